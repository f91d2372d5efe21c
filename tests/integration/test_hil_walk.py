"""Walks over CAN in lockstep (slow): the unified QP and the sequential baseline, 10 steps each.

The controller runs in the loop on the state the loop estimates (encoders + IMU + stance kinematics,
contact from the drives' torques); the plant (its own truth) must not fall, and every step must be
seen landing. Plant and loop meet only on the CAN bus (virtual bus, plant thread).
"""

from __future__ import annotations

import pytest

from amber_hil.loop.options import RunOptions, validate
from amber_hil.loop.session import Session


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("RERUN_ANALYTICS", "0")


def walk(controller: str, steps: int = 10):
    options = validate(RunOptions(bus="virtual", controller=controller, steps=steps, mode="lockstep"))
    session = Session(options)
    return session.run(), session.summary_dict


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["unified", "sequential"])
def test_ten_steps_over_can_without_fall_or_fault(controller):
    code, s = walk(controller)
    assert s["plant"]["fell"] is False, s["plant"]["fall"]
    assert s["fell"] is False and s["faults"] == [], s["faults"]
    assert s["steps_completed"] == 10 and s["touchdowns_seen"] == 10
    assert s["plant"]["events"]["touchdown"] >= 10
    assert s["qp"]["failures"] == 0 and s["qp"]["fallbacks"] == 0
    assert s["torque_max_nm"] <= s["torque_limit_nm"]
    assert s["zmp_margin_min_m"] > 0
    assert s["stopped_by"] == "completed" and code == 0
