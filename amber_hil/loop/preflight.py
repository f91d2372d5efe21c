"""Checks of a run that need the robot file, done before anything starts (no plant, no bus, no file).

Bad input changes nothing (the project's standard): a rate the plant cannot step, an ops endpoint
that is not a locator, an output path that cannot be written, or a broken robot table is refused
with one message naming the flag or field and what would be accepted, before the banner is printed,
the plant is started, a bus is opened or a recording is created.
"""

from __future__ import annotations

import math
import os
from pathlib import Path


class PreflightError(ValueError):
    """The run cannot start as asked; the message names the flag/field and what would work."""


# Sub-step multiples offered when a rate does not fit (1 kHz, 500 Hz, ... at the default 0.5 ms).
_FITTING_MULTIPLES = (1, 2, 4, 5, 8, 10, 20)


def check_rate_fits_substep(rate_hz: float, substep_s: float, flag: str) -> None:
    """The plant integrates a whole number of `substep_s` physics steps per loop period (sim_plant.physics)."""
    period = 1.0 / rate_hz
    substeps = period / substep_s
    if abs(substeps - round(substeps)) <= 1e-6 and round(substeps) >= 1:
        return
    fitting = ", ".join(
        f"{1.0 / (k * substep_s):g}" for k in _FITTING_MULTIPLES if 10 <= 1.0 / (k * substep_s) <= 10000
    )
    raise PreflightError(
        f"{flag} {rate_hz:g} Hz gives a {period * 1e3:g} ms period, not a whole number of the plant's "
        f"{substep_s * 1e3:g} ms physics steps (plant file [physics] timestep_s); rates that fit: {fitting} Hz"
    )


def check_output_path(flag: str, path: Path) -> None:
    """`path` can be created or overwritten: its directory exists and is writable, it is not a directory.

    Directories are not created here (a typo must not create a tree, possibly as root); the
    default runs/ folder is the caller's to create.
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise PreflightError(f"{flag} {path}: is a directory; give a file path")
    if not parent.is_dir():
        what = "is not a directory" if parent.exists() else "does not exist"
        raise PreflightError(f"{flag} {path}: the folder {parent} {what}; create it first or choose another path")
    if not os.access(parent, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise PreflightError(f"{flag} {path}: not writable by this user; choose another path")


def plant_substep_s(plant: str | Path | None) -> float:
    """The plant's physics step from its plant file (`--plant`; validated by schema.plant)."""
    from amber_hil.sim_plant.profile import load_plant_file

    return float(load_plant_file(plant).physics.timestep_s)


# Realtime over a simulated transport (udp_multicast, virtual) on a shared host: the plant and the
# loop are ordinary processes competing for the CPU, so a feedback gap of some tens of ms is a
# scheduling hiccup, not a dead drive. The stale budget is then at least this long in time (50 ms
# faulted twice in ~10 full test runs here, in a 1 s hold: the last drive's frames late 13 cycles in
# a row; docs/performance.md, "Late feedback, analysed").
SIM_REALTIME_STALE_FLOOR_S = 0.1
# ... and the feedback window at least this share of the period: the frames that came too late in
# those faults were the cycle's last, just after a window of half the period.
SIM_REALTIME_FEEDBACK_FRACTION = 0.7


# Realtime over a simulated transport: the plant (a Python process or thread) and the loop share the
# host's CPUs with whatever else runs there, so a realtime sim without --rate runs at most this fast.
# Measured with loop and plant pinned apart at SCHED_FIFO (docs/performance.md, "Realtime walk"):
# 250 Hz, 10-step walks at load 18-108, 0.13-1.69 % overruns; 500 Hz 0.67-1.84 %. On socketcan (vcan,
# the robot) the file's rate holds.
SIM_REALTIME_MAX_DEFAULT_RATE_HZ = 250.0


def sim_realtime_rate(file_rate_hz: float, interface: str) -> tuple[float, str | None]:
    """The loop rate of a realtime sim run without --rate: the robot file's, capped on a simulated
    transport. Returns (rate, a note for the start-up line or None)."""
    if interface == "socketcan" or file_rate_hz <= SIM_REALTIME_MAX_DEFAULT_RATE_HZ:
        return file_rate_hz, None
    rate = SIM_REALTIME_MAX_DEFAULT_RATE_HZ
    return rate, (
        f"{rate:g} Hz, not the robot file's {file_rate_hz:g} Hz: the fastest rate a realtime walk on a simulated "
        f"{interface} bus was measured to hold on a shared host (docs/performance.md; give --rate to choose)"
    )


def sim_realtime_stale_budget(cycles: int, rate_hz: float, interface: str, explicit: bool) -> tuple[int, str | None]:
    """The stale-feedback budget for a sim run: `[loop] stale_budget_cycles`, floored in time for a
    realtime run over a non-kernel transport unless the robot file sets the budget itself.
    Returns (cycles, a note for the start-up line or None)."""
    if explicit or interface == "socketcan":
        return cycles, None
    floor = math.ceil(SIM_REALTIME_STALE_FLOOR_S * rate_hz - 1e-9)
    if floor <= cycles:
        return cycles, None
    return floor, (
        f"stale-feedback budget {floor} cycles ({SIM_REALTIME_STALE_FLOOR_S * 1e3:g} ms) instead of "
        f"{cycles} on {interface} (set [loop] stale_budget_cycles to choose)"
    )


def sim_realtime_feedback_fraction(fraction: float, interface: str, explicit: bool) -> tuple[float, str | None]:
    """The feedback window of a sim run: `[loop] feedback_fraction`, at least
    SIM_REALTIME_FEEDBACK_FRACTION of the period for a realtime run over a non-kernel transport unless
    the robot file sets it itself. Returns (fraction, a note for the start-up line or None)."""
    if explicit or interface == "socketcan" or fraction >= SIM_REALTIME_FEEDBACK_FRACTION:
        return fraction, None
    return SIM_REALTIME_FEEDBACK_FRACTION, (
        f"feedback window {SIM_REALTIME_FEEDBACK_FRACTION:g} of the period instead of {fraction:g} on {interface} "
        "(set [loop] feedback_fraction to choose)"
    )


def sim_realtime_rpdo_timeout(
    timeout_ms: int, stale_budget_s: float, interface: str, explicit: bool
) -> tuple[int, str | None]:
    """The RPDO deadline written to the drives (0x1400:05) for a sim run: `[can] rpdo_timeout_ms`, for a
    realtime run over a non-kernel transport at least twice the stale floor and the loop's stale budget,
    unless the robot file sets it itself: the drives must tolerate the scheduling jitter the master
    tolerates (a master stall shorter than its own budget must not quick-stop the robot).
    Returns (ms, a note for the start-up line or None)."""
    # Twice the loop's own budget: the drives' deadline is the backstop for a dead master; the master's
    # own stale check must be what reports a stall it sees.
    floor = min(0xFFFF, math.ceil(2 * max(SIM_REALTIME_STALE_FLOOR_S, stale_budget_s) * 1e3 - 1e-9))
    if explicit or interface == "socketcan" or timeout_ms == 0 or timeout_ms >= floor:
        return timeout_ms, None
    return floor, (
        f"drive RPDO deadline {floor} ms instead of {timeout_ms} ms on {interface} "
        "(set [can] rpdo_timeout_ms to choose)"
    )


def sim_realtime_cpus(loop_cpu: int, plant_cpu: int, allowed: set[int] | None = None) -> tuple[int, int, str | None]:
    """The CPUs of a realtime sim's loop thread and plant process ([loop] cpu, sim_plant_cpu; -1: pick).

    Two different CPUs when this process may use two: on one CPU the plant's physics step and the loop's
    tick would queue behind each other every period (docs/performance.md, "Realtime walk"). Picked
    from the top of the allowed set (the loop the highest). Returns (loop, plant, a note or None); -1
    stays -1 when only one CPU is allowed (then nothing is pinned and the note says so).
    """
    allowed = set(os.sched_getaffinity(0)) if allowed is None else set(allowed)
    if loop_cpu >= 0 and plant_cpu >= 0:
        return loop_cpu, plant_cpu, None
    free = sorted(allowed - {loop_cpu, plant_cpu}, reverse=True)
    if loop_cpu < 0 and plant_cpu < 0 and len(free) < 2:
        return -1, -1, f"loop and plant not pinned: this process may use only CPU {sorted(allowed)}"
    if loop_cpu < 0:
        loop_cpu = free.pop(0)
    if plant_cpu < 0:
        if not free:
            return loop_cpu, -1, f"plant not pinned: no CPU besides the loop's {loop_cpu}"
        plant_cpu = free.pop(0)
    return loop_cpu, plant_cpu, f"loop on CPU {loop_cpu}, plant on CPU {plant_cpu} ([loop] cpu, sim_plant_cpu)"
