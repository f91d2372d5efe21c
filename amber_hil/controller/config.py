"""Typed controller configuration: frozen dataclasses built from the [controller], [clf], [gait] and
[mpc] TOML tables, validated with messages naming the field and what is allowed.

The gait and MPC tables belong to `controller.gait.GaitParams` and `controller.lip_mpc.MpcParams`;
this module only gathers them with the CLF and QP settings of the unified/sequential controllers.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from amber_hil.controller.gait import GaitParams
from amber_hil.controller.lip_mpc import MpcParams, squat_com_height

SOLVERS = ("osqp", "daqp")


# The controllers' own defaults for [mpc] keys (measured in closed loop, tests/controller/test_walk.py):
# - bridge_lead = one control period: the bridge (22) equates the LIP ZMP of the robot to the plan's
#   ZMP at the next tick, so the executed ZMP is the plan's continuous ZMP. With the plan's first
#   sample (τ = ΔT = 0.1 s) the robot's ZMP runs 0.1 s ahead of the plan and the COM overshot the
#   stance foot in the first step (walk fails in SS1); see the bench/notes for the comparison.
# - w_capture = 100: the plan must end capturable; at 10 the plan's COM diverges inside the horizon.
CONTROLLER_MPC_DEFAULTS = {"bridge_lead": 1.0e-3, "w_capture": 100.0}


class ControllerConfigError(ValueError):
    """A controller setting is missing or out of range; the message names the field and the allowed values."""


def _number(section: str, name: str, value: Any, *, positive: bool = False, non_negative: bool = False,
            upper: float | None = None) -> None:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise ControllerConfigError(f"[{section}] {name} must be a finite number, got {value!r}")
    if positive and not value > 0:
        raise ControllerConfigError(f"[{section}] {name} must be > 0, got {value!r}")
    if non_negative and not value >= 0:
        raise ControllerConfigError(f"[{section}] {name} must be >= 0, got {value!r}")
    if upper is not None and value > upper:
        raise ControllerConfigError(f"[{section}] {name} must be <= {upper}, got {value!r}")


def _from_table(cls, section: str, table: Mapping[str, Any] | None):
    table = dict(table or {})
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - names)
    if unknown:
        raise ControllerConfigError(f"[{section}] unknown key(s) {unknown}; known keys: {sorted(names)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in table.items()})


@dataclass(frozen=True)
class ClfParams:
    """RES-CLF of eqs. (9, 12) and its relaxation weight ([clf] table)."""

    epsilon: float = 0.1  # convergence parameter ε (s): P_ε = diag(I/ε, I) P diag(I/ε, I)
    q_position: float = 1.0  # Q = diag(q_position I, q_velocity I) of the CARE
    q_velocity: float = 1.0
    rate_scale: float = 1.0  # γ = rate_scale · c₃/ε in (12)
    relaxation_weight: float = 1.0e4  # p of p δ² (14)

    def __post_init__(self) -> None:
        for name in ("epsilon", "q_position", "q_velocity", "rate_scale", "relaxation_weight"):
            _number("clf", name, getattr(self, name), positive=True)

    @classmethod
    def from_toml(cls, table: Mapping[str, Any] | None) -> "ClfParams":
        return _from_table(cls, "clf", table)


@dataclass(frozen=True)
class QpParams:
    """The instantaneous rows (10, 11), the bridge (22) and the solver ([controller] table)."""

    # DAQP by default: on recorded walk QPs p99 140 µs vs OSQP 226 µs with a >1 ms tail (amber-hil bench solvers).
    solver: str = "daqp"  # QP backend, one of SOLVERS
    regularisation_torque: float = 1.0e-4  # weight on uᵀu: makes the Hessian positive definite (DS)
    regularisation_force: float = 1.0e-6  # weight on each foot's (Fx, Fz, τy)
    mpc_weight: float = 1.0  # scale of the MPC cost (21) against the CLF cost (14) in (22)
    min_normal_force: float = 5.0  # F_min (N) of a stance foot
    friction_mu: float = 0.6  # μ of |Fx| ≤ μ Fz (the plant's ground: 0.8)
    zmp_margin: float = 0.01  # the foot ZMP rows keep the CoP this far inside heel and toe (m)
    zmp_slack_weight: float = 1.0e6  # weight of the ZMP slack of the fallback problem
    plan_torque_fraction: float = 0.9  # the plan's ZMP region: sole ∩ this share of u_max/(M g) around the ankle
    fallback_budget: int = 20  # ticks the last good solution may be reused before a fault
    post_impact_com_velocity_zeroing: bool = True  # §IV: the planner does not see the impact's jump
    impact_window_s: float = 0.1  # how long after a touchdown the planner's ẋ_c ignores the jump
    control_period_s: float = 1.0e-3
    touchdown_depth: float = 0.001  # the swing z polynomial ends this far below the ground (m)
    swing_x_fraction: float = 0.85  # the swing x reaches its target at this fraction of T_SS
    hover_height: float = 0.002  # a support foot the touchdown impulse lifted is held this high (m)
    # True: plan DS on the front sole only, for a plant whose rigid touchdown throws the trailing foot
    # off. The plant's finite impact (sim_plant impact_duration_s) keeps both feet down, so the default
    # is the paper's DS support region (rear heel to front toe, eq. 18).
    trailing_foot_unloaded: bool = False
    transfer_window_s: float = 0.5  # end of SS in which the plan's ZMP must already be on both soles

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            raise ControllerConfigError(f"[controller] solver must be one of {SOLVERS}, got {self.solver!r}")
        for name in ("regularisation_torque", "regularisation_force", "mpc_weight", "friction_mu",
                     "zmp_slack_weight", "control_period_s"):
            _number("controller", name, getattr(self, name), positive=True)
        for name in ("min_normal_force", "impact_window_s", "touchdown_depth", "hover_height", "transfer_window_s"):
            _number("controller", name, getattr(self, name), non_negative=True)
        _number("controller", "zmp_margin", self.zmp_margin, non_negative=True, upper=0.05)
        _number("controller", "plan_torque_fraction", self.plan_torque_fraction, positive=True, upper=1.0)
        _number("controller", "swing_x_fraction", self.swing_x_fraction, positive=True, upper=1.0)
        if not isinstance(self.fallback_budget, int) or isinstance(self.fallback_budget, bool) \
                or self.fallback_budget < 0:
            raise ControllerConfigError(
                f"[controller] fallback_budget must be an integer number of ticks >= 0, got {self.fallback_budget!r}")
        for name in ("post_impact_com_velocity_zeroing", "trailing_foot_unloaded"):
            if not isinstance(getattr(self, name), bool):
                raise ControllerConfigError(f"[controller] {name} must be true or false, got {getattr(self, name)!r}")

    @classmethod
    def from_toml(cls, table: Mapping[str, Any] | None) -> "QpParams":
        return _from_table(cls, "controller", table)


@dataclass(frozen=True)
class ControllerConfig:
    """Everything a controller needs besides the robot description."""

    mpc: MpcParams  # needs z0: see from_toml
    qp: QpParams = field(default_factory=QpParams)
    clf: ClfParams = field(default_factory=ClfParams)
    gait: GaitParams = field(default_factory=GaitParams)

    @classmethod
    def from_toml(cls, doc: Mapping[str, Any] | None, robot=None) -> "ControllerConfig":
        """From a parsed TOML document with optional [controller], [clf], [gait], [mpc] tables.

        [mpc] z0 defaults to the squat's COM height of `robot` (the LIP height the outputs hold).
        """
        doc = doc or {}
        mpc = {**CONTROLLER_MPC_DEFAULTS, **dict(doc.get("mpc") or {})}
        if "z0" not in mpc and robot is None:
            raise ControllerConfigError("[mpc] z0 missing: give it, or pass the robot to take its squat COM height")
        return cls(
            mpc=MpcParams.from_toml(mpc, None if "z0" in mpc else squat_com_height(robot)),
            qp=QpParams.from_toml(doc.get("controller")),
            clf=ClfParams.from_toml(doc.get("clf")),
            gait=GaitParams.from_toml(doc.get("gait") or {}),
        )
