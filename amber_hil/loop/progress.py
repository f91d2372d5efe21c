"""The progress line of a run on a terminal: steps, simulated time, real-time factor (quiet otherwise).

Drawn by the main thread a few times a second from numbers the loop thread updates; it never touches
the loop's period.
"""

from __future__ import annotations

import sys
from typing import TextIO

WIDTH = 24


def progress_line(steps_done: int, steps_total: int, sim_s: float, sim_total_s: float | None, wall_s: float,
                  mode: str) -> str:
    if steps_total > 0:
        frac = steps_done / steps_total
        what = f"steps {steps_done}/{steps_total}"
    elif sim_total_s:
        frac = sim_s / sim_total_s
        what = f"{sim_s:5.1f}/{sim_total_s:g} s"
    else:
        frac, what = 0.0, ""
    frac = min(max(frac, 0.0), 1.0)
    filled = int(round(frac * WIDTH))
    rtf = sim_s / wall_s if wall_s > 0 else 0.0
    return f"[{'#' * filled}{'-' * (WIDTH - filled)}] {what}  sim {sim_s:6.2f} s  RT x{rtf:4.2f}  {mode}"


class Progress:
    def __init__(self, enabled: bool, stream: TextIO = sys.stderr) -> None:
        self.enabled = enabled
        self.stream = stream
        self._width = 0

    def draw(self, line: str) -> None:
        if not self.enabled:
            return
        self._width = max(self._width, len(line))
        self.stream.write("\r" + line.ljust(self._width))
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self._width:
            self.stream.write("\n")
            self.stream.flush()
