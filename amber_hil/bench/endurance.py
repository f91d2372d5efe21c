"""`amber-hil bench endurance [--steps N]`: one long walk, to show nothing degrades or grows with it.

The whole `amber-hil sim` session (plant and loop over CAN, lockstep, the in-process virtual bus;
the campaign's runner, amber_hil.campaign.runner) walks N steps (default 400) on the realistic
plant with the unified controller and no recording. Reported: walked or not, steps seen, wall time,
QP solve p50/p99 and failures, the least ZMP (controller) and CoP (plant) margins and the largest
torque over the whole run, and the process's resident memory sampled while it walks: at the first
step, at the end, and its growth per step fitted over the walk (a buffer that grows per tick shows
here as kB per step). Numbers: docs/paper.md, "Endurance".
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time

NAME = "endurance"
DESCRIPTION = "a long lockstep walk on the realistic plant (default 400 steps): QP times, margins, memory"
ON_REQUEST = True  # whole walks: run only when named

DEFAULT_STEPS = 400
QUICK_STEPS = 20
# RSS is read this often (wall time) while the loop runs: a few hundred samples over a long walk.
SAMPLE_PERIOD_S = 2.0
# A progress line (steps, RSS) on stderr this often, so a long run says how far it got if stopped.
REPORT_PERIOD_S = 60.0


def add_arguments(group: argparse._ArgumentGroup) -> None:
    group.add_argument(
        "--steps",
        "--endurance-steps",
        dest="endurance_steps",
        type=int,
        default=None,
        metavar="N",
        help=f"endurance: steps to walk (default {DEFAULT_STEPS}; --quick {QUICK_STEPS})",
    )
    group.add_argument(
        "--endurance-controller",
        default="unified",
        choices=("unified", "sequential"),
        help="endurance: the controller that walks (default unified)",
    )


def rss_kb() -> float:
    """Resident set size of this process, kB (Linux /proc; NaN elsewhere)."""
    try:
        with open(f"/proc/{os.getpid()}/statm") as f:
            pages = int(f.read().split()[1])
    except (OSError, ValueError, IndexError):
        return float("nan")
    return pages * os.sysconf("SC_PAGE_SIZE") / 1024.0


class MemoryWatch:
    """A thread sampling (steps completed, RSS) while the loop runs, through the session's seam."""

    def __init__(self, period_s: float = SAMPLE_PERIOD_S, report_s: float = REPORT_PERIOD_S) -> None:
        self.period_s = period_s
        self.report_s = report_s
        self.samples: list[tuple[int, float]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._loop = None

    def on_parts(self, parts) -> None:
        self._loop = parts.loop
        self._thread = threading.Thread(target=self._run, name="endurance-rss", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        t0 = last = time.perf_counter()
        while not self._stop.wait(self.period_s):
            steps, rss = int(self._loop.steps_completed), rss_kb()
            self.samples.append((steps, rss))
            now = time.perf_counter()
            if now - last >= self.report_s:
                last = now
                print(
                    f"amber-hil bench endurance: {now - t0:.0f} s wall, {steps} steps, "
                    f"{self._loop.clock.time_s:.1f} s simulated, RSS {rss / 1024:.1f} MB",
                    file=sys.__stderr__,
                    flush=True,
                )

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self._loop is not None:
            self.samples.append((int(self._loop.steps_completed), rss_kb()))

    def growth_kb_per_step(self) -> float:
        """Least-squares slope of RSS over steps, from the first step on (start-up allocations excluded)."""
        pts = [(s, r) for s, r in self.samples if s >= 1]
        if len({s for s, _ in pts}) < 2:
            return float("nan")
        n = len(pts)
        ms = sum(s for s, _ in pts) / n
        mr = sum(r for _, r in pts) / n
        sxx = sum((s - ms) ** 2 for s, _ in pts)
        return sum((s - ms) * (r - mr) for s, r in pts) / sxx

    def at_first_step_kb(self) -> float:
        for s, r in self.samples:
            if s >= 1:
                return r
        return float("nan")


class EnduranceArgumentError(ValueError):
    """An endurance option is wrong; the message names it."""


def run(args: argparse.Namespace) -> dict[str, float]:
    from amber_hil.campaign.cases import Case
    from amber_hil.campaign.runner import Job, reduce_summary, run_job

    steps = args.endurance_steps if args.endurance_steps is not None else (QUICK_STEPS if args.quick else DEFAULT_STEPS)
    if not 1 <= steps <= 10000:
        raise EnduranceArgumentError(f"--steps must be 1..10000, got {steps}")
    case = Case("endurance", "nominal (realistic plant)", "nominal")
    watch = MemoryWatch()
    rss0 = rss_kb()
    print(
        f"amber-hil bench endurance: {steps} steps, {args.endurance_controller}, lockstep over the in-process "
        "virtual CAN bus on the realistic plant ...",
        file=sys.stderr,
        flush=True,
    )
    t0 = time.perf_counter()
    try:
        result = run_job(Job(case, args.endurance_controller, steps), on_parts=watch.on_parts)
    finally:
        watch.stop()
    wall = time.perf_counter() - t0
    s = result.summary
    row = reduce_summary(s, steps, None)
    qp = s["qp"]
    return {
        "steps_requested": steps,
        "survived": row["survived"],
        "steps_seen": int(s["steps_seen"]),
        "steps_completed": int(s["steps_completed"]),
        "fell": row["fell"],
        "faulted": row["faulted"],
        "timed_out": int(result.timed_out),
        "sim_s": row["sim_s"],
        "wall_s": round(wall, 1),
        "qp_solves": int(qp["solves"] or 0),
        "qp_solve_us_p50": float(qp["solve_us_p50"] or float("nan")),
        "qp_solve_us_p99": float(qp["solve_us_p99"] or float("nan")),
        "qp_failures": row["qp_failures"],
        "qp_fallbacks": row["qp_fallbacks"],
        "zmp_margin_min_mm": row["zmp_margin_min_mm"],
        "cop_margin_min_mm": row["cop_margin_min_mm"],
        "torque_max_nm": row["torque_max_nm"],
        "torque_limit_nm": float(s["torque_limit_nm"]),
        "cycle_us_p99": float(s["loop"].get("cycle_us_p99") or float("nan")),
        "rss_start_kb": round(rss0),
        "rss_first_step_kb": round(watch.at_first_step_kb()),
        "rss_end_kb": round(watch.samples[-1][1]) if watch.samples else float("nan"),
        "rss_growth_kb_per_step": round(watch.growth_kb_per_step(), 3),
        "rss_samples": len(watch.samples),
    }


def format_result(r: dict[str, float]) -> str:
    walked = "walked" if r["survived"] else ("FELL" if r["fell"] else "did not finish")
    return "\n".join(
        [
            f"{walked}: {r['steps_seen']:.0f}/{r['steps_requested']:.0f} steps seen, {r['sim_s']:.1f} s simulated "
            f"in {r['wall_s']:.0f} s wall (lockstep, in-process virtual CAN bus, realistic plant)",
            f"QP: {r['qp_solves']:.0f} solves, p50 {r['qp_solve_us_p50']:.0f} us, p99 {r['qp_solve_us_p99']:.0f} us, "
            f"{r['qp_failures']:.0f} failures, {r['qp_fallbacks']:.0f} fallbacks",
            f"min ZMP margin {r['zmp_margin_min_mm']:.1f} mm (controller), min CoP margin "
            f"{r['cop_margin_min_mm']:.1f} mm (plant), max torque {r['torque_max_nm']:.1f} / "
            f"{r['torque_limit_nm']:.0f} N·m",
            f"RSS: {r['rss_start_kb'] / 1024:.1f} MB at start, {r['rss_first_step_kb'] / 1024:.1f} MB at the first "
            f"step, {r['rss_end_kb'] / 1024:.1f} MB at the end; growth {r['rss_growth_kb_per_step']:.2f} kB/step "
            f"({r['rss_samples']:.0f} samples)",
        ]
    )


if __name__ == "__main__":
    from amber_hil.bench import main

    sys.exit(main(sys.modules[__name__]))
