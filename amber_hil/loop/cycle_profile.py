"""Where one cycle of the loop goes: timestamps at fixed points of `HilLoop._tick`, per cycle.

The tick calls `mark(i)` at each point; a mark is two clock reads (`time.perf_counter_ns`,
`time.thread_time_ns`) stored into preallocated int64 rows of a ring (no allocation, no logging in
the tick). `parts()` turns the rows into per-part durations after the run, off the hot path (wall =
perf_counter, cpu = the loop thread's CPU time; a part is the mark after minus the mark before). The
loop has no profile unless one is attached (`HilLoop.profile`); `amber-hil bench cycle` attaches one.
The parts (sync, feedback_wait, decode, estimate, qp_build, solve, setpoints, ops, send, telemetry)
and the marks that bound them: docs/performance.md, "The tools".
"""

from __future__ import annotations

import time

import numpy as np

START, SYNC, FEEDBACK, DECODED, ESTIMATED, STEP_BEGIN, STEP_END, COMMANDED, OPERATOR, SENT, TELEMETRY, OPS = range(12)
N_MARKS = 12
PARTS = ("sync", "feedback_wait", "decode", "estimate", "qp_build", "solve", "setpoints", "ops", "send", "telemetry")


class CycleProfile:
    """A ring of the last `capacity` cycles' marks (capacity a power of two)."""

    def __init__(self, capacity: int = 1 << 16) -> None:
        if capacity < 1 or capacity & (capacity - 1):
            raise ValueError(f"cycle profile capacity must be a power of two >= 1, got {capacity}")
        self.capacity = capacity
        self._mask = capacity - 1
        self.wall = np.zeros((capacity, N_MARKS), dtype=np.int64)
        self.cpu = np.zeros((capacity, N_MARKS), dtype=np.int64)
        self.solve_ns = np.zeros(capacity, dtype=np.int64)
        self.cycles = 0  # cycles ended so far (the ring holds the last min(cycles, capacity))
        self._row = 0
        self._stepped = False
        self._wall_row = self.wall[0]
        self._cpu_row = self.cpu[0]

    def mark(self, point: int) -> None:
        self._wall_row[point] = time.perf_counter_ns()
        self._cpu_row[point] = time.thread_time_ns()
        if point == STEP_END:
            self._stepped = True

    def solve_time(self, seconds: float) -> None:
        self.solve_ns[self._row] = int(seconds * 1e9)

    def end_cycle(self) -> None:
        """Close the row; a cycle without a controller step gets a zero-length step."""
        if not self._stepped:
            w, c = self._wall_row, self._cpu_row
            w[STEP_BEGIN] = w[STEP_END] = w[ESTIMATED]
            c[STEP_BEGIN] = c[STEP_END] = c[ESTIMATED]
            self.solve_ns[self._row] = 0
        self._stepped = False
        self.cycles += 1
        self._row = self.cycles & self._mask
        self._wall_row = self.wall[self._row]
        self._cpu_row = self.cpu[self._row]

    def parts(self, skip: int = 0) -> dict[str, dict[str, np.ndarray]]:
        """{"wall"|"cpu": {part: durations in µs per cycle}} of the recorded cycles (oldest first),
        the first `skip` cycles left out (start-up)."""
        n = min(self.cycles, self.capacity)
        order = (np.arange(n) + (self.cycles - n)) & self._mask
        order = order[skip:] if skip < n else order[:0]
        solve = self.solve_ns[order] / 1e3
        out: dict[str, dict[str, np.ndarray]] = {}
        for kind, marks in (("wall", self.wall), ("cpu", self.cpu)):
            m = marks[order] / 1e3

            def d(a: int, b: int, m=m) -> np.ndarray:
                return m[:, b] - m[:, a]

            step = d(STEP_BEGIN, STEP_END)
            out[kind] = {
                "sync": d(START, SYNC),
                "feedback_wait": d(SYNC, FEEDBACK),
                "decode": d(FEEDBACK, DECODED),
                "estimate": d(DECODED, ESTIMATED),
                "qp_build": step - np.minimum(solve, step),
                "solve": np.minimum(solve, step),
                "setpoints": d(ESTIMATED, COMMANDED) - step,
                "ops": d(COMMANDED, OPERATOR) + d(TELEMETRY, OPS),
                "send": d(OPERATOR, SENT),
                "telemetry": d(SENT, TELEMETRY),
                "cycle": d(START, OPS),
            }
        return out
