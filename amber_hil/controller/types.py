"""Values that cross the controller's boundary (docs/design.md §1): small, typed, numpy inside.

The loop owns one instance of each and the controller fills them in place every tick, so the hot
path does not allocate them; `copy()` is for telemetry and tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

NQ = 9
NJ = 6


@dataclass
class RobotState:
    """The controller's view of the robot at time t (model order, docs/design.md §2).

    q = (x, z, pitch, left hip, knee, ankle, right hip, knee, ankle); v likewise. On the robot x and z
    come from stance-foot kinematics and the pitch from the IMU, never from a simulator.
    `contact` says which soles the estimator believes are on the ground (left, right).
    """

    t: float = 0.0
    q: np.ndarray = field(default_factory=lambda: np.zeros(NQ))
    v: np.ndarray = field(default_factory=lambda: np.zeros(NQ))
    contact: np.ndarray = field(default_factory=lambda: np.ones(2, dtype=bool))

    def copy(self) -> RobotState:
        return RobotState(self.t, self.q.copy(), self.v.copy(), self.contact.copy())


@dataclass
class Setpoints:
    """What the drives are told for one period, per joint in model order (SI units, joint side).

    The drive applies τ = kp (position − q) + kd (velocity − q̇) + torque_offset (docs/design.md §3).
    """

    position: np.ndarray = field(default_factory=lambda: np.zeros(NJ))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(NJ))
    torque_offset: np.ndarray = field(default_factory=lambda: np.zeros(NJ))

    def copy(self) -> Setpoints:
        return Setpoints(self.position.copy(), self.velocity.copy(), self.torque_offset.copy())


@dataclass
class ControlResult:
    """One tick's solution: torques, accelerations, contact forces, the MPC plan and solver facts."""

    torque: np.ndarray = field(default_factory=lambda: np.zeros(NJ))  # u*, N*m
    acceleration: np.ndarray = field(default_factory=lambda: np.zeros(NQ))  # q̈* predicted by the QP
    contact_force: np.ndarray = field(default_factory=lambda: np.zeros(6))  # (Fx, Fz, τy) left, right
    zmp: float = 0.0  # ZMP the QP's forces imply, world x
    zmp_bounds: np.ndarray = field(default_factory=lambda: np.zeros(2))  # instantaneous [a, b], world x
    com_plan: np.ndarray = field(default_factory=lambda: np.zeros(0))  # predicted x_c over the horizon
    zmp_plan: np.ndarray = field(default_factory=lambda: np.zeros(0))  # predicted x_z over the horizon
    clf_value: float = 0.0  # V_ε
    clf_relaxation: float = 0.0  # δ
    status: str = "unsolved"  # solver status, or "fallback" when the last good solution was reused
    solved: bool = False
    fallback: bool = False
    solve_time_s: float = 0.0
    iterations: int = 0
