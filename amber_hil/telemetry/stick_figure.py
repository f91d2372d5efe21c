"""2-D stick figure of AMBER 3 from a configuration q, computed in the telemetry thread.

Rerun's 2-D views draw +y downward (image convention), so a world point (x, z) is drawn at
(x, -z): the robot stands upright in the viewer. The loop only records q; forward kinematics runs
here, off the hot path, on this module's own `pinocchio.Data`.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from amber_hil.robot.description import SIDES, RobotDescription

# Strips drawn per configuration: torso, left leg + foot, right leg + foot.
STRIP_NAMES = ("torso", "left", "right")
STRIP_COLORS = np.array([[90, 90, 90, 255], [40, 110, 220, 255], [235, 130, 30, 255]], dtype=np.uint8)
# Points per leg strip: hip, knee, ankle, heel, toe, ankle (the foot drawn as a closed triangle).
LEG_POINTS = 6


def to_view(xz: np.ndarray) -> np.ndarray:
    """World (x, z) → Rerun 2-D view coordinates (x, -z)."""
    out = np.array(xz, dtype=np.float32)
    out[..., 1] *= -1.0
    return out


class StickFigure:
    def __init__(self, robot: RobotDescription) -> None:
        self.robot = robot
        self.model = robot.model
        self.data = robot.new_data()
        m = robot.model
        self._hip = {s: m.getJointId(f"{s}_hip") for s in SIDES}
        self._knee = {s: m.getJointId(f"{s}_knee") for s in SIDES}
        self._ankle = {s: m.getJointId(f"{s}_ankle") for s in SIDES}

    def strips(self, q: np.ndarray) -> list[np.ndarray]:
        """World (x, z) polylines [torso (2 points), left leg (6), right leg (6)] for one q."""
        m, d = self.model, self.data
        pin.forwardKinematics(m, d, q)
        pin.updateFramePlacements(m, d)

        def joint(jid: int) -> np.ndarray:
            return d.oMi[jid].translation[[0, 2]]

        def frame(fid: int) -> np.ndarray:
            return d.oMf[fid].translation[[0, 2]]

        hip = joint(self._hip["left"])
        torso = np.stack([hip, frame(self.robot.imu_frame)])
        legs = []
        for s in SIDES:
            ankle = joint(self._ankle[s])
            legs.append(
                np.stack(
                    [
                        joint(self._hip[s]),
                        joint(self._knee[s]),
                        ankle,
                        frame(self.robot.heel_frame[s]),
                        frame(self.robot.toe_frame[s]),
                        ankle,
                    ]
                )
            )
        return [torso, *legs]

    def com(self, q: np.ndarray) -> np.ndarray:
        """World (x, z) of the centre of mass (for drawing the MPC COM plan at the current height)."""
        return pin.centerOfMass(self.model, self.data, q)[[0, 2]].copy()
