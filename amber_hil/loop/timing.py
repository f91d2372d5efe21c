"""Loop timing: cycle-time histogram, overruns, late and missing feedback (docs/design.md §6).

Everything is preallocated; recording one sample is an index and an increment, so the tick can call
it every period. Percentiles come from the histogram (bin width = resolution), not from a growing
list of samples.
"""

from __future__ import annotations

import numpy as np


class LatencyHistogram:
    """Fixed-width bins in microseconds; the last bin also holds everything above the range."""

    def __init__(self, bin_us: float = 5.0, max_us: float = 100_000.0) -> None:
        if not (bin_us > 0 and max_us > bin_us):
            raise ValueError(f"histogram needs 0 < bin_us < max_us, got bin_us={bin_us}, max_us={max_us}")
        self.bin_us = float(bin_us)
        self.counts = np.zeros(int(np.ceil(max_us / bin_us)) + 1, dtype=np.int64)
        self._last = len(self.counts) - 1
        self.n = 0
        self.max_us = 0.0
        self.sum_us = 0.0

    def record(self, us: float) -> None:
        i = int(us / self.bin_us)
        if i > self._last:
            i = self._last
        elif i < 0:
            i = 0
        self.counts[i] += 1
        self.n += 1
        self.sum_us += us
        if us > self.max_us:
            self.max_us = us

    def percentile(self, p: float) -> float:
        """Upper edge of the bin holding the p-th percentile (conservative by at most one bin); 0 if empty."""
        if self.n == 0:
            return 0.0
        rank = max(1, int(np.ceil(p / 100.0 * self.n)))
        i = int(np.searchsorted(np.cumsum(self.counts), rank))
        if i >= self._last:  # the overflow bin: its only honest value is the largest sample seen
            return self.max_us
        return min((i + 1) * self.bin_us, self.max_us)

    @property
    def mean_us(self) -> float:
        return self.sum_us / self.n if self.n else 0.0


class LoopTiming:
    """Per-run loop counters. `cycle` is the work time of a tick (SYNC sent → RPDOs sent)."""

    def __init__(self) -> None:
        self.cycle = LatencyHistogram()
        self.feedback_wait = LatencyHistogram()
        self.ticks = 0
        self.overruns = 0  # ticks whose work ended after their deadline
        self.skipped_periods = 0
        self.late_feedback = 0  # ticks where at least one drive's feedback missed the deadline
        self.stale_drive_samples = 0  # drive·ticks without fresh feedback

    def record_tick(self, cycle_us: float, feedback_wait_us: float, n_stale: int) -> None:
        self.ticks += 1
        self.cycle.record(cycle_us)
        self.feedback_wait.record(feedback_wait_us)
        if n_stale:
            self.late_feedback += 1
            self.stale_drive_samples += n_stale

    def as_dict(self) -> dict[str, float | int]:
        return {
            "ticks": self.ticks,
            "cycle_us_p50": self.cycle.percentile(50),
            "cycle_us_p99": self.cycle.percentile(99),
            "cycle_us_max": round(self.cycle.max_us, 1),
            "overruns": self.overruns,
            "skipped_periods": self.skipped_periods,
            "late_feedback": self.late_feedback,
            "stale_drive_samples": self.stale_drive_samples,
            "feedback_wait_us_p50": self.feedback_wait.percentile(50),
            "feedback_wait_us_p99": self.feedback_wait.percentile(99),
        }
