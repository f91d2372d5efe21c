"""AMBER 3 in 3-D: its URDF's `<visual>` geometry, posed by the estimated q of every tick.

The URDF is logged once per recording file (`rerun.urdf.UrdfTree`: a box or cylinder per link and
the fixed joints' transforms, all in named frames rooted at the URDF's `world` link). A block of
ticks then becomes one `send_columns` call per moving joint: Rerun computes the joint's full
parent → child `Transform3D` (translation, rotation and both frame names, every row: the viewer
draws the robot in its zero pose if the frames are logged statically and only the motion per tick)
from its column of q (planar base x, z, pitch, then the six joints, in the Pinocchio model's order,
which is built from the same URDF). The telemetry thread
runs all of this; the loop only records q. The world-frame drawings around the robot (ground, ZMP,
MPC plans) use the COM height computed here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
import rerun as rr
import rerun.urdf as rru

from amber_hil.robot.description import RobotDescription

WORLD_PATH = "world"  # entity prefix of everything drawn in the world frame
WORLD_FRAME = "world"  # the URDF's root link: the frame the ground, ZMP and plans are drawn in


class RobotModelError(ValueError):
    """The URDF cannot be drawn for this model (missing file, a model joint the URDF lacks)."""


@dataclass(frozen=True)
class MovingJoint:
    joint: rru.UrdfJoint
    q_index: int  # column of q that drives it
    path: str  # entity path its transforms are sent to

    def columns(self, values: np.ndarray):
        """One full transform per value of the joint. No clamping to the URDF's limits: the estimate
        may leave them (e.g. in a fall) and is drawn as it is."""
        return self.joint.compute_transform_columns(values, clamp=False)


class RobotPose:
    """The URDF robot for one recording: static geometry once, joint transforms per block of ticks."""

    def __init__(self, robot: RobotDescription, urdf_path: Path | None = None) -> None:
        path = urdf_path if urdf_path is not None else robot.urdf_path
        if path is None or not Path(path).is_file():
            raise RobotModelError(f"the robot's URDF {path} is not a file: telemetry draws the robot from it")
        self.urdf_path = Path(path)
        self.tree = rru.UrdfTree.from_file_path(self.urdf_path, entity_path_prefix=WORLD_PATH)
        self.root_path = f"{WORLD_PATH}/{self.tree.name}"
        m = robot.model
        joints = []
        for jid in range(1, m.njoints):
            name = m.names[jid]
            urdf_joint = self.tree.get_joint_by_name(name)
            if (
                urdf_joint is None
                or m.nqs[jid] != 1
                or urdf_joint.joint_type not in ("revolute", "continuous", "prismatic")
            ):
                raise RobotModelError(f"URDF {self.urdf_path} has no one-dof joint {name!r} of the model")
            joints.append(MovingJoint(urdf_joint, int(m.idx_qs[jid]), f"{self.root_path}/joints/{name}"))
        self.joints: tuple[MovingJoint, ...] = tuple(joints)
        self.torso_path = self.tree.get_visual_geometry_paths("torso")[0].lstrip("/")
        self._model = m
        self._data = robot.new_data()

    @property
    def paths(self) -> tuple[str, ...]:
        return tuple(j.path for j in self.joints)

    def log_static(self, rec: rr.RecordingStream) -> None:
        """The geometry and the fixed transforms (entity `world/amber3/...` and `/tf_static`)."""
        self.tree.log_urdf_to_recording(rec)

    def send(self, rec: rr.RecordingStream, index: list, q: np.ndarray, wait: Callable[[], None] | None = None) -> None:
        """One column of transforms per moving joint for the rows of q (n, nq); `wait` before each call."""
        for j in self.joints:
            if wait is not None:
                wait()
            rec.send_columns(j.path, indexes=index, columns=j.columns(q[:, j.q_index]))

    def com(self, q: np.ndarray) -> np.ndarray:
        """World (x, z) of the centre of mass for one q."""
        return pin.centerOfMass(self._model, self._data, q)[[0, 2]].copy()
