"""`bench budget`: the host stage scales the guest's CAN I/O by the I/O factor and adds the
compute measured here, cycle by cycle (docs/performance.md, "The 1 kHz budget")."""

import argparse
import json

import numpy as np
import pytest

from amber_hil.bench import budget


def test_host_stage_scales_the_guest_io_and_adds_the_native_compute(tmp_path, monkeypatch):
    io = np.linspace(100.0, 300.0, 200)  # the guest's CAN I/O per cycle, µs
    guest = {
        # a frame round trip of 400 µs in the guest, 100 of them framing (Python), 300 socket calls
        "calibration": {"compute_us": 3000.0, "syscall_us": 40.0, "framing_us": 100.0, "socketcan_us": 400.0},
        "samples": {"io": io.tolist(), "compute": np.full(200, 6000.0).tolist(), "cycle": (io + 6000.0).tolist()},
    }
    path = tmp_path / "guest.json"
    path.write_text(json.dumps(guest))
    monkeypatch.setattr(
        budget, "calibrate", lambda ticks, roundtrips: {"compute_us": 100.0, "syscall_us": 5.0, "framing_us": 2.5}
    )
    native = {"io": [50.0] * 200, "compute": [200.0] * 200, "cycle": [250.0] * 200}
    monkeypatch.setattr(budget, "profiled_run", lambda bus, duration: (native, {}))
    args = argparse.Namespace(budget_vm=path, budget_ticks=10, budget_roundtrips=10, budget_duration=0.1)
    res = budget.run(args)
    assert res["compute_factor"] == pytest.approx(30.0) and res["syscall_factor"] == pytest.approx(8.0)
    assert res["compute_scaled_cpu_us_p50"] == pytest.approx(200.0)  # 6000 / 30: the calibration's check
    # here the round trip would be 2.5 µs framing + 300 / 8 µs socket work = 40 µs: factor 10
    assert res["io_factor"] == pytest.approx(10.0)
    assert res["budget_cpu_us_p99"] == pytest.approx(200.0 + np.percentile(io, 99) / 10.0)
    assert res["budget_upper_cpu_us_p99"] == pytest.approx(200.0 + np.percentile(io, 99) / 8.0)
    assert res["budget_cpu_us_p99"] <= res["budget_cpu_us_p99_bound"]
    assert res["budget_met_count"] == int(res["budget_cpu_us_p99"] <= 600.0) == 1


def test_a_guest_file_without_the_socketcan_calibration_is_refused_with_what_to_do(tmp_path, monkeypatch):
    path = tmp_path / "guest.json"
    path.write_text(json.dumps({"calibration": {"compute_us": 1.0, "syscall_us": 1.0}, "samples": {}}))
    monkeypatch.setattr(
        budget, "calibrate", lambda ticks, roundtrips: {"compute_us": 1.0, "syscall_us": 1.0, "framing_us": 1.0}
    )
    args = argparse.Namespace(budget_vm=path, budget_ticks=10, budget_roundtrips=10, budget_duration=0.1)
    with pytest.raises(ValueError, match="run the guest stage again"):
        budget.run(args)


def test_the_framing_calibration_times_python_can_s_own_socketcan_code():
    # pure Python: runs without a CAN socket, here and in the guest alike
    assert 0.0 < budget._framing_us(50) < 1e5
