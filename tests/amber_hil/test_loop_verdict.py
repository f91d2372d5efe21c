"""The verdict: OK only when completed, no fall, no fault and every requested step seen landing."""

from __future__ import annotations

from amber_hil.loop.summary import RunSummary, format_table
from amber_hil.loop.verdict import StepCount, verdict


def _v(stopped_by="completed", fell=False, faults=(), requested=4, seen=4, planned=4, fall_reason=None):
    return verdict(
        stopped_by=stopped_by,
        fell=fell,
        fall_reason=fall_reason,
        faults=list(faults),
        steps=StepCount(requested, seen, planned),
    )


def test_completed_with_every_step_seen_is_ok():
    v = _v()
    assert v.ok and "4 of 4 requested steps seen landing" in v.reason


def test_a_gait_that_ran_out_with_no_landing_seen_fails_and_says_so():
    # The run that printed "OK (completed)" with "steps 0 of 4" (mass x0.92): the gait ran out on the
    # clock, the loop's contact estimate saw no landing.
    v = _v(seen=0, planned=4)
    assert not v.ok
    assert v.reason == "only 0 of 4 requested steps seen landing, 4 planned by the gait"


def test_one_step_short_is_not_ok():
    assert not _v(seen=3).ok


def test_a_fall_a_fault_or_another_end_is_never_ok_even_with_every_step_seen():
    fell = _v(fell=True, fall_reason="torso pitch +0.700 rad beyond ±0.600 rad (IMU)")
    assert not fell.ok and fell.reason.startswith("fell: torso pitch")
    fault = _v(faults=["feedback: no IMU frame for 5 cycles (budget 5)"])
    assert not fault.ok and "no IMU frame" in fault.reason
    for end in ("fault", "estop", "signal", "duration", "operator", None):
        assert not _v(stopped_by=end).ok, end


def test_hold_and_limp_request_no_steps_and_are_ok_when_completed():
    v = _v(requested=0, seen=0, planned=0)
    assert v.ok and "no steps requested" in v.reason


def test_the_summary_and_its_table_use_the_verdict():
    s = RunSummary("unified", "virtual", "lockstep", 1000.0, 4, 30.0)
    s.stopped_by, s.steps_planned, s.steps_seen, s.steps_completed = "completed", 4, 0, 0
    d = s.as_dict()
    assert d["ok"] is False and d["steps_seen"] == 0 and d["steps_planned"] == 4
    d["can"] = {k: None for k in ("frames_tx", "frames_rx", "unknown", "bad_length", "lost", "load_pct")}
    table = format_table(d)
    assert "FAILED (only 0 of 4 requested steps seen landing" in table
    assert "steps requested / seen / planned" in table and "4 / 0 / 4" in table
    s.steps_seen = s.steps_completed = 4
    assert s.as_dict()["ok"] is True
