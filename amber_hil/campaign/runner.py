"""Walk one case: the whole `amber-hil sim` session (plant and loop on CAN, lockstep) on the
in-process virtual bus, reduced to the table's numbers.

The case's plant is the realistic profile with the case's changes, written as a complete plant file
(the file `amber-hil sim --plant FILE` takes; `bench robustness --robustness-plants DIR` writes
them, so any row can be re-run by hand).
Runs without a Rerun recording. `walk` is a top-level function of plain, picklable arguments and
results: it is what a local worker process or a Dask worker calls.
"""

from __future__ import annotations

import contextlib
import functools
import io
import math
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from amber_hil.campaign.cases import Case, GaitTiming, apply_changes

BUS = "virtual"  # the plant as a thread: frames through python-can's in-process bus, no kernel, no UDP
MODE = "lockstep"
# Result fields, every one a number (the bench contract: a flat table of named numbers).
FIELDS = (
    "survived",  # 1: every requested step landed, no fall (estimate or plant), no fault
    "steps",  # steps the loop saw completed
    "fell",
    "faulted",
    "timed_out",  # 1: stopped by the campaign's wall-time watchdog (a stall), not by the walk
    "loop_ok",  # the loop's own verdict (summary "ok"); 1 with steps missing is a verdict that lies
    "end_s",  # simulated time of the fall / fault / end, s
    "cop_margin_min_mm",  # the plant's measured CoP: least distance to its support's edge before a fall
    "zmp_margin_min_mm",  # the controller's ZMP: least distance to the support's edge (NaN: no QP ran)
    "torque_max_nm",
    "qp_failures",
    "qp_fallbacks",
    "wall_s",
    "cpu_s",  # CPU time of the walk's process (plant and loop threads): the cost on an idle machine
    "sim_s",
    "push_at_walk_s",  # gait time the push landed at (NaN: no push, or the run ended before it)
)


@dataclass(frozen=True)
class Job:
    case: Case
    controller: str  # unified / sequential
    steps: int
    seed: int = 0
    duration_s: float | None = None  # a cap on simulated time (None: walk_cap_s; hold runs: their length)


@functools.cache
def _joint_names() -> tuple[str, ...]:
    from amber_hil.config import load_app_config

    return tuple(load_app_config(None, check_budget=False).robot.joint_names)


@functools.cache
def timing() -> GaitTiming:
    """The robot file's gait timing."""
    from amber_hil.config import load_app_config

    g = load_app_config(None, check_budget=False).file.gait
    return GaitTiming(t_start_ds=g.t_start_ds, t_ss=g.t_ss, t_ds=g.t_ds)


def walk_start_s(rate_hz: float | None) -> float:
    """Plant time at which the loop starts walking on a ground start: the drives enable within the
    first cycles after the SYNCs start (CiA 402 shutdown, switch on, enable: 3 cycles), then the loop
    stands [loop] stand_s in the squat. Checked against each run's own mode log (`push_at_walk_s`)."""
    from amber_hil.config import load_app_config

    app = load_app_config(None, rate_hz=rate_hz, check_budget=False)
    return 3.0 / app.rate_hz + app.loop.stand_s


# A walk's cap on simulated time, against a loop that never ends its gait (a missed touchdown that
# holds the gait, a robot stuck standing): this times the walk's own length, plus the support's
# lowering and stand-up on a support start.
CAP_FACTOR = 1.5
SUPPORT_START_S = 5.0


# The wall-time watchdog of one walk: this many wall seconds per simulated second of its cap, plus
# start-up. Far beyond a walk's cost (about 1.5 wall s per simulated s on a 2-core machine, 10 under
# heavy load); what it catches is a walk that stops advancing (a lockstep stall or deadlock).
WALL_PER_SIM_S = 20.0
WALL_START_S = 120.0


def wall_limit_s(cap_s: float) -> float:
    return WALL_START_S + WALL_PER_SIM_S * cap_s


def walk_cap_s(steps: int, start: str | None, rate_hz: float | None = None) -> float:
    """Simulated seconds after which a walk of `steps` is ended ("ended T s, steps missing")."""
    from amber_hil.config import load_app_config

    app = load_app_config(None, rate_hz=rate_hz, check_budget=False)
    g = timing()
    # ... + the final DS's transfer before the walk-out (its move, a fraction of a second, is in the
    # factor) + the hold after it (docs/design.md §3 "Moves")
    length = walk_start_s(rate_hz) + g.t_start_ds + steps * (g.t_ss + g.t_ds) + g.t_ds + app.loop.settle_s
    return round(CAP_FACTOR * length + (SUPPORT_START_S if start == "support" else 0.0), 3)


def plant_table(case: Case, rate_hz: float | None) -> dict[str, Any]:
    """The case's plant file as a table: the realistic profile with its changes (validated)."""
    from amber_hil.sim_plant.profile import load_plant_file, validate_plant_table

    base = load_plant_file("realistic").model_dump(exclude_none=True)
    table = apply_changes(base, case.plant, _joint_names())
    table["name"] = f"realistic, {case.name}"
    table["description"] = f"robustness case {case.key}: the realistic profile with {case.name}"
    if case.push_at_walk_s is not None and case.push_ns:
        at = walk_start_s(rate_hz) + case.push_at_walk_s
        table["push"] = [*table.get("push", []), {"time_s": at, "impulse_ns": case.push_ns, "duration_s": 0.0}]
    if case.start is not None:
        table.setdefault("start", {})["mode"] = case.start
    validate_plant_table(table, f"case {case.key}")  # a bad case is an error here, not a fall later
    return table


def write_plant(table: dict[str, Any], path: Path) -> None:
    from amber_hil.cli.config import to_toml

    path.write_text(to_toml(table))


def robot_table(case: Case) -> dict[str, Any]:
    """The case's robot file (merged over the packaged amber3.toml by the loader): its controller
    changes, e.g. `{"mpc": {"bridge_lead": 0.01}}`. Validated here, so a bad case fails before a walk."""
    from amber_hil.config import load_app_config

    table: dict[str, dict[str, Any]] = {}
    for change in case.robot:
        table.setdefault(change.section, {})[change.key] = change.value
    with tempfile.TemporaryDirectory(prefix="amber-hil-case-") as tmp:
        path = Path(tmp) / "robot.toml"
        write_plant(table, path)
        load_app_config(path, check_budget=False).controller_config()
    return table


def _walk_start(summary: dict[str, Any]) -> float | None:
    for m in summary.get("modes") or ():
        if m.get("to") == "WALKING":
            return float(m["t"])
    return None


def reduce_summary(summary: dict[str, Any], steps: int, push_time_s: float | None) -> dict[str, float]:
    """The table's numbers from a run's JSON summary (loop.summary)."""
    plant = summary.get("plant") or {}
    fell = bool(summary["fell"] or plant.get("fell"))
    faulted = bool(summary["faults"])
    done = summary["steps_completed"]
    survived = bool(summary["ok"]) and done >= steps and not fell and not faulted
    if fell and summary.get("fall_time_s") is not None:
        end = float(summary["fall_time_s"])
    elif faulted:
        end = float(summary["faults"][0]["time"])
    else:
        end = float(summary["sim_time_s"])
    margin = summary.get("zmp_margin_min_m")
    cop = plant.get("cop_margin_min_m")
    walk = _walk_start(summary)
    applied = (plant.get("disturbances") or {}).get("pushes_applied") or []
    pushed = [p["t"] for p in applied if push_time_s is not None and abs(p["t"] - push_time_s) < 1e-3]
    return {
        "survived": int(survived),
        "steps": int(done),
        "fell": int(fell),
        "faulted": int(faulted),
        "timed_out": 0,
        "loop_ok": int(bool(summary["ok"])),
        "end_s": end,
        "cop_margin_min_mm": math.nan if cop is None else 1000.0 * float(cop),
        "zmp_margin_min_mm": math.nan if margin is None else 1000.0 * float(margin),
        "torque_max_nm": float(summary["torque_max_nm"]),
        "qp_failures": int(summary["qp"]["failures"] or 0),
        "qp_fallbacks": int(summary["qp"]["fallbacks"] or 0),
        "wall_s": float(summary["wall_time_s"]),
        "cpu_s": math.nan,
        "sim_s": float(summary["sim_time_s"]),
        "push_at_walk_s": math.nan if not pushed or walk is None else pushed[0] - walk,
    }


@dataclass
class SessionRun:
    """What one job's session left: its summary dict (loop.summary) and how the run went."""

    summary: dict[str, Any]
    timed_out: bool
    wall_s: float
    cpu_s: float
    push_time_s: float | None


def run_job(job: Job, on_parts=None) -> SessionRun:
    """Run the job's whole session (no recording, output captured); `on_parts(parts)` is the
    session's seam, called once the loop is built (the endurance bench watches the loop through it).
    A run that could not start raises (a broken case)."""
    from amber_hil.loop.options import RunOptions, validate
    from amber_hil.loop.session import Session

    case = job.case
    table = plant_table(case, case.rate_hz)
    push_time = table["push"][-1]["time_s"] if case.push_at_walk_s is not None and case.push_ns else None
    with tempfile.TemporaryDirectory(prefix="amber-hil-case-") as tmp:
        path = Path(tmp) / f"{case.key.replace('@', '_')}.toml"
        write_plant(table, path)
        config = None
        if case.robot:
            config = Path(tmp) / f"{case.key.replace('@', '_')}-robot.toml"
            write_plant(robot_table(case), config)
        cap_s = job.duration_s if job.duration_s is not None else walk_cap_s(job.steps, case.start, case.rate_hz)
        options = validate(
            RunOptions(
                bus=BUS,
                steps=job.steps,
                duration_s=cap_s,
                controller=job.controller,
                mode=MODE,
                rate_hz=case.rate_hz,
                config=config,
                seed=job.seed,
                plant_file=str(path),
                start=case.start,
                record=False,
                progress=False,
            )
        )
        session = Session(options, on_parts=on_parts)
        wall0, cpu0 = time.perf_counter(), time.process_time()
        out, err = io.StringIO(), io.StringIO()
        # The session's start-up lines and final table would interleave across parallel runs; the
        # numbers come back in its summary.
        expired = threading.Event()

        def expire() -> None:  # the loop's safe stop, as on SIGTERM
            expired.set()
            session.stop_request.set()

        watchdog = threading.Timer(wall_limit_s(cap_s), expire)
        watchdog.daemon = True
        watchdog.start()
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                session.run()
        finally:
            watchdog.cancel()
        summary = session.summary_dict
    if summary is None:
        raise RuntimeError(
            f"case {case.key} ({job.controller}): the run left no summary; its output:\n{err.getvalue()}"
        )
    return SessionRun(summary, expired.is_set(), time.perf_counter() - wall0, time.process_time() - cpu0, push_time)


def walk(job: Job) -> dict[str, float]:
    """Run the job's walk; its numbers (FIELDS). A run that could not start raises (a broken case)."""
    run = run_job(job)
    result = reduce_summary(run.summary, job.steps, run.push_time_s)
    result["timed_out"] = int(run.timed_out)
    result["wall_s"] = max(result["wall_s"], run.wall_s)
    result["cpu_s"] = run.cpu_s
    return result


def describe_end(r: dict[str, float], steps: int) -> str:
    """A result's outcome in words: walked / fell at t / fault at t."""
    if r["survived"]:
        return "walked"
    if r["fell"]:
        return f"fell {r['end_s']:.1f} s"
    if r.get("timed_out"):
        return f"timed out at {r['end_s']:.1f} s"
    if r["faulted"]:
        return f"fault {r['end_s']:.1f} s"
    return "loop said OK, steps missing" if r["loop_ok"] else f"ended {r['end_s']:.1f} s, steps missing"
