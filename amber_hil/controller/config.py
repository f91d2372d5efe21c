"""What a walking controller is built from: the robot file's [controller], [clf], [gait], [mpc] tables
(typed and range-checked by `amber_hil.schema.controller`) plus what the run decides, the control period.

`ControllerConfig.build(robot, ...)` fills the one value of these tables that depends on the robot:
[mpc] z0, unset by default, becomes the start squat's COM height (the LIP height the outputs hold).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from amber_hil.controller.lip_mpc import squat_com_height
from amber_hil.robot.description import ConfigError, RobotDescription
from amber_hil.schema.controller import SOLVERS, ClfParams, GaitParams, MpcParams, QpParams

__all__ = ["SOLVERS", "ClfParams", "ControllerConfig", "GaitParams", "MpcParams", "QpParams"]


@dataclass(frozen=True)
class ControllerConfig:
    """Everything a controller needs besides the robot description."""

    mpc: MpcParams  # z0 set (see build)
    qp: QpParams = field(default_factory=QpParams)
    clf: ClfParams = field(default_factory=ClfParams)
    gait: GaitParams = field(default_factory=GaitParams)
    control_period_s: float = 1.0e-3  # 1 / [can] rate_hz: the loop's period

    @classmethod
    def build(
        cls,
        robot: RobotDescription,
        *,
        qp: QpParams | None = None,
        clf: ClfParams | None = None,
        gait: GaitParams | None = None,
        mpc: MpcParams | None = None,
        control_period_s: float = 1.0e-3,
    ) -> ControllerConfig:
        """The tables (defaults where not given) with [mpc] z0 from the robot's squat if unset."""
        mpc = MpcParams() if mpc is None else mpc
        if mpc.z0 is None:
            mpc = mpc.updated(z0=squat_com_height(robot))
        gait = GaitParams() if gait is None else gait
        sole = robot.sole
        if 2 * gait.zmp_margin >= sole.toe_m + sole.heel_m:
            raise ConfigError(
                ("gait", "zmp_margin"),
                gait.zmp_margin,
                f"leaves no single-support region: must be < {(sole.toe_m + sole.heel_m) / 2:g} m "
                "(half the sole's length, from the URDF)",
            )
        if not control_period_s > 0:
            raise ValueError(f"control period must be > 0 s, got {control_period_s!r}")
        return cls(
            mpc=mpc,
            qp=QpParams() if qp is None else qp,
            clf=ClfParams() if clf is None else clf,
            gait=gait,
            control_period_s=float(control_period_s),
        )

    def with_gait(self, **changes) -> ControllerConfig:
        """The same controller on a [gait] with `changes` (validated by the schema's ranges)."""
        return ControllerConfig(self.mpc, self.qp, self.clf, self.gait.updated(**changes), self.control_period_s)
