"""The loop clock keeps absolute deadlines, counts overruns and skips (never replays) missed periods."""

import pytest

from amber_hil.loop.clock import ClockConfigError, ClockSettings, LoopClock


class FakeTime:
    def __init__(self) -> None:
        self.t = 100.0
        self.sleeps: list[float] = []

    def now(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.sleeps.append(dt)
        self.t += dt


def realtime(rate=1000.0, fraction=0.5):
    ft = FakeTime()
    clock = LoopClock(ClockSettings("realtime", rate, feedback_fraction=fraction), now=ft.now, sleep=ft.sleep)
    clock.start()
    return clock, ft


def test_realtime_sleeps_to_absolute_deadline_not_relative():
    clock, ft = realtime()
    for k in range(1, 50):
        ft.t += 0.0003  # 0.3 ms of work each tick
        assert clock.wait_next() is False
        # The tick starts exactly on the grid: jitter does not accumulate.
        assert clock.tick_start == pytest.approx(100.0 + k * 0.001, abs=1e-12)
    assert clock.index == 49
    assert clock.time_s == pytest.approx(0.049)
    assert clock.overruns == 0


def test_feedback_deadline_is_a_fraction_of_the_period_after_the_tick_start():
    clock, ft = realtime(rate=500.0, fraction=0.4)
    assert clock.feedback_deadline() == pytest.approx(100.0 + 0.4 * 0.002)
    ft.t += 0.001
    clock.wait_next()
    assert clock.feedback_deadline() == pytest.approx(100.0 + 0.002 + 0.4 * 0.002)


def test_a_tick_that_wakes_late_keeps_its_feedback_window_up_to_the_next_sync():
    ft = FakeTime()
    late = [0.0015, 0.003]  # the next two wake-ups come 1.5 ms and 3 ms after the deadline asked for

    def sleep(dt: float) -> None:
        ft.t += dt + (late.pop(0) if late else 0.0)

    clock = LoopClock(ClockSettings("realtime", 250.0, feedback_fraction=0.5), now=ft.now, sleep=sleep)
    clock.start()
    ft.t += 0.001
    assert clock.wait_next() is False  # the tick ended in time; waking late is not an overrun
    assert clock.tick_start == pytest.approx(100.0055)
    # Its SYNC goes out 1.5 ms into the period; the drives still get half a period to answer.
    assert clock.feedback_deadline() == pytest.approx(100.0055 + 0.002)
    ft.t += 0.001
    assert clock.wait_next() is False
    assert clock.tick_start == pytest.approx(100.011)
    # 3 ms into a 4 ms period: the window ends where the next SYNC is due.
    assert clock.feedback_deadline() == pytest.approx(100.012)


def test_overrun_starts_next_tick_at_once_and_skips_whole_missed_periods():
    clock, ft = realtime()
    ft.t += 0.0015  # half a period late
    assert clock.wait_next() is True
    assert clock.index == 1 and clock.overruns == 1 and clock.skipped_periods == 0
    assert ft.sleeps == []  # no sleeping when late
    ft.t += 0.0034  # this tick's deadline was 100.002; now 100.0049: periods 2, 3 never ran
    assert clock.wait_next() is True
    assert clock.skipped_periods == 2
    assert clock.index == 4
    # Back on the grid: the next deadline is 100.005, the end of tick 4.
    assert clock.deadline() == pytest.approx(100.005)


def test_lockstep_never_sleeps_and_counts_periods():
    ft = FakeTime()
    clock = LoopClock(ClockSettings("lockstep", 200.0, lockstep_timeout_s=0.25), now=ft.now, sleep=ft.sleep)
    clock.start()
    for _ in range(10):
        ft.t += 1.0  # however slow the tick, lockstep is never late
        assert clock.wait_next() is False
    assert ft.sleeps == [] and clock.overruns == 0
    assert clock.time_s == pytest.approx(10 * 0.005)
    assert clock.feedback_deadline() == pytest.approx(ft.t + 0.25)


@pytest.mark.parametrize(
    "kwargs, word",
    [({"mode": "fast"}, "mode"), ({"rate_hz": 0.5}, "rate"), ({"feedback_fraction": 1.0}, "feedback_fraction")],
)
def test_bad_clock_settings_name_the_field(kwargs, word):
    with pytest.raises(ClockConfigError, match=word):
        ClockSettings(**kwargs)
