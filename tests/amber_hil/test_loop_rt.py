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
