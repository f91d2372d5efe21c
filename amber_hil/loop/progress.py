"""What a run is doing while it runs: steps, simulated time, real-time factor and the loop mode.

On a terminal a live `rich` progress bar on stderr, redrawn a few times a second; otherwise (a log
file, CI, a pipe) one plain line every `every_s` (about 10 s) of wall time, and none at all for a
run shorter than that. Drawn by the main thread from numbers the loop thread updates (a plain
attribute read each); it never touches the loop's period.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import TextIO

PLAIN_EVERY_S = 10.0


@dataclass(frozen=True)
class RunProgress:
    steps_done: int
    steps_total: int  # 0: a run measured in time (hold, limp)
    sim_s: float
    sim_total_s: float | None
    wall_s: float
    mode: str

    @property
    def fraction(self) -> float:
        if self.steps_total > 0:
            frac = self.steps_done / self.steps_total
        elif self.sim_total_s:
            frac = self.sim_s / self.sim_total_s
        else:
            frac = 0.0
        return min(max(frac, 0.0), 1.0)

    @property
    def realtime_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else 0.0

    def what(self) -> str:
        if self.steps_total > 0:
            return f"steps {self.steps_done}/{self.steps_total}"
        if self.sim_total_s:
            return f"{self.sim_s:.1f}/{self.sim_total_s:g} s"
        return ""


def progress_line(p: RunProgress) -> str:
    """The plain line: `amber-hil: 12 s: steps 3/10, sim 4.21 s, real-time x0.37, WALKING`."""
    parts = [p.what(), f"sim {p.sim_s:.2f} s", f"real-time x{p.realtime_factor:.2f}", p.mode]
    return f"amber-hil: {p.wall_s:.0f} s: " + ", ".join(x for x in parts if x)


class Progress:
    """`live=True`: a rich progress bar on `stream` (a terminal); else plain periodic lines."""

    def __init__(self, live: bool, stream: TextIO = sys.stderr, every_s: float = PLAIN_EVERY_S) -> None:
        self.live = live
        self.stream = stream
        self.every_s = every_s
        self.lines = 0
        self._next_line = every_s
        self._bar = None
        self._task = None
        if live:
            from rich.console import Console
            from rich.progress import BarColumn, TextColumn, TimeElapsedColumn
            from rich.progress import Progress as RichProgress

            console = Console(file=stream)
            self._bar = RichProgress(
                TextColumn("[bold]{task.fields[what]}"),
                BarColumn(),
                TextColumn("sim {task.fields[sim]}"),
                TextColumn("real-time x{task.fields[rtf]}"),
                TextColumn("[cyan]{task.fields[mode]}"),
                TimeElapsedColumn(),
                console=console,
                auto_refresh=False,
                transient=False,
            )
            self._task = self._bar.add_task("run", total=1.0, what="", sim="0.00 s", rtf="0.00", mode="")
            self._bar.start()

    def update(self, p: RunProgress) -> None:
        if self._bar is not None:
            self._bar.update(
                self._task,
                completed=p.fraction,
                what=p.what(),
                sim=f"{p.sim_s:.2f} s",
                rtf=f"{p.realtime_factor:.2f}",
                mode=p.mode,
            )
            self._bar.refresh()
        elif p.wall_s >= self._next_line:
            self.stream.write(progress_line(p) + "\n")
            self.stream.flush()
            self.lines += 1
            self._next_line = (int(p.wall_s // self.every_s) + 1) * self.every_s

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None
