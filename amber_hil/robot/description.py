"""The AMBER 3 description: the Pinocchio model, named frames, limits and the initial squat.

Pinocchio's split is kept: `RobotDescription` is immutable and shared (controller and plant each
hold one), every algorithm writes into a `pinocchio.Data` the caller owns (see `model_terms`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

DEFAULT_ROBOT_FILE = Path(__file__).with_name("amber3.toml")

SIDES = ("left", "right")
JOINT_KINDS = ("hip", "knee", "ankle")
# Reflected motor inertia of each joint ("largeMotors", Amber3_FlatFeet body_struct.yaml).
ARMATURE_KGM2 = 0.4195543
N_BASE = 3  # x, z, pitch
_FLAT_TOL_M = 1e-9  # toe, heel and sole point of a flat sole are at one height


class ConfigError(ValueError):
    """A robot value does not fit the model (URDF, joints); `loc` is the robot-file field it came from."""

    def __init__(self, loc: tuple[str, ...], value: Any, problem: str) -> None:
        super().__init__(f"[{'.'.join(loc[:-1])}] {loc[-1]} = {value!r}: {problem}")
        self.loc, self.value, self.problem = loc, value, problem


@dataclass(frozen=True)
class JointLimits:
    """Per actuated joint, in model order."""

    position_rad: np.ndarray  # (6, 2) lower, upper
    velocity_rad_s: np.ndarray  # (6,)
    torque_nm: np.ndarray  # (6,)


@dataclass(frozen=True)
class SoleGeometry:
    """The flat sole, from the URDF's `*_sole`, `*_toe` and `*_heel` frames (docs/design.md §2)."""

    toe_m: float  # toe edge ahead of the sole point under the ankle
    heel_m: float  # heel edge behind it
    ankle_height_m: float  # the ankle axis above the sole


@dataclass(frozen=True)
class RobotDescription:
    """Immutable model of AMBER 3 plus the names every package agrees on."""

    name: str
    model: pin.Model
    joint_names: tuple[str, ...]  # actuated joints, model order (q[3:], v[3:])
    limits: JointLimits
    initial_pose_rad: np.ndarray  # (6,) joint angles of the start squat
    sole_frame: Mapping[str, int]  # side -> frame id of the sole point under the ankle
    toe_frame: Mapping[str, int]
    heel_frame: Mapping[str, int]
    torso_frame: int
    imu_frame: int
    total_mass: float
    sole: SoleGeometry
    actuation: np.ndarray = field(repr=False)  # B (nv, 6)
    urdf_path: Path | None = None  # the URDF the model was built from (drawn by telemetry)

    @property
    def nq(self) -> int:
        return self.model.nq

    @property
    def nv(self) -> int:
        return self.model.nv

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    def joint_index(self, name: str) -> int:
        """Index of an actuated joint in the 6-vector of joint quantities."""
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise ValueError(f"unknown joint {name!r}; the joints are {', '.join(self.joint_names)}") from None

    def new_data(self) -> pin.Data:
        return self.model.createData()

    def squat_configuration(self, x: float = 0.0) -> np.ndarray:
        """q of the initial squat, both soles flat on the ground (z = 0), sole points at `x`."""
        q = np.zeros(self.nq)
        q[N_BASE:] = self.initial_pose_rad
        data = self.model.createData()
        pin.framesForwardKinematics(self.model, data, q)
        sole = data.oMf[self.sole_frame["left"]].translation
        q[0] = x - sole[0]
        q[1] = -sole[2]
        return q


def build_robot(
    *,
    name: str,
    urdf: Path | str,
    joints: Sequence[str],
    torque_nm: float,
    velocity_rad_s: float,
    position_rad: Mapping[str, tuple[float, float]],
    initial_pose_rad: Mapping[str, float],
) -> RobotDescription:
    """The description from plain values of the robot file (validated by the loader, `amber_hil.config`).

    `position_rad` and `initial_pose_rad` are per joint kind (hip, knee, ankle), the same for both legs.
    A relative `urdf` is relative to the packaged robot file. The model's limits are set from these
    values: the URDF's <limit> tags are placeholders (docs/config.md, "One source of truth").
    """
    urdf_path = Path(urdf)
    if not urdf_path.is_absolute():
        urdf_path = DEFAULT_ROBOT_FILE.parent / urdf_path
    if not urdf_path.exists():
        raise ConfigError(("robot", "urdf"), str(urdf), f"no such file at {urdf_path}")
    model = pin.buildModelFromUrdf(str(urdf_path))
    joints = tuple(joints)
    model_joints = tuple(model.names[i] for i in range(1 + N_BASE, model.njoints))
    if joints != model_joints:
        raise ConfigError(
            ("robot", "joints"), list(joints), f"must be listed in the URDF's model order {list(model_joints)}"
        )
    if model.nq != N_BASE + len(joints) or model.nv != model.nq:
        raise ConfigError(
            ("robot", "urdf"), str(urdf), f"expected nq = nv = 9 (planar base + 6 joints), got {model.nq}"
        )

    kinds = [name.split("_", 1)[1] for name in joints]
    position = np.array([position_rad[k] for k in kinds], dtype=float)
    limits = JointLimits(
        position_rad=position,
        velocity_rad_s=np.full(len(joints), float(velocity_rad_s)),
        torque_nm=np.full(len(joints), float(torque_nm)),
    )
    model.armature[N_BASE:] = ARMATURE_KGM2
    model.effortLimit[N_BASE:] = limits.torque_nm
    model.velocityLimit[N_BASE:] = limits.velocity_rad_s
    model.lowerPositionLimit[N_BASE:] = position[:, 0]
    model.upperPositionLimit[N_BASE:] = position[:, 1]
    initial = np.array([initial_pose_rad[k] for k in kinds], dtype=float)

    def frame(name: str) -> int:
        if not model.existFrame(name):
            raise ConfigError(("robot", "urdf"), str(urdf), f"the URDF has no frame {name!r}")
        return model.getFrameId(name)

    sole_frame = {s: frame(f"{s}_sole") for s in SIDES}
    toe_frame = {s: frame(f"{s}_toe") for s in SIDES}
    heel_frame = {s: frame(f"{s}_heel") for s in SIDES}
    actuation = np.zeros((model.nv, len(joints)))
    actuation[N_BASE:, :] = np.eye(len(joints))
    return RobotDescription(
        name=name,
        model=model,
        joint_names=joints,
        limits=limits,
        initial_pose_rad=initial,
        sole_frame=sole_frame,
        toe_frame=toe_frame,
        heel_frame=heel_frame,
        torso_frame=frame("torso"),
        imu_frame=frame("torso_imu"),
        total_mass=float(sum(inertia.mass for inertia in model.inertias)),
        sole=_sole_geometry(model, sole_frame, toe_frame, heel_frame, str(urdf)),
        actuation=actuation,
        urdf_path=urdf_path,
    )


def _sole_geometry(
    model: pin.Model, sole: Mapping[str, int], toe: Mapping[str, int], heel: Mapping[str, int], urdf: str
) -> SoleGeometry:
    """Toe, heel and ankle height from the frames' placements on the ankle joint; both feet must agree."""
    found = []
    for side in SIDES:
        frames = [model.frames[f] for f in (sole[side], toe[side], heel[side])]
        if len({f.parentJoint for f in frames}) != 1:
            raise ConfigError(("robot", "urdf"), urdf, f"the {side} sole, toe and heel frames must hang on one joint")
        s, t, h = (f.placement.translation for f in frames)
        if abs(t[2] - s[2]) > _FLAT_TOL_M or abs(h[2] - s[2]) > _FLAT_TOL_M:
            raise ConfigError(("robot", "urdf"), urdf, f"the {side} sole is not flat (toe, heel, sole at one height)")
        geometry = SoleGeometry(toe_m=float(t[0] - s[0]), heel_m=float(s[0] - h[0]), ankle_height_m=float(-s[2]))
        if not (geometry.toe_m > 0 and geometry.heel_m >= 0 and geometry.ankle_height_m >= 0):
            raise ConfigError(
                ("robot", "urdf"), urdf, f"the {side} toe must be ahead of the sole point, the heel behind"
            )
        found.append(geometry)
    if found[0] != found[1]:
        raise ConfigError(("robot", "urdf"), urdf, f"the two soles differ: {found[0]} vs {found[1]}")
    return found[0]
