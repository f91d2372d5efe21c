"""The loop's period: absolute deadlines on a fixed grid, in lockstep or realtime (docs/design.md §6).

Realtime: tick k starts at t0 + k·period on the monotonic clock, never "sleep period after waking",
so jitter does not accumulate. A tick that ends after its deadline is an overrun; the next tick then
starts at once (still on the grid's index), and whole periods that were missed entirely are skipped,
not replayed in a burst, so the controller's time keeps following the wall clock like the plant does.

Lockstep: the plant advances exactly one period per SYNC (docs/design.md §5), so there is nothing to
wait for between ticks; controller time is k·period and the feedback deadline is a generous wall-clock
timeout (a plant that is computing is not late; a plant that has gone is).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

MODES = ("lockstep", "realtime")


class ClockConfigError(ValueError):
    """A clock parameter is out of range; the message names it."""


@dataclass(frozen=True)
class ClockSettings:
    mode: str = "lockstep"  # "lockstep" | "realtime"
    rate_hz: float = 1000.0
    # Realtime: feedback must be in by this fraction of the period after SYNC, leaving the rest for
    # estimate + controller + RPDOs.
    feedback_fraction: float = 0.5
    # Lockstep: wall-clock seconds to wait for the plant's replies before they count as missing.
    lockstep_timeout_s: float = 2.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ClockConfigError(f"clock mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not (isinstance(self.rate_hz, (int, float)) and 1.0 <= self.rate_hz <= 10000.0):
            raise ClockConfigError(f"rate must be within 1..10000 Hz, got {self.rate_hz!r}")
        if not 0.05 <= self.feedback_fraction <= 0.95:
            raise ClockConfigError(
                f"feedback_fraction must be within 0.05..0.95 of the period, got {self.feedback_fraction!r}"
            )
        if not self.lockstep_timeout_s > 0:
            raise ClockConfigError(f"lockstep_timeout_s must be > 0 s, got {self.lockstep_timeout_s!r}")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


class LoopClock:
    """Owns the tick index and the deadlines of one run.

    `start()` once, then per tick: `feedback_deadline()` (absolute, monotonic seconds) for the bus,
    and `wait_next()` at the end of the tick. `index` counts periods since start (skipped ones
    included in realtime), `time_s` = index · period is the controller's time.
    """

    def __init__(
        self,
        settings: ClockSettings,
        now: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.settings = settings
        self.period_s = settings.period_s
        self.realtime = settings.mode == "realtime"
        self._now = now
        self._sleep = sleep
        self._t0 = 0.0
        self.index = 0
        self.tick_start = 0.0  # when the current tick actually began (monotonic)
        self.overruns = 0  # ticks that ended after their deadline (realtime only)
        self.skipped_periods = 0  # whole periods with no tick at all (realtime only)

    @property
    def mode(self) -> str:
        return self.settings.mode

    @property
    def time_s(self) -> float:
        return self.index * self.period_s

    def start(self) -> None:
        self._t0 = self._now()
        self.index = 0
        self.tick_start = self._t0

    def deadline(self) -> float:
        """The absolute end of the current period (= the start of the next one on the grid)."""
        return self._t0 + (self.index + 1) * self.period_s

    def feedback_deadline(self) -> float:
        if self.realtime:
            # From the tick's actual start (when its SYNC goes out), not from the grid: a tick that
            # woke late (a stolen vCPU, the GIL held by a helper in native code) still gives the
            # drives their window, instead of closing it on answers that could not have come yet.
            # Not past the end of the period, where the next SYNC is due.
            start = self.tick_start + self.settings.feedback_fraction * self.period_s
            return min(start, self.deadline())
        return self._now() + self.settings.lockstep_timeout_s

    def wait_next(self) -> bool:
        """End the current tick; block until the next deadline. Returns True if this tick overran."""
        if not self.realtime:
            self.index += 1
            self.tick_start = self._now()
            return False
        deadline = self.deadline()
        now = self._now()
        if now <= deadline:
            self.index += 1
            remaining = deadline - now
            if remaining > 0:
                self._sleep(remaining)
            # Sleep may wake a little late; waking early is impossible for time.sleep, but a fake
            # or signal-interrupted sleep is finished off on the grid anyway.
            now = self._now()
            while now < deadline:
                self._sleep(deadline - now)
                now = self._now()
            self.tick_start = now
            return False
        self.overruns += 1
        # Start at once; whole periods that passed without a tick are skipped (counted), not replayed.
        behind = int((now - deadline) / self.period_s)
        self.skipped_periods += behind
        self.index += 1 + behind
        self.tick_start = now
        return True
