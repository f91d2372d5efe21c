"""Real-time set-up of the loop thread: SCHED_FIFO, mlockall, CPU affinity (docs/design.md §6).

Each is attempted only when asked for, and a refusal is not an error: a development machine or a
container may not allow it. What was applied and what was refused is returned, and `line()` says it
in one line for the run's output, so a jittery run on a host without RT rights explains itself.
The scheduler and affinity calls act on the calling thread (Linux: pid 0 = this thread), so call
this from the thread that owns the period.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from dataclasses import dataclass

# <sys/mman.h>: lock pages mapped now and in the future, so a page fault never stalls a tick.
MCL_CURRENT = 1
MCL_FUTURE = 2


class RtConfigError(ValueError):
    """A real-time setting is out of range; the message names it."""


@dataclass(frozen=True)
class RtSettings:
    fifo_priority: int | None = 80  # SCHED_FIFO priority 1..99; None leaves the scheduler alone
    lock_memory: bool = True
    cpu: int | None = None  # pin the loop thread to this CPU; None leaves the affinity alone

    def __post_init__(self) -> None:
        if self.fifo_priority is not None and not (
            isinstance(self.fifo_priority, int) and 1 <= self.fifo_priority <= 99
        ):
            raise RtConfigError(f"[loop] fifo_priority must be an integer 1..99 or absent, got {self.fifo_priority!r}")
        if self.cpu is not None and not (isinstance(self.cpu, int) and self.cpu >= 0):
            raise RtConfigError(f"[loop] cpu must be a CPU index >= 0 or absent, got {self.cpu!r}")


@dataclass(frozen=True)
class RtReport:
    applied: tuple[str, ...]
    refused: tuple[str, ...]  # each "what: why"

    def line(self) -> str:
        parts = []
        if self.applied:
            parts.append("real-time: " + ", ".join(self.applied))
        if self.refused:
            parts.append("not applied: " + "; ".join(self.refused))
        return " | ".join(parts) if parts else "real-time: nothing requested"


def _mlockall() -> str | None:
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        return f"{os.strerror(err)} (raise RLIMIT_MEMLOCK / ulimit -l, or run with CAP_IPC_LOCK)"
    return None


def apply_realtime(settings: RtSettings) -> RtReport:
    applied: list[str] = []
    refused: list[str] = []
    if settings.fifo_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(settings.fifo_priority))
            # Read back: what is reported as applied is what the kernel holds for this thread.
            policy, priority = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
            if policy == os.SCHED_FIFO and priority == settings.fifo_priority:
                applied.append(f"SCHED_FIFO {settings.fifo_priority}")
            else:
                refused.append(
                    f"SCHED_FIFO {settings.fifo_priority}: the kernel reports policy {policy} priority {priority}"
                )
        except (OSError, AttributeError) as exc:
            refused.append(f"SCHED_FIFO {settings.fifo_priority}: {exc} (needs CAP_SYS_NICE or an rtprio limit)")
    if settings.lock_memory:
        why = _mlockall()
        if why is None:
            applied.append("mlockall")
        else:
            refused.append(f"mlockall: {why}")
    if settings.cpu is not None:
        try:
            allowed = os.sched_getaffinity(0)
            if settings.cpu not in allowed:
                refused.append(f"CPU {settings.cpu}: not in this process's CPUs {sorted(allowed)}")
            else:
                os.sched_setaffinity(0, {settings.cpu})
                now = os.sched_getaffinity(0)
                if now == {settings.cpu}:
                    applied.append(f"CPU {settings.cpu}")
                else:
                    refused.append(f"CPU {settings.cpu}: the kernel reports CPUs {sorted(now)}")
        except OSError as exc:
            refused.append(f"CPU {settings.cpu}: {exc}")
    return RtReport(tuple(applied), tuple(refused))


def release_realtime() -> None:
    """Back to SCHED_OTHER for this thread and unlock memory (after the loop, before the summary)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    libc.munlockall()


def pin_helper_threads(cpu: int | None, fifo_priority: int | None, skip: set[int]):
    """Every other thread of this process (tids in /proc/self/task but `skip`) onto the loop's CPU at a
    low SCHED_FIFO priority; threads started later inherit it from their creator. Returns (a line
    saying what holds, a function that puts the threads still alive back as they were).

    Why: the loop thread needs the GIL, and a helper (telemetry, candump writer, pipe readers) holding
    it while an ordinary process or the plant preempts it stalls the loop for as long as that lasts
    (measured: 19 % overruns at 250 Hz on a loaded host, 0.04 % with telemetry off). On the loop's
    CPU below the loop's priority a helper runs only while the loop waits, and is never preempted by
    anything else while it holds the GIL; the loop takes the GIL back within the switch interval.
    """
    saved: dict[int, tuple[int, int, set[int]]] = {}

    def restore() -> None:
        for tid, (policy, priority, cpus) in saved.items():
            try:
                os.sched_setscheduler(tid, policy, os.sched_param(priority))
                os.sched_setaffinity(tid, cpus)
            except OSError:  # ended meanwhile
                pass

    if cpu is None and fifo_priority is None:
        return "helper threads: left alone", restore
    done, refused = 0, []
    for entry in os.listdir("/proc/self/task"):
        tid = int(entry)
        if tid in skip:
            continue
        try:
            saved[tid] = (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority, os.sched_getaffinity(tid))
            if cpu is not None:
                os.sched_setaffinity(tid, {cpu})
            if fifo_priority is not None:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(fifo_priority))
            done += 1
        except ProcessLookupError:  # the thread ended meanwhile
            saved.pop(tid, None)
        except OSError as exc:
            refused.append(f"{tid}: {exc}")
    what = ", ".join(
        x
        for x in (f"SCHED_FIFO {fifo_priority}" if fifo_priority else "", f"CPU {cpu}" if cpu is not None else "")
        if x
    )
    line = f"{done} helper thread(s): {what}"
    return line + (f"; not applied to {len(refused)}: {refused[0]}" if refused else ""), restore
