"""AMBER 3 in 3-D: its URDF's `<visual>` geometry, posed by the estimated q of every tick.

The URDF is logged once per recording file (`rerun.urdf.UrdfTree`: a box or cylinder per link and
the fixed joints' transforms, all in named frames rooted at the URDF's `world` link). Each moving
joint gets an entity whose `Transform3D` names its parent and child frame and holds the constant
part (statically); a block of ticks then becomes one `send_columns` call per joint carrying only
what moves: the rotation of a revolute joint (origin rotation · rotation about its axis by q) or
the translation of a prismatic one (origin + axis · q), from its column of q (planar base x, z,
pitch, then the six joints, in the Pinocchio model's order, which is built from the same URDF). The telemetry thread
runs all of this; the loop only records q. The world-frame drawings around the robot (ground, ZMP,
MPC plans) use the COM height computed here.
"""

from __future__ import annotations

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


def _quat_xyzw_from_rpy(rpy: tuple[float, float, float]) -> np.ndarray:
    """URDF origin rotation (fixed-axis roll, pitch, yaw: R = Rz Ry Rx) as a unit quaternion."""
    r, p, y = (0.5 * a for a in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of xyzw quaternions, a (4,) times b (n, 4)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], axis=1)


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vector v (3,) rotated by the unit quaternion q (4,)."""
    u, w = q[:3], q[3]
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


@dataclass(frozen=True)
class MovingJoint:
    joint: rru.UrdfJoint
    q_index: int  # column of q that drives it
    path: str  # entity path its transforms are sent to
    revolute: bool
    origin: np.ndarray  # (3,) joint origin in the parent link
    rotation: np.ndarray  # (4,) xyzw origin rotation
    axis: np.ndarray  # (3,) unit axis in the joint frame

    def static_transform(self) -> rr.Transform3D:
        """The part that never moves, and the frames: parent link -> child link."""
        j = self.joint
        if self.revolute:
            return rr.Transform3D(translation=self.origin, parent_frame=j.parent_link, child_frame=j.child_link)
        return rr.Transform3D(quaternion=rr.Quaternion(xyzw=self.rotation), parent_frame=j.parent_link,
                              child_frame=j.child_link)

    def columns(self, values: np.ndarray):
        """What moves, one row per value of the joint."""
        if self.revolute:
            half = 0.5 * values
            local = np.empty((len(values), 4))
            local[:, :3] = np.sin(half)[:, None] * self.axis
            local[:, 3] = np.cos(half)
            return rr.Transform3D.columns(quaternion=_quat_mul(self.rotation, local).astype(np.float32))
        step = _rotate(self.rotation, self.axis)
        return rr.Transform3D.columns(translation=(self.origin + values[:, None] * step).astype(np.float32))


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
            if urdf_joint is None or m.nqs[jid] != 1 or urdf_joint.joint_type not in ("revolute", "continuous",
                                                                                      "prismatic"):
                raise RobotModelError(f"URDF {self.urdf_path} has no one-dof joint {name!r} of the model")
            axis = np.asarray(urdf_joint.axis, dtype=float)
            joints.append(MovingJoint(
                urdf_joint, int(m.idx_qs[jid]), f"{self.root_path}/joints/{name}",
                revolute=urdf_joint.joint_type != "prismatic", origin=np.asarray(urdf_joint.origin_xyz, dtype=float),
                rotation=_quat_xyzw_from_rpy(urdf_joint.origin_rpy), axis=axis / np.linalg.norm(axis)))
        self.joints: tuple[MovingJoint, ...] = tuple(joints)
        self.torso_path = self.tree.get_visual_geometry_paths("torso")[0].lstrip("/")
        self._model = m
        self._data = robot.new_data()

    @property
    def paths(self) -> tuple[str, ...]:
        return tuple(j.path for j in self.joints)

    def log_static(self, rec: rr.RecordingStream) -> None:
        """The geometry, the fixed transforms (entity `world/amber3/...` and `/tf_static`) and the frames
        and constant part of every moving joint."""
        self.tree.log_urdf_to_recording(rec)
        for j in self.joints:
            rec.log(j.path, j.static_transform(), static=True)

    def send(self, rec: rr.RecordingStream, index: list, q: np.ndarray) -> None:
        """One column of what moves per moving joint for the rows of q (n, nq). No clamping to the URDF's
        limits: the estimate may leave them (e.g. in a fall) and is drawn as it is."""
        for j in self.joints:
            rec.send_columns(j.path, indexes=index, columns=j.columns(q[:, j.q_index]))

    def com(self, q: np.ndarray) -> np.ndarray:
        """World (x, z) of the centre of mass for one q."""
        return pin.centerOfMass(self._model, self._data, q)[[0, 2]].copy()
