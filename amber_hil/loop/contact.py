"""Which feet are on the ground, from what the loop measures: joint torques and kinematics.

AMBER 3 has no foot force sensors, and the controller's support set follows `state.contact`
(early/late touchdown, a trailing foot lifted by the impact), so the loop estimates contact itself.
The drives report the torque they apply; with the model, the ground forces follow from the equation
of motion (paper eq. 2), D q̈ + H = B τ + Σ J_iᵀ F_i: with q̈ the QP's predicted acceleration of the
last tick (zero when there is none) the six unknowns F = (F_left, F_right) are the least-squares
solution of the nine rows [J_Lᵀ J_Rᵀ] F = D q̈ + H − B τ (the three base rows make it
over-determined). A foot is in contact when its normal force is above `on_n` or its sole is back within `touch_m` of
the ground, out of contact
below `off_n` AND its sole is `lift_m` above the other sole (hysteresis; an unloaded foot still on the
ground is being released, not lifted), and never while its sole is estimated more than
`max_height_m` above the ground. The same forces give the measured ZMP of the telemetry.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from amber_hil.robot.description import SIDES, RobotDescription

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_SAGITTAL = np.array([0, 2, 4])


class ContactEstimator:
    def __init__(self, robot: RobotDescription, on_n: float = 40.0, off_n: float = 15.0,
                 max_height_m: float = 0.02, lift_m: float = 0.002, touch_m: float = 0.0002) -> None:
        self.robot = robot
        self.model = robot.model
        self.data = robot.new_data()
        self.on_n, self.off_n, self.max_height, self.lift_m = on_n, off_n, max_height_m, lift_m
        self.touch_m = touch_m
        self.sole = tuple(robot.sole_frame[s] for s in SIDES)
        nv = robot.nv
        self._J6 = np.zeros((6, nv))
        self._JT = np.zeros((nv, 6))  # [J_Lᵀ J_Rᵀ]
        self._rhs = np.zeros(nv)
        self._btau = np.zeros(nv)
        self.force = np.zeros(6)  # (Fx, Fz, τy) left, right, world axes at the sole points
        self.contact = np.ones(2, dtype=bool)
        self.sole_height = np.zeros(2)
        self.sole_x = np.zeros(2)

    def reset(self) -> None:
        self.contact[:] = True
        self.force[:] = 0.0

    def update(self, q: np.ndarray, v: np.ndarray, torque: np.ndarray, qdd: np.ndarray | None) -> np.ndarray:
        model, data = self.model, self.data
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        for i, fid in enumerate(self.sole):
            self._J6[:] = pin.getFrameJacobian(model, data, fid, _LWA)
            self._JT[:, 3 * i:3 * i + 3] = self._J6[_SAGITTAL].T
            p = data.oMf[fid].translation
            self.sole_x[i], self.sole_height[i] = p[0], p[2]
        h = pin.nonLinearEffects(model, data, q, v)
        rhs = self._rhs
        if qdd is not None:
            rhs[:] = pin.crba(model, data, q) @ qdd
            rhs += h
        else:
            rhs[:] = h
        self._btau[3:] = torque
        rhs -= self._btau
        self.force[:] = np.linalg.lstsq(self._JT, rhs, rcond=None)[0]
        for i in (0, 1):
            fz = self.force[3 * i + 1]
            other = 1 - i
            # Height above the other sole when that one is down (flat ground: the other sole is the
            # reference the kinematics know best), else above the estimated ground.
            height = self.sole_height[i] - self.sole_height[other] if self.contact[other] else self.sole_height[i]
            if height > self.max_height:
                self.contact[i] = False
            elif self.contact[i]:
                # Lift-off needs the foot unloaded AND off the ground: an unloaded foot that is still
                # down (the controller is releasing it) stays a contact.
                self.contact[i] = not (fz < self.off_n and height > self.lift_m)
            else:
                # Touchdown: loaded, or the sole is back at the ground (kinematics see the landing the
                # tick it happens; the torques only once the controller has reacted to it).
                self.contact[i] = fz > self.on_n or height < self.touch_m
        return self.contact

    def zmp(self) -> float:
        """ZMP of the estimated forces (world x), NaN when no foot carries load."""
        fz = self.force[1] + self.force[4]
        if fz <= self.off_n:
            return float("nan")
        # Per foot: x_sole·Fz − τy about the sole point; summed over the feet (DS: tuning-facts formula).
        m = (self.sole_x[0] * self.force[1] - self.force[2]) + (self.sole_x[1] * self.force[4] - self.force[5])
        return float(m / fz)
