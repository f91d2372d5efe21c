"""Histogram percentiles, late-feedback counting, and the summary's required keys."""

import json

import numpy as np
import pytest

from amber_hil.loop.summary import CAN_KEYS, LOOP_KEYS, QP_KEYS, REQUIRED_KEYS, RunSummary, format_table, write_summary
from amber_hil.loop.timing import LatencyHistogram, LoopTiming


def test_histogram_percentiles_match_numpy_within_one_bin():
    rng = np.random.default_rng(1)
    samples = rng.gamma(4.0, 60.0, size=20000)
    h = LatencyHistogram(bin_us=5.0, max_us=10000.0)
    for s in samples:
        h.record(float(s))
    for p in (50, 90, 99):
        assert abs(h.percentile(p) - np.percentile(samples, p)) <= 5.0 + 1e-9
    assert h.n == samples.size and h.max_us == pytest.approx(samples.max())


def test_histogram_overflow_goes_to_last_bin_and_caps_at_max():
    h = LatencyHistogram(bin_us=10.0, max_us=100.0)
    for us in (5.0, 5.0, 5.0, 1e6):
        h.record(us)
    assert h.counts[-1] == 1
    assert h.percentile(100) == pytest.approx(1e6)
    assert h.percentile(50) == 10.0
    assert LatencyHistogram().percentile(50) == 0.0


def test_loop_timing_counts_ticks_with_stale_drives():
    t = LoopTiming()
    t.record_tick(300.0, 100.0, 0)
    t.record_tick(300.0, 500.0, 2)
    t.record_tick(300.0, 500.0, 1)
    d = t.as_dict()
    assert d["ticks"] == 3 and d["late_feedback"] == 2 and d["stale_drive_samples"] == 3


def test_summary_has_every_key_of_the_issue(tmp_path):
    s = RunSummary("hold", "virtual", "lockstep", 1000.0, 0, 30.0)
    s.stopped_by = "completed"
    s.record_torque(12.5)
    s.record_torque(3.0)
    s.add_fault(0.5, "drive left_knee", "EMCY 0x8130")
    d = s.as_dict()
    for k in REQUIRED_KEYS:
        assert k in d, k
    for k in QP_KEYS:
        assert k in d["qp"]
    for k in LOOP_KEYS:
        assert k in d["loop"]
    for k in CAN_KEYS:
        assert k in d["can"]
    assert d["torque_max_nm"] == 12.5
    assert d["faults"] == [{"time": 0.5, "source": "drive left_knee", "reason": "EMCY 0x8130"}]
    assert d["ok"] is False  # a fault is never OK, even if the run reached its end
    assert d["qp"]["solve_us_p50"] is None and d["zmp_margin_min_m"] is None
    path = tmp_path / "sub" / "s.json"
    write_summary(path, d)
    assert json.loads(path.read_text())["controller"] == "hold"
    # The result row gives the verdict's reason: the fault, not "completed".
    assert "FAILED (1 fault(s); first: drive left_knee: EMCY 0x8130)" in format_table(d)
    assert "stopped by completed" not in format_table(d)
