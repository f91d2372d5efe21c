"""[robot], [limits] and [initial_pose]: which robot, its joints in model order, its software limits, its start squat.

The joint limits live here and only here: the URDF's <limit> tags are placeholders the URDF format
requires for revolute joints, and the loader replaces the model's limits with these (docs/config.md).
The sole geometry is not configured: it is read from the URDF's toe/heel/sole frames.
"""

from __future__ import annotations

import math
from typing import Annotated

from pydantic import Field, model_validator

from amber_hil.schema.errors import raise_problems
from amber_hil.schema.section import Section

SIDES = ("left", "right")
JOINT_KINDS = ("hip", "knee", "ankle")
JOINT_NAMES = tuple(f"{side}_{kind}" for side in SIDES for kind in JOINT_KINDS)

JointAngle = Annotated[float, Field(ge=-math.pi, le=math.pi)]
Interval = tuple[JointAngle, JointAngle]


class RobotTable(Section):
    """[robot]: the robot's name, its URDF and the model order of its six actuated joints."""

    name: str = Field(
        "amber3",
        min_length=1,
        max_length=64,
        pattern=r"^[A-Za-z0-9_.-]+$",
        description="Robot name: the ops key prefix and the recording's name.",
    )
    urdf: str = Field(
        "amber3.urdf", min_length=1, description="URDF file, relative to the packaged amber3.toml unless absolute."
    )
    joints: tuple[str, ...] = Field(
        JOINT_NAMES,
        min_length=6,
        max_length=6,
        description="The six actuated joints in the URDF's model order (q[3:9]).",
    )

    @model_validator(mode="after")
    def _each_joint_once(self) -> RobotTable:
        if sorted(self.joints) != sorted(JOINT_NAMES):
            raise_problems(
                "RobotTable",
                [(("joints",), list(self.joints), f"must name each of {', '.join(JOINT_NAMES)} exactly once")],
            )
        return self


class Limits(Section):
    """[limits]: every joint's software limits: the QP, the setpoint clamp, the loop's check and the plant's drives."""

    torque_nm: float = Field(
        gt=0, le=1000, description="Joint torque bound, N*m (no larger than any drive's rated_torque_nm)."
    )
    velocity_rad_s: float = Field(gt=0, le=100, description="Joint speed bound, rad/s.")
    hip_rad: Interval = Field(description="Hip angle range [lower, upper], rad.")
    knee_rad: Interval = Field(description="Knee angle range [lower, upper], rad.")
    ankle_rad: Interval = Field(description="Ankle angle range [lower, upper], rad.")

    @model_validator(mode="after")
    def _ordered(self) -> Limits:
        ranges = {k: self.position_rad(k) for k in JOINT_KINDS}
        raise_problems(
            "Limits", [((f"{k}_rad",), r, "lower must be < upper") for k, r in ranges.items() if not r[0] < r[1]]
        )
        return self

    def position_rad(self, kind: str) -> tuple[float, float]:
        return getattr(self, f"{kind}_rad")


class InitialPose(Section):
    """[initial_pose]: the squat the robot starts from (both legs alike), degrees."""

    hip_deg: float = Field(ge=-180, le=180, description="Hip angle of the start squat, degrees.")
    knee_deg: float = Field(ge=-180, le=180, description="Knee angle of the start squat, degrees.")
    ankle_deg: float = Field(ge=-180, le=180, description="Ankle angle of the start squat, degrees.")

    def angle_rad(self, kind: str) -> float:
        return math.radians(getattr(self, f"{kind}_deg"))
