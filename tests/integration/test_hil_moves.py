"""Ruckig moves in the loop, lockstep over the virtual bus (plant thread): a support start stands up
and walks; an operator stop crouches in double support and holds the crouch, no quick stop."""

from __future__ import annotations

import numpy as np
import pytest

from amber_hil.loop.options import RunOptions, validate
from amber_hil.loop.session import Session
from amber_hil.ops.commands import Command


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("RERUN_ANALYTICS", "0")


def run(on_parts=None, on_plant=None, **changes):
    options = validate(RunOptions(bus="virtual", **({"controller": "unified", "mode": "lockstep"} | changes)))
    session = Session(options, on_plant=on_plant, on_parts=on_parts)
    return session.run(), session.summary_dict


def mode_time(s, target, reason_has=""):
    return next(m["t"] for m in s["modes"] if m["to"] == target and reason_has in m["reason"])


@pytest.mark.slow
def test_a_support_start_stands_up_then_walks():
    """Hanging in the lab's support (hip -5°, knee 10°, ankle -5°), the drives enable and Ruckig moves
    the legs to the squat at the drives' limits; the walk waits until the support has lowered the
    robot onto its feet (the legs carry its weight), then walks both steps."""
    code, s = run(steps=2, start="support")
    assert s["plant"]["fell"] is False and s["faults"] == [], s["faults"]
    assert s["steps_completed"] == 2 and code == 0, s["verdict"]
    stand_up = s["ruckig"]["moves"][0]
    assert stand_up["kind"] == "stand_up" and stand_up["scale"] == 1.0
    # 18° of knee at 6 rad/s, 70 rad/s², 4.5e4 rad/s³: 0.1355 s (tests/controller/test_moves.py bounds)
    assert stand_up["max_distance_rad"] == pytest.approx(np.radians(18.0), abs=0.02)
    assert 0.12 < stand_up["duration_s"] < 0.15
    assert stand_up["t_end"] - stand_up["t_start"] == pytest.approx(stand_up["duration_s"], abs=2e-3)
    # The walk starts only after the support let the robot go (the plant's truth), on its feet.
    released = next(p["t"] for p in s["plant"]["support"]["phases"] if p["phase"] == "released")
    walk = mode_time(s, "WALKING")
    assert walk > released > stand_up["t_end"]
    assert s["ruckig"]["load_at_walk"] > 0.8
    f = s["ruckig"]["filter"]
    assert f["updates"] == f["passed"] + f["replanned"] + f["failures"] and f["failures"] == 0
    # Hanging at the probe's end: the legs carry nothing, the stand-up is at the drives' limits.
    assert stand_up["loaded"] is False and stand_up["load"] < 0.5
    # Out of the walk: once the final DS's transfer (t_ds = 1 s) is over, a move to the squat's
    # height at the loaded scale, then held settle_s (0.5 s) with the feet flat where they landed.
    walk_out = s["ruckig"]["moves"][-1]
    assert [m["kind"] for m in s["ruckig"]["moves"]] == ["stand_up", "walk_out"]
    final_ds = mode_time(s, "STANDING", "gait finished")
    assert walk_out["t_start"] == pytest.approx(final_ds + 1.0, abs=2e-3) and walk_out["scale"] == 0.1
    assert walk_out["t_end"] - walk_out["t_start"] == pytest.approx(walk_out["duration_s"], abs=2e-3)
    assert mode_time(s, "STOPPING") == pytest.approx(walk_out["t_end"] + 0.5, abs=2e-3)
    assert s["stopped_by"] == "completed"
    after = [e for e in s["plant"]["event_log"] if e["t"] >= walk_out["t_start"]]
    assert not [e for e in after if e["kind"] in ("heel_rotation", "toe_rotation", "liftoff", "slip")], after
    state = s["plant"]["state"]
    assert all(state["feet_loaded"]) and abs(state["pitch_rad"]) < 0.03, state


class _StopAt:
    """Stands in for the ops server: one operator `stop` once the loop's clock reaches `t_s`."""

    def __init__(self, loop, t_s: float) -> None:
        self.loop, self.t_s, self.sent = loop, t_s, False

    def poll_command(self):
        if self.sent or self.loop.clock.time_s < self.t_s:
            return None
        self.sent = True
        return Command("stop", {}, id=7)


@pytest.mark.slow
def test_an_operator_stop_mid_step_crouches_in_double_support_and_holds_it():
    """Stop in the first step's single support (walk time 1.5 s): the swing foot lands, the crouch
    starts in the middle of DS1, the robot lowers and then holds the crouch, the drives enabled,
    until the run's duration; no fault, no fall, no quick stop before the run's own end."""
    stop_at = 0.3 + 1.0 + 1.0  # stand, DS0, 1 s into SS1 (paper TABLE I timing)

    def inject(parts):
        parts.loop.ops = _StopAt(parts.loop, stop_at)

    duration = 6.5
    code, s = run(on_parts=inject, steps=4, duration_s=duration)
    assert s["plant"]["fell"] is False and s["fell"] is False and s["faults"] == [], s["faults"]
    assert s["stopped_by"] == "operator" and code != 0  # not a completed walk, not a fault
    c = s["controlled_stop"]
    assert c["requested_s"] == pytest.approx(stop_at, abs=2e-3) and c["mode"] == "WALKING"
    crouch = next(m for m in s["ruckig"]["moves"] if m["kind"] == "crouch")
    # It waited for the landing and the middle of DS1: gait time 1 + 2 + 0.5 = 3.5 s after the walk start.
    walk = mode_time(s, "WALKING")
    assert crouch["t_start"] == pytest.approx(walk + 3.5, abs=5e-3)
    assert mode_time(s, "STANDING", "operator stop: crouching in DS1") == crouch["t_start"]
    assert crouch["scale"] == 0.1 and crouch["t_end"] - crouch["t_start"] == pytest.approx(
        crouch["duration_s"], abs=2e-3
    )
    assert c["held_s"] > 1.0 and c["ended_s"] == pytest.approx(duration, abs=2e-3)
    # No STOPPING (the quick stop) before the run's end; the one at the end is the duration's.
    assert mode_time(s, "STOPPING") == pytest.approx(duration, abs=2e-3)
    assert s["steps_completed"] == 1
    # The robot crouched (plant truth): the hip 4 cm below the double support's 0.843 m (the walk's
    # final DS, measured), the trailing leg's nearly straight knee bent too, both feet still loaded.
    state = s["plant"]["state"]
    assert state["z_m"] < 0.843 - 0.03, state
    assert np.all(np.degrees(np.array(state["joints_rad"])[[1, 4]]) > 25.0), state
    assert all(state["feet_loaded"])


def _ground_start_in(pose_rad):
    """`on_plant`: the robot on the floor in `pose_rad` (both soles flat, side by side, at rest)
    instead of the plant file's squat, the drives' encoders reading it from power-on."""
    import pinocchio as pin

    from amber_hil.config import load_robot

    robot = load_robot()

    def hook(plant):
        p = plant.process.plant
        q = np.zeros(robot.nq)
        q[3:] = pose_rad
        data = robot.model.createData()
        pin.framesForwardKinematics(robot.model, data, q)
        sole = data.oMf[robot.sole_frame["left"]].translation
        q[0], q[1] = -sole[0], -sole[2]
        p.reset(q)
        plant.process.bank.set_plant_state(p.q, p.v, p.torso_pitch, p.torso_pitch_rate)

    return hook


@pytest.mark.slow
@pytest.mark.parametrize("knee_deg", [16.0, 40.0], ids=["straighter", "deeper"])
def test_a_robot_enabled_standing_off_the_squat_stands_up_slowly_on_flat_feet(knee_deg):
    """On the floor with the knees at 16° or 40° (the squat's 28°), the legs under the hip: the
    drives hold that pose for the probe, the legs are seen carrying the weight, and the stand-up to
    the squat moves the whole robot at the loaded scale, not at the drives' own limits (which took
    the torque to the 30 N·m limit and rocked the feet onto heel and toe 4-14 times, measured); the
    feet stay flat."""
    from amber_hil.config import load_app_config

    moves = load_app_config(None).moves
    pose = np.radians([-knee_deg / 2, knee_deg, -knee_deg / 2] * 2)
    code, s = run(controller="hold", duration_s=1.0, on_plant=_ground_start_in(pose))
    assert s["plant"]["fell"] is False and s["faults"] == [] and code == 0, s["faults"]
    stand_up = s["ruckig"]["moves"][0]
    assert stand_up["kind"] == "stand_up" and stand_up["loaded"] is True and stand_up["load"] > 0.5
    assert stand_up["scale"] == moves.stand_up_loaded_scale < moves.stand_up_scale
    assert stand_up["t_start"] == pytest.approx(0.003 + moves.stand_up_probe_s, abs=2e-3)
    assert stand_up["max_distance_rad"] == pytest.approx(np.radians(12.0), abs=1e-3)
    assert stand_up["t_end"] - stand_up["t_start"] == pytest.approx(stand_up["duration_s"], abs=2e-3)
    state, events = s["plant"]["state"], s["plant"]["events"]
    assert events["slip"] == 0 and events["heel_rotation"] == 0 and events["toe_rotation"] == 0, events
    assert all(state["feet_loaded"]) and s["torque_max_nm"] < 25.0
    # The knees reached the squat's 28° (the drives' PD under the weight leaves a few degrees).
    assert np.all(np.abs(np.degrees(np.array(state["joints_rad"])[[1, 4]]) - 28.0) < 4.0), state
