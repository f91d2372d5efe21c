"""Ruckig joint moves: reach the target, keep every limit at the samples, take no longer than needed."""

import numpy as np
import pytest

from amber_hil.controller.moves import JointMove, MoveError
from amber_hil.schema.controller import MovesConfig

DT = 0.001
V, A, J = 6.0, 70.0, 4.5e4


def sampled(move, dt=DT, extra_s=0.05):
    """The move sampled every dt to a little past its end: positions and velocities (n, 6)."""
    n = int(np.ceil((move.duration + extra_s) / dt)) + 1
    p, v = np.zeros((n, move.n)), np.zeros((n, move.n))
    for k in range(n):
        move.sample(k * dt, p[k], v[k])
    return p, v


def time_bounds(distance, v, a, j):
    """Bounds on the time-optimal rest-to-rest time of one joint over `distance`.

    Lower: each limit alone (the others infinite) already needs d / v, 2 sqrt(d / a) (acceleration
    bang-bang) or (32 d / j)^(1/3) (four equal jerk phases). Upper: the time of a feasible profile,
    the 7-segment S-curve with peak velocity v' <= v and peak acceleration a' = min(a, sqrt(v' j)),
    T = d / v' + v' / a' + a' / j, valid while its ramps fit in d (d >= v' (v' / a' + a' / j));
    the best v' on a fine grid. Ruckig's time-optimal move must lie between."""
    d = abs(distance)
    lower = max(d / v, 2 * np.sqrt(d / a), (32 * d / j) ** (1 / 3))
    vp = np.linspace(v * 1e-4, v, 200_001)
    ap = np.minimum(a, np.sqrt(vp * j))
    fits = d >= vp * (vp / ap + ap / j)
    upper = float(np.min((d / vp + vp / ap + ap / j)[fits]))
    return lower, upper


@pytest.mark.parametrize("scale", [1.0, 0.1])
def test_a_stand_up_reaches_the_squat_within_every_limit_and_no_slower_than_needed(scale):
    hanging = np.radians([-5.0, 10.0, -5.0, -5.0, 10.0, -5.0])
    squat = np.radians([-14.0, 28.0, -14.0, -14.0, 28.0, -14.0])
    move = JointMove([V] * 6, [A] * 6, [J] * 6)
    duration = move.plan(hanging, np.zeros(6), squat, scale)
    p, v = sampled(move)
    assert np.abs(p[-1] - squat).max() < 1e-9 and np.abs(v[-1]).max() == 0.0
    assert np.abs(p[0] - hanging).max() < 1e-12  # it starts where the drives are: no step
    # the limits at the samples, from the sampled stream's own differences (what a drive sees)
    vs, as_, js = V * scale, A * scale, J * scale
    fd_v = np.diff(p, axis=0) / DT
    fd_a = np.diff(fd_v, axis=0) / DT
    fd_j = np.diff(fd_a, axis=0) / DT
    assert np.abs(v).max() <= vs * (1 + 1e-9)
    assert np.abs(fd_v).max() <= vs * (1 + 1e-9)
    assert np.abs(fd_a).max() <= as_ * (1 + 1e-6)
    # finite differences of a piecewise cubic spread a jerk switch over a sample: bounded by j
    assert np.abs(fd_j).max() <= js * (1 + 1e-6)
    # not slower than needed: the knee (0.314 rad) is the slowest joint, the move takes its own time
    knee = squat[1] - hanging[1]
    assert duration == pytest.approx(max(move.independent_min_durations()))
    lower, upper = time_bounds(knee, vs, as_, js)
    assert lower - 1e-9 <= duration <= upper + 1e-9, (lower, duration, upper)


def test_the_joints_arrive_together_synchronised():
    move = JointMove([V] * 6, [A] * 6, [J] * 6)
    start, target = np.zeros(6), np.array([0.3, 0.05, -0.1, 0.0, 0.2, -0.3])
    move.plan(start, np.zeros(6), target)
    p, _ = sampled(move, extra_s=0.0)
    k_half = int(move.duration / 2 / DT)
    # every joint that moves is part-way at mid-move (a lone fastest joint would be done already)
    frac = (p[k_half] - start)[target != 0] / (target - start)[target != 0]
    assert np.all((frac > 0.2) & (frac < 0.8)), frac


def test_a_move_from_a_moving_state_starts_with_that_velocity():
    move = JointMove([V] * 6, [A] * 6, [J] * 6)
    v0 = np.array([0.5, -0.5, 0.0, 0.2, 0.0, 0.0])
    move.plan(np.zeros(6), v0, np.full(6, 0.1))
    p, v = np.zeros(6), np.zeros(6)
    move.sample(0.0, p, v)
    assert np.allclose(v, v0)
    # a start velocity beyond the limit is clipped, not turned into a long brake profile
    move.plan(np.zeros(6), np.full(6, 100.0), np.zeros(6), scale=0.5)
    move.sample(0.0, p, v)
    assert np.allclose(v, 0.5 * V)


def test_bad_limits_and_scales_are_refused():
    with pytest.raises(ValueError, match="> 0"):
        JointMove([0.0] * 6, [A] * 6, [J] * 6)
    with pytest.raises(ValueError, match="one value per joint"):
        JointMove([V] * 6, [A] * 5, [J] * 6)
    move = JointMove([V] * 6, [A] * 6, [J] * 6)
    with pytest.raises(ValueError, match="scale"):
        move.plan(np.zeros(6), np.zeros(6), np.ones(6), scale=1.5)
    with pytest.raises(MoveError):
        move.plan(np.zeros(6), np.zeros(6), np.full(6, np.nan))


@pytest.mark.parametrize(
    "pose_deg",
    [
        [-14.0, 28.0, -14.0, -14.0, 28.0, -14.0],  # the squat, feet side by side
        [-5.1, 22.8, -17.3, 12.1, 1.9, -13.8],  # a double support of the walk, feet a step apart
    ],
    ids=["squat", "walk-DS"],
)
def test_the_crouch_lowers_the_hip_and_leaves_the_feet_where_they_are(pose_deg):
    import pinocchio as pin

    from amber_hil.config import load_robot
    from amber_hil.controller.moves import crouch_pose

    robot = load_robot()
    pose = np.radians(pose_deg)
    drop = 0.04
    out = crouch_pose(robot, pose, 0.0, drop, np.zeros(6))

    def ankles(joints):
        q = np.zeros(robot.nq)
        q[3:] = joints
        data = robot.new_data()
        pin.forwardKinematics(robot.model, data, q)
        ids = [robot.model.getJointId(robot.joint_names[i]) for i in (2, 5)]
        return np.array([data.oMi[i].translation[[0, 2]] for i in ids])

    # Hip fixed at the origin: the ankles rise by `drop` (the hip goes down), no horizontal slide.
    moved = ankles(out) - ankles(pose)
    assert np.allclose(moved[:, 0], 0.0, atol=1e-8) and np.allclose(moved[:, 1], drop, atol=1e-8)
    # The soles' pitch (hip + knee + ankle per leg) is kept, the knees bend further.
    assert np.allclose(out[0:3].sum(), pose[0:3].sum()) and np.allclose(out[3:6].sum(), pose[3:6].sum())
    assert np.all(out[[1, 4]] > pose[[1, 4]] + np.radians(5.0))


def test_the_robot_file_moves_are_the_drives_limits():
    from amber_hil.config import load_app_config

    app = load_app_config(None)
    m = app.moves
    # docs/drives.md "Limits of the moves": the speed bound, rated torque on the reflected motor
    # inertia, and the current loop's rise time on the same inertia
    assert m.max_velocity == (app.robot.limits.velocity_rad_s[0],) * 6
    inertia, rated, tau = 0.4195543, 30.0, 0.5e-3
    assert m.max_acceleration[0] <= rated / inertia
    assert m.max_jerk[0] <= rated / (3 * tau) / inertia
    with pytest.raises(Exception, match="velocity_rad_s"):
        from amber_hil.schema.robot_file import RobotFile

        RobotFile.model_validate(app.file.model_dump() | {"moves": MovesConfig(max_velocity=7.0).model_dump()})


@pytest.mark.parametrize("pitch", [0.0, 0.08])
def test_the_walk_out_sets_the_hip_at_the_squat_height_with_the_feet_and_the_hip_x_kept_the_torso_upright(pitch):
    """From a double support a step apart (and a torso pitched by `pitch`): the ankles end as far
    below the hip as the squat's (their mean), the hip keeps its x over the feet, the feet do not
    move relative to each other, the soles keep their pitch in the world while the torso goes upright."""
    import pinocchio as pin

    from amber_hil.config import load_robot
    from amber_hil.controller.moves import hip_height, squat_height_pose

    robot = load_robot()
    pose = np.radians([-15.2, 29.3, -14.2, -20.2, 25.0, -4.8])  # the 2-step walk's final DS, measured
    pose[[1, 4]] += 0.2  # knees bent 11° more: the hip a few cm lower than the squat's
    out = squat_height_pose(robot, pose, pitch, np.zeros(6))

    def frames(joints, torso_pitch):
        q = np.zeros(robot.nq)
        q[2], q[3:] = torso_pitch, joints
        data = robot.new_data()
        pin.framesForwardKinematics(robot.model, data, q)
        ankles = [data.oMi[robot.model.getJointId(robot.joint_names[i])].translation[[0, 2]] for i in (2, 5)]
        soles = [data.oMf[robot.sole_frame[s]].rotation for s in ("left", "right")]
        return np.array(ankles), [np.arctan2(r[0, 2], r[0, 0]) for r in soles]

    squat = hip_height(robot, robot.initial_pose_rad, 0.0)
    before, pitch_before = frames(pose, pitch)
    after, pitch_after = frames(out, 0.0)
    assert squat - hip_height(robot, pose, pitch) > 0.01  # the case starts below the squat's height
    assert hip_height(robot, out, 0.0) == pytest.approx(squat, abs=1e-8)
    assert np.allclose(after - before, (after - before)[0], atol=1e-8)  # both feet by the same (the hip's) move
    assert np.allclose((after - before)[:, 0], 0.0, atol=1e-8)  # ... which is vertical: the hip keeps its x
    assert np.allclose(pitch_after, pitch_before, atol=1e-9)  # flat soles stay flat
    assert abs(before[0, 0] - before[1, 0]) > 0.05  # the case is a step apart, not the squat's feet
