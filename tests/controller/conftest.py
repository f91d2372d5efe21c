"""Shared test helpers for the controller package.

`reference_qp` is an independent QP solver (clarabel, a test-only dependency, interior point) used to
check OSQP/DAQP answers: same problem form as controller.qp_solver, ½xᵀPx + qᵀx, l ≤ Ax ≤ u.
"""

from __future__ import annotations

import clarabel
import numpy as np
import pytest
import scipy.sparse as sp


def clarabel_solve(P, q, A, l, u):
    """Solve with clarabel; returns (x, status string). Rows with l == u become equalities."""
    P = sp.csc_matrix(P)
    A = sp.csc_matrix(A)
    l = np.asarray(l, dtype=float)
    u = np.asarray(u, dtype=float)
    eq = np.isclose(l, u, rtol=0.0, atol=0.0)
    hi = ~eq & (u < 1e20)
    lo = ~eq & (l > -1e20)
    blocks = [A[eq], A[hi], -A[lo]]
    rhs = np.concatenate([u[eq], u[hi], -l[lo]])
    Ac = sp.vstack(blocks, format="csc")
    cones = []
    if eq.sum():
        cones.append(clarabel.ZeroConeT(int(eq.sum())))
    if hi.sum() + lo.sum():
        cones.append(clarabel.NonnegativeConeT(int(hi.sum() + lo.sum())))
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = 1e-10
    settings.tol_gap_rel = 1e-10
    settings.tol_feas = 1e-10
    solver = clarabel.DefaultSolver(sp.triu(P, format="csc"), np.asarray(q, dtype=float), Ac, rhs, cones, settings)
    sol = solver.solve()
    return np.array(sol.x), str(sol.status)


@pytest.fixture
def reference_qp():
    return clarabel_solve
