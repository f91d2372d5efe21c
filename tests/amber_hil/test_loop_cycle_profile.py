"""loop.cycle_profile: a profiled loop accounts for every part of its cycles, the ring keeps the
newest cycles, and `bench cycle` reports the parts per bus as named numbers."""

import json
import subprocess
import sys

import numpy as np
import pytest

from amber_hil.loop import cycle_profile as cp


def test_parts_are_the_differences_of_the_marks_and_sum_to_the_cycle():
    prof = cp.CycleProfile(capacity=4)
    for _ in range(3):
        for point in range(cp.N_MARKS):
            prof.mark(point)
        prof.solve_time(0.0)
        prof.end_cycle()
    parts = prof.parts()
    for kind in ("wall", "cpu"):
        p = parts[kind]
        assert p["cycle"].shape == (3,)
        total = sum(p[name] for name in cp.PARTS)
        np.testing.assert_allclose(total, p["cycle"], atol=1e-9)
        assert all((p[name] >= 0).all() for name in cp.PARTS if name != "setpoints")


def test_a_cycle_without_a_controller_step_has_zero_qp_parts_and_the_ring_keeps_the_newest():
    prof = cp.CycleProfile(capacity=2)
    for _ in range(5):
        for point in (cp.START, cp.SYNC, cp.FEEDBACK, cp.DECODED, cp.ESTIMATED, cp.COMMANDED):
            prof.mark(point)
        for point in (cp.OPERATOR, cp.SENT, cp.TELEMETRY, cp.OPS):
            prof.mark(point)
        prof.end_cycle()
    assert prof.cycles == 5
    parts = prof.parts()
    assert parts["wall"]["cycle"].shape == (2,)
    assert (parts["wall"]["qp_build"] == 0).all() and (parts["wall"]["solve"] == 0).all()
    assert prof.parts(skip=5)["wall"]["cycle"].size == 0


def test_capacity_must_be_a_power_of_two():
    with pytest.raises(ValueError, match="power of two"):
        cp.CycleProfile(capacity=3)


def test_a_profiled_walk_in_process_times_every_part(tmp_path):
    from amber_hil.bench.cycle import run_profiled

    profile, summary = run_profiled("virtual", "unified", 1, 0.0, tmp_path / "walk.rrd")
    assert summary["ok"], summary.get("faults")
    parts = profile.parts(skip=10)
    n = parts["wall"]["cycle"].size
    assert n > 3000  # a 1-step walk at 1 kHz, every cycle recorded
    for name in ("sync", "feedback_wait", "decode", "estimate", "setpoints", "send", "telemetry"):
        assert np.median(parts["cpu"][name]) > 0, name
    # the controller ran on the walking cycles, and its solve is inside its step
    assert (parts["wall"]["solve"] > 0).sum() > 2000
    assert (parts["wall"]["qp_build"] >= 0).all()
    # the parts account for the whole cycle
    total = sum(parts["wall"][name] for name in cp.PARTS)
    np.testing.assert_allclose(total, parts["wall"]["cycle"], atol=1e-3)


def test_bench_cycle_json_has_the_parts_per_bus(tmp_path):
    out = tmp_path / "cycle.json"
    res = subprocess.run(
        [sys.executable, "-m", "amber_hil.cli", "bench", "cycle", "--quick", "--cycle-buses", "virtual",
         "--cycle-controller", "hold", "--json", str(out)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    doc = json.loads(out.read_text())["results"]["cycle"]
    for name in cp.PARTS:
        assert f"virtual_{name}_cpu_us_p50" in doc and f"virtual_{name}_wall_us_p99" in doc
    assert doc["virtual_run_ok_count"] == 1
    assert doc["virtual_realtime_factor"] > 0
