"""Torque → drive setpoints (docs/design.md §3, "Torque → setpoints"; paper §V).

The drives run their own position loop, τ = K_p (q_d − q) + K_d (q̇_d − q̇) + τ_off, so the QP's
torques u* and accelerations q̈* reach the robot only as (q_d, q̇_d, τ_off). Two ways, one per run:

- ``"setpoints"`` (default; the paper's robot got position/velocity commands only, §V):
  q̇_d = q̇ + q̈*·Δt and q_d = q + (u* − K_d (q̇_d − q̇)) / K_p, τ_off = 0. At the state the command is
  computed from, the drive's own law gives back exactly u*.
- ``"feedforward"``: τ_off = u* and (q_d, q̇_d) = the state the QP predicts one period ahead,
  (q + q̇Δt + ½q̈*Δt², q̇ + q̈*Δt), so the PD part only corrects deviations from the prediction.

Never both at once: a feed-forward u* on top of setpoints that already encode u* doubles the torque.

Both are clamped to the joint position and velocity limits of the robot file. A clamp changes the
torque the drive will produce, so every clamp is counted per joint and the loop reports the counts.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from amber_hil.controller.types import ControlResult, RobotState, Setpoints
from amber_hil.robot.description import N_BASE, RobotDescription
from amber_hil.schema.can import Drive
from amber_hil.schema.controller import SetpointConfig

MODES = ("setpoints", "feedforward")


def drive_gains(robot: RobotDescription, drives: Sequence[Drive]) -> tuple[np.ndarray, np.ndarray]:
    """(K_p, K_d) per actuated joint in model order, from the robot file's [[drives]] (one per joint)."""
    by_joint = {d.joint: d for d in drives}
    missing = [n for n in robot.joint_names if n not in by_joint]
    if missing:
        raise ValueError(f"[[drives]] has no drive for joint(s) {', '.join(missing)}")
    kp = np.array([by_joint[n].kp for n in robot.joint_names], dtype=float)
    kd = np.array([by_joint[n].kd for n in robot.joint_names], dtype=float)
    return kp, kd


def drive_torque(
    kp: np.ndarray,
    kd: np.ndarray,
    setpoints: Setpoints,
    joint_position: np.ndarray,
    joint_velocity: np.ndarray,
) -> np.ndarray:
    """The torque a drive's position loop produces for `setpoints` at the given joint state (docs/design.md §3)."""
    return (
        kp * (setpoints.position - joint_position)
        + kd * (setpoints.velocity - joint_velocity)
        + setpoints.torque_offset
    )


class SetpointConverter:
    """Turns one tick's (state, u*, q̈*) into drive setpoints, in place, with per-joint clamp counts."""

    def __init__(
        self,
        robot: RobotDescription,
        gains: tuple[np.ndarray, np.ndarray],
        period_s: float,
        config: SetpointConfig | None = None,
    ) -> None:
        """`gains`: the drives' (K_p, K_d) per joint (`drive_gains`); `period_s`: the setpoint period Δt."""
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"setpoint period must be a number of seconds > 0, got {period_s!r}")
        self.config = SetpointConfig() if config is None else config
        self.kp, self.kd = (np.array(g, dtype=float) for g in gains)
        if self.kp.shape != (robot.n_joints,) or self.kd.shape != (robot.n_joints,) or not (self.kp > 0).all():
            raise ValueError(f"gains must be ({robot.n_joints},) arrays with K_p > 0, got {gains!r}")
        self._feedforward = self.config.mode == "feedforward"
        self._dt = float(period_s)
        self._q_lower = robot.limits.position_rad[:, 0].copy()
        self._q_upper = robot.limits.position_rad[:, 1].copy()
        self._v_upper = robot.limits.velocity_rad_s.copy()
        self._v_lower = -self._v_upper
        self._scratch = np.zeros(robot.n_joints)
        self._clamped = np.zeros(robot.n_joints, dtype=bool)
        self._clamped_v = np.zeros(robot.n_joints, dtype=bool)
        self.position_clamp_counts = np.zeros(robot.n_joints, dtype=np.int64)
        self.velocity_clamp_counts = np.zeros(robot.n_joints, dtype=np.int64)

    @property
    def mode(self) -> str:
        return self.config.mode

    @property
    def clamp_counts(self) -> np.ndarray:
        """Ticks on which joint i's position or velocity setpoint was clamped (a fresh array)."""
        return self.position_clamp_counts + self.velocity_clamp_counts

    def reset_counts(self) -> None:
        self.position_clamp_counts[:] = 0
        self.velocity_clamp_counts[:] = 0

    def _clip(self, values: np.ndarray, lower: np.ndarray, upper: np.ndarray, counts: np.ndarray) -> None:
        np.less(values, lower, out=self._clamped)
        np.greater(values, upper, out=self._clamped_v)
        np.logical_or(self._clamped, self._clamped_v, out=self._clamped)
        np.add(counts, self._clamped, out=counts)
        np.maximum(values, lower, out=values)  # np.clip's values without its Python layer
        np.minimum(values, upper, out=values)

    def convert(self, state: RobotState, result: ControlResult, out: Setpoints) -> Setpoints:
        """Fill `out` from the measured state and the QP's u* (result.torque), q̈* (result.acceleration)."""
        q = state.q[N_BASE:]
        v = state.v[N_BASE:]
        qdd = result.acceleration[N_BASE:]
        u = result.torque
        dt = self._dt
        # q̇_d = q̇ + q̈*Δt in both modes: the velocity the QP predicts one period ahead.
        np.multiply(qdd, dt, out=out.velocity)
        np.add(out.velocity, v, out=out.velocity)
        self._clip(out.velocity, self._v_lower, self._v_upper, self.velocity_clamp_counts)
        if self._feedforward:
            out.torque_offset[:] = u
            # q_d = q + q̇Δt + ½q̈*Δt²: the predicted position, so the PD term vanishes on the prediction.
            np.multiply(qdd, 0.5 * dt * dt, out=out.position)
            np.multiply(v, dt, out=self._scratch)
            np.add(out.position, self._scratch, out=out.position)
            np.add(out.position, q, out=out.position)
        else:
            out.torque_offset[:] = 0.0
            # q_d = q + (u* − K_d(q̇_d − q̇))/K_p with the (possibly clamped) q̇_d, so that a velocity
            # clamp alone does not change the torque: the position term absorbs it.
            np.subtract(out.velocity, v, out=self._scratch)
            np.multiply(self._scratch, self.kd, out=self._scratch)
            np.subtract(u, self._scratch, out=self._scratch)
            np.divide(self._scratch, self.kp, out=self._scratch)
            np.add(q, self._scratch, out=out.position)
        self._clip(out.position, self._q_lower, self._q_upper, self.position_clamp_counts)
        return out
