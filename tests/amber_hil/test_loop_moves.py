"""The behaviours' moves (amber_hil.loop.behaviour): the walk's blend weight and the crouch's start."""

import numpy as np
import pytest

from amber_hil.config import load_app_config
from amber_hil.controller.smoothing import SetpointSmoother
from amber_hil.controller.types import RobotState, Setpoints
from amber_hil.loop.behaviour import Moves, blend_move


@pytest.mark.parametrize("blend_s", [0.05, 0.1, 0.5])
def test_the_blend_weight_goes_from_0_to_1_in_exactly_blend_s_without_overshoot(blend_s):
    move = blend_move(blend_s)
    duration = move.plan(np.zeros(1), np.zeros(1), np.ones(1))
    assert duration == pytest.approx(blend_s, rel=1e-9)  # only the jerk limit binds
    w, wd = np.zeros(1), np.zeros(1)
    ts = np.linspace(0.0, blend_s, 201)
    ws = []
    for t in ts:
        move.sample(t, w, wd)
        ws.append(w[0])
    ws = np.array(ws)
    assert ws[0] == 0.0 and ws[-1] == pytest.approx(1.0) and np.all(np.diff(ws) >= -1e-12)


def test_the_crouch_starts_at_the_last_setpoint_and_keeps_its_offset_from_the_pose():
    """The move starts where the drives were told to be (no torque step) and ends the crouch's pose
    change away from it; the torque offset sent is left as it was."""
    app = load_app_config(None)
    robot = app.robot
    moves = Moves(app.moves, robot)
    smoother = SetpointSmoother(app.smoothing, app.period_s)
    state = RobotState()
    state.q[:] = robot.squat_configuration()
    sp = Setpoints()
    sp.position[:] = state.q[3:] + 0.02  # a held torque of K_p · 0.02 per joint
    sp.torque_offset[:] = 1.5
    smoother.reset(sp.position, np.zeros(6))
    moves.crouch(1.0, sp, state)
    start = sp.position.copy()
    moves.command(1.0, sp, smoother)
    assert np.allclose(sp.position, start) and np.all(sp.torque_offset == 1.5)
    t = 1.0
    while not moves.command(t, sp, smoother):  # every period: the filter sees the stream as the drives do
        t += app.period_s
    assert smoother.passed == smoother.updates  # the move is within the filter's limits throughout
    from amber_hil.controller.moves import crouch_pose

    pose = crouch_pose(robot, state.q[3:], 0.0, app.moves.crouch_drop_m, np.zeros(6))
    assert np.allclose(sp.position - 0.02, pose, atol=1e-9)
    entry = moves.log[-1]
    assert (
        entry["kind"] == "crouch"
        and entry["scale"] == app.moves.crouch_scale
        and entry["t_end"] == pytest.approx(1.0 + entry["duration_s"], abs=app.period_s)
    )
