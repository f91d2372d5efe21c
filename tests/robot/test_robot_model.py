"""AMBER 3 model: the numbers of docs/design.md §2 and the model terms against finite differences."""

import numpy as np
import pinocchio as pin
import pytest

from amber_hil.config import load_robot
from amber_hil.robot import (
    ConfigError,
    ModelTerms,
    build_robot,
    compute_terms,
    constrained_dynamics,
    impact_map,
)
from amber_hil.robot.description import DEFAULT_ROBOT_FILE

ROBOT = load_robot()
RNG = np.random.default_rng(7)


def random_state(rng=RNG):
    q = ROBOT.squat_configuration()
    q[2] += rng.uniform(-0.2, 0.2)
    q[3:] += rng.uniform(-0.3, 0.3, 6)
    v = rng.uniform(-1.0, 1.0, 9)
    return q, v


def terms_at(q, v):
    data = ROBOT.new_data()
    out = ModelTerms.empty(ROBOT)
    compute_terms(ROBOT, data, q, v, out)
    return data, out


def test_total_mass_is_the_authors_28_181_kg():
    assert ROBOT.total_mass == pytest.approx(28.181, abs=1e-6)


def test_straight_leg_com_height():
    q = np.zeros(9)
    data = ROBOT.new_data()
    pin.framesForwardKinematics(ROBOT.model, data, q)
    q[1] = -data.oMf[ROBOT.sole_frame["left"]].translation[2]
    _, t = terms_at(q, np.zeros(9))
    # Hip at 2 * 0.4064 + 0.0508 = 0.8636 m; docs/design.md §2 quotes ~0.67 m for the COM.
    assert q[1] == pytest.approx(0.8636, abs=1e-9)
    assert t.com[1] == pytest.approx(0.6726, abs=5e-4)


def test_armature_is_in_the_mass_matrix():
    q, v = random_state()
    _, t = terms_at(q, v)
    model_no_arm = ROBOT.model.copy()
    model_no_arm.armature[:] = 0.0
    D0 = pin.crba(model_no_arm, model_no_arm.createData(), q)
    np.testing.assert_allclose(np.diag(t.D - D0)[3:], 0.4195543, atol=1e-12)


def test_squat_puts_both_soles_flat_on_the_ground():
    _, t = terms_at(ROBOT.squat_configuration(), np.zeros(9))
    for side in ("left", "right"):
        np.testing.assert_allclose(t.sole_pose[side], 0.0, atol=1e-12)
    assert 0.62 < t.com[1] < 0.67
    # COM above the support polygon [-heel, toe].
    assert -ROBOT.sole.heel_m < t.com[0] < ROBOT.sole.toe_m


@pytest.mark.parametrize("seed", range(3))
def test_sole_jacobian_and_drift_against_finite_differences(seed):
    rng = np.random.default_rng(seed)
    q, v = random_state(rng)
    h = 1e-6
    _, t0 = terms_at(q, v)
    for side in ("left", "right"):
        _, tp = terms_at(q + h * v, v)
        _, tm = terms_at(q - h * v, v)
        pose_rate = (tp.sole_pose[side] - tm.sole_pose[side]) / (2 * h)
        np.testing.assert_allclose(t0.sole_jacobian[side] @ v, pose_rate, atol=1e-6)
        # d/dt (J v) at constant v along the motion = J̇ v.
        jv_rate = (tp.sole_jacobian[side] @ v - tm.sole_jacobian[side] @ v) / (2 * h)
        np.testing.assert_allclose(t0.sole_drift[side], jv_rate, atol=1e-5)


@pytest.mark.parametrize("seed", range(3))
def test_com_jacobian_and_drift_against_finite_differences(seed):
    rng = np.random.default_rng(10 + seed)
    q, v = random_state(rng)
    h = 1e-6
    _, t0 = terms_at(q, v)
    _, tp = terms_at(q + h * v, v)
    _, tm = terms_at(q - h * v, v)
    np.testing.assert_allclose(t0.com_jacobian @ v, (tp.com - tm.com) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(t0.com_velocity, t0.com_jacobian @ v, atol=1e-12)
    np.testing.assert_allclose(t0.com_drift, (tp.com_jacobian @ v - tm.com_jacobian @ v) / (2 * h), atol=1e-5)


@pytest.mark.parametrize("contacts", [("left",), ("right",), ("left", "right")])
def test_constrained_dynamics_satisfies_eq2_and_eq13(contacts):
    q, v = random_state()
    data, t = terms_at(q, v)
    tau = RNG.uniform(-30, 30, 6)
    qdd, F = constrained_dynamics(ROBOT, data, q, v, tau, t, contacts)
    J = np.vstack([t.sole_jacobian[s] for s in contacts])
    drift = np.concatenate([t.sole_drift[s] for s in contacts])
    np.testing.assert_allclose(J @ qdd + drift, 0.0, atol=1e-9)
    np.testing.assert_allclose(t.D @ qdd + t.H, ROBOT.actuation @ tau + J.T @ F, atol=1e-9)


def test_unconstrained_dynamics_is_free_fall_of_the_com():
    q, v = random_state()
    data, t = terms_at(q, v)
    qdd, F = constrained_dynamics(ROBOT, data, q, v, np.zeros(6), t, ())
    assert F.size == 0
    com_acc = t.com_jacobian @ qdd + t.com_drift
    np.testing.assert_allclose(com_acc, [0.0, -9.81], atol=1e-9)


@pytest.mark.parametrize("contacts", [("left",), ("right",), ("left", "right")])
def test_impact_map_zeroes_contact_velocity_and_matches_impulse(contacts):
    q, v = random_state()
    data, t = terms_at(q, v)
    v_plus, impulse = impact_map(ROBOT, data, q, v, t, contacts)
    J = np.vstack([t.sole_jacobian[s] for s in contacts])
    np.testing.assert_allclose(J @ v_plus, 0.0, atol=1e-9)
    np.testing.assert_allclose(t.D @ (v_plus - v), J.T @ impulse, atol=1e-9)


def test_limits_come_from_the_robot_file_not_the_urdf(tmp_path):
    override = tmp_path / "robot.toml"
    override.write_text("[limits]\ntorque_nm = 20.0\nknee_rad = [0.1, 2.0]\n")
    robot = load_robot(override)
    assert np.all(robot.limits.torque_nm == 20.0)
    assert np.all(robot.model.effortLimit[3:] == 20.0)
    np.testing.assert_allclose(robot.model.lowerPositionLimit[[4, 7]], 0.1)
    np.testing.assert_allclose(robot.model.upperPositionLimit[[4, 7]], 2.0)
    # The URDF's own <limit> tags are placeholders the format requires; the model never keeps them.
    urdf = pin.buildModelFromUrdf(str(DEFAULT_ROBOT_FILE.parent / "amber3.urdf"))
    assert not np.allclose(urdf.effortLimit[3:], ROBOT.model.effortLimit[3:])


def test_sole_geometry_is_read_from_the_urdf_frames():
    sole = ROBOT.sole
    assert (sole.toe_m, sole.heel_m, sole.ankle_height_m) == pytest.approx((0.1524, 0.0508, 0.0508))
    data = ROBOT.new_data()
    q = ROBOT.squat_configuration()
    pin.framesForwardKinematics(ROBOT.model, data, q)
    for side in ("left", "right"):
        toe = data.oMf[ROBOT.toe_frame[side]].translation
        heel = data.oMf[ROBOT.heel_frame[side]].translation
        mid = data.oMf[ROBOT.sole_frame[side]].translation
        assert toe[0] - mid[0] == pytest.approx(sole.toe_m) and mid[0] - heel[0] == pytest.approx(sole.heel_m)


def test_a_urdf_that_does_not_fit_the_file_names_the_field(tmp_path):
    values = dict(
        name="amber3",
        urdf="amber3.urdf",
        torque_nm=30.0,
        velocity_rad_s=6.0,
        position_rad={k: (-1.0, 1.0) for k in ("hip", "knee", "ankle")},
        initial_pose_rad={k: 0.0 for k in ("hip", "knee", "ankle")},
    )
    joints = ["left_hip", "left_knee", "left_ankle", "right_hip", "right_knee", "right_ankle"]
    with pytest.raises(ConfigError, match=r"\[robot\] joints = .*must be listed in the URDF's model order") as exc:
        build_robot(joints=list(reversed(joints)), **values)
    assert exc.value.loc == ("robot", "joints")
    with pytest.raises(ConfigError, match="no such file") as exc:
        build_robot(joints=joints, **{**values, "urdf": str(tmp_path / "none.urdf")})
    assert exc.value.loc == ("robot", "urdf")
    text = (DEFAULT_ROBOT_FILE.parent / "amber3.urdf").read_text()
    skewed = tmp_path / "skewed.urdf"
    toe = '<origin xyz="0.1524 0 -0.0508" rpy="0 0 0"/>'
    skewed.write_text(text.replace(toe, toe.replace("-0.0508", "-0.04"), 1))
    with pytest.raises(ConfigError, match="left sole is not flat"):
        build_robot(joints=joints, **{**values, "urdf": str(skewed)})


def test_a_shared_model_pass_gives_the_terms_of_the_state_it_is_asked_about():
    """The loop's estimators and the controller share one pass, which evaluates the model with the
    base at x = z = 0 at rest and shifts it: the terms must be those of the state itself, wherever
    the base is and however fast it translates (planar robot, uniform gravity), whatever state the
    pass was asked about before, and however the caller's arrays were changed in place."""
    from amber_hil.robot import ModelTermsPass

    shared = ModelTermsPass(ROBOT)
    rng = np.random.default_rng(11)
    states = []
    for _ in range(3):
        q, v = random_state(rng)
        q[:2] += rng.uniform(-2.0, 2.0, 2)  # the base anywhere, translating at up to 1.5 m/s
        v[:2] = rng.uniform(-1.5, 1.5, 2)
        states.append((q, v))
    states.append((states[0][0].copy(), states[0][1].copy()))
    states[-1][0][:2] += 0.3  # only the base moved: no new evaluation needed, still the right terms
    states[-1][1][:2] -= 0.2

    def check(got, q, v):
        _, want = terms_at(q, v)
        for field in ("D", "H", "com", "com_velocity", "com_jacobian", "com_drift"):
            np.testing.assert_allclose(getattr(got, field), getattr(want, field), rtol=1e-12, atol=1e-12, err_msg=field)
        for side in ("left", "right"):
            for field in ("sole_jacobian", "sole_drift", "sole_pose"):
                np.testing.assert_allclose(
                    getattr(got, field)[side], getattr(want, field)[side], rtol=1e-12, atol=1e-12, err_msg=field
                )

    for q, v in states:
        check(shared.at(q, v), q, v)
    q, v = states[1]
    v[4] += 0.5  # the same array, changed in place: a new state
    check(shared.at(q, v), q, v)
    toe = ROBOT.toe_frame["left"]
    data = ROBOT.new_data()
    pin.framesForwardKinematics(ROBOT.model, data, q)
    assert shared.frame_height(toe) == pytest.approx(data.oMf[toe].translation[2], abs=1e-12)
