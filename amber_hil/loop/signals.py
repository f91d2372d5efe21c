"""SIGINT/SIGTERM handlers that turn a signal into a stop request without taking a lock.

A Python signal handler runs in the main thread between two bytecodes of whatever it interrupted.
`threading.Event.set()` takes the event's lock, so a handler that calls it deadlocks when the
interrupted code holds that lock, or when a second signal arrives inside the first handler's
`set()`: a plant started by `amber-hil sim` gets its parent-death SIGTERM (PR_SET_PDEATHSIG) once
per thread of the killed sim, as Linux hands it from one dying thread to the next. Here the handler
only starts a thread that sets the event; that thread waits for the lock if the interrupted code
holds it.
"""

from __future__ import annotations

import _thread
import threading
from collections.abc import Callable
from types import FrameType


def stop_handler(
    stop: threading.Event, note: Callable[[int], None] | None = None
) -> Callable[[int, FrameType | None], None]:
    """A signal handler that sets `stop` (after `note(signum)`, which must take no lock either)."""

    def on_signal(signum: int, frame: FrameType | None) -> None:  # noqa: ARG001 (signal handler signature)
        if note is not None:
            note(signum)
        _thread.start_new_thread(stop.set, ())

    return on_signal
