"""The loop's quiet window: when in a realtime period the telemetry thread may hold the GIL.

The loop `close()`s the window when a tick starts (SYNC, feedback, estimate, controller, RPDOs) and
`open_until(t)` once the setpoints are sent and the observer has its snapshot, `t` being a margin
before the next SYNC. The telemetry thread calls `wait()` before each Rerun call: it returns at
once while the window is open, else blocks (GIL released) until the loop opens it. A Rerun call
holds the GIL for up to a few ms in native code, where the interpreter cannot hand it to the loop
at its switch interval; measured, a segment rotation beside a 250 Hz loop woke 12–17 % of the
ticks in it more than 1 ms late (0–0.3 % elsewhere). `wait()` never blocks longer than `patience_s`,
so a loop that stalls or has ended never stops telemetry; the loop never blocks on the window.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class TelemetryGate(Protocol):
    """What the telemetry thread asks before each call into Rerun."""

    def wait(self) -> None: ...


class AlwaysOpen:
    """No window: lockstep and tests (nothing has a deadline)."""

    def wait(self) -> None:
        return None


class QuietWindow:
    """Opened and closed by the loop thread, waited on by the telemetry thread."""

    def __init__(self, patience_s: float = 0.1) -> None:
        self.patience_s = patience_s
        # Open until the loop's first tick closes it (start-up and the static data are not gated).
        self._open = threading.Event()
        self._open.set()
        self._until = float("inf")
        self._released = False
        self.waits = 0  # calls that had to wait for a window (the telemetry side's count)

    # -- loop side -----------------------------------------------------------------------------
    def close(self) -> None:
        self._open.clear()

    def open_until(self, until: float) -> None:
        """Telemetry may run until `until` (time.monotonic seconds)."""
        self._until = until
        self._open.set()

    def release(self) -> None:
        """The loop has ended: open for good."""
        self._released = True
        self._until = float("inf")
        self._open.set()

    # -- telemetry side --------------------------------------------------------------------------
    def wait(self) -> None:
        if self._released or (self._open.is_set() and time.monotonic() < self._until):
            return
        self.waits += 1
        give_up = time.monotonic() + self.patience_s
        while not self._released:
            now = time.monotonic()
            if now >= give_up:
                return
            if self._open.is_set():
                if now < self._until:
                    return
                # The window ran out and the loop has not closed it yet: its tick is starting.
                time.sleep(min(0.0002, give_up - now))
            else:
                self._open.wait(give_up - now)
