"""Walks over CAN in lockstep (slow): the unified QP and the sequential baseline, 10 steps each.

The controller runs in the loop on the state the loop estimates (encoders + IMU + stance kinematics,
contact from the drives' torques); the plant (its own truth) must not fall, and every step must be
seen landing. Plant and loop meet only on the CAN bus (virtual bus, plant thread).
"""

from __future__ import annotations

import pytest

from amber_hil.loop.options import Disturbances, Push, RunOptions, validate
from amber_hil.loop.session import Session

# Physics steps (0.5 ms) a landing heel may slide before it sticks: measured 5-6 on the realistic plant.
SCUFF_STEPS = 10


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("RERUN_ANALYTICS", "0")


def walk(controller: str, steps: int = 10, **changes):
    options = validate(RunOptions(bus="virtual", controller=controller, steps=steps, mode="lockstep", **changes))
    session = Session(options)
    return session.run(), session.summary_dict


def assert_walked(code, s, steps):
    assert s["plant"]["fell"] is False, s["plant"]["fall"]
    assert s["fell"] is False and s["faults"] == [], s["faults"]
    assert s["steps_completed"] == steps and s["touchdowns_seen"] == steps
    assert s["plant"]["events"]["touchdown"] >= steps
    assert s["stopped_by"] == "completed" and code == 0


@pytest.mark.slow
@pytest.mark.parametrize(
    "case",
    [
        # the plant 10 % heavier than the controller's model (masses and inertias)
        {"disturbances": Disturbances(mass_scale=1.1)},
        {"disturbances": Disturbances(mass_scale=0.9)},
        # the loop at 500 Hz: each setpoint holds for 2 ms, the drives' own position loop runs at 4 kHz
        {"rate_hz": 500.0},
        # a 4 N*s push backwards in the double support after the first step
        {"disturbances": Disturbances(push=Push(time_s=3.6, impulse_ns=-4.0))},
        # 1 % of the CAN frames lost (both ways): the lost joints are predicted, the cycle does not stall
        {"disturbances": Disturbances(frame_loss=0.01)},
    ],
    ids=["mass-x1.1", "mass-x0.9", "500Hz", "push-4Ns-DS", "frame-loss-1%"],
)
def test_the_unified_walk_survives_an_imperfect_robot(case):
    code, s = walk("unified", steps=4, **case)
    assert_walked(code, s, 4)
    if case.get("disturbances", Disturbances()).frame_loss:
        assert s["stale_joint_cycles_predicted"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["unified", "sequential"])
def test_ten_steps_over_can_without_fall_or_fault(controller):
    code, s = walk(controller)
    assert s["plant"]["fell"] is False, s["plant"]["fall"]
    assert s["fell"] is False and s["faults"] == [], s["faults"]
    assert s["steps_completed"] == 10 and s["touchdowns_seen"] == 10
    assert s["plant"]["events"]["touchdown"] >= 10
    assert s["plant"]["events"]["slip_steps"] <= SCUFF_STEPS * s["plant"]["events"]["touchdown"]
    assert s["qp"]["failures"] == 0 and s["qp"]["fallbacks"] == 0
    assert s["torque_max_nm"] <= s["torque_limit_nm"]
    assert s["zmp_margin_min_m"] > 0
    assert s["stopped_by"] == "completed" and code == 0


@pytest.mark.slow
def test_the_main_job_walks_ten_steps_between_two_processes(tmp_path):
    """`amber-hil sim --steps 10` as the README runs it (`make sim`): --bus auto picks a bus two processes
    share (socketcan with vcan links, else udp_multicast), the plant runs as its own process, and the
    run ends with exit 0, 10 steps, no fall or fault, and a recording `rerun rrd verify` accepts."""
    import json
    import os
    import subprocess
    import sys

    from amber_hil.telemetry.rrd import verify

    summary, rrd = tmp_path / "summary.json", tmp_path / "walk.rrd"
    cli = [sys.executable, "-c", "import sys; from amber_hil.cli import main; sys.exit(main(sys.argv[1:]))"]
    r = subprocess.run(
        [*cli, "sim", "--steps", "10", "--summary", str(summary), "--rrd", str(rrd)],
        capture_output=True,
        text=True,
        timeout=900,
        env=dict(os.environ, RERUN_ANALYTICS="0"),
    )
    assert summary.exists(), r.stdout + r.stderr
    s = json.loads(summary.read_text())
    why = {k: s.get(k) for k in ("faults", "fall_reason", "stopped_by", "loop", "can", "modes")}
    assert r.returncode == 0, f"{r.stderr}\n{why}"
    assert s["bus"] in ("socketcan", "udp_multicast") and "plant process" in r.stderr
    assert s["controller"] == "unified" and s["mode"] == "lockstep"
    assert s["steps_completed"] == 10 and s["fell"] is False and s["faults"] == []
    # Feet land on the heel and peel off on the toe (the plant's heel/toe rotation events); a landing heel
    # may scuff for a few physics steps, but no foot slides: at most SCUFF_STEPS sliding steps per landing.
    ev = s["plant"]["events"]
    assert s["plant"]["fell"] is False and ev["slip_steps"] <= SCUFF_STEPS * ev["touchdown"], ev
    assert s["stopped_by"] == "completed"
    check = verify(rrd)
    assert check.returncode == 0, check.stdout + check.stderr
