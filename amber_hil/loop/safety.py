"""Limit checks of every tick from what the loop measures, never simulator truth (falls: loop.fall).

Limits: a measured joint position
outside [limits] by more than the margin, or a measured or commanded torque above
torque_limit_factor · the torque limit. Each check is a few comparisons on preallocated arrays; a
message is built only when a check fails (then the run is ending anyway).
"""

from __future__ import annotations

import numpy as np

from amber_hil.controller.types import RobotState
from amber_hil.loop.settings import LoopSettings
from amber_hil.robot.description import N_BASE, RobotDescription


class SafetyMonitor:
    def __init__(self, robot: RobotDescription, settings: LoopSettings) -> None:
        self.names = robot.joint_names
        margin = settings.joint_limit_margin_rad
        self.q_low = robot.limits.position_rad[:, 0] - margin
        self.q_high = robot.limits.position_rad[:, 1] + margin
        self.tau_limit = robot.limits.torque_nm * settings.torque_limit_factor
        self._abs = np.zeros(robot.n_joints)
        self._bad = np.zeros(robot.n_joints, dtype=bool)
        self._bad2 = np.zeros(robot.n_joints, dtype=bool)

    def joint_limits(self, state: RobotState) -> str | None:
        q = state.q[N_BASE:]
        np.less(q, self.q_low, out=self._bad)
        np.greater(q, self.q_high, out=self._bad2)
        np.logical_or(self._bad, self._bad2, out=self._bad)
        if not self._bad.any():
            return None
        i = int(np.argmax(self._bad))
        return (
            f"joint {self.names[i]} at {q[i]:+.3f} rad outside its limits "
            f"[{self.q_low[i]:+.3f}, {self.q_high[i]:+.3f}] rad (margin included)"
        )

    def torque(self, torque: np.ndarray, what: str) -> str | None:
        np.abs(torque, out=self._abs)
        np.greater(self._abs, self.tau_limit, out=self._bad)
        if not self._bad.any():
            return None
        i = int(np.argmax(self._bad))
        return f"{what} torque of {self.names[i]} {torque[i]:+.2f} N*m beyond ±{self.tau_limit[i]:.2f} N*m"
