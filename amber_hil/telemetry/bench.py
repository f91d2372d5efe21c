"""Benchmark: what telemetry costs the loop, and what a block costs the telemetry thread.

    python -m amber_hil.telemetry.bench [--seconds 10] [--rate 1000] [--switch-interval S]

A stand-in loop thread ticks at --rate with absolute deadlines, fills a snapshot and records it,
first with no telemetry thread, then with the recorder draining to .rrd segments in a temporary
directory. Printed: record() cost, tick lateness (how late each tick woke vs its deadline) with and
without draining, the CPU the telemetry thread adds (process time of the two runs' difference) and
its wall time per block. The lateness difference is the GIL the
telemetry thread takes from the loop; --switch-interval sets sys.setswitchinterval to show how a
shorter interval bounds it.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("RERUN_ANALYTICS", "0")

from amber_hil.config import load_robot  # noqa: E402
from amber_hil.telemetry.recorder import TelemetryRecorder, TelemetrySinks  # noqa: E402


def _stand_in_loop(
    rec: TelemetryRecorder, q0: np.ndarray, rate: float, seconds: float
) -> tuple[np.ndarray, np.ndarray]:
    snap = rec.new_snapshot()
    n = int(rate * seconds)
    late = np.zeros(n)
    record_s = np.zeros(n)
    period = 1.0 / rate
    deadline = time.perf_counter()
    for k in range(n):
        now = time.perf_counter()
        late[k] = now - deadline
        snap.t[...] = k * period
        snap.tick[...] = k
        np.copyto(snap.q, q0)
        snap.com_plan[:] = k * 1e-4
        t0 = time.perf_counter()
        rec.record(snap)
        record_s[k] = time.perf_counter() - t0
        deadline += period
        while (remaining := deadline - time.perf_counter()) > 0:
            time.sleep(remaining)
    return late, record_s


def _pct(x: np.ndarray) -> str:
    us = x * 1e6
    return f"p50 {np.percentile(us, 50):8.1f} us  p99 {np.percentile(us, 99):8.1f} us  max {us.max():8.1f} us"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument(
        "--switch-interval", type=float, default=None, help="sys.setswitchinterval, s (default: Python's 0.005)"
    )
    args = parser.parse_args(argv)
    if args.switch_interval is not None:
        sys.setswitchinterval(args.switch_interval)
    robot = load_robot()
    q0 = robot.squat_configuration()
    with tempfile.TemporaryDirectory() as tmp:
        idle = TelemetryRecorder(robot, TelemetrySinks(rrd=Path(tmp) / "idle"))
        idle.buffer.capacity = int(args.rate * args.seconds) + 1  # never drained: keep every row
        idle.buffer.rows = np.zeros(idle.buffer.capacity, dtype=idle.dtype)
        c0 = time.process_time()
        late_idle, record_idle = _stand_in_loop(idle, q0, args.rate, args.seconds)
        cpu_idle = time.process_time() - c0

        rec = TelemetryRecorder(robot, TelemetrySinks(rrd=Path(tmp) / "run"), period_s=1.0 / args.rate)
        c0 = time.process_time()
        rec.start()
        late_busy, record_busy = _stand_in_loop(rec, q0, args.rate, args.seconds)
        stats = rec.close()
        cpu_busy = time.process_time() - c0
        size = sum(f.stat().st_size for f in stats.segments)
    print(
        f"telemetry bench: {args.seconds:g} s at {args.rate:g} Hz, "
        f"switch interval {sys.getswitchinterval() * 1e3:g} ms, {os.cpu_count()} CPUs"
    )
    print(f"  record() cost            : {_pct(record_busy)}")
    print(f"  tick lateness, no drain  : {_pct(late_idle)}")
    print(f"  tick lateness, draining  : {_pct(late_busy)}")
    print(
        f"  telemetry CPU (process time, draining minus not): {(cpu_busy - cpu_idle) / args.seconds * 1e3:.0f} ms "
        "per second of ticks"
    )
    print(
        f"  block log time ({stats.blocks} blocks of <= {rec.config.block_rows} rows): "
        f"p50 {stats.block_log_ms(50):.1f} ms  p99 {stats.block_log_ms(99):.1f} ms"
    )
    print(
        f"  rows logged {stats.rows_logged}, dropped {stats.rows_dropped}, world frames {stats.world_frames}, "
        f"{len(stats.segments)} segments (close + reopen p50 {np.median(stats.rotate_s) * 1e3:.1f} ms), "
        f"recording {size / 1e6:.1f} MB, error {stats.error}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
