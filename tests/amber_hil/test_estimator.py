"""State estimator: base x, z and rates from stance-foot kinematics, against states built from the model."""

import numpy as np
import pinocchio as pin
import pytest
from scipy.optimize import least_squares

from amber_hil.config import load_robot
from amber_hil.controller.types import RobotState
from amber_hil.estimator import EstimatorError, StateEstimator, stance_flags
from amber_hil.robot.model_terms import frame_pitch

ROBOT = load_robot()
LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
SOLE = {s: ROBOT.sole_frame[s] for s in ("left", "right")}
ANKLE = {"left": 5, "right": 8}  # q index of each ankle
ROBOT_SIDE = {"left": 0, "right": 1}


def sole_pose(q, side):
    data = ROBOT.new_data()
    pin.framesForwardKinematics(ROBOT.model, data, q)
    t = data.oMf[SOLE[side]].translation
    return np.array([t[0], t[2], frame_pitch(data, SOLE[side])])


def sole_jacobian(q, side):
    data = ROBOT.new_data()
    pin.computeJointJacobians(ROBOT.model, data, q)
    pin.updateFramePlacements(ROBOT.model, data)
    return pin.getFrameJacobian(ROBOT.model, data, SOLE[side], LWA)[[0, 2, 4]]


def stance_state(rng, side, anchor_x, spread=0.3):
    """Random pitch and joints, ankle set so the `side` sole is flat, base placed so it sits at
    (anchor_x, 0); velocities random in the null space of that sole's 3 constraint rows (eq. 11)."""
    q = ROBOT.squat_configuration()
    q[2] = rng.uniform(-spread, spread)
    q[3:] += rng.uniform(-spread, spread, 6)
    q[ANKLE[side]] -= sole_pose(q, side)[2]  # the ankle is a pitch joint: this flattens the sole
    pose = sole_pose(q, side)
    q[0] += anchor_x - pose[0]
    q[1] -= pose[1]
    J = sole_jacobian(q, side)
    null = np.linalg.svd(J)[2][3:].T  # (9, 6) basis of {v : J v = 0}
    v = null @ rng.uniform(-1.0, 1.0, 6)
    return q, v


def measure(est, t, q, v, stance, out=None):
    out = RobotState() if out is None else out
    return est.update(t, q[3:].copy(), v[3:].copy(), float(q[2]), float(v[2]), stance, out)


def test_stance_state_generator_is_what_it_claims():
    rng = np.random.default_rng(1)
    q, v = stance_state(rng, "right", 0.3)
    assert np.allclose(sole_pose(q, "right"), [0.3, 0.0, 0.0], atol=1e-12)
    assert np.allclose(sole_jacobian(q, "right") @ v, 0.0, atol=1e-12)


def test_reset_on_the_squat_reproduces_it():
    est = StateEstimator(ROBOT)
    q0 = ROBOT.squat_configuration(0.2)
    est.reset(q0)
    out = measure(est, 0.0, q0, np.zeros(9), (True, True))
    assert np.allclose(out.q, q0, atol=1e-12)
    assert np.allclose(out.v, 0.0, atol=1e-12)
    assert out.contact.tolist() == [True, True]
    assert np.allclose(est.anchor, [[0.2, 0.0], [0.2, 0.0]], atol=1e-12)
    assert est.stance_pitch_residual < 1e-12


@pytest.mark.parametrize("side", ["left", "right"])
def test_single_stance_recovers_q_and_v(side):
    rng = np.random.default_rng(2 if side == "left" else 3)
    est = StateEstimator(ROBOT)
    est.reset(ROBOT.squat_configuration())
    for k in range(20):
        anchor = rng.uniform(-1.0, 1.0)
        est.anchor[ROBOT_SIDE[side]] = (anchor, 0.0)
        q, v = stance_state(rng, side, anchor)
        est.stance = (side == "left", side == "right")  # this foot stays in stance: no re-anchoring
        out = measure(est, 0.001 * k, q, v, (side,))
        assert np.allclose(out.q, q, atol=1e-9, rtol=0), out.q - q
        assert np.allclose(out.v, v, atol=1e-9, rtol=0), out.v - v
        assert out.t == pytest.approx(0.001 * k)
        assert out.contact.tolist() == [side == "left", side == "right"]
        assert est.stance_pitch_residual < 1e-9


def double_support_state(rng, step):
    """A double-support pose: left sole flat at (0, 0), right sole flat at (step, 0) (IK on the right
    leg), velocities in the null space of both soles' constraints."""
    q, _ = stance_state(rng, "left", 0.0, spread=0.1)  # keeps a 0.1 m step within the leg's reach

    def residual(right):
        qq = q.copy()
        qq[6:9] = right
        return sole_pose(qq, "right") - [step, 0.0, 0.0]

    sol = least_squares(residual, q[6:9], xtol=1e-15, ftol=1e-15, gtol=1e-15)
    q[6:9] = sol.x
    assert np.allclose(residual(sol.x), 0.0, atol=1e-11)
    J = np.vstack([sole_jacobian(q, "left"), sole_jacobian(q, "right")])
    null = np.linalg.svd(J)[2][6:].T
    v = null @ rng.uniform(-1.0, 1.0, 3)
    return q, v


def test_double_support_recovers_q_and_v():
    rng = np.random.default_rng(4)
    est = StateEstimator(ROBOT)
    for _ in range(5):
        q, v = double_support_state(rng, rng.uniform(-0.1, 0.1))
        est.reset(ROBOT.squat_configuration())
        est.anchor[:] = [sole_pose(q, "left")[:2], sole_pose(q, "right")[:2]]
        out = measure(est, 0.0, q, v, ("left", "right"))
        assert np.allclose(out.q, q, atol=1e-9, rtol=0)
        assert np.allclose(out.v, v, atol=1e-9, rtol=0)


def test_touchdown_anchors_the_new_foot_and_keeps_the_estimate_continuous():
    rng = np.random.default_rng(5)
    q, v = double_support_state(rng, 0.1)
    est = StateEstimator(ROBOT)
    est.reset(ROBOT.squat_configuration())
    est.anchor[0] = sole_pose(q, "left")[:2]
    est.stance = (True, False)
    before = measure(est, 0.0, q, v, ("left",)).copy()
    after = measure(est, 0.001, q, v, ("left", "right"))
    assert np.allclose(est.anchor[1], [0.1, 0.0], atol=1e-9)
    assert np.allclose(after.q, before.q, atol=1e-12)
    assert np.allclose(after.v, before.v, atol=1e-12)
    assert np.allclose(after.q, q, atol=1e-9) and np.allclose(after.v, v, atol=1e-9)
    # Lift-off of the left foot: the right foot carries on, no jump.
    single = measure(est, 0.002, q, v, ("right",))
    assert np.allclose(single.q, q, atol=1e-9) and np.allclose(single.v, v, atol=1e-9)


def test_liftoff_does_not_jump_when_the_feet_disagree():
    rng = np.random.default_rng(6)
    q, v = double_support_state(rng, 0.1)
    est = StateEstimator(ROBOT)
    est.reset(ROBOT.squat_configuration())
    # The right anchor is 4 mm off (a slip): double support splits it, lift-off must not re-split it.
    est.anchor[:] = [sole_pose(q, "left")[:2], sole_pose(q, "right")[:2] + [0.004, 0.002]]
    ds = measure(est, 0.0, q, v, (True, True)).copy()
    assert ds.q[0] == pytest.approx(q[0] + 0.002, abs=1e-9)
    assert ds.q[1] == pytest.approx(q[1] + 0.001, abs=1e-9)
    ss = measure(est, 0.001, q, v, (False, True))
    assert np.allclose(ss.q, ds.q, atol=1e-12)


def test_a_touchdown_near_the_ground_is_anchored_on_it_and_the_error_shows():
    """A foot landing within GROUND_TOLERANCE_M of the ground the robot stands on is anchored at
    z = 0 (flat ground: kinematic errors do not accumulate): with the left foot believed 3 mm up the
    base height estimate moves by half of it in double support, visibly."""
    rng = np.random.default_rng(8)
    q, v = double_support_state(rng, 0.1)
    est = StateEstimator(ROBOT)
    est.reset(ROBOT.squat_configuration())
    est.anchor[0] = sole_pose(q, "left")[:2] + [0.0, 0.003]
    est.stance = (True, False)
    before = measure(est, 0.0, q, v, ("left",)).copy()
    assert before.q[1] == pytest.approx(q[1] + 0.003, abs=1e-9)
    after = measure(est, 0.001, q, v, ("left", "right"))
    assert est.anchor[1, 1] == 0.0
    assert after.q[1] == pytest.approx(before.q[1] - 0.0015, abs=1e-9)


def test_a_touchdown_on_a_step_keeps_the_estimate_and_relevels_the_ground():
    """Stepping 20 mm down (docs/robustness.md, the -2 cm step): anchored at z = 0 the landed foot
    had made the base height jump by half the step and the robot walked on 10 mm taller than
    planned. Now it is anchored where the kinematics put it (no jump), and the frame then moves
    at RELEVEL_RATE_M_S, both anchors together, until the new ground is z = 0."""
    from amber_hil.estimator import RELEVEL_RATE_M_S

    rng = np.random.default_rng(8)
    q, v = double_support_state(rng, 0.1)
    est = StateEstimator(ROBOT)
    est.reset(ROBOT.squat_configuration())
    est.anchor[0] = sole_pose(q, "left")[:2] + [0.0, -0.020]  # the right foot lands 20 mm below the left's ground
    est.stance = (True, False)
    before = measure(est, 0.0, q, v, ("left",)).copy()
    assert before.q[1] == pytest.approx(q[1] - 0.020, abs=1e-9)
    after = measure(est, 0.001, q, v, ("left", "right")).copy()
    assert after.q[1] == pytest.approx(before.q[1] + 0.001 * RELEVEL_RATE_M_S, abs=1e-9)  # moved by the rate only
    assert est.anchor[1, 1] == pytest.approx(-0.020 + 0.001 * RELEVEL_RATE_M_S, abs=1e-9)
    assert est.anchor[0, 1] == pytest.approx(
        est.anchor[1, 1], abs=1e-9
    )  # the feet still agree (both soles at z = 0 in q)
    for k in range(2, 202):
        out = measure(est, 0.001 * k, q, v, ("left", "right"))
    assert out.q[1] == pytest.approx(before.q[1] + 0.201 * RELEVEL_RATE_M_S, abs=1e-9)
    for k in range(202, 1000):  # done after 0.02 / RELEVEL_RATE_M_S s: the new ground is z = 0
        out = measure(est, 0.001 * k, q, v, ("left", "right"))
    assert est.anchor[1, 1] == 0.0 and est.anchor[0, 1] == pytest.approx(0.0, abs=1e-9)
    assert out.q[1] == pytest.approx(q[1], abs=1e-9)


def test_flight_holds_position_and_reports_no_contact():
    est = StateEstimator(ROBOT)
    q0 = ROBOT.squat_configuration()
    est.reset(q0)
    v = np.zeros(9)
    v[3:] = 0.5
    out = measure(est, 0.0, q0, v, ())
    assert out.contact.tolist() == [False, False]
    assert np.allclose(out.q[:2], q0[:2]) and np.allclose(out.v[:2], 0.0)


def test_bad_stance_and_shapes_are_rejected():
    with pytest.raises(EstimatorError, match="left.*right"):
        stance_flags(("left", "middle"))
    with pytest.raises(EstimatorError, match="two booleans"):
        stance_flags([True, False, True])
    assert stance_flags("right") == (False, True)
    assert stance_flags(np.array([True, False])) == (True, False)
    with pytest.raises(EstimatorError, match=r"shape \(9,\)"):
        StateEstimator(ROBOT).reset(np.zeros(6))


def test_imu_pitch_is_the_torso_pitch():
    """The IMU frame is on the torso, so the estimate's q[2] is the IMU pitch less the mounting angle."""
    rng = np.random.default_rng(9)
    q, v = stance_state(rng, "left", 0.0)
    data = ROBOT.new_data()
    pin.framesForwardKinematics(ROBOT.model, data, q)
    imu = frame_pitch(data, ROBOT.imu_frame)
    est = StateEstimator(ROBOT)
    est.reset(ROBOT.squat_configuration())
    est.anchor[0] = (0.0, 0.0)
    est.stance = (True, False)
    out = est.update(0.0, q[3:], v[3:], imu, float(v[2]), ("left",), RobotState())
    assert np.allclose(out.q, q, atol=1e-9)


def test_an_imu_pitch_bias_is_measured_standing_and_removed():
    """The IMU reads 0.01 rad too much: standing on both flat feet the kinematics show both soles
    pitched by that much; after 0.5 s of standing the estimate takes it for the IMU's bias."""
    rng = np.random.default_rng(11)
    q, v = double_support_state(rng, 0.1)
    v[:] = 0.0
    est = StateEstimator(ROBOT)
    est.reset(q)
    bias = 0.01
    out = RobotState()
    for k in range(400):
        est.update(k * 1e-3, q[3:], v[3:], float(q[2]) + bias, 0.0, ("left", "right"), out)
    assert out.q[2] == pytest.approx(q[2] + bias, abs=1e-9)  # not yet: 0.4 s of standing
    for k in range(400, 700):
        est.update(k * 1e-3, q[3:], v[3:], float(q[2]) + bias, 0.0, ("left", "right"), out)
    assert est.imu_bias == pytest.approx(bias, abs=1e-9)
    assert out.q[2] == pytest.approx(q[2], abs=1e-9)
    assert est.stance_pitch_residual == pytest.approx(0.0, abs=1e-9)


def test_standing_on_one_foot_or_far_from_level_measures_no_bias():
    rng = np.random.default_rng(12)
    q, v = double_support_state(rng, 0.1)
    v[:] = 0.0
    est = StateEstimator(ROBOT)
    est.reset(q)
    out = RobotState()
    for k in range(700):  # a foot off every 0.3 s: the window restarts and never completes
        stance = ("left",) if k % 300 == 299 else ("left", "right")
        est.update(k * 1e-3, q[3:], v[3:], float(q[2]) + 0.01, 0.0, stance, out)
    assert est.imu_bias == 0.0
    est = StateEstimator(ROBOT)
    est.reset(q)
    for k in range(700):  # 0.2 rad: not a bias, a robot that is not standing level
        est.update(k * 1e-3, q[3:], v[3:], float(q[2]) + 0.2, 0.0, ("left", "right"), out)
    assert est.imu_bias == 0.0


def test_a_tilt_the_compliant_soles_explain_is_not_taken_for_a_bias():
    """Soles standing on rubber pads tilt by a fraction of a milliradian: below 2 mrad nothing is removed."""
    rng = np.random.default_rng(13)
    q, v = double_support_state(rng, 0.1)
    v[:] = 0.0
    est = StateEstimator(ROBOT)
    est.reset(q)
    out = RobotState()
    for k in range(700):
        est.update(k * 1e-3, q[3:], v[3:], float(q[2]) + 0.0009, 0.0, ("left", "right"), out)
    assert est.imu_bias == 0.0 and out.q[2] == pytest.approx(q[2] + 0.0009, abs=1e-9)
