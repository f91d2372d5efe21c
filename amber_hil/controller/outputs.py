"""Walking outputs of paper §III-C and the affine map from ū to their accelerations, eq. (8).

y = y_a(q) − y_d(t), stacked in a fixed order so the QP never changes shape between domains:
x_com − x_c^d (only when the COM x is an output: the sequential baseline; the unified QP drives x_com
through the bridge row, paper §IV "first adjustment"), z_com − z0 (the LIP's constant height), torso
pitch − 0, then, in single support only, the swing sole's x − x_d(t), z − z_d(t) and pitch − 0 (it
lands flat). Inactive rows are zero in y, ẏ, J_y and the drift, so they add nothing to V, the CLF
row or the cost (the CLF's P is output-decoupled, see `clf`).

With q̈ = D⁻¹(B̄ū − H) (eq. 2): ÿ_a = J_y q̈ + J̇_y q̇ = A ū + L_f²y_a with A = J_y D⁻¹ B̄ and
L_f²y_a = J̇_y q̇ − J_y D⁻¹ H. All buffers are preallocated and filled in place each tick.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg.lapack

from amber_hil.robot.description import RobotDescription
from amber_hil.robot.model_terms import ModelTerms

N_U = 6  # joint torques
N_F = 3  # (Fx, Fz, τy) per foot
N_UBAR = N_U + 2 * N_F  # ū = [u; F_left; F_right]
FORCE_SLICE = {"left": slice(N_U, N_U + N_F), "right": slice(N_U + N_F, N_UBAR)}
PITCH = 2  # q index of the torso pitch


@dataclass(frozen=True)
class SwingProfile:
    """Time shape of the swing foot (paper §III-C: smooth polynomials, zero boundary vel and acc).

    x: quintic blend s ↦ 10s³ − 15s⁴ + 6s⁵ from the lift-off x to the target x, with
       s = t / (x_fraction · T_SS): the foot stops moving forward before it lands, so the touchdown
       impulse has no horizontal part from the swing (the plant checks its friction cone);
    z: stride_height · 64 s³(1 − s)³ (peak stride_height at s = ½, zero vel/acc at both ends), plus a
       quintic blend to −touchdown_depth, with s = t / T_SS: the sole reaches the ground slightly
       before the end of single support, so contact is made by a touchdown, not by the clock.
    s is clipped to [0, 1]. After T_SS (a late landing: the ground lower than planned) z goes on down
    at `search_velocity` to at most `search_depth` below the ground, until the foot finds it.
    """

    stride_height: float = 0.05
    touchdown_depth: float = 0.003
    x_fraction: float = 0.85
    search_velocity: float = 0.0
    search_depth: float = 0.0


def _blend(s: float) -> tuple[float, float, float]:
    """Quintic 0→1 with zero first and second derivative at both ends: value, d/ds, d²/ds²."""
    s2 = s * s
    s3 = s2 * s
    return (10 * s3 - 15 * s3 * s + 6 * s3 * s2, 30 * s2 - 60 * s3 + 30 * s2 * s2, 60 * s - 180 * s2 + 120 * s3)


def _bump(s: float) -> tuple[float, float, float]:
    """64 s³(1 − s)³: 0 at both ends with zero first and second derivatives, 1 at s = ½."""
    a, b = s, 1.0 - s
    return (
        64 * a**3 * b**3,
        64 * (3 * a * a * b**3 - 3 * a**3 * b * b),
        64 * (6 * a * b**3 - 18 * a * a * b * b + 6 * a**3 * b),
    )


class SwingTrajectory:
    """Desired swing-sole (x, z, pitch) with first and second time derivatives for one step."""

    def __init__(self, profile: SwingProfile) -> None:
        self.profile = profile
        self.x_start = 0.0
        self.x_target = 0.0
        self.z_start = 0.0
        self.duration = 1.0
        self.duration_x = 1.0
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self.acc = np.zeros(3)

    def start(self, x_start: float, z_start: float, x_target: float, t_ss: float) -> None:
        if not t_ss > 0:
            raise ValueError(f"single-support duration must be > 0 s, got {t_ss}")
        self.x_start, self.z_start, self.x_target = x_start, z_start, x_target
        self.duration = t_ss
        self.duration_x = self.profile.x_fraction * t_ss

    def hold(self, x: float, height: float) -> None:
        """A still target: sole at x, `height` above the ground, flat."""
        self.pos[:] = (x, height, 0.0)
        self.vel.fill(0.0)
        self.acc.fill(0.0)

    def evaluate(self, t_in_phase: float) -> None:
        Tx = self.duration_x
        s = min(max(t_in_phase / Tx, 0.0), 1.0)
        b, db, ddb = _blend(s)
        dx = self.x_target - self.x_start
        self.pos[0] = self.x_start + dx * b
        self.vel[0] = dx * db / Tx
        self.acc[0] = dx * ddb / (Tx * Tx)
        T = self.duration
        s = min(max(t_in_phase / T, 0.0), 1.0)
        b, db, ddb = _blend(s)
        h, dh, ddh = _bump(s)
        dz = -self.profile.touchdown_depth - self.z_start
        H = self.profile.stride_height
        self.pos[1] = self.z_start + dz * b + H * h
        self.vel[1] = (dz * db + H * dh) / T
        self.acc[1] = (dz * ddb + H * ddh) / (T * T)
        p = self.profile
        if t_in_phase > T and p.search_velocity > 0.0:
            # The polynomial ended with the foot not down: lower it at a constant, landing-sized
            # velocity (the ground step down: docs/robustness.md) until search_depth below the ground.
            room = max(p.search_depth - p.touchdown_depth, 0.0)
            below = p.search_velocity * (t_in_phase - T)
            if below < room:
                self.pos[1] -= below
                self.vel[1] = -p.search_velocity
            else:
                self.pos[1] -= room
                self.vel[1] = 0.0
            self.acc[1] = 0.0
        # pitch target 0, already in pos/vel/acc[2]


class AffineDynamics:
    """q̈ = D⁻¹(B̄ū − H) as M_bar = D⁻¹B̄ (nv×12) and M_h = D⁻¹H (nv), eq. (2).

    B̄ = [B, J_leftᵀ, J_rightᵀ] always (fixed shape); a foot off the ground has its F bounded to
    zero in the QP, so its column block is harmless.
    """

    def __init__(self, robot: RobotDescription) -> None:
        nv = robot.nv
        self._D = np.zeros((nv, nv), order="F")
        self._rhs = np.zeros((nv, N_UBAR + 1), order="F")  # [B̄ | H], solved in place
        self.M = np.zeros((nv, N_UBAR + 1))
        self.M_bar = self.M[:, :N_UBAR]
        self.M_h = self.M[:, N_UBAR]
        self._B = robot.actuation

    def update(self, terms: ModelTerms) -> None:
        rhs = self._rhs
        rhs[:, :N_U] = self._B
        rhs[:, N_U : N_U + N_F] = terms.sole_jacobian["left"].T
        rhs[:, N_U + N_F : N_UBAR] = terms.sole_jacobian["right"].T
        rhs[:, N_UBAR] = terms.H
        self._D[:] = terms.D
        # D is symmetric positive definite: one LAPACK Cholesky solve (dposv) for all 13 right-hand
        # sides, in place in Fortran-ordered scratch (the scipy wrappers cost ~10× more per tick).
        _, x, info = scipy.linalg.lapack.dposv(self._D, rhs, overwrite_a=1, overwrite_b=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"mass matrix D not positive definite (dposv info {info})")
        self.M[:] = x


class WalkingOutputs:
    """The §III-C outputs at one (q, v, t): y, ẏ, J_y, J̇_y q̇, ÿ_d, then A and L_f²y (eq. 8)."""

    def __init__(self, robot: RobotDescription, z0: float, com_x_output: bool) -> None:
        if not z0 > 0:
            raise ValueError(f"COM height z0 must be > 0 m, got {z0}")
        self.robot = robot
        self.z0 = float(z0)
        self.com_x_output = com_x_output
        o = 1 if com_x_output else 0
        self.row_com_x = 0 if com_x_output else None
        self.row_com_z = o
        self.row_pitch = o + 1
        self.row_swing = slice(o + 2, o + 5)
        self.n = o + 5
        nv = robot.nv
        self.y = np.zeros(self.n)
        self.dy = np.zeros(self.n)
        self.J = np.zeros((self.n, nv))
        self.drift = np.zeros(self.n)  # J̇_y q̇
        self.ydd_d = np.zeros(self.n)
        self.active = np.zeros(self.n, dtype=bool)
        self.A = np.zeros((self.n, N_UBAR))
        self.Lf2 = np.zeros(self.n)  # L_f²y_a − ÿ_d: the μ of eq. (8) at ū = 0
        self.com_x_desired = np.zeros(3)  # x_c^d, ẋ_c^d, ẍ_c^d (sequential baseline)

    def evaluate(
        self, terms: ModelTerms, q: np.ndarray, v: np.ndarray, swing_side: str | None, swing: SwingTrajectory | None
    ) -> None:
        """Fill y, ẏ, J, drift, ÿ_d for the current domain (swing_side None: double support)."""
        self.y.fill(0.0)
        self.dy.fill(0.0)
        self.J.fill(0.0)
        self.drift.fill(0.0)
        self.ydd_d.fill(0.0)
        self.active.fill(False)
        if self.com_x_output:
            r = self.row_com_x
            xd, vd, ad = self.com_x_desired
            self.y[r] = terms.com[0] - xd
            self.dy[r] = terms.com_velocity[0] - vd
            self.J[r] = terms.com_jacobian[0]
            self.drift[r] = terms.com_drift[0]
            self.ydd_d[r] = ad
            self.active[r] = True
        r = self.row_com_z
        self.y[r] = terms.com[1] - self.z0
        self.dy[r] = terms.com_velocity[1]
        self.J[r] = terms.com_jacobian[1]
        self.drift[r] = terms.com_drift[1]
        self.active[r] = True
        r = self.row_pitch
        self.y[r] = q[PITCH]
        self.dy[r] = v[PITCH]
        self.J[r, PITCH] = 1.0
        self.active[r] = True
        if swing_side is not None:
            s = self.row_swing
            Js = terms.sole_jacobian[swing_side]
            self.y[s] = terms.sole_pose[swing_side] - swing.pos
            self.dy[s] = Js @ v - swing.vel
            self.J[s] = Js
            self.drift[s] = terms.sole_drift[swing_side]
            self.ydd_d[s] = swing.acc
            self.active[s] = True

    def affine(self, dyn: AffineDynamics) -> None:
        """A = J_y D⁻¹B̄ and Lf2 = J̇_y q̇ − J_y D⁻¹H − ÿ_d, so that μ = ÿ = A ū + Lf2 (eq. 8)."""
        np.dot(self.J, dyn.M_bar, out=self.A)
        np.dot(self.J, dyn.M_h, out=self.Lf2)
        np.subtract(self.drift, self.Lf2, out=self.Lf2)
        self.Lf2 -= self.ydd_d
