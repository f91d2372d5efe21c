"""`amber-hil sim --controller hold --duration 5` stands on the realistic plant; `--push 4.5,40` knocks it over.

Lockstep on the in-process virtual bus: the loop holds the squat through the emulated drives; the plant
is the default (realistic) profile. That the pushed robot ends lying on the floor, with the drives
still holding, is shown at the plant (tests/sim_plant/test_support_and_falls.py): here the loop's own
fall check ends the run while the robot is going over, as it must.
"""

from __future__ import annotations

import pytest

from amber_hil.loop.options import Disturbances, Push, RunOptions, parse_push, validate
from amber_hil.loop.session import Session


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("RERUN_ANALYTICS", "0")


def _hold(duration_s: float, disturbances: Disturbances | None = None):
    options = validate(
        RunOptions(
            bus="virtual",
            controller="hold",
            duration_s=duration_s,
            mode="lockstep",
            disturbances=disturbances or Disturbances(),
        )
    )
    session = Session(options)
    code = session.run()
    return code, session.summary_dict


@pytest.mark.slow
def test_hold_for_5_s_stands_on_the_realistic_plant():
    code, s = _hold(5.0)
    assert code == 0 and s["ok"] and not s["fell"], s["faults"]
    plant = s["plant"]
    assert plant["plant"] == "realistic" and not plant["fell"]
    assert plant["state"]["feet_loaded"] == [True, True] and abs(plant["state"]["pitch_rad"]) < 0.05
    assert plant["events"]["touchdown"] == 2 and plant["events"]["liftoff"] == 0 and plant["events"]["slip"] == 0


@pytest.mark.slow
def test_a_40_ns_push_at_4_5_s_knocks_the_holding_robot_over():
    assert parse_push("4.5,40") == Push(4.5, 40.0)
    code, s = _hold(8.0, Disturbances(push=parse_push("4.5,40")))
    assert code == 1 and s["stopped_by"] == "fall" and s["fall_detected_by"] == "estimate"
    assert 4.5 < s["fall_time_s"] < 5.5
    plant = s["plant"]
    assert plant["events"]["push"] == 1 and plant["disturbances"]["pushes_applied"][0]["t"] == pytest.approx(4.5)
    assert plant["state"]["pitch_rad"] > 0.5  # going over forward when the loop stopped
