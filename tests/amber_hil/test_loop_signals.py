"""loop.signals: a signal handler that sets a stop event never blocks on the event's lock."""

import signal
import threading

from amber_hil.loop.signals import stop_handler


def _handle_holding_the_lock(stop, handler, n):
    """As a signal would: the handler runs in the thread that holds the event's lock (the code it
    interrupted, or a first handler inside Event.set), n times."""
    with stop._cond:
        for _ in range(n):
            handler(signal.SIGTERM, None)


def test_a_signal_while_the_stop_event_s_lock_is_held_does_not_deadlock_and_still_stops():
    stop, seen = threading.Event(), []
    handler = stop_handler(stop, seen.append)
    worker = threading.Thread(target=_handle_holding_the_lock, args=(stop, handler, 3), daemon=True)
    worker.start()
    worker.join(10)
    # Event.set() in the handler itself would block here for ever on the lock its own thread holds.
    assert not worker.is_alive(), "the handler blocked on the stop event's lock"
    assert stop.wait(10) and seen == [signal.SIGTERM] * 3


def test_a_real_signal_sets_the_stop_event():
    stop = threading.Event()
    previous = signal.signal(signal.SIGUSR1, stop_handler(stop))
    try:
        signal.raise_signal(signal.SIGUSR1)
        assert stop.wait(10)
    finally:
        signal.signal(signal.SIGUSR1, previous)
