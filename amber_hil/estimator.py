"""The loop's state estimate: base x, z and their rates from stance-foot kinematics.

Nothing measures where the base is; a stance sole is at rest, flat on the ground at its touchdown
anchor, so x, z = anchor − s(pitch, joints) (the mean over both feet in double support) and
(ẋ, ż) = −J_rest q̇_rest from the holonomic constraint of eq. (11). The stance set comes from the
caller (gait schedule or contact belief). A touchdown anchors the foot at z = 0 (one landing on a
step: where it is, then the frame moves at a bounded rate until it is at z = 0); a foot staying in stance is
re-anchored so the estimate never jumps. With no foot in stance the position is held and
the velocity is zero. `imu_bias` is the IMU pitch error learnt over the first 0.5 s standing on both
feet; `stance_pitch_residual` (largest |sole pitch| in stance) is a tip-over or IMU fault sign.
Anchors and bias in detail: docs/design.md §6, "The state estimate".
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from amber_hil.controller.types import RobotState
from amber_hil.robot.description import N_BASE, SIDES, RobotDescription
from amber_hil.robot.model_terms import ModelTermsPass, frame_pitch


class EstimatorError(ValueError):
    """Bad input to the estimator; the message says what was wrong and what is allowed."""


def stance_flags(stance: Sequence[str] | Sequence[bool] | np.ndarray) -> tuple[bool, bool]:
    """(left, right) from ("left", ...) / a bool pair / a bool array of 2."""
    if isinstance(stance, str):
        stance = (stance,)
    if len(stance) == 0:
        return False, False
    first = stance[0]
    if isinstance(first, str):
        bad = [s for s in stance if s not in SIDES]
        if bad:
            raise EstimatorError(f"stance sides must be 'left' and/or 'right', got {list(stance)!r}")
        return "left" in stance, "right" in stance
    if len(stance) != 2:
        raise EstimatorError(f"stance as flags must be two booleans (left, right), got {list(stance)!r}")
    return bool(stance[0]), bool(stance[1])


# Standing time over which the IMU's pitch bias is measured, and the largest bias taken as one. Below
# MIN_IMU_BIAS_RAD the soles' own tilt on their compliant pads explains it (0.4-0.9 mrad measured
# standing in the squat on the realistic plant): that is not an IMU error and is not removed.
LEVEL_CALIBRATION_S = 0.5
MIN_IMU_BIAS_RAD = 0.002
MAX_IMU_BIAS_RAD = 0.05
# Uneven ground (docs/robustness.md, "Stepping down"). A touchdown the kinematics put within
# GROUND_TOLERANCE_M of z = 0 is taken as flat ground (anchored at z = 0: the soles' sinking and the
# kinematics' error do not accumulate); one farther off, with another foot in stance, is a step and
# is anchored where it is, so the estimate does not jump. The frame is then shifted (all stance
# anchors together, so the feet keep agreeing) at RELEVEL_RATE_M_S until that foot's ground is z = 0:
# the COM height output (z0 above z = 0) and the next swing's planned ground follow the new ground
# without a jump. 0.05 m/s takes a 2 cm step in 0.4 s, a third of the double support.
GROUND_TOLERANCE_M = 0.005
RELEVEL_RATE_M_S = 0.05


class StateEstimator:
    """Encoders + IMU pitch + stance feet → `RobotState` (q, v in model order), filled in place."""

    def __init__(self, robot: RobotDescription, model_pass: ModelTermsPass | None = None) -> None:
        self.robot = robot
        # The kinematics with the base at x = z = 0 at rest: the loop shares this pass with its contact
        # estimate and the controller, which then evaluate nothing again (robot.model_terms)
        self._pass = ModelTermsPass(robot) if model_pass is None else model_pass
        self._q_fk = np.zeros(robot.nq)  # (0, 0, pitch, joints)
        self._v_fk = np.zeros(robot.nv)  # (0, 0, pitch rate, joint rates)
        self._offset = np.zeros((2, 2))  # per side: s = sole (x, z) relative to the base (x, z)
        self._rate = np.zeros((2, 2))  # per side: −J_rest q̇_rest = base (ẋ, ż) if that foot is at rest
        self.sole_pitch = np.zeros(2)  # per side: the sole's world pitch (0 = flat), from the joints and the IMU
        self.anchor = np.zeros((2, 2))  # per side (left, right): sole (x, z) on the ground
        self.base = np.zeros(2)  # x, z
        self.base_velocity = np.zeros(2)
        self.stance = (True, True)
        self.stance_pitch_residual = 0.0
        self._t_prev: float | None = None
        self._stepped = [False, False]  # per side: anchored off z = 0 at its touchdown, being relevelled
        # The IMU is fixed on the torso: its pitch is the base pitch q[2] plus a mounting constant.
        q0 = np.zeros(robot.nq)
        data = robot.new_data()
        pin.framesForwardKinematics(robot.model, data, q0)
        self._imu_offset = frame_pitch(data, robot.imu_frame)
        self._imu_mount = self._imu_offset
        # Level calibration: the IMU's pitch bias (mounting error, sensor offset) from the first
        # LEVEL_CALIBRATION_S of standing on both feet, when the soles are flat on flat ground.
        self.imu_bias = 0.0  # rad, estimated; subtracted from every IMU pitch once known
        self._level_sum = 0.0
        self._level_n = 0
        self._level_t0: float | None = None
        self._levelled = False
        # False while the feet do not carry the weight (the loop's estimate, `level_gate`): hanging
        # in the lab's support the stance flags say "both feet" but the soles are not on the floor.
        self.level_gate = True

    @property
    def levelled(self) -> bool:
        """The level calibration is over (applied or found below MIN_IMU_BIAS_RAD)."""
        return self._levelled

    def reset(self, q0: np.ndarray) -> None:
        """Start from the full configuration `q0` (the initial squat), both feet in stance where q0 puts them."""
        q0 = np.asarray(q0, dtype=float)
        if q0.shape != (self.robot.nq,):
            raise EstimatorError(f"reset expects q0 of shape ({self.robot.nq},), got {q0.shape}")
        self._kinematics(q0[2], q0[N_BASE:], np.zeros(self.robot.nv - N_BASE), 0.0, velocities=False)
        self.base[:] = q0[:2]
        self.anchor[:] = self.base + self._offset
        self.base_velocity[:] = 0.0
        self.stance = (True, True)
        self._t_prev = None
        self._stepped[:] = [False, False]
        self._level_sum, self._level_n, self._level_t0 = 0.0, 0, None

    def update(
        self,
        t: float,
        joint_position: np.ndarray,
        joint_velocity: np.ndarray,
        imu_pitch: float,
        imu_rate: float,
        stance: Sequence[str] | Sequence[bool] | np.ndarray,
        out: RobotState,
    ) -> RobotState:
        """Estimate the state at time t from one tick's measurements and write it into `out`."""
        flags = stance_flags(stance)
        pitch = imu_pitch - self._imu_offset
        self._kinematics(pitch, joint_position, joint_velocity, imu_rate, velocities=any(flags))
        dt = 0.0 if self._t_prev is None else max(t - self._t_prev, 0.0)
        self._t_prev = t
        if flags != self.stance:
            self._place_base(self.stance)
            carried = self.stance[0] or self.stance[1]  # a foot stays in stance: the base is known
            for i in (0, 1):
                if flags[i]:
                    self.anchor[i, 0] = self.base[0] + self._offset[i, 0]
                    # Staying in stance: where it is now. Touchdown: on the (flat) ground, unless the
                    # kinematics put it GROUND_TOLERANCE_M off the ground the robot stands on (a step).
                    z = self.base[1] + self._offset[i, 1]
                    if not self.stance[i]:
                        self._stepped[i] = carried and abs(z) > GROUND_TOLERANCE_M
                        if not self._stepped[i]:
                            z = 0.0
                    self.anchor[i, 1] = z
                else:
                    self._stepped[i] = False
            self.stance = flags
        for i in (0, 1):
            if flags[i] and self._stepped[i] and dt > 0.0:
                # A stance foot that landed on a step: shift the whole frame (both stance anchors, so
                # the feet keep agreeing) until its ground is z = 0, at a bounded rate.
                z = self.anchor[i, 1]
                shift = math.copysign(min(abs(z), RELEVEL_RATE_M_S * dt), z)
                for j in (0, 1):
                    if flags[j]:
                        self.anchor[j, 1] -= shift
                self._stepped[i] = abs(z) > abs(shift)
                if not self._stepped[i]:
                    self.anchor[i, 1] = 0.0
                break
        self._place_base(flags)
        if not self._levelled:
            self._level(t, flags)
        out.t = t
        out.q[0] = self.base[0]
        out.q[1] = self.base[1]
        out.q[2] = pitch
        out.q[N_BASE:] = joint_position
        out.v[0] = self.base_velocity[0]
        out.v[1] = self.base_velocity[1]
        out.v[2] = imu_rate
        out.v[N_BASE:] = joint_velocity
        out.contact[0] = flags[0]
        out.contact[1] = flags[1]
        return out

    def _kinematics(
        self, pitch: float, joints: np.ndarray, joint_rates: np.ndarray, pitch_rate: float, velocities: bool
    ) -> None:
        """Sole offsets s (and, if asked, the at-rest base rates) at x = z = 0 for both feet."""
        q, v = self._q_fk, self._v_fk
        q[2] = pitch
        q[N_BASE:] = joints
        v[2] = pitch_rate
        v[N_BASE:] = joint_rates
        terms = self._pass.at(q, v)
        for i, side in enumerate(SIDES):
            pose = terms.sole_pose[side]
            self._offset[i, 0], self._offset[i, 1] = pose[0], pose[1]
            self.sole_pitch[i] = pose[2]
            if velocities:
                # Base columns of the x, z rows are the identity (PX, PZ in world axes), so the sole
                # at rest (eq. 11) gives the base rate directly.
                np.dot(terms.sole_jacobian[side][0:2, 2:], v[2:], out=self._rate[i])
                np.negative(self._rate[i], out=self._rate[i])

    def _level(self, t: float, flags: tuple[bool, bool]) -> None:
        """Average the stance soles' signed pitch while both feet stand; then take it as the IMU's bias.

        Both soles flat on flat ground have pitch 0; what the kinematics with the IMU's pitch give
        instead is the IMU's error. The window restarts whenever a foot leaves stance; a mean beyond
        MAX_IMU_BIAS_RAD is not a bias (the robot is not standing level) and is not applied."""
        if not (flags[0] and flags[1] and self.level_gate):
            self._level_sum, self._level_n, self._level_t0 = 0.0, 0, None
            return
        if self._level_t0 is None:
            self._level_t0 = t
        self._level_sum += 0.5 * (self.sole_pitch[0] + self.sole_pitch[1])
        self._level_n += 1
        if t - self._level_t0 >= LEVEL_CALIBRATION_S:
            bias = self._level_sum / self._level_n
            self._levelled = True
            if MIN_IMU_BIAS_RAD <= abs(bias) <= MAX_IMU_BIAS_RAD:
                self.imu_bias = bias
                self._imu_offset = self._imu_mount + bias

    def _place_base(self, flags: tuple[bool, bool]) -> None:
        n = int(flags[0]) + int(flags[1])
        if n == 0:
            self.base_velocity[:] = 0.0
            self.stance_pitch_residual = 0.0
            return
        self.base[:] = 0.0
        self.base_velocity[:] = 0.0
        residual = 0.0
        for i in (0, 1):
            if flags[i]:
                self.base += self.anchor[i] - self._offset[i]
                self.base_velocity += self._rate[i]
                residual = max(residual, abs(self.sole_pitch[i]))
        if n == 2:
            self.base *= 0.5
            self.base_velocity *= 0.5
        self.stance_pitch_residual = residual
