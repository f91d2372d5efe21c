"""Controller tick cost: RobotState -> ControlResult, unified (eq. 22) vs sequential, OSQP vs DAQP.

The states come from an in-process walk (amber_hil.closed_loop: the controller on the plant's MuJoCo
physics, ideal profile, 1 kHz) of `--controller-steps` steps; they are then replayed through a fresh controller of
each kind with `time.perf_counter` around `step` only (no plant, no telemetry), so every controller
sees the same states. The tick includes the model terms, the gait horizon, the MPC blocks, the QP
update + warm solve and the result; the QP's own share is reported separately (`solve` = the
backend's update-free solve time as the solver reports it). `tick` is wall time (what a loop
sees, including being descheduled on a shared machine); `tick_cpu` is the thread's CPU time for
the same tick (the controller's own cost, independent of other processes' load).

    python -m amber_hil.bench.controller [--quick] [--json PATH]
    amber-hil bench controller
"""

from __future__ import annotations

import argparse
import gc
import sys
import time
from dataclasses import replace

import numpy as np

from amber_hil.bench import main, percentiles_us

NAME = "controller"
DESCRIPTION = "controller tick (state -> torques) median/p99: unified vs sequential, OSQP vs DAQP"


def add_arguments(group: argparse._ArgumentGroup) -> None:
    group.add_argument(
        "--controller-steps",
        type=int,
        default=2,
        help="steps of the walk whose states are replayed (default 2: ~7 s, 7000 ticks)",
    )
    group.add_argument(
        "--controller-solvers", default="osqp,daqp", help="comma-separated QP backends to time (default osqp,daqp)"
    )


def record_states(steps: int):
    """States of an in-process unified walk (the plant's exact state each tick)."""
    from amber_hil.config import load_robot
    from amber_hil.controller import make_controller
    from amber_hil.controller.config import ControllerConfig
    from amber_hil.controller.types import ControlResult, RobotState
    from amber_hil.sim_plant.physics import MujocoPlant
    from amber_hil.sim_plant.profile import load_plant_file

    robot = load_robot()
    config = ControllerConfig.build(robot).with_gait(n_steps=steps)
    plant = MujocoPlant(robot, load_plant_file("ideal"))
    plant.reset(robot.squat_configuration())
    ctrl = make_controller("unified", robot, config)
    state, out = RobotState(), ControlResult()
    states = []

    def read() -> None:
        state.t, state.q[:], state.v[:], state.contact[:] = plant.t, plant.q, plant.v, plant.contact

    read()
    ctrl.reset(state, 0.0)
    n = int(round((ctrl.schedule.t_end + 0.5) / config.control_period_s))
    for _ in range(n):
        read()
        states.append(state.copy())
        ctrl.step(state, out)
        plant.step(out.torque, config.control_period_s)
        if plant.fallen:
            break
    return robot, config, states, plant.fallen


def time_ticks(robot, config, states, name: str, solver: str, gc_on: bool = True) -> dict[str, float]:
    """Tick times of a fresh controller replaying `states`; gc_on=False measures without collection
    pauses (what a loop that disables or freezes the collector would see)."""
    from amber_hil.controller import make_controller
    from amber_hil.controller.types import ControlResult

    cfg = replace(config, qp=config.qp.updated(solver=solver))
    ctrl = make_controller(name, robot, cfg)
    out = ControlResult()
    ctrl.reset(states[0], 0.0)
    tick = np.zeros(len(states))
    cpu = np.zeros(len(states))
    solve = np.zeros(len(states))
    gc.collect()
    if not gc_on:
        gc.disable()
    try:
        for k, s in enumerate(states):
            c0 = time.thread_time()
            t0 = time.perf_counter()
            ctrl.step(s, out)
            tick[k] = time.perf_counter() - t0
            cpu[k] = time.thread_time() - c0
            solve[k] = out.solve_time_s
    finally:
        gc.enable()
    c = ctrl.counters
    key = f"{name}_{solver}" + ("" if gc_on else "_nogc")
    res = {
        **percentiles_us(tick, f"{key}_tick"),
        **percentiles_us(cpu, f"{key}_tick_cpu"),
        **percentiles_us(solve, f"{key}_solve"),
    }
    res[f"{key}_ticks_count"] = len(states)
    res[f"{key}_not_solved_count"] = c.failures
    res[f"{key}_fallbacks_count"] = c.fallbacks
    res[f"{key}_tick_over_1ms_count"] = int((tick > 1e-3).sum())
    return res


def run(args: argparse.Namespace) -> dict[str, float]:
    steps = 1 if getattr(args, "quick", False) else int(getattr(args, "controller_steps", 2))
    solvers = [s for s in str(getattr(args, "controller_solvers", "osqp,daqp")).split(",") if s]
    robot, config, states, fell = record_states(steps)
    if getattr(args, "quick", False):
        states = states[:1500]
    result: dict[str, float] = {"walk_fell_count": int(fell), "states_count": len(states)}
    for solver in solvers:
        for name in ("unified", "sequential"):
            result.update(time_ticks(robot, config, states, name, solver))
    result.update(time_ticks(robot, config, states, "unified", solvers[0], gc_on=False))
    return result


if __name__ == "__main__":
    sys.exit(main(sys.modules[__name__]))
