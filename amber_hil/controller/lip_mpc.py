"""LIP-MPC of paper §III-D: prediction matrices (eq. 16), ZMP bounds and goals over three domains
(eq. 18), cost (eq. 19–21), optional terminal equalities (eq. 17–18), and the bridge data of eq. 22.

State x = (x_c, ẋ_c, x_z) (COM position, COM velocity, ZMP; world x, m and m/s), input U_k = ZMP
velocity held over sample k (eq. 5). LIP: ẍ_c = ω²(x_c − x_z), ω² = g/z0 (eq. 4). Discretisation
"zoh" (exact, default) or "euler" (the paper's eq. 5). A terminal capture-point cost
w_capture·(λ^(−N)(ξ_N − x_z,N^goal))² keeps the divergent mode ξ = x_c + ẋ_c/ω bounded after the
horizon; it adds no rows. The bridge's ZMP is x_z(t + τ) = x_z0 + τ·U₀, τ = `bridge_lead` (default
ΔT); x0's x_z is usually `predict_zmp(elapsed)`. Matrices, the capture cost's measurements and the
bridge in detail: docs/design.md §3, "The LIP-MPC".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import scipy.sparse as sp

from amber_hil.controller.gait import Horizon
from amber_hil.controller.qp_solver import QpSolution, make_solver
from amber_hil.schema.controller import MpcParams

DISCRETISATIONS = ("zoh", "euler")


def squat_com_height(robot) -> float:
    """COM height (m) of the robot's initial squat with the soles on the ground: the LIP's z0."""
    data = robot.new_data()
    pin.centerOfMass(robot.model, data, robot.squat_configuration())
    return float(data.com[0][2])


def lip_discrete(omega: float, dt: float, method: str = "zoh") -> tuple[np.ndarray, np.ndarray]:
    """(A_d (3,3), B_d (3,)) of the LIP with ZMP-velocity input, exact ZOH or forward Euler (eq. 5)."""
    if method == "zoh":
        c, s = np.cosh(omega * dt), np.sinh(omega * dt)
        Ad = np.array([[c, s / omega, 1.0 - c], [omega * s, c, -omega * s], [0.0, 0.0, 1.0]])
        Bd = np.array([dt - s / omega, 1.0 - c, dt])
    elif method == "euler":
        w2 = omega * omega
        Ad = np.array([[1.0, dt, 0.0], [w2 * dt, 1.0, -w2 * dt], [0.0, 0.0, 1.0]])
        Bd = np.array([0.0, 0.0, dt])
    else:
        raise ValueError(f"discretisation must be one of {DISCRETISATIONS}, got {method!r}")
    return Ad, Bd


@dataclass
class MpcBlocks:
    """The MPC's pieces of a QP in U (N,), refilled in place by LipMpc.qp_blocks.

    cost ½UᵀH U + fᵀU (eq. 20–21 plus the capture-point term); zmp rows lower ≤ G U ≤ upper (eq. 18,
    G = B_zmp); terminal rows T U = t_rhs (eq. 17–18 recombined as scaled-ξ_N and s_N rows, see
    LipMpc.__init__; used only if terminal_constraints);
    bridge: x_z(t + τ) = bridge_row·U + bridge_const[0] (eq. 22).
    """

    H: np.ndarray
    f: np.ndarray
    G: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    T: np.ndarray
    t_rhs: np.ndarray
    x_goal: np.ndarray  # (x_c^goal, ẋ_c^goal) of the terminal rule
    bridge_row: np.ndarray
    bridge_const: np.ndarray  # (1,)
    zmp_free: np.ndarray  # A_zmp x0: the ZMP plan with U = 0


@dataclass
class MpcSolution:
    U: np.ndarray
    X_c: np.ndarray
    X_cv: np.ndarray
    X_z: np.ndarray
    com_acceleration: float  # ω²(x_c0 − x_z(t + τ)): the LIP's COM acceleration the bridge implies
    zmp_bridge: float  # x_z(t + τ)
    capture_gap: float  # λ^(−N)(ξ_N − x_z,N^goal), m: ≈ 0 when the plan is capturable; large = falling
    qp: QpSolution

    @property
    def solved(self) -> bool:
        return self.qp.solved


class LipMpc:
    """Prediction matrices built once; qp_blocks fills the QP data; solve runs it on its own QpSolver."""

    def __init__(self, params: MpcParams, solver: str = "osqp", **solver_settings) -> None:
        self.params = p = params
        n, w = p.n, p.omega
        self.omega = w
        self.Ad, self.Bd = lip_discrete(w, p.dt, p.discretisation)
        # eq. 16 by recursion: X_k = A_d^k x0 + Σ_j A_d^(k−1−j) B_d U_j, rows k = 1..N
        A_pred = np.zeros((n, 3, 3))
        B_pred = np.zeros((n, 3, n))
        Ak = np.eye(3)
        for k in range(n):
            Ak = self.Ad @ Ak
            A_pred[k] = Ak
            if k:
                B_pred[k] = self.Ad @ B_pred[k - 1]
            B_pred[k][:, k] = self.Bd
        self.A_com, self.A_comv, self.A_zmp = (np.ascontiguousarray(A_pred[:, i, :]) for i in range(3))
        self.B_com, self.B_comv, self.B_zmp = (np.ascontiguousarray(B_pred[:, i, :]) for i in range(3))
        self._Bz_T = np.ascontiguousarray(self.B_zmp.T)
        # The divergent mode grows by λ = max|eig(A_d)| (e^{ωΔT} for ZOH) per sample, so ξ_N's row has
        # entries ~λ^N ≈ 1e5 for a 3 s horizon: a cost or constraint on it as such wrecks the QP's
        # conditioning (OSQP hits max_iter). Rows on ξ_N are therefore scaled by λ^(−N): the scaled
        # residual λ^(−N)(ξ_N − goal) is the gap, in metres, between the DCM now and the DCM that the
        # planned ZMP (held at its last goal after the horizon) keeps bounded.
        lam_n = float(np.max(np.abs(np.linalg.eigvals(self.Ad)))) ** n
        self.unstable_gain = lam_n
        self.a_xi = (self.A_com[-1] + self.A_comv[-1] / w) / lam_n
        self.c_xi = (self.B_com[-1] + self.B_comv[-1] / w) / lam_n
        # the stable component s = x_c − ẋ_c/ω at N: decays, so its row is well scaled as is
        self.a_s = self.A_com[-1] - self.A_comv[-1] / w
        self.c_s = self.B_com[-1] - self.B_comv[-1] / w
        H = (
            2.0 * p.w_input * np.eye(n)
            + 2.0 * p.w_zmp * self._Bz_T @ self.B_zmp
            + 2.0 * p.w_capture * np.outer(self.c_xi, self.c_xi)
        )
        H = 0.5 * (H + H.T)
        bridge_row = np.zeros(n)
        bridge_row[0] = p.lead
        # What qp_blocks computes is linear in (x0, X_z^goal): A_zmp x0; f (eq. 21 plus the capture
        # term); the terminal rows' right-hand sides for the "rest" goal (x_goal = X_z,N^goal,
        # ẋ_goal = 0, so ξ_goal = s_goal = X_z,N^goal). One (2N + 2) × (3 + N) matrix gives them all.
        last = np.zeros(n)
        last[-1] = 1.0
        f_x0 = 2.0 * p.w_zmp * self._Bz_T @ self.A_zmp + 2.0 * p.w_capture * np.outer(self.c_xi, self.a_xi)
        f_goal = -2.0 * p.w_zmp * self._Bz_T - 2.0 * p.w_capture / lam_n * np.outer(self.c_xi, last)
        self._affine = np.block(
            [
                [self.A_zmp, np.zeros((n, n))],
                [f_x0, f_goal],
                [-self.a_xi[None, :], last[None, :] / lam_n],
                [-self.a_s[None, :], last[None, :]],
            ]
        )
        self._x0_goal = np.zeros(3 + n)
        self._affine_out = np.zeros(2 * n + 2)
        self.blocks = MpcBlocks(
            H=H,
            f=self._affine_out[n : 2 * n],
            G=self.B_zmp,
            lower=np.zeros(n),
            upper=np.zeros(n),
            T=np.vstack([self.c_xi, self.c_s]),
            t_rhs=self._affine_out[2 * n :],
            x_goal=np.zeros(2),
            bridge_row=bridge_row,
            bridge_const=np.zeros(1),
            zmp_free=self._affine_out[:n],
        )
        self._tmp = np.zeros(n)
        # own QP for the standalone / sequential use: U only; rows = ZMP bounds (+ 2 terminal rows)
        self._solver = make_solver(solver, **solver_settings)
        self._P = _dense_csc(H)
        rows = [self.B_zmp] + ([self.blocks.T] if p.terminal_constraints else [])
        self._A = _dense_csc(np.vstack(rows), lower_triangular_rows=n)
        m = self._A.shape[0]
        self._l = np.zeros(m)
        self._u = np.zeros(m)
        self._is_setup = False
        self.solution = MpcSolution(
            np.zeros(n),
            np.zeros(n),
            np.zeros(n),
            np.zeros(n),
            0.0,
            0.0,
            0.0,
            QpSolution(np.zeros(n), "unsolved", False, 0, 0.0),
        )
        self._x0 = np.zeros(3)

    @property
    def n(self) -> int:
        return self.params.n

    def qp_blocks(self, x0: np.ndarray, horizon: Horizon) -> MpcBlocks:
        """Fill self.blocks for state x0 = (x_c, ẋ_c, x_z) and the horizon's bounds and goals."""
        p, b = self.params, self.blocks
        if horizon.n != p.n or not abs(horizon.dt - p.dt) <= 1e-8 + 1e-5 * abs(p.dt):  # np.isclose's rule
            raise ValueError(
                f"horizon has n={horizon.n}, dt={horizon.dt}; this MPC needs n={p.n}, dt={p.dt}: "
                f"make it with schedule.new_horizon({p.n}, {p.dt})"
            )
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (3,) or not math.isfinite(sum(x0.tolist())):  # a NaN or ±inf makes the sum one
            raise ValueError(f"MPC state x0 must be finite (x_c, ẋ_c, x_z), got {x0!r}")
        goal = horizon.zmp_goal
        xg = self._x0_goal
        xg[:3] = x0
        xg[3:] = goal
        # zmp_free = A_zmp x0; eq. 21: f = 2ω2 B_zmpᵀ(A_zmp x0 − X_z^goal) + 2w_c c_ξ (a_ξ·x0 − goal_N);
        # terminal rows: eq. 17–18, rule "rest": x_c,N = goal, ẋ_c,N = 0, written as the equivalent
        # pair λ^(−N)(ξ_N − ξ_goal) = 0 and s_N − s_goal = 0 (an invertible recombination of the two
        # rows, same solution set, well conditioned). All four in the one product of __init__.
        np.dot(self._affine, xg, out=self._affine_out)
        # eq. 18: a − A_zmp x0 ≤ B_zmp U ≤ b − A_zmp x0
        np.subtract(horizon.a, b.zmp_free, out=b.lower)
        np.subtract(horizon.b, b.zmp_free, out=b.upper)
        b.x_goal[0] = goal[-1]
        b.x_goal[1] = 0.0
        b.bridge_const[0] = x0[2]
        return b

    def solve(self, x0: np.ndarray, horizon: Horizon) -> MpcSolution:
        """The MPC-QP (eq. 20) alone, warm-started on this object's solver."""
        b = self.qp_blocks(x0, horizon)
        n = self.n
        self._l[:n] = b.lower
        self._u[:n] = b.upper
        if self.params.terminal_constraints:
            self._l[n:] = b.t_rhs
            self._u[n:] = b.t_rhs
        if not self._is_setup:
            self._solver.setup(self._P, b.f, self._A, self._l, self._u)
            self._is_setup = True
        else:
            self._solver.update(q=b.f, l=self._l, u=self._u)
        qp = self._solver.solve()
        s = self.solution
        s.qp = qp
        np.copyto(self._x0, x0)
        np.copyto(s.U, qp.x)
        for X, A, B in (
            (s.X_c, self.A_com, self.B_com),
            (s.X_cv, self.A_comv, self.B_comv),
            (s.X_z, self.A_zmp, self.B_zmp),
        ):
            np.dot(A, self._x0, out=X)
            np.dot(B, s.U, out=self._tmp)
            X += self._tmp
        s.zmp_bridge = float(b.bridge_row @ s.U + b.bridge_const[0])
        s.com_acceleration = self.omega**2 * (self._x0[0] - s.zmp_bridge)
        s.capture_gap = float(self.a_xi @ self._x0 + self.c_xi @ s.U - horizon.zmp_goal[-1] / self.unstable_gain)
        return s

    def predict_zmp(self, elapsed: float) -> float:
        """The last solved plan's ZMP `elapsed` s after its x0 (x_z0 + U_0·elapsed, exact for elapsed ≤ dt)."""
        return float(self._x0[2] + self.solution.U[0] * elapsed)


def _dense_csc(M: np.ndarray, lower_triangular_rows: int = 0) -> sp.csc_matrix:
    """csc with every entry structural (so values can change without changing the pattern), except the
    strictly upper triangle of the first `lower_triangular_rows` rows (B_zmp is lower-triangular)."""
    mask = np.ones(M.shape, dtype=bool)
    k = lower_triangular_rows
    if k:
        mask[:k, :k] = np.tril(np.ones((k, k), dtype=bool))
    col, row = np.nonzero(mask.T)  # column-major order, matching M.T[mask.T]
    out = sp.csc_matrix((M.T[mask.T], (row, col)), shape=M.shape)
    out.sort_indices()
    return out
