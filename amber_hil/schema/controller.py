"""[controller], [clf], [gait], [mpc], [setpoints] and [smoothing]: the walking controller and its setpoint path.

Defaults are the stack's closed-loop choices (docs/config.md). The loop period is not a key of any of
these tables: it is 1 / [can] rate_hz, handed to the controller and the setpoint stream by the loader.
`GAIT_SET_FIELDS` are the [gait] fields an operator may `set` (amber_hil.ops.commands reads their
ranges from `GaitParams`, so the file and ops accept the same values).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BeforeValidator, Field, WithJsonSchema, model_validator

from amber_hil.schema.errors import raise_problems
from amber_hil.schema.section import Section

SOLVERS = ("osqp", "daqp")
GAIT_SET_FIELDS = ("step_length", "t_ss", "t_ds", "stride_height", "n_steps")
N_JOINTS = 6


def _unit(unit: str) -> dict:
    return {"unit": unit}


class QpParams(Section):
    """[controller]: the instantaneous rows (10, 11), the bridge (22) and the QP solver of the walking controllers."""

    solver: Literal["osqp", "daqp"] = Field("daqp", description="QP backend.")
    regularisation_torque: float = Field(
        1.0e-4, gt=0, le=1.0, description="Weight on u^T u: keeps the Hessian positive definite in DS."
    )
    regularisation_force: float = Field(1.0e-6, gt=0, le=1.0, description="Weight on each foot's (Fx, Fz, tau_y).")
    mpc_weight: float = Field(
        1.0, gt=0, le=1e6, description="Scale of the MPC cost (21) against the CLF cost (14) in (22)."
    )
    min_normal_force: float = Field(
        5.0, ge=0, le=1000, description="F_min of a stance foot, N.", json_schema_extra=_unit("N")
    )
    friction_mu: float = Field(0.6, gt=0, le=2.0, description="Friction coefficient of |Fx| <= mu Fz.")
    zmp_margin: float = Field(
        0.01, ge=0, le=0.05, description="The foot ZMP rows keep the CoP this far inside heel and toe, m."
    )
    zmp_slack_weight: float = Field(
        1.0e6, gt=0, le=1e12, description="Weight of the ZMP slack of the fallback problem."
    )
    plan_torque_fraction: float = Field(
        0.9, gt=0, le=1.0, description="The plan's ZMP region: the sole within this share of u_max/(M g) of the ankle."
    )
    fallback_budget: int = Field(
        20, ge=0, le=10_000, description="Ticks the last good solution may be reused before a fault."
    )
    post_impact_com_velocity_zeroing: bool = Field(
        True, description="The planner ignores the impact's COM velocity jump (paper §IV)."
    )
    impact_window_s: float = Field(
        0.1, ge=0, le=1.0, description="How long after a touchdown the planner ignores the jump, s."
    )
    touchdown_depth: float = Field(
        0.001, ge=0, le=0.05, description="The swing z polynomial ends this far below the ground, m."
    )
    swing_x_fraction: float = Field(
        0.85, gt=0, le=1.0, description="The swing x reaches its target at this fraction of T_SS."
    )
    hover_height: float = Field(
        0.002, ge=0, le=0.05, description="A support foot the touchdown impulse lifted is held this high, m."
    )
    touchdown_search_velocity: float = Field(
        0.05,
        ge=0,
        le=1.0,
        description="A swing foot not down at the end of SS goes on down at this speed, m/s (0: it waits).",
    )
    touchdown_search_depth: float = Field(
        0.04, ge=0, le=0.2, description="... to at most this far below the planned ground, m."
    )
    touchdown_after_fraction: float = Field(
        0.5,
        ge=0,
        le=1.0,
        description="A swing foot back on the ground before this share of T_SS is still lifting, not landed.",
    )
    trailing_foot_unloaded: bool = Field(
        False, description="Plan DS on the front sole only (false: rear heel to front toe, eq. 18)."
    )
    transfer_window_s: float = Field(
        0.5, ge=0, le=5.0, description="End of SS in which the plan's ZMP must already be on both soles, s."
    )
    disturbance_time_constant_s: float = Field(
        0.05,
        ge=0,
        le=10.0,
        description="Output disturbance observer's low-pass time constant, s (0: off; torso rows only).",
    )
    disturbance_limit: float = Field(
        5.0, gt=0, le=100.0, description="Cap on the observer's |d| per output, m/s^2 or rad/s^2."
    )


class ClfParams(Section):
    """[clf]: the RES-CLF of eqs. (9, 12) and its relaxation weight."""

    epsilon: float = Field(0.1, gt=0, le=10, description="Convergence parameter epsilon, s.")
    q_position: float = Field(
        1.0, gt=0, le=1e6, description="Q = diag(q_position I, q_velocity I) of the CARE: position part."
    )
    q_velocity: float = Field(1.0, gt=0, le=1e6, description="Q of the CARE: velocity part.")
    rate_scale: float = Field(1.0, gt=0, le=100, description="gamma = rate_scale * c3 / epsilon in (12).")
    relaxation_weight: float = Field(1.0e4, gt=0, le=1e12, description="p of p delta^2 (14).")


class GaitParams(Section):
    """[gait]: the walk (paper TABLE I). The ranges of the operator-settable fields are also ops' `set` ranges."""

    t_ss: float = Field(2.0, ge=0.5, le=4.0, description="Single-support duration, s.", json_schema_extra=_unit("s"))
    t_ds: float = Field(1.0, ge=0.2, le=3.0, description="Double-support duration, s.", json_schema_extra=_unit("s"))
    step_length: float = Field(
        0.10, ge=0.0, le=0.2, description="Forward length of one step, m.", json_schema_extra=_unit("m")
    )
    stride_height: float = Field(
        0.05, ge=0.0, le=0.1, description="Swing-foot clearance, m.", json_schema_extra=_unit("m")
    )
    n_steps: int = Field(
        10, ge=0, le=1000, description="Steps to walk; the walk then stands in DS.", json_schema_extra=_unit("steps")
    )
    t_start_ds: float = Field(1.0, gt=0, le=10.0, description="Double support in the squat before the first step, s.")
    first_swing: Literal["left", "right"] = Field("left", description="The leg that swings first.")
    zmp_margin: float = Field(
        0.01, ge=0, le=0.05, description="ZMP bounds kept this far inside the soles' heel/toe edges, m."
    )


class MpcParams(Section):
    """[mpc]: the LIP-MPC of paper §III-D (eqs. 16-21) and the bridge's ZMP sample (22).

    Two defaults are the whole-body controller's, not the LIP's alone: `bridge_lead` = one control
    period (the bridge (22) ties the robot's ZMP to the plan's at the next tick; with the first plan
    sample, 0.1 s ahead, the COM overshot the stance foot in the first step) and `w_capture` = 100 (at
    10 the plan's COM diverges inside the horizon). The LIP-only tests use 1e4 and the first sample.
    """

    z0: float | None = Field(None, gt=0, le=2.0, description="LIP COM height, m; unset: the start squat's COM height.")
    dt: float = Field(0.1, gt=0, le=1.0, description="Sample time Delta T, s (TABLE I).")
    n: int = Field(30, ge=2, le=500, description="Horizon N, samples.")
    g: float = Field(9.81, gt=0, le=20.0, description="Gravity, m/s^2.")
    w_input: float = Field(1e-3, gt=0, le=1e6, description="omega_1 on U^T U, (m/s)^-2.")
    w_zmp: float = Field(1.0, ge=0, le=1e6, description="omega_2 on |X_z - X_z^goal|^2, m^-2.")
    w_capture: float = Field(100.0, ge=0, le=1e9, description="Weight on the scaled terminal capture residual, m^-2.")
    discretisation: Literal["zoh", "euler"] = Field(
        "zoh", description="Exact zero-order hold or the paper's forward Euler (5)."
    )
    terminal_constraints: bool = Field(
        False, description="Terminal equalities (17-18): the pendulum at rest over the last goal."
    )
    terminal_goal: Literal["rest"] = Field("rest", description="The terminal rule.")
    bridge_lead: float | None = Field(
        1.0e-3, gt=0, le=1.0, description="tau of the bridge ZMP x_z(t + tau), s, at most dt; unset: dt."
    )

    @model_validator(mode="after")
    def _lead_within_sample(self) -> MpcParams:
        if self.bridge_lead is not None and self.bridge_lead > self.dt:
            raise_problems("MpcParams", [(("bridge_lead",), self.bridge_lead, f"must be <= dt = {self.dt:g} s")])
        return self

    @property
    def omega(self) -> float:
        if self.z0 is None:
            raise ValueError("[mpc] z0 is unset: the loader sets it to the squat's COM height")
        return math.sqrt(self.g / self.z0)

    @property
    def lead(self) -> float:
        return self.dt if self.bridge_lead is None else float(self.bridge_lead)


class SetpointConfig(Section):
    """[setpoints]: how the QP's u* reaches the drives' position loops (docs/design.md §3)."""

    mode: Literal["setpoints", "feedforward"] = Field(
        "setpoints", description="setpoints: u* encoded in (q_d, qdot_d); feedforward: u* as torque offset."
    )


def _per_joint(value: object) -> object:
    """One number is every joint's limit; a list gives one per joint (model order)."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return (value,) * N_JOINTS
    return value


def _joint_limit(unit: str, description: str):
    schema = {
        "anyOf": [
            {"type": "number", "exclusiveMinimum": 0},
            {
                "type": "array",
                "items": {"type": "number", "exclusiveMinimum": 0},
                "minItems": N_JOINTS,
                "maxItems": N_JOINTS,
            },
        ],
        "description": f"{description}, {unit}: one number for every joint or a list of six (model order).",
    }
    return Annotated[
        tuple[Annotated[float, Field(gt=0)], ...],
        BeforeValidator(_per_joint),
        WithJsonSchema(schema),
        Field(min_length=N_JOINTS, max_length=N_JOINTS, description=schema["description"]),
    ]


class SmoothingConfig(Section):
    """[smoothing]: the Ruckig safety filter on the position setpoint stream (controller.smoothing)."""

    enabled: bool = Field(True, description="Filter the setpoint stream (false: pass it through).")
    max_velocity: _joint_limit("rad/s", "Velocity limit") = (6.0,) * N_JOINTS  # type: ignore[valid-type]
    max_acceleration: _joint_limit("rad/s^2", "Acceleration limit") = (500.0,) * N_JOINTS  # type: ignore[valid-type]
    max_jerk: _joint_limit("rad/s^3", "Jerk limit") = (1.0e5,) * N_JOINTS  # type: ignore[valid-type]


class MovesConfig(Section):
    """[moves]: the Ruckig joint moves (controller.moves): stand-up, crouch, the blend into the walk.

    The limits are the drives' own (docs/drives.md, "Limits of the moves"); a move plans a time-optimal
    synchronised trajectory at `scale` times them."""

    max_velocity: _joint_limit("rad/s", "The drives' joint velocity limit") = (6.0,) * N_JOINTS  # type: ignore[valid-type]
    max_acceleration: _joint_limit("rad/s^2", "The drives' joint acceleration limit") = (70.0,) * N_JOINTS  # type: ignore[valid-type]
    max_jerk: _joint_limit("rad/s^3", "The drives' joint jerk limit") = (4.5e4,) * N_JOINTS  # type: ignore[valid-type]
    stand_up_scale: float = Field(
        1.0,
        gt=0,
        le=1.0,
        description="Stand-up at enable, legs unloaded: this share of each limit (1: the drives' own).",
    )
    stand_up_loaded_scale: float = Field(
        0.1,
        gt=0,
        le=1.0,
        description="Stand-up at enable with the legs carrying the weight: this share of each limit.",
    )
    stand_up_probe_s: float = Field(
        0.08,
        ge=0.005,
        le=1.0,
        description="The drives hold the pose they enabled at this long, then its load picks the stand-up's scale, s.",
    )
    stand_up_load_fraction: float = Field(
        0.6,
        gt=0,
        le=1.0,
        description="Loaded legs at the stand-up: they carry at least this share of the weight at the probe's end.",
    )
    crouch_scale: float = Field(
        0.1,
        gt=0,
        le=1.0,
        description="Crouch on an operator stop: this share of each limit (it moves the loaded robot).",
    )
    crouch_drop_m: float = Field(
        0.04, ge=0, le=0.2, description="The crouch lowers the hip this much, feet and soles' pitch kept, m."
    )
    walk_out_scale: float = Field(
        0.1,
        gt=0,
        le=1.0,
        description="Out of the walk, the final double support to the squat's height: this share of each limit.",
    )
    blend_s: float = Field(
        0.1,
        ge=0,
        le=2.0,
        description="Blend from the squat hold into the walk's setpoints over this long, s (0: none).",
    )
