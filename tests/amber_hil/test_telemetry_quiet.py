"""The quiet window keeps the telemetry thread out of the loop's tick, and never holds it for good."""

import threading
import time

from amber_hil.telemetry.quiet import QuietWindow


def test_the_window_is_open_before_the_first_tick_and_after_the_loop():
    w = QuietWindow(patience_s=10.0)
    w.wait()  # start-up (static data, the first segment) is not gated
    assert w.waits == 0
    w.close()
    w.release()
    w.wait()
    assert w.waits == 0


def test_telemetry_waits_while_the_tick_runs_and_goes_on_when_the_loop_opens_the_window():
    w = QuietWindow(patience_s=10.0)
    w.close()  # a tick started
    passed = threading.Event()

    def telemetry():
        w.wait()
        passed.set()

    t = threading.Thread(target=telemetry)
    t.start()
    assert not passed.wait(0.05)  # the tick is running: no call into Rerun
    w.open_until(time.monotonic() + 10.0)  # setpoints sent: until shortly before the next SYNC
    assert passed.wait(5.0)
    t.join(5.0)
    assert w.waits == 1


def test_a_window_that_ran_out_is_closed_even_before_the_loop_closes_it():
    w = QuietWindow(patience_s=10.0)
    w.open_until(time.monotonic() - 1e-3)  # the margin before the next SYNC has begun
    passed = threading.Event()
    t = threading.Thread(target=lambda: (w.wait(), passed.set()))
    t.start()
    assert not passed.wait(0.05)
    w.close()
    w.open_until(time.monotonic() + 10.0)  # the next tick's window
    assert passed.wait(5.0)
    t.join(5.0)


def test_a_loop_that_stalls_never_stops_telemetry_for_longer_than_its_patience():
    w = QuietWindow(patience_s=0.05)
    w.close()  # and the loop never opens it again
    done = threading.Event()
    t = threading.Thread(target=lambda: (w.wait(), done.set()))
    t.start()
    assert done.wait(10.0)
    t.join(5.0)
