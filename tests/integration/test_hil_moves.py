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


def run(on_parts=None, **changes):
    options = validate(RunOptions(bus="virtual", controller="unified", mode="lockstep", **changes))
    session = Session(options, on_parts=on_parts)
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
