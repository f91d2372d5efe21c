"""In-process closed loop: a controller walking the plant's MuJoCo physics, no CAN, ideal drives.

Every control period (1 ms default) the controller sees the plant's exact state (q, v, and which feet
are loaded) and its torques are applied to `sim_plant.physics.MujocoPlant` directly, held over the
period (an ideal drive: no position loop, lag or quantisation). The plant is a plant file's robot as
built (default the packaged `ideal` profile: the controller's own model). The `controller` package
itself never imports `sim_plant`; this module wires the two (docs/design.md §1).

`walk(controller_name, steps, ...) -> WalkResult` runs the gait of `steps` steps from the squat and
then `settle_s` of standing in the final double support.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from amber_hil.config import load_robot
from amber_hil.controller import make_controller
from amber_hil.controller.config import ControllerConfig
from amber_hil.controller.types import ControlResult, RobotState
from amber_hil.robot.description import SIDES, RobotDescription
from amber_hil.schema.plant import PlantFile
from amber_hil.sim_plant.physics import MujocoPlant
from amber_hil.sim_plant.profile import load_plant_file
from amber_hil.sim_plant.trace import PlantTrace


@dataclass
class WalkResult:
    controller: str
    steps_commanded: int
    touchdowns: int  # plant touchdown events (a step's landing, plus any re-landing of the trailing foot)
    steps_landed: int  # landings of a foot that had been in the air at least STEP_AIR_TIME_S: completed steps
    fell: bool
    fall_reason: str | None
    fall_time_s: float | None
    faulted: bool  # controller fault (fallback budget exhausted)
    duration_s: float  # simulated
    ticks: int
    counters: dict[str, int]
    min_zmp_margin_m: float  # min over ticks of the plant CoP's distance inside its sole (m)
    max_loaded_sole_tilt_rad: float  # max |pitch| of a sole carrying >= LOADED_SHARE of the weight
    max_abs_torque_nm: float
    torque_limit_nm: float
    plant_counters: dict[str, int]
    tick_time_p50_s: float
    tick_time_p99_s: float
    final_x_m: float  # COM x at the end
    trace: dict[str, np.ndarray] = field(default_factory=dict)

    def summary(self) -> str:
        return (
            f"{self.controller}: {self.steps_landed}/{self.steps_commanded} steps "
            f"({self.touchdowns} touchdowns), "
            f"{'FELL ' + str(self.fall_reason) + f' at {self.fall_time_s:.3f} s' if self.fell else 'no fall'}"
            f"{', CONTROLLER FAULT' if self.faulted else ''}; min ZMP margin {self.min_zmp_margin_m * 1e3:.1f} mm, "
            f"max |u| {self.max_abs_torque_nm:.2f}/{self.torque_limit_nm:.0f} N·m, counters {self.counters}, "
            f"tick p50 {self.tick_time_p50_s * 1e6:.0f} µs p99 {self.tick_time_p99_s * 1e6:.0f} µs"
        )


# A swing lasts most of T_SS; a foot re-landing right after a touchdown (it bounced, or the impact
# unloaded it for a few physics steps) is not a step.
STEP_AIR_TIME_S = 0.1


def _steps_landed(events) -> int:
    """Touchdowns of a foot after at least STEP_AIR_TIME_S in the air since its lift-off."""
    lifted: dict[str, float] = {}
    steps = 0
    for e in events:
        if e.kind == "liftoff":
            lifted[e.side] = e.t
        elif e.kind == "touchdown" and e.side in lifted:
            if e.t - lifted.pop(e.side) >= STEP_AIR_TIME_S:
                steps += 1
    return steps


# A sole carrying at least this share of the total normal force counts as a support for the tilt measure:
# a foot landing on its heel or peeling off on its toe carries little, a foot tipping over its edge a lot.
LOADED_SHARE = 0.5


def _loaded_sole_tilt(plant: MujocoPlant, sole_pose: dict[str, np.ndarray]) -> float:
    """Largest |pitch| of a sole that carries at least LOADED_SHARE of the normal force (rad)."""
    f = plant.contact_force
    total = f[1] + f[4]
    if total <= 1e-6:
        return 0.0
    tilt = 0.0
    for i, side in enumerate(SIDES):
        if f[3 * i + 1] >= LOADED_SHARE * total:
            tilt = max(tilt, abs(float(sole_pose[side][2])))
    return tilt


def _sole_margin(plant: MujocoPlant) -> float:
    """Smallest distance of any loaded sole's CoP to its heel or toe edge (m); +inf if none loaded."""
    margin = math.inf
    f = plant.contact_force
    for i, _side in enumerate(SIDES):
        fz = f[3 * i + 1]
        if fz <= 1e-6:
            continue
        cop_rel = -f[3 * i + 2] / fz
        margin = min(margin, cop_rel + plant.robot.sole.heel_m, plant.robot.sole.toe_m - cop_rel)
    return margin


def walk(
    controller_name: str = "unified",
    steps: int = 30,
    config: ControllerConfig | None = None,
    plant: PlantFile | str | None = None,
    seed: int = 0,
    robot: RobotDescription | None = None,
    settle_s: float = 1.0,
    initial_velocity_noise: float = 0.0,
    trace: bool = False,
    record_qp_ticks: tuple[int, ...] = (),
    record_qp_path: Path | str | None = None,
    observe: Callable[[Any, ControlResult], None] | None = None,
) -> WalkResult:
    """Walk `steps` steps in-process; `seed` drives the optional initial joint-velocity noise (rad/s std).

    `plant`: a plant file, or the name/path of one (default the packaged `ideal` profile).

    `record_qp_ticks`: ticks whose primary QP (P, q, A, l, u and the solution) is saved to
    `record_qp_path` (npz) for solver benchmarks and cross-checks.

    `observe(controller, result)`: called after every tick's `step`, before the plant steps; a
    diagnostic seam (analysis.bridge solves the MPC alone there), not part of the loop's cost.
    """
    robot = robot or load_robot()
    config = (config or ControllerConfig.build(robot)).with_gait(n_steps=steps)
    spec = plant if isinstance(plant, PlantFile) else load_plant_file(plant or "ideal")
    plant = MujocoPlant(robot, spec)
    q0 = robot.squat_configuration()  # the controller starts standing in its squat, whatever the file's start
    q0[1] += spec.ground.level_m
    v0 = np.zeros(robot.nv)
    if initial_velocity_noise > 0:
        v0[3:] = np.random.default_rng(seed).normal(0.0, initial_velocity_noise, 6)
    plant.reset(q0, v0)
    ctrl = make_controller(controller_name, robot, config)
    state = RobotState()
    result = ControlResult()
    dt = config.control_period_s

    def read_state() -> None:
        state.t = plant.t
        state.q[:] = plant.q
        state.v[:] = plant.v
        state.contact[:] = plant.contact

    read_state()
    ctrl.reset(state, 0.0)
    t_end = ctrl.schedule.t_end + settle_s
    n_ticks = int(round(t_end / dt))
    tick_times = np.zeros(n_ticks)
    min_margin = math.inf
    max_tilt = 0.0
    max_torque = 0.0
    rec = {k: np.zeros(n_ticks) for k in ("t", "x_com", "zmp_qp", "cop_margin", "V", "delta")} if trace else {}
    if trace:
        rec["torque"] = np.zeros((n_ticks, 6))
        rec["q"] = np.zeros((n_ticks, robot.nq))
        rec["contact"] = np.zeros((n_ticks, 2), dtype=bool)
        # For the paper's comparisons (amber_hil.analysis.paper): the QP's own forces, the bounds and the
        # plan's first samples; the plant's truth per tick comes from sim_plant.trace.
        rec["force_qp"] = np.zeros((n_ticks, 6))
        rec["zmp_bounds"] = np.zeros((n_ticks, 2))
        rec["com_plan0"] = np.full(n_ticks, np.nan)
        rec["zmp_plan0"] = np.full(n_ticks, np.nan)
        rec["fallback"] = np.zeros(n_ticks, dtype=bool)
        truth = PlantTrace()
    recorded: dict[str, np.ndarray] = {}
    record_set = set(record_qp_ticks)
    k = 0
    for k in range(n_ticks):
        read_state()
        t0 = time.perf_counter()
        ctrl.step(state, result)
        tick_times[k] = time.perf_counter() - t0
        if observe is not None:
            observe(ctrl, result)
        if k in record_set:
            for name, value in ctrl.snapshot_qp().items():
                recorded[f"tick{k}_{name}"] = value
        if ctrl.faulted:
            break
        max_torque = max(max_torque, float(np.abs(result.torque).max()))
        plant.step(result.torque, dt)
        margin = _sole_margin(plant)
        min_margin = min(min_margin, margin)
        max_tilt = max(max_tilt, _loaded_sole_tilt(plant, ctrl.terms.sole_pose))
        if trace:
            rec["t"][k] = state.t
            rec["x_com"][k] = ctrl.terms.com[0]
            rec["zmp_qp"][k] = result.zmp
            rec["cop_margin"][k] = margin
            rec["V"][k] = result.clf_value
            rec["delta"][k] = result.clf_relaxation
            rec["torque"][k] = result.torque
            rec["q"][k] = state.q
            rec["contact"][k] = state.contact
            rec["force_qp"][k] = result.contact_force
            rec["zmp_bounds"][k] = result.zmp_bounds
            if len(result.com_plan):
                rec["com_plan0"][k] = result.com_plan[0]
                rec["zmp_plan0"][k] = result.zmp_plan[0]
            rec["fallback"][k] = result.fallback
            truth.record(plant)
        if plant.fallen:
            break
    ticks = k + 1
    if recorded and record_qp_path is not None:
        Path(record_qp_path).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(record_qp_path, **recorded)
    times = tick_times[:ticks]
    fall = plant.fall
    if trace:
        rec = {key: v[:ticks] for key, v in rec.items()}
        rec.update({f"plant_{key}": v for key, v in truth.arrays().items()})
    return WalkResult(
        controller=controller_name,
        steps_commanded=steps,
        touchdowns=plant.counters["touchdown"],
        steps_landed=_steps_landed(plant.events),
        fell=plant.fallen,
        fall_reason=fall.reason if fall else None,
        fall_time_s=fall.t if fall else None,
        faulted=ctrl.faulted,
        duration_s=plant.t,
        ticks=ticks,
        counters=ctrl.counters.as_dict(),
        min_zmp_margin_m=min_margin,
        max_loaded_sole_tilt_rad=max_tilt,
        max_abs_torque_nm=max_torque,
        torque_limit_nm=float(robot.limits.torque_nm.max()),
        plant_counters=dict(plant.counters),
        tick_time_p50_s=float(np.percentile(times, 50)),
        tick_time_p99_s=float(np.percentile(times, 99)),
        final_x_m=float(ctrl.terms.com[0]),
        trace=rec,
    )
