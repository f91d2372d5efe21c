"""Fall detection from the loop's own sensors, never the plant's report (docs/design.md §6, "Falls").

Four rules, each evaluated every tick on that tick's estimate (encoders, IMU, stance-foot kinematics
and the contact belief of `loop.contact`):
- torso pitch (IMU) beyond ±fall_pitch_rad;
- hip height (stance-foot kinematics) more than fall_height_drop_m below the start squat;
- a sole believed on the ground pitched by more than fall_sole_tilt_rad (the foot is rolling over its
  toe or heel edge: the robot is tipping over that edge);
- both feet believed off the ground for fall_airborne_s or longer (AMBER walks, it never runs: no
  foot carrying the robot means it was lifted or is falling; the base estimate is held meanwhile,
  so the height rule alone would not see it).
Bound: a rule trips in the first tick whose estimate crosses its threshold, so the fault comes at most
one period after the measurement crossed it (plus the drives' feedback delay); the airborne rule
after `fall_airborne_s` plus one period. `bound_s` is that worst case.
"""

from __future__ import annotations

import numpy as np

from amber_hil.controller.types import RobotState
from amber_hil.loop.settings import LoopSettings
from amber_hil.robot.description import RobotDescription


class FallDetector:
    def __init__(self, robot: RobotDescription, settings: LoopSettings, period_s: float) -> None:
        self.pitch_max = settings.fall_pitch_rad
        self.drop_max = settings.fall_height_drop_m
        self.tilt_max = settings.fall_sole_tilt_rad
        self.airborne_max = settings.fall_airborne_s
        self.height0 = float(robot.squat_configuration()[1])
        self.period_s = period_s
        self._airborne_since: float | None = None

    @property
    def bound_s(self) -> float:
        """Worst-case time from the estimate crossing a threshold to the fall being reported."""
        return self.airborne_max + self.period_s

    def reset(self) -> None:
        self._airborne_since = None

    def check(self, t: float, state: RobotState, contact: np.ndarray, sole_pitch: np.ndarray) -> str | None:
        """None while standing or walking; else why the robot is falling (one line)."""
        pitch = state.q[2]
        if abs(pitch) > self.pitch_max:
            return f"torso pitch {pitch:+.3f} rad beyond ±{self.pitch_max:.3f} rad (IMU)"
        height = state.q[1]
        if height < self.height0 - self.drop_max:
            return (
                f"hip height {height:.3f} m is {self.height0 - height:.3f} m below the squat's {self.height0:.3f} m "
                f"(limit {self.drop_max:.3f} m, stance-foot kinematics)"
            )
        left, right = bool(contact[0]), bool(contact[1])
        for i, down in ((0, left), (1, right)):
            if down and abs(sole_pitch[i]) > self.tilt_max:
                side = "left" if i == 0 else "right"
                return (
                    f"{side} sole on the ground tilted {sole_pitch[i]:+.3f} rad beyond ±{self.tilt_max:.3f} rad "
                    "(joint kinematics and IMU)"
                )
        if left or right:
            self._airborne_since = None
            return None
        if self._airborne_since is None:
            self._airborne_since = t
        if t - self._airborne_since >= self.airborne_max - 1e-9:
            return (
                f"both feet off the ground for {t - self._airborne_since:.3f} s "
                f"(limit {self.airborne_max:.3f} s, contact estimate)"
            )
        return None
