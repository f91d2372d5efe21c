"""controller.qp_solver: OSQP and DAQP behind one interface agree with clarabel, stay correct across
value-only updates, report infeasibility honestly, and reject bad shapes/patterns with a clear error."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from amber_hil.controller.qp_solver import QpShapeError, make_solver

BACKENDS = ["osqp", "daqp"]
TIGHT = {"osqp": dict(eps_abs=1e-8, eps_rel=1e-8, max_iter=20000), "daqp": {}}


def small_qp(rng):
    """6 variables, 2 equality rows, 4 inequality rows, 6 box rows; P has a structural zero."""
    n = 6
    M = rng.normal(size=(n, n))
    P = M @ M.T + 0.5 * np.eye(n)
    P[0, 5] = P[5, 0] = 0.0  # kept as an explicit structural entry below
    mask = np.abs(P) > 0
    mask[0, 5] = mask[5, 0] = True
    P = sp.csc_matrix(
        (
            P.T[mask.T],
            np.nonzero(mask.T)[1],  # column-major data, explicit zero kept
            np.concatenate([[0], np.cumsum(mask.sum(axis=0))]),
        ),
        shape=(n, n),
    )
    q = rng.normal(size=n)
    Aeq = rng.normal(size=(2, n))
    Ain = rng.normal(size=(4, n))
    A = sp.csc_matrix(np.vstack([Aeq, Ain, np.eye(n)]))
    x_feas = rng.normal(size=n) * 0.3
    beq = Aeq @ x_feas
    l = np.concatenate([beq, np.full(4, -np.inf), np.full(n, -1.0)])
    u = np.concatenate([beq, Ain @ x_feas + 0.05, np.full(n, 1.0)])
    return P, q, A, l, u


def perturbed(P, A, rng, factor):
    """P scaled by `factor` (stays PD and symmetric) and A with its first 12 entries nudged: new
    values, the same pattern."""
    P2 = P.copy()
    P2.data *= factor
    A2 = A.copy()
    A2.data[:12] += 0.05 * rng.normal(size=12)
    return P2, A2


def explicit_zero_pattern_ok(P):
    return P.nnz == 36 and P.has_canonical_format


@pytest.mark.parametrize("name", BACKENDS)
def test_backends_match_clarabel_on_equality_and_inequality_qp(name, reference_qp):
    rng = np.random.default_rng(1)
    P, q, A, l, u = small_qp(rng)
    assert explicit_zero_pattern_ok(P)
    x_ref, status = reference_qp(P, q, A, l, u)
    assert status == "Solved"
    s = make_solver(name, **TIGHT[name])
    s.setup(P, q, A, l, u)
    sol = s.solve()
    assert sol.solved and sol.status.startswith("solved")
    assert sol.iterations > 0
    np.testing.assert_allclose(sol.x, x_ref, atol=1e-6)
    # the equalities hold and some inequality is active (so the test exercises the active set)
    Ax = A @ sol.x
    np.testing.assert_allclose(Ax[:2], u[:2], atol=1e-6)
    assert np.any(np.abs(Ax[2:] - u[2:]) < 1e-6) or np.any(np.abs(Ax[2:] - l[2:]) < 1e-6)


@pytest.mark.parametrize("name", BACKENDS)
def test_value_updates_without_setup_track_clarabel(name, reference_qp):
    rng = np.random.default_rng(2)
    P, q, A, l, u = small_qp(rng)
    s = make_solver(name, **TIGHT[name])
    s.setup(P, q, A, l, u)
    s.solve()
    for k in range(6):
        P2, A2 = perturbed(P, A, rng, 1.0 + 0.2 * k)
        q2 = rng.normal(size=6)
        l2, u2 = l.copy(), u.copy()
        l2[:2] = u2[:2] = A2[:2].toarray() @ (0.2 * rng.normal(size=6))
        which = k % 3
        kwargs = dict(q=q2, l=l2, u=u2)
        if which >= 1:
            kwargs["P"] = P2
        if which >= 2:
            kwargs["A"] = A2
        s.update(**kwargs)
        Pk = P2 if which >= 1 else P
        Ak = A2 if which >= 2 else A
        x_ref, status = reference_qp(Pk, q2, Ak, l2, u2)
        sol = s.solve()
        if status == "Solved":
            assert sol.solved, sol.status
            np.testing.assert_allclose(sol.x, x_ref, atol=1e-5)
        else:
            assert not sol.solved
        P, A = Pk, Ak


def test_data_refilled_in_place_in_same_matrix_is_picked_up():
    rng = np.random.default_rng(3)
    P, q, A, l, u = small_qp(rng)
    for name in BACKENDS:
        s = make_solver(name, **TIGHT[name])
        s.setup(P, q, A, l, u)
        x0 = s.solve().x.copy()
        P.data *= 3.0  # the caller's own matrix, refilled in place: the fast path
        s.update(P=P)
        x1 = s.solve().x.copy()
        P.data /= 3.0
        s.update(P=P)
        x2 = s.solve().x.copy()
        assert np.abs(x1 - x0).max() > 1e-3
        np.testing.assert_allclose(x2, x0, atol=1e-6)


@pytest.mark.parametrize("name", BACKENDS)
def test_jointly_infeasible_rows_report_unsolved_with_nan(name):
    P = sp.csc_matrix(np.eye(2))
    q = np.array([-1.0, -1.0])
    A = sp.csc_matrix(np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
    l = np.array([-np.inf, 1.0, -1.0])
    u = np.array([0.0, np.inf, 1.0])  # x0 <= 0 and x0 >= 1: infeasible, each row is consistent
    s = make_solver(name)
    s.setup(P, q, A, l, u)
    sol = s.solve()
    assert not sol.solved
    assert "infeasible" in sol.status
    assert np.all(np.isnan(sol.x))
    # recovery: make it feasible by an update only
    s.update(l=np.array([-np.inf, -1.0, -1.0]))
    sol = s.solve()
    assert sol.solved
    np.testing.assert_allclose(sol.x, [0.0, 1.0], atol=1e-4)


@pytest.mark.parametrize("name", BACKENDS)
def test_crossed_bounds_after_setup_are_reported_not_silently_ignored(name):
    # OSQP 1.1.3 and DAQP 0.11 on their own accept l > u after setup and return a point marked solved.
    P = sp.csc_matrix(np.eye(2))
    A = sp.csc_matrix(np.array([[1.0, 1.0]]))
    s = make_solver(name)
    s.setup(P, np.array([-1.0, -1.0]), A, np.array([-np.inf]), np.array([1.0]))
    assert s.solve().solved
    s.update(l=np.array([3.0]), u=np.array([2.0]))
    sol = s.solve()
    assert not sol.solved
    assert "l > u" in sol.status
    assert np.all(np.isnan(sol.x))


@pytest.mark.parametrize("name", BACKENDS)
def test_bad_shape_or_pattern_in_update_raises_and_changes_nothing(name):
    rng = np.random.default_rng(4)
    P, q, A, l, u = small_qp(rng)
    s = make_solver(name, **TIGHT[name])
    s.setup(P, q, A, l, u)
    x_before = s.solve().x.copy()
    with pytest.raises(QpShapeError, match="q has shape"):
        s.update(q=np.zeros(5))
    with pytest.raises(QpShapeError, match="u has shape"):
        s.update(u=np.zeros(A.shape[0] + 1))
    A_other = A.copy().tolil()
    A_other[2, 0] = 0.0
    A_other[2, 1] = 7.0
    A_other = sp.csc_matrix(A_other)
    A_other.eliminate_zeros()
    with pytest.raises(QpShapeError, match="pattern"):
        s.update(A=A_other)
    with pytest.raises(QpShapeError, match="csc_matrix with the setup.. pattern or a dense float64"):
        s.update(P=P.toarray().astype(np.float32))
    with pytest.raises(QpShapeError, match=r"shape \(6, 6\)"):
        s.update(P=np.eye(7))
    with pytest.raises(QpShapeError, match="shape"):
        s.update(A=sp.csc_matrix(np.ones((3, 6))))
    np.testing.assert_allclose(s.solve().x, x_before, atol=1e-8)


@pytest.mark.parametrize("name", BACKENDS)
def test_a_dense_update_solves_what_the_same_csc_update_solves(name, reference_qp):
    """Only the setup pattern's entries of a dense P or A are read, and mixing dense and csc updates
    never reuses a factorisation built from other values."""
    rng = np.random.default_rng(9)
    P, q, A, l, u = small_qp(rng)
    s = make_solver(name, **TIGHT[name])
    s.setup(P, q, A, l, u)
    s.solve()
    for k in range(4):
        P2, A2 = perturbed(P, A, rng, 1.0 + 0.3 * k)
        Pd, Ad = P2.toarray(), A2.toarray()
        Ad[6, 1] = 50.0  # off the pattern (x0's box row): read, it would bind and move the solution
        x_ref, status = reference_qp(P2, q, A2, l, u)
        assert status == "Solved"
        if k % 2:
            s.update(P=Pd, A=Ad)
        else:
            s.update(P=P2, A=A2)
        np.testing.assert_allclose(s.solve().x, x_ref, atol=1e-6)
    # back to the setup values, once dense after a csc update of other values
    s.update(P=P.toarray(), A=A.toarray())
    x_ref, _ = reference_qp(P, q, A, l, u)
    np.testing.assert_allclose(s.solve().x, x_ref, atol=1e-6)


def test_daqp_reports_an_indefinite_P_as_nonconvex_and_recovers_when_it_is_definite_again():
    """DAQP's own solve after an update with an indefinite H returns NaN marked optimal: the wrapper
    must report it unsolved, and solve again once P is positive definite."""
    rng = np.random.default_rng(5)
    P, q, A, l, u = small_qp(rng)
    s = make_solver("daqp")
    s.setup(P, q, A, l, u)
    x_good = s.solve().x.copy()
    bad = P.copy()
    bad.data[:] = -bad.data
    s.update(P=bad)
    sol = s.solve()
    assert not sol.solved and "nonconvex" in sol.status and np.isnan(sol.x).all()
    s.update(P=P)
    sol = s.solve()
    assert sol.solved
    np.testing.assert_allclose(sol.x, x_good, atol=1e-8)


def test_setup_rejects_upper_triangular_P_and_unknown_names():
    P = sp.csc_matrix(np.array([[2.0, 1.0], [0.0, 2.0]]))
    A = sp.csc_matrix(np.eye(2))
    for name in BACKENDS:
        with pytest.raises(QpShapeError, match="FULL symmetric"):
            make_solver(name).setup(P, np.zeros(2), A, -np.ones(2), np.ones(2))
    with pytest.raises(ValueError, match="unknown QP solver 'gurobi'"):
        make_solver("gurobi")
    with pytest.raises(ValueError, match="unknown daqp setting"):
        make_solver("daqp", max_iter=3)
    with pytest.raises(RuntimeError, match="setup"):
        make_solver("osqp").solve()


def test_iteration_limit_is_reported_unsolved():
    rng = np.random.default_rng(5)
    P, q, A, l, u = small_qp(rng)
    s = make_solver("osqp", max_iter=2, check_termination=1, polishing=False)
    s.setup(P, q, A, l, u)
    sol = s.solve()
    assert not sol.solved
    assert "maximum iterations" in sol.status
    assert np.all(np.isnan(sol.x))
