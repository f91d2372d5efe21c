"""The robot file as one model: every table typed, and the rules that span tables.

`RobotFile.model_validate(doc)` takes the merged TOML document (amber_hil.config merges the user's
file over the packaged amber3.toml) and either returns frozen models or raises one ValidationError
listing every problem. Rules across tables run once every table is valid on its own. A new table is
one field here, like [ops] from amber_hil.schema.ops.
"""

from __future__ import annotations

from pydantic import Field, model_validator

from amber_hil.schema.can import CanBus, Drive, Imu
from amber_hil.schema.controller import (
    ClfParams,
    GaitParams,
    MovesConfig,
    MpcParams,
    QpParams,
    SetpointConfig,
    SmoothingConfig,
)
from amber_hil.schema.errors import Problem, raise_problems
from amber_hil.schema.loop import LoopSettings
from amber_hil.schema.ops import OpsSection
from amber_hil.schema.robot import InitialPose, Limits, RobotTable
from amber_hil.schema.section import Section


class RobotFile(Section):
    """A robot file (amber3.toml, or a file merged over it): the robot, its CAN layout, controller and loop.

    The simulated robot is not in it: it is its plant file (schema.plant, sim_plant/profiles)."""

    robot: RobotTable = Field(default_factory=RobotTable, description="[robot]: name, URDF, joints in model order.")
    limits: Limits = Field(description="[limits]: joint torque, speed and angle limits.")
    initial_pose: InitialPose = Field(description="[initial_pose]: the start squat.")
    can: CanBus = Field(description="[can]: loop rate and buses.")
    imu: Imu | None = Field(None, description="[imu]: the torso IMU's node; absent: no IMU.")
    drives: tuple[Drive, ...] = Field(min_length=1, description="[[drives]]: one drive per joint.")
    controller: QpParams = Field(default_factory=QpParams, description="[controller]: QP rows and solver.")
    clf: ClfParams = Field(default_factory=ClfParams, description="[clf]: the RES-CLF.")
    gait: GaitParams = Field(default_factory=GaitParams, description="[gait]: the walk.")
    mpc: MpcParams = Field(default_factory=MpcParams, description="[mpc]: the LIP-MPC.")
    setpoints: SetpointConfig = Field(
        default_factory=SetpointConfig, description="[setpoints]: torque to drive setpoints."
    )
    smoothing: SmoothingConfig = Field(default_factory=SmoothingConfig, description="[smoothing]: the Ruckig filter.")
    moves: MovesConfig = Field(default_factory=MovesConfig, description="[moves]: stand-up, crouch, blend (Ruckig).")
    loop: LoopSettings = Field(default_factory=LoopSettings, description="[loop]: budgets and real-time set-up.")
    ops: OpsSection = Field(
        default_factory=OpsSection, description="[ops]: the operator channel's certificates and who may command."
    )

    @model_validator(mode="after")
    def _across_tables(self) -> RobotFile:
        problems: list[Problem] = []
        problems += self._drives_match_joints()
        problems += self._channels_exist()
        problems += self._node_ids_unique()
        problems += self._limits_within_ratings()
        problems += self._pose_within_limits()
        problems += self._moves_within_speed_limit()
        raise_problems("RobotFile", problems)
        return self

    def drive(self, joint: str) -> Drive:
        return next(d for d in self.drives if d.joint == joint)

    def _drives_match_joints(self) -> list[Problem]:
        problems: list[Problem] = []
        seen: set[str] = set()
        for i, d in enumerate(self.drives):
            if d.joint not in self.robot.joints:
                problems.append(
                    (("drives", i, "joint"), d.joint, f"not a [robot] joint; one of {', '.join(self.robot.joints)}")
                )
            elif d.joint in seen:
                problems.append((("drives", i, "joint"), d.joint, "listed twice; one drive per joint"))
            seen.add(d.joint)
        missing = [j for j in self.robot.joints if j not in seen]
        if missing:
            problems.append((("drives",), None, f"no drive for {', '.join(missing)}; one drive per joint"))
        return problems

    def _channels_exist(self) -> list[Problem]:
        names = [c.name for c in self.can.channels]
        declared = f"not declared in [[can.channels]]; declared: {', '.join(names)}"
        problems: list[Problem] = [
            (("drives", i, "channel"), d.channel, declared) for i, d in enumerate(self.drives) if d.channel not in names
        ]
        if self.imu is not None and self.imu.channel not in names:
            problems.append((("imu", "channel"), self.imu.channel, declared))
        return problems

    def _node_ids_unique(self) -> list[Problem]:
        problems: list[Problem] = []
        users: dict[tuple[str, int], str] = {}
        if self.imu is not None:
            users[(self.imu.channel, self.imu.node_id)] = "the [imu]"
        for i, d in enumerate(self.drives):
            key = (d.channel, d.node_id)
            if key in users:
                problem = f"already used by {users[key]} on channel {d.channel}; node ids are unique per channel"
                problems.append((("drives", i, "node_id"), d.node_id, problem))
            else:
                users[key] = f"drive {d.joint}"
        return problems

    def _limits_within_ratings(self) -> list[Problem]:
        if not self.drives:
            return []
        weakest = min(self.drives, key=lambda d: d.torque_rating_nm)
        rating = weakest.torque_rating_nm
        if self.limits.torque_nm <= rating:
            return []
        return [
            (
                ("limits", "torque_nm"),
                self.limits.torque_nm,
                f"must be <= {rating:g} N*m, the smallest drive rating ([[drives]] {weakest.joint})",
            )
        ]

    def _moves_within_speed_limit(self) -> list[Problem]:
        """A move planned faster than [limits] velocity_rad_s would trip the drives' speed fault."""
        bound = self.limits.velocity_rad_s
        return [
            (("moves", "max_velocity", i), v, f"must be <= [limits] velocity_rad_s = {bound:g} rad/s")
            for i, v in enumerate(self.moves.max_velocity)
            if v > bound
        ]

    def _pose_within_limits(self) -> list[Problem]:
        problems: list[Problem] = []
        for kind in ("hip", "knee", "ankle"):
            lo, hi = self.limits.position_rad(kind)
            angle = self.initial_pose.angle_rad(kind)
            if not lo <= angle <= hi:
                problems.append(
                    (
                        ("initial_pose", f"{kind}_deg"),
                        getattr(self.initial_pose, f"{kind}_deg"),
                        f"outside [limits] {kind}_rad = [{lo:g}, {hi:g}] rad",
                    )
                )
        return problems
