"""The behaviours' moves (amber_hil.loop.behaviour): the walk's blend weight and the crouch's start."""

import numpy as np
import pytest

from amber_hil.config import load_app_config
from amber_hil.controller.smoothing import SetpointSmoother
from amber_hil.controller.types import RobotState, Setpoints
from amber_hil.loop.joint_moves import Moves, blend_move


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


class _Loop:
    """What `Moves.command` reads of the loop during the stand-up's probe: the legs' load."""

    def __init__(self, load: float) -> None:
        self.ground_load = load


@pytest.mark.parametrize(
    ("above", "loaded"),
    [(-0.6, False), (-0.01, False), (0.0, True), (0.35, True)],
    ids=["hanging", "just-below", "at", "standing"],
)
def test_the_stand_up_holds_the_enable_pose_for_the_probe_then_picks_its_scale_by_the_legs_load(above, loaded):
    """Enabled standing on the floor with the knees straighter than the squat's (knee 16°, the legs
    under the hip): during the probe the drives are told the pose they enabled at; then the move is
    planned at the loaded scale if the legs carry at least `stand_up_load_fraction` of the weight,
    and takes the time of a move at that scale."""
    from amber_hil.controller.moves import JointMove

    app = load_app_config(None)
    cfg = app.moves
    load = cfg.stand_up_load_fraction + above
    moves = Moves(cfg, app.robot)
    smoother = SetpointSmoother(app.smoothing, app.period_s)
    enabled_at = np.radians([-8.0, 16.0, -8.0, -8.0, 16.0, -8.0])
    smoother.reset(enabled_at, np.zeros(6))
    moves.stand_up(enabled_at, app.robot.initial_pose_rad)
    sp = Setpoints()
    loop = _Loop(load)
    t0 = 0.003
    t = t0
    while t - t0 < cfg.stand_up_probe_s - 1e-9:
        assert moves.command(t, sp, smoother, loop) is False and moves.probing
        assert np.array_equal(sp.position, enabled_at) and not sp.velocity.any()
        t += app.period_s
    moves.command(t, sp, smoother, loop)
    assert not moves.probing
    entry = moves.log[-1]
    scale = cfg.stand_up_loaded_scale if loaded else cfg.stand_up_scale
    assert entry["kind"] == "stand_up" and entry["loaded"] is loaded and entry["scale"] == scale
    assert entry["t_start"] == pytest.approx(t0 + cfg.stand_up_probe_s, abs=1e-9) and entry["load"] == pytest.approx(
        load, abs=1e-4
    )
    expected = JointMove.from_config(cfg).plan(enabled_at, np.zeros(6), app.robot.initial_pose_rad, scale)
    assert entry["duration_s"] == pytest.approx(expected, abs=1e-6)
    if loaded:  # the whole robot lowered 12° of knee: a tenth of the drives' limits, not their own
        assert cfg.stand_up_loaded_scale < cfg.stand_up_scale and entry["duration_s"] > 0.3
    while not moves.command(t, sp, smoother, loop):
        t += app.period_s
    assert np.allclose(sp.position, app.robot.initial_pose_rad) and smoother.failures == 0


def test_the_walk_out_starts_at_the_last_setpoint_and_ends_at_the_squat_height_with_its_offset():
    from amber_hil.controller.moves import squat_height_pose

    app = load_app_config(None)
    robot = app.robot
    moves = Moves(app.moves, robot)
    smoother = SetpointSmoother(app.smoothing, app.period_s)
    state = RobotState()
    state.q[2] = 0.02
    state.q[3:] = np.radians([-5.1, 22.8, -17.3, 12.1, 1.9, -13.8])
    state.v[3:] = 0.05
    sp = Setpoints()
    sp.position[:] = state.q[3:] - 0.03
    smoother.reset(sp.position, state.v[3:])
    moves.walk_out(5.0, sp, state)
    start = sp.position.copy()
    moves.command(5.0, sp, smoother)
    assert np.allclose(sp.position, start) and np.allclose(sp.velocity, 0.05)  # at the stream's state
    t = 5.0
    while not moves.command(t, sp, smoother):
        t += app.period_s
    pose = squat_height_pose(robot, state.q[3:], 0.02, np.zeros(6))
    assert np.allclose(sp.position + 0.03, pose, atol=1e-9)
    entry = moves.log[-1]
    assert entry["kind"] == "walk_out" and entry["scale"] == app.moves.walk_out_scale
    assert entry["t_end"] == pytest.approx(5.0 + entry["duration_s"], abs=app.period_s)
