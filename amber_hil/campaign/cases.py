"""The campaign's cases: each one change of the simulated robot as built (or of the run) from the
realistic plant, applied to the plant file or the run options, never to the controller's model.

A `PlantChange` names a field of the plant file (schema.plant.PlantFile) by its dotted path; `joints.*`
stands for every joint. Pushes are given in gait time (seconds after the walk starts) and placed on
the plant's clock by the runner, at four phases of the third step (paper TABLE I timing: the gait
starts with `t_start_ds` of double support, then single support `t_ss` and double support `t_ds` per
step). The numbers of each case and why they were chosen are in docs/robustness.md.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

# The nominal sensor noise of the noise case: an encoder's +/-1 count, and a MEMS IMU's attitude
# filter (1 mrad pitch, 10 mrad/s rate, 1 sigma: above a BMI088-class gyro's 0.014 deg/s/sqrt(Hz)
# over a 500 Hz band, about 5 mrad/s).
NOISE = {"encoder_noise_counts": 1.0, "imu_pitch_noise_rad": 1.0e-3, "imu_rate_noise_rad_s": 1.0e-2}
# The step whose phases the pushes hit: the third, so the walk is in its periodic regime.
PUSH_STEP = 3
PUSH_NS = 4.0
# Where the ground changes height: between the footholds of the second and third steps (0.1 m steps;
# the soles are 0.2 m long, so some sole always spans the ledge).
LEDGE_X_M = 0.25


@dataclass(frozen=True)
class PlantChange:
    """Set the plant file's field at `path` to `value`; with `add`, add `value` to the base's value
    (element-wise for pairs such as a link's `com_offset_m`)."""

    path: str
    value: Any
    add: bool = False


@dataclass(frozen=True)
class RobotChange:
    """Set `key` of the robot file's `[section]` table to `value` (merged over the packaged
    amber3.toml): a change of what the controller knows or is set to, not of the robot as built."""

    section: str
    key: str
    value: Any


@dataclass(frozen=True)
class GaitTiming:
    """The gait's timing (the robot file's [gait]), for placing pushes at phases of a step."""

    t_start_ds: float = 1.0
    t_ss: float = 2.0
    t_ds: float = 1.0

    def single_support_start(self, step: int) -> float:
        return self.t_start_ds + (step - 1) * (self.t_ss + self.t_ds)

    def phases(self, step: int) -> dict[str, float]:
        """Gait time of the four push phases of `step`: early and late single support, the middle of
        the double support after it, and just after its touchdown (50 ms)."""
        ss = self.single_support_start(step)
        ds = ss + self.t_ss
        return {
            "early SS": ss + 0.25 * self.t_ss,
            "late SS": ss + 0.75 * self.t_ss,
            "DS": ds + 0.5 * self.t_ds,
            "after touchdown": ds + 0.05,
        }


PAPER_TIMING = GaitTiming()  # paper TABLE I, the robot file's defaults


@dataclass(frozen=True)
class Case:
    """One row of the table."""

    key: str  # stable identifier (JSON keys): lowercase, no spaces
    name: str  # the row's label
    group: str
    plant: tuple[PlantChange, ...] = ()
    rate_hz: float | None = None  # None: the robot file's
    start: str | None = None  # ground / support; None: the plant file's
    push_at_walk_s: float | None = None  # a push on the torso this long after the walk started
    push_ns: float = 0.0
    phase: str = ""  # the gait phase of the push (push cases)
    quick: bool = False  # part of the --quick subset
    robot: tuple[RobotChange, ...] = ()  # the robot file's changes (the controller's settings and limits)

    def with_push(self, impulse_ns: float) -> Case:
        """This push case with another impulse (the bisection's walks)."""
        return replace(
            self, key=f"{self.key}@{impulse_ns:g}", name=f"push {impulse_ns:+g} N·s, {self.phase}", push_ns=impulse_ns
        )


def mass_case(scale: float) -> Case:
    """Every link's mass (and with it its inertia) times `scale`, on top of the realistic errors."""
    return Case(f"mass_x{scale:g}", f"mass ×{scale:g}", "model", (PlantChange("mass_scale", scale),))


def push_cases(timing: GaitTiming) -> list[Case]:
    """A push of ±PUSH_NS at each of the four phases of the third step."""
    cases = []
    for phase, t in timing.phases(PUSH_STEP).items():
        slug = phase.replace(" ", "_")
        for sign, word in ((1.0, "fwd"), (-1.0, "back")):
            cases.append(
                Case(
                    key=f"push_{slug}_{word}",
                    name=f"push {sign * PUSH_NS:+g} N·s, {phase}",
                    group="push",
                    push_at_walk_s=t,
                    push_ns=sign * PUSH_NS,
                    phase=phase,
                    quick=(phase, word) in (("early SS", "fwd"), ("late SS", "back")),
                )
            )
    return cases


def table(timing: GaitTiming = PAPER_TIMING) -> list[Case]:
    """Every case of the campaign, in the table's order."""
    return [
        Case("nominal", "nominal (realistic plant)", "nominal", quick=True),
        replace(mass_case(0.9), quick=True),
        replace(mass_case(1.1), quick=True),
        Case("inertia_x0.8", "link inertia ×0.8", "model", (PlantChange("inertia_scale", 0.8),)),
        Case("inertia_x1.2", "link inertia ×1.2", "model", (PlantChange("inertia_scale", 1.2),), quick=True),
        Case(
            "torso_com_fwd",
            "torso COM +1 cm forward",
            "model",
            (PlantChange("links.torso.com_offset_m", (0.01, 0.0), add=True),),
            quick=True,
        ),
        Case(
            "torso_com_back",
            "torso COM 1 cm back",
            "model",
            (PlantChange("links.torso.com_offset_m", (-0.01, 0.0), add=True),),
        ),
        Case("support_start", "start from the support", "start", start="support"),
        Case(
            "joint_friction",
            "joint friction 0.5 N·m·s/rad + 1 N·m",
            "drives",
            (PlantChange("joints.*.viscous_nms_per_rad", 0.5), PlantChange("joints.*.coulomb_nm", 1.0)),
            quick=True,
        ),
        Case(
            "current_lag", "drive current lag 1 ms", "drives", (PlantChange("drives.current_time_constant_s", 1.0e-3),)
        ),
        Case(
            "delay_1",
            "feedback delay 1 cycle",
            "link",
            (PlantChange("drives.feedback_delay_cycles", 1),),
            quick=True,
        ),
        Case(
            "sensor_noise",
            "encoder ±1 count, IMU 1 mrad / 10 mrad/s noise",
            "sensing",
            tuple(PlantChange(f"drives.{k}", v) for k, v in NOISE.items()),
        ),
        Case(
            "imu_bias",
            "IMU pitch bias 0.01 rad",
            "sensing",
            (PlantChange("drives.imu_pitch_bias_rad", 0.01),),
            quick=True,
        ),
        Case(
            "loss_1pct",
            "frame loss 1 %",
            "link",
            (PlantChange("drives.tx_loss", 0.01), PlantChange("drives.rx_loss", 0.01)),
            quick=True,
        ),
        Case(
            "loss_5pct",
            "frame loss 5 %",
            "link",
            (PlantChange("drives.tx_loss", 0.05), PlantChange("drives.rx_loss", 0.05)),
        ),
        Case("rate_500", "control rate 500 Hz", "rate", rate_hz=500.0, quick=True),
        Case("rate_250", "control rate 250 Hz", "rate", rate_hz=250.0),
        *push_cases(timing),
        Case(
            "ground_up_1cm",
            "ground step +1 cm",
            "ground",
            (PlantChange("ground.step", {"x_m": LEDGE_X_M, "height_m": 0.01}),),
        ),
        Case(
            "ground_down_2cm",
            "ground step −2 cm",
            "ground",
            (PlantChange("ground.step", {"x_m": LEDGE_X_M, "height_m": -0.02}),),
            quick=True,
        ),
        Case("friction_0.5", "ground friction 0.5", "ground", (PlantChange("ground.friction", 0.5),), quick=True),
    ]


# Where a limit binds (docs/paper.md, "Where unification pays"): the unified QP plans under the
# torque and ZMP rows, the sequential MPC does not see them; these cases make a limit bind.
UNIFICATION_TORQUE_NM = 20.0
UNIFICATION_PUSH_NS = 6.0


def unification_table(timing: GaitTiming = PAPER_TIMING) -> list[Case]:
    """The unification suite: the nominal row, then cases where a limit binds. The torque limit and
    the step length are the robot file's (the controller knows them, and the drives' 0x6072 max
    torque follows the limit); the mass and the pushes are the plant's, as in `table`."""
    phases = timing.phases(PUSH_STEP)
    return [
        Case("nominal", "nominal (realistic plant)", "nominal"),
        Case(
            "torque_20",
            f"torque limit {UNIFICATION_TORQUE_NM:g} N·m",
            "limit",
            robot=(RobotChange("limits", "torque_nm", UNIFICATION_TORQUE_NM),),
            quick=True,
        ),
        Case(
            "torque_25",
            "torque limit 25 N·m",
            "limit",
            robot=(RobotChange("limits", "torque_nm", 25.0),),
        ),
        mass_case(1.2),
        mass_case(1.3),
        Case(
            "torque_20_mass_x1.1",
            f"torque limit {UNIFICATION_TORQUE_NM:g} N·m, mass ×1.1",
            "limit",
            (PlantChange("mass_scale", 1.1),),
            robot=(RobotChange("limits", "torque_nm", UNIFICATION_TORQUE_NM),),
        ),
        Case(
            "push_early_SS_fwd_6",
            f"push {UNIFICATION_PUSH_NS:+g} N·s, early SS",
            "push",
            push_at_walk_s=phases["early SS"],
            push_ns=UNIFICATION_PUSH_NS,
            phase="early SS",
        ),
        Case(
            "push_late_SS_back_6",
            f"push {-UNIFICATION_PUSH_NS:+g} N·s, late SS",
            "push",
            push_at_walk_s=phases["late SS"],
            push_ns=-UNIFICATION_PUSH_NS,
            phase="late SS",
        ),
        Case("step_0.15", "step length 0.15 m", "gait", robot=(RobotChange("gait", "step_length", 0.15),)),
        Case("step_0.18", "step length 0.18 m", "gait", robot=(RobotChange("gait", "step_length", 0.18),)),
    ]


def quick_table(timing: GaitTiming = PAPER_TIMING) -> list[Case]:
    return [c for c in table(timing) if c.quick]


class CaseError(ValueError):
    """A case names a plant field that does not exist; the message says which."""


def apply_changes(table: dict[str, Any], changes: tuple[PlantChange, ...], joints: tuple[str, ...]) -> dict[str, Any]:
    """A copy of the plant table (`PlantFile.model_dump()`) with the changes made."""
    import copy

    out = copy.deepcopy(table)
    for change in changes:
        parts = change.path.split(".")
        targets = [parts]
        if "*" in parts:
            i = parts.index("*")
            targets = [[*parts[:i], j, *parts[i + 1 :]] for j in joints]
        for path in targets:
            node = out
            for key in path[:-1]:
                node = node.setdefault(key, {})
                if not isinstance(node, dict):
                    raise CaseError(f"plant change {change.path}: {key} is not a table")
            leaf = path[-1]
            if change.add:
                if leaf not in node:
                    raise CaseError(f"plant change {change.path}: no value to add to (the base has no {leaf})")
                base = node[leaf]
                if isinstance(base, (list, tuple)):
                    node[leaf] = [b + v for b, v in zip(base, change.value, strict=True)]
                else:
                    node[leaf] = base + change.value
            else:
                node[leaf] = change.value
    return out
