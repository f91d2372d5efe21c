"""The CLF-QP of eq. (22) as one problem: its variables, rows and fixed sparsity pattern.

`ClfQp` lays out x = (ū, U, δ[, slacks]) and the rows (CLF (12), holonomic (11, 13), ZMP and friction
(10), torque/force boxes, the MPC block (16-21), terminal rows (17) and the bridge (22)); the
controller (controller.unified) fills its dense scratch matrices each tick and `_Pattern` hands the
solver the values in a csc structure that never changes. docs/design.md §3 has the row table.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp

from amber_hil.controller.config import ControllerConfig
from amber_hil.controller.outputs import (
    FORCE_SLICE,
    N_U,
    N_UBAR,
)
from amber_hil.controller.qp_solver import make_solver
from amber_hil.robot.description import SIDES, RobotDescription

INF = math.inf


class _Pattern:
    """A dense scratch matrix plus the fixed csc pattern taken from it each tick (values only).

    `entry_scale` (one factor per structural entry) applies the variable scaling of `ClfQp`.
    """

    def __init__(self, mask: np.ndarray, row_scale: np.ndarray, col_scale: np.ndarray) -> None:
        rows, cols = np.nonzero(mask)
        self.dense = np.zeros(mask.shape)
        ones = np.ones(rows.size)
        self.csc = sp.csc_matrix((ones, (rows, cols)), shape=mask.shape)
        self.csc.sort_indices()
        if self.csc.nnz != rows.size:
            raise AssertionError("pattern lost structural entries")
        col_of = np.repeat(np.arange(mask.shape[1]), np.diff(self.csc.indptr))
        self._flat = (self.csc.indices * mask.shape[1] + col_of).astype(np.intp)
        self._ravel = self.dense.reshape(-1)
        self._entry_scale = row_scale[self.csc.indices] * col_scale[col_of]

    def refresh(self) -> sp.csc_matrix:
        np.take(self._ravel, self._flat, out=self.csc.data)
        self.csc.data *= self._entry_scale
        return self.csc


class ClfQp:
    """The rows and cost above for one problem instance; `slack` adds the ZMP slacks (fallback)."""

    def __init__(
        self, robot: RobotDescription, config: ControllerConfig, n_mpc: int, terminal: bool, slack: bool
    ) -> None:
        qp = config.qp
        self.n_mpc = N = n_mpc
        self.iU = slice(N_UBAR, N_UBAR + N)
        self.i_delta = N_UBAR + N
        self.i_sf = self.i_delta + 1 if slack else None
        self.i_sm = self.i_delta + 2 if slack and N else None
        self.n = self.i_delta + 1 + (1 if slack else 0) + (1 if slack and N else 0)
        r = 0
        self.r_clf = r
        r += 1
        self.r_hol = slice(r, r + 6)
        r += 6
        self.r_zmp = slice(r, r + 4)
        r += 4
        self.r_fric = slice(r, r + 4)
        r += 4
        self.r_box = slice(r, r + N_UBAR)
        r += N_UBAR
        self.r_delta = r
        r += 1
        self.r_mpc = slice(r, r + N)
        r += N
        self.r_term = slice(r, r + (2 if terminal and N else 0))
        r += 2 if terminal and N else 0
        self.r_bridge = r if N else None
        r += 1 if N else 0
        self.r_slack = slice(r, r + (self.n - self.i_delta - 1))
        r += self.n - self.i_delta - 1
        self.r_mpc2 = slice(r, r + (N if slack else 0))
        r += N if slack else 0
        self.m = r

        n, m = self.n, self.m
        maskA = np.zeros((m, n), dtype=bool)
        maskA[self.r_clf, :N_UBAR] = True
        maskA[self.r_clf, self.i_delta] = True
        maskA[self.r_hol, :N_UBAR] = True
        maskA[self.r_box, :N_UBAR] = np.eye(N_UBAR, dtype=bool)
        maskA[self.r_delta, self.i_delta] = True
        if N:
            maskA[self.r_mpc, self.iU] = np.tril(np.ones((N, N), dtype=bool))
            maskA[self.r_term, self.iU] = True
            maskA[self.r_bridge, :N_UBAR] = True
            maskA[self.r_bridge, self.iU] = True
        Ad = np.zeros((m, n))
        heel = robot.sole.heel_m - qp.zmp_margin
        toe = robot.sole.toe_m - qp.zmp_margin
        mu = qp.friction_mu
        for k, side in enumerate(SIDES):
            fs = FORCE_SLICE[side]
            fx, fz, ty = fs.start, fs.start + 1, fs.start + 2
            zr, fr = self.r_zmp.start + 2 * k, self.r_fric.start + 2 * k
            # Single-foot ZMP = x_sole − τ_y/F_z (model_terms): heel ≤ −τ_y/F_z ≤ toe, times F_z > 0.
            Ad[zr, ty], Ad[zr, fz] = -1.0, heel  # −τ_y + heel F_z ≥ 0
            Ad[zr + 1, ty], Ad[zr + 1, fz] = -1.0, -toe  # −τ_y − toe F_z ≤ 0
            Ad[fr, fx], Ad[fr, fz] = 1.0, -mu  # F_x − μF_z ≤ 0
            Ad[fr + 1, fx], Ad[fr + 1, fz] = 1.0, mu  # F_x + μF_z ≥ 0
            maskA[zr : zr + 2, [ty, fz]] = True
            maskA[fr : fr + 2, [fx, fz]] = True
            if slack:
                Ad[zr, self.i_sf], Ad[zr + 1, self.i_sf] = 1.0, -1.0
                maskA[zr : zr + 2, self.i_sf] = True
        Ad[self.r_box, :N_UBAR] = np.eye(N_UBAR)
        Ad[self.r_delta, self.i_delta] = 1.0
        Ad[self.r_clf, self.i_delta] = -1.0
        if slack:
            for j, i in enumerate(range(self.i_delta + 1, n)):
                Ad[self.r_slack.start + j, i] = 1.0
                maskA[self.r_slack.start + j, i] = True
            if N:
                maskA[self.r_mpc, self.i_sm] = True
                maskA[self.r_mpc2, self.iU] = np.tril(np.ones((N, N), dtype=bool))
                maskA[self.r_mpc2, self.i_sm] = True
                Ad[self.r_mpc, self.i_sm] = 1.0  # B U + σ_m ≥ a − A x₀
                Ad[self.r_mpc2, self.i_sm] = -1.0  # B U − σ_m ≤ b − A x₀
        # Variable scaling z = S z̃: torques in 10 N·m, forces in 100 N, τ_y in 10 N·m, so every
        # entry of z̃ is O(1) and OSQP's relative tolerance (eps_rel·‖z‖∞) does not become
        # millimetres on the MPC rows because a normal force is 276 N.
        self.scale = np.ones(n)
        self.scale[:N_U] = 10.0
        for side in SIDES:
            fs = FORCE_SLICE[side]
            self.scale[fs] = (100.0, 100.0, 10.0)
        self._q_scaled = np.zeros(n)
        self.x = np.zeros(n)  # the last solution, unscaled
        self.Apat = _Pattern(maskA, np.ones(m), self.scale)
        self.Apat.dense[:] = Ad

        maskP = np.zeros((n, n), dtype=bool)
        maskP[:N_UBAR, :N_UBAR] = True
        maskP[self.iU, self.iU] = True
        maskP[np.arange(self.i_delta, n), np.arange(self.i_delta, n)] = True
        self.Ppat = _Pattern(maskP, self.scale, self.scale)
        Pd = self.Ppat.dense
        Pd[self.i_delta, self.i_delta] = 2.0 * config.clf.relaxation_weight
        for i in range(self.i_delta + 1, n):
            Pd[i, i] = 2.0 * qp.zmp_slack_weight
        self.reg = np.r_[np.full(N_U, qp.regularisation_torque), np.full(2 * 3, qp.regularisation_force)]
        self.reg_matrix = np.diag(2.0 * self.reg)  # added to 2AᵀA each tick
        self.q = np.zeros(n)
        if slack:
            self.q[self.i_delta + 1 :] = qp.zmp_slack_weight  # linear part: an exact penalty
        self.l = np.full(m, -INF)
        self.u = np.full(m, INF)
        self.l[self.r_zmp] = [0.0, -INF, 0.0, -INF]
        self.u[self.r_zmp] = [INF, 0.0, INF, 0.0]
        self.l[self.r_fric] = [-INF, 0.0, -INF, 0.0]
        self.u[self.r_fric] = [0.0, INF, 0.0, INF]
        self.l[self.r_delta] = 0.0
        self.l[self.r_slack] = 0.0
        self.u_max = robot.limits.torque_nm
        self.l[self.r_box.start : self.r_box.start + N_U] = -self.u_max
        self.u[self.r_box.start : self.r_box.start + N_U] = self.u_max
        self.solver = make_solver(qp.solver)
        np.multiply(self.q, self.scale, out=self._q_scaled)
        self.solver.setup(self.Ppat.refresh(), self._q_scaled, self.Apat.refresh(), self.l, self.u)

    def solve(self):
        """Update + warm solve; on success `self.x` (and the returned solution's x) is unscaled."""
        if self.solver.scale_invariant:
            # the scaling is for OSQP's tolerances; a backend it does not change gets the dense rows as they are
            self.solver.update(P=self.Ppat.dense, q=self.q, A=self.Apat.dense, l=self.l, u=self.u)
            sol = self.solver.solve()
            if sol.solved:
                np.copyto(self.x, sol.x)
                sol.x = self.x
            return sol
        np.multiply(self.q, self.scale, out=self._q_scaled)
        self.solver.update(P=self.Ppat.refresh(), q=self._q_scaled, A=self.Apat.refresh(), l=self.l, u=self.u)
        sol = self.solver.solve()
        if sol.solved:
            np.multiply(sol.x, self.scale, out=self.x)
            sol.x = self.x
        return sol

    def scaled_problem(self) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray]:
        """P, q, A (scaled variables z̃ = z / scale) of the last solve and its scaled solution (NaN if
        unsolved), whichever form the backend was given: for records and solver benchmarks."""
        np.multiply(self.q, self.scale, out=self._q_scaled)
        x = self.solver._x
        scaled_x = x / self.scale if self.solver.scale_invariant else x.copy()
        return self.Ppat.refresh(), self._q_scaled, self.Apat.refresh(), scaled_x
