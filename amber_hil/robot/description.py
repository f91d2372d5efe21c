"""The AMBER 3 description: the Pinocchio model, named frames, limits and the initial squat.

Pinocchio's split is kept: `RobotDescription` is immutable and shared (controller and plant each
hold one), every algorithm writes into a `pinocchio.Data` the caller owns (see `model_terms`).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pinocchio as pin

DEFAULT_ROBOT_FILE = Path(__file__).with_name("amber3.toml")

SIDES = ("left", "right")
JOINT_KINDS = ("hip", "knee", "ankle")
# Reflected motor inertia of each joint ("largeMotors", Amber3_FlatFeet body_struct.yaml).
ARMATURE_KGM2 = 0.4195543
# Sole geometry relative to the sole point under the ankle (docs/design.md §2).
SOLE_TOE_M = 0.1524
SOLE_HEEL_M = 0.0508
ANKLE_HEIGHT_M = 0.0508
N_BASE = 3  # x, z, pitch


# Every top-level table of a robot file and who reads it; anything else is a typo and is refused.
ROBOT_FILE_TABLES = {
    "robot": "amber_hil.robot", "limits": "amber_hil.robot", "initial_pose": "amber_hil.robot",
    "can": "drivers", "imu": "drivers", "drives": "drivers",
    "gait": "controller", "mpc": "controller", "clf": "controller", "controller": "controller",
    "setpoints": "controller", "smoothing": "controller",
    "plant": "sim_plant", "loop": "amber_hil.loop",
}


class ConfigError(ValueError):
    """A robot file field is missing or out of range; the message names the field and what is allowed."""


@dataclass(frozen=True)
class JointLimits:
    """Per actuated joint, in model order."""

    position_rad: np.ndarray  # (6, 2) lower, upper
    velocity_rad_s: np.ndarray  # (6,)
    torque_nm: np.ndarray  # (6,)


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
    actuation: np.ndarray = field(repr=False)  # B (nv, 6)
    raw: Mapping[str, Any] = field(repr=False, default_factory=dict)  # the whole robot file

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
            raise ConfigError(
                f"unknown joint {name!r}; the joints are {', '.join(self.joint_names)}"
            ) from None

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


def _table(raw: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    value = raw.get(key)
    if not isinstance(value, Mapping):
        raise ConfigError(f"robot file: section [{key}] is missing or not a table")
    return value


def _positive(section: str, table: Mapping[str, Any], key: str) -> float:
    value = table.get(key)
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not value > 0:
        raise ConfigError(f"robot file: [{section}] {key} must be a positive number, got {value!r}")
    return float(value)


def _interval(section: str, table: Mapping[str, Any], key: str) -> tuple[float, float]:
    value = table.get(key)
    if (
        not isinstance(value, list)
        or len(value) != 2
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
        or not value[0] < value[1]
    ):
        raise ConfigError(
            f"robot file: [{section}] {key} must be [lower, upper] in rad with lower < upper, got {value!r}"
        )
    return float(value[0]), float(value[1])


def merge_robot_files(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """Sections of `override` replace whole top-level keys of `base`, tables merge one level deep."""
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    return merged


def read_robot_file(path: Path | str | None = None) -> dict[str, Any]:
    """The default robot file, with `path` (if given) merged over it."""
    with open(DEFAULT_ROBOT_FILE, "rb") as f:
        raw = tomllib.load(f)
    if path is not None:
        path = Path(path)
        try:
            with open(path, "rb") as f:
                override = tomllib.load(f)
        except FileNotFoundError:
            raise ConfigError(f"robot file {path} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"robot file {path} is not valid TOML: {exc}") from None
        unknown = sorted(set(override) - set(ROBOT_FILE_TABLES))
        if unknown:
            raise ConfigError(
                f"robot file {path}: unknown table(s) {', '.join(f'[{k}]' for k in unknown)}; "
                f"allowed: {', '.join(f'[{k}]' for k in ROBOT_FILE_TABLES)}"
            )
        raw = merge_robot_files(raw, override)
    return raw


def load_robot(path: Path | str | None = None, raw: Mapping[str, Any] | None = None) -> RobotDescription:
    """Build the description from the robot file (default: the packaged amber3.toml)."""
    if raw is None:
        raw = read_robot_file(path)
    robot = _table(raw, "robot")
    urdf_name = robot.get("urdf", "amber3.urdf")
    urdf_path = Path(urdf_name)
    if not urdf_path.is_absolute():
        urdf_path = DEFAULT_ROBOT_FILE.parent / urdf_path
    if not urdf_path.exists():
        raise ConfigError(f"robot file: [robot] urdf = {urdf_name!r}: no such file at {urdf_path}")
    model = pin.buildModelFromUrdf(str(urdf_path))

    expected = tuple(f"{s}_{k}" for s in SIDES for k in JOINT_KINDS)
    joints = tuple(robot.get("joints", expected))
    if sorted(joints) != sorted(expected):
        raise ConfigError(
            f"robot file: [robot] joints must name each of {', '.join(expected)} once, got {list(joints)}"
        )
    model_joints = tuple(model.names[i] for i in range(1 + N_BASE, model.njoints))
    if joints != model_joints:
        raise ConfigError(
            f"robot file: [robot] joints must be listed in the URDF's model order {list(model_joints)}, "
            f"got {list(joints)}"
        )
    if model.nq != N_BASE + len(joints) or model.nv != model.nq:
        raise ConfigError(f"URDF {urdf_path}: expected nq = nv = 9 (planar base + 6 joints), got {model.nq}")

    lim = _table(raw, "limits")
    torque = _positive("limits", lim, "torque_nm")
    velocity = _positive("limits", lim, "velocity_rad_s")
    intervals = {k: _interval("limits", lim, f"{k}_rad") for k in JOINT_KINDS}
    position = np.array([intervals[name.split("_", 1)[1]] for name in joints])
    limits = JointLimits(
        position_rad=position,
        velocity_rad_s=np.full(len(joints), velocity),
        torque_nm=np.full(len(joints), torque),
    )
    model.armature[N_BASE:] = ARMATURE_KGM2
    model.effortLimit[N_BASE:] = torque
    model.velocityLimit[N_BASE:] = velocity
    model.lowerPositionLimit[N_BASE:] = position[:, 0]
    model.upperPositionLimit[N_BASE:] = position[:, 1]

    pose = _table(raw, "initial_pose")
    pose_deg = {}
    for k in JOINT_KINDS:
        value = pose.get(f"{k}_deg")
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise ConfigError(f"robot file: [initial_pose] {k}_deg must be a number of degrees, got {value!r}")
        pose_deg[k] = float(value)
    initial = np.array([math.radians(pose_deg[name.split("_", 1)[1]]) for name in joints])
    outside = [(n, float(v)) for n, v, (lo, hi) in zip(joints, initial, position) if not lo <= v <= hi]
    if outside:
        raise ConfigError(f"robot file: [initial_pose] puts joints outside [limits]: {outside}")

    def frame(name: str) -> int:
        if not model.existFrame(name):
            raise ConfigError(f"URDF {urdf_path} has no frame {name!r}")
        return model.getFrameId(name)

    actuation = np.zeros((model.nv, len(joints)))
    actuation[N_BASE:, :] = np.eye(len(joints))
    return RobotDescription(
        name=str(robot.get("name", "amber3")),
        model=model,
        joint_names=joints,
        limits=limits,
        initial_pose_rad=initial,
        sole_frame={s: frame(f"{s}_sole") for s in SIDES},
        toe_frame={s: frame(f"{s}_toe") for s in SIDES},
        heel_frame={s: frame(f"{s}_heel") for s in SIDES},
        torso_frame=frame("torso"),
        imu_frame=frame("torso_imu"),
        total_mass=float(sum(inertia.mass for inertia in model.inertias)),
        actuation=actuation,
        raw=raw,
    )
