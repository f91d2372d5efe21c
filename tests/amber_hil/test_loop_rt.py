"""Real-time set-up reports what it applied and what it could not, in one line; settings are checked."""

import os
import threading

import pytest

from amber_hil.loop import rt
from amber_hil.loop.rt import RtConfigError, RtReport, RtSettings, apply_realtime


def test_refusals_are_reported_not_raised(monkeypatch):
    def refuse(*_):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(rt, "_mlockall", lambda: "Cannot allocate memory (raise RLIMIT_MEMLOCK)")
    report = apply_realtime(RtSettings(fifo_priority=50, lock_memory=True, cpu=10_000))
    assert report.applied == ()
    assert len(report.refused) == 3
    line = report.line()
    assert "\n" not in line and "SCHED_FIFO 50" in line and "mlockall" in line and "CPU 10000" in line


def test_affinity_is_applied_to_the_calling_thread_only():
    cpu = sorted(os.sched_getaffinity(0))[-1]
    seen = {}

    def worker():
        seen["report"] = apply_realtime(RtSettings(fifo_priority=None, lock_memory=False, cpu=cpu))
        seen["affinity"] = os.sched_getaffinity(0)

    before = os.sched_getaffinity(0)
    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen["report"].applied == (f"CPU {cpu}",)
    assert seen["affinity"] == {cpu}
    assert os.sched_getaffinity(0) == before


def test_nothing_requested_says_so():
    assert RtReport((), ()).line() == "real-time: nothing requested"


@pytest.mark.parametrize("kwargs", [{"fifo_priority": 0}, {"fifo_priority": 100}, {"cpu": -2}])
def test_bad_settings_are_refused(kwargs):
    with pytest.raises(RtConfigError):
        RtSettings(**kwargs)


def test_a_setting_the_kernel_does_not_hold_is_reported_as_refused(monkeypatch):
    # sched_setscheduler "succeeds" but the thread is still SCHED_OTHER: the read-back says so.
    monkeypatch.setattr(os, "sched_setscheduler", lambda *_: None)
    monkeypatch.setattr(os, "sched_getscheduler", lambda _: os.SCHED_OTHER)
    report = apply_realtime(RtSettings(fifo_priority=50, lock_memory=False, cpu=None))
    assert report.applied == () and "the kernel reports policy" in report.refused[0]


def test_helper_threads_are_pinned_and_put_back():
    cpu = sorted(os.sched_getaffinity(0))[-1]
    stop = threading.Event()
    helper = threading.Thread(target=stop.wait)
    helper.start()
    before = os.sched_getaffinity(helper.native_id)
    try:
        line, restore = rt.pin_helper_threads(cpu, None, skip={threading.get_native_id()})
        assert os.sched_getaffinity(helper.native_id) == {cpu}
        assert os.sched_getaffinity(0) == before  # the caller was skipped
        assert line.startswith(f"{len(os.listdir('/proc/self/task')) - 1} helper thread(s): CPU {cpu}")
        restore()
        assert os.sched_getaffinity(helper.native_id) == before
    finally:
        stop.set()
        helper.join()


def test_helpers_left_alone_when_nothing_is_asked():
    line, restore = rt.pin_helper_threads(None, None, skip=set())
    assert line == "helper threads: left alone"
    restore()
