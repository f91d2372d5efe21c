"""One cycle of the real loop, part by part: `amber-hil sim` runs (lockstep, MuJoCo plant) with a
`loop.cycle_profile.CycleProfile` attached to the loop, on each bus asked for.

For every part of the cycle (SYNC send, feedback wait, decode, estimate, QP build, solve,
setpoints, encode/send, telemetry, ops; docs/performance.md) the p50 and p99 of wall time
(perf_counter) and of the loop thread's CPU time (thread_time), over every cycle of the run after
the first `--cycle-skip` (start-up). Also the run's real-time factor (simulated s per wall s) and
whether it completed. Telemetry is recorded to a temporary .rrd as `sim` does by default.

    amber-hil bench cycle [--cycle-buses virtual,udp_multicast] [--cycle-controller unified]
                          [--cycle-steps 1] [--json PATH]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import tempfile
from pathlib import Path

import numpy as np

from amber_hil.bench import main

NAME = "cycle"
DESCRIPTION = "one loop cycle part by part (SYNC, feedback, decode, estimate, QP, setpoints, send, telemetry, ops)"


def add_arguments(group: argparse._ArgumentGroup) -> None:
    group.add_argument("--cycle-buses", default="virtual,udp_multicast", help="buses to run on, comma-separated")
    group.add_argument(
        "--cycle-controller", default="unified", help="controller of the runs (unified, sequential, hold)"
    )
    group.add_argument("--cycle-steps", type=int, default=1, help="steps of each walk (hold: --cycle-duration)")
    group.add_argument("--cycle-duration", type=float, default=3.0, help="seconds of a hold run")
    group.add_argument("--cycle-skip", type=int, default=50, help="first cycles left out (start-up)")


def run_profiled(bus: str, controller: str, steps: int, duration_s: float, rrd: Path | None):
    """One lockstep sim run with a cycle profile on its loop: (profile, summary dict)."""
    from amber_hil.cli.sim import options_from_args
    from amber_hil.loop.cycle_profile import CycleProfile
    from amber_hil.loop.session import Session

    walking = controller in ("unified", "sequential")
    args = argparse.Namespace(
        bus=bus,
        steps=steps if walking else 0,
        duration=None if walking else duration_s,
        controller=controller,
        terminal_constraints=None,
        mode="lockstep",
        rate=None,
        config=None,
        seed=0,
        rrd=str(rrd) if rrd is not None else None,
        spawn=False,
        connect=None,
        candump=None,
        candump_max_mb=None,
        keep_runs=20,
        summary=None,
        ops=None,
        plant=None,
        start=None,
    )
    options = options_from_args(args, plant=True)
    profile = CycleProfile()

    def attach(parts) -> None:
        parts.loop.profile = profile

    session = Session(options, on_parts=attach)
    with contextlib.redirect_stdout(io.StringIO()):  # the run's own final table
        session.run()
    return profile, session.summary_dict


def run(args: argparse.Namespace) -> dict[str, float]:
    buses = [b for b in str(getattr(args, "cycle_buses", "virtual,udp_multicast")).split(",") if b]
    controller = str(getattr(args, "cycle_controller", "unified"))
    quick = getattr(args, "quick", False)
    steps = 1 if quick else int(getattr(args, "cycle_steps", 1))
    duration = 1.0 if quick else float(getattr(args, "cycle_duration", 3.0))
    skip = int(getattr(args, "cycle_skip", 50))
    result: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="amber-bench-cycle-") as tmp:
        for bus in buses:
            profile, summary = run_profiled(bus, controller, steps, duration, Path(tmp) / f"{bus}.rrd")
            parts = profile.parts(skip)
            for kind in ("cpu", "wall"):
                for part, us in parts[kind].items():
                    if us.size:
                        result[f"{bus}_{part}_{kind}_us_p50"] = float(np.percentile(us, 50))
                        result[f"{bus}_{part}_{kind}_us_p99"] = float(np.percentile(us, 99))
            result[f"{bus}_cycles_count"] = int(parts["wall"]["cycle"].size)
            sim_s = float(summary.get("sim_time_s") or 0.0)
            wall_s = float(summary.get("wall_time_s") or 0.0)
            result[f"{bus}_realtime_factor"] = sim_s / wall_s if wall_s > 0 else 0.0
            result[f"{bus}_run_ok_count"] = int(bool(summary.get("ok")))
    return result


if __name__ == "__main__":
    sys.exit(main(sys.modules[__name__]))
