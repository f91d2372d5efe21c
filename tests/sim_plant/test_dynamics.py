"""The hybrid dynamics: falls, standing, impacts, lift-off, slip/tip detection, disturbances, config."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from amber_hil.config import load_robot
from amber_hil.robot.model_terms import ModelTerms, compute_terms, constrained_dynamics
from amber_hil.sim_plant.dynamics import HybridPlant, PlantConfig, Push


@pytest.fixture(scope="module")
def robot():
    return load_robot()


class HoldPD:
    """The drives' CSP law with fixed targets: τ = kp (q_d − q) − kd q̇ + offset, saturated."""

    def __init__(self, target, offset=None, kp=200.0, kd=5.0, limit=30.0):
        self.target = np.array(target, dtype=float)
        self.offset = np.zeros(6) if offset is None else np.array(offset, dtype=float)
        self.kp, self.kd, self.limit = kp, kd, limit

    def joint_torque(self, t, q, v, out):
        np.clip(self.kp * (self.target - q[3:]) - self.kd * v[3:] + self.offset, -self.limit, self.limit, out=out)


def test_without_torque_the_robot_falls_with_a_reason_and_a_time(robot):
    plant = HybridPlant(robot)
    plant.step(np.zeros(6), 3.0)
    assert plant.fallen
    assert plant.fall.reason
    assert 0.0 < plant.fall.t < 3.0
    assert plant.t == pytest.approx(3.0, abs=plant.config.substep_s)  # simulated on after the fall
    falls = [e for e in plant.events if e.kind == "fall"]
    assert len(falls) == 1 and falls[0].t == plant.fall.t and falls[0].detail == plant.fall.reason
    # Afterwards the locked robot (joints as they were at the fall) goes on under gravity about a
    # sole edge; here the collapse's momentum is absorbed by the flat soles and it rests, crouched.
    t_end, t_fall, joints = plant.t, plant.fall.t, plant.q[3:].copy()
    plant.step(np.zeros(6), 0.1)
    assert plant.t == pytest.approx(t_end + 0.1) and np.array_equal(plant.q[3:], joints)
    assert plant.fall.t == t_fall and len([e for e in plant.events if e.kind == "fall"]) == 1
    assert plant.q[1] < robot.squat_configuration()[1] - 0.15  # hip height the encoders show: down


@pytest.mark.parametrize("impulse", [60.0, -40.0])
def test_after_a_tip_the_robot_keeps_falling_about_the_sole_edge_until_it_lies_on_the_ground(robot, impulse):
    plant = HybridPlant(robot, PlantConfig(push=(Push(time_s=0.0, impulse_ns=impulse, duration_s=0.1),)))
    hold = HoldPD(robot.initial_pose_rad)
    while not plant.fallen:
        plant.advance(0.01, hold)
    fall, joints = plant.fall, plant.q[3:].copy()
    edge = "toe" if impulse > 0 else "heel"
    assert fall.reason.startswith("tip") and edge in fall.reason
    pitch = []
    while plant.t < fall.t + 1.0:
        plant.advance(0.01, hold)
        pitch.append(plant.torso_pitch)
        assert np.array_equal(plant.q[3:], joints)  # rigid: the joints as they were held
    pitch = np.array(pitch)
    sign = np.sign(impulse)
    assert np.all(np.diff(sign * pitch) >= -1e-12)  # monotone: it rotates one way about the edge
    assert sign * pitch[-1] > 0.6  # the loop's fall range (IMU pitch beyond ±0.6 rad)
    # It came to rest lying on the ground: the hip or the torso is (about) at ground height.
    assert plant.torso_pitch_rate == 0.0 and np.all(plant.v == 0.0)
    assert plant.fall == fall and len([e for e in plant.events if e.kind == "fall"]) == 1


@pytest.mark.slow
def test_holding_the_squat_it_stands_10_s_flat_with_the_cop_inside_the_soles(robot):
    plant = HybridPlant(robot)
    hold = HoldPD(robot.initial_pose_rad)
    for _ in range(1000):
        plant.advance(0.01, hold)
        assert not plant.fallen, plant.fall
        assert plant.contact.all()
        for i, side in enumerate(("left", "right")):
            x, z, pitch = plant.sole_pose(side)
            assert abs(z) < 1e-6 and abs(pitch) < 1e-6
            cop = plant.cop(side)
            assert x - robot.sole.heel_m <= cop <= x + robot.sole.toe_m
            assert plant.contact_force[3 * i + 1] > 0
    assert plant.t == pytest.approx(10.0)
    assert plant.counters["slip"] == plant.counters["tip"] == plant.counters["liftoff"] == 0
    # Static balance: the ground carries the robot's weight.
    assert plant.contact_force[[1, 4]].sum() == pytest.approx(robot.total_mass * 9.81, rel=1e-3)


def test_the_contact_solve_is_eq_2_with_the_baumgarte_term(robot):
    plant = HybridPlant(robot)
    rng = np.random.default_rng(3)
    q = robot.squat_configuration()
    v = 0.05 * rng.standard_normal(9)
    plant.reset(q, v, contact=(True, True))
    tau = rng.uniform(-5, 5, 6)
    plant._tau[:] = tau
    plant._kinematics()
    qdd = plant._solve().copy()
    data = robot.new_data()
    terms = compute_terms(robot, data, q, v, ModelTerms.empty(robot))
    cfg = plant.config
    stab = np.concatenate([cfg.baumgarte_kd * terms.sole_jacobian[s] @ v for s in ("left", "right")])
    ref, force = constrained_dynamics(robot, data, q, v, tau, terms, ["left", "right"], stabilisation=stab)
    np.testing.assert_allclose(qdd, ref, atol=1e-9)
    np.testing.assert_allclose(plant.contact_force, force, atol=1e-7)


def test_touchdown_zeroes_the_feet_velocity_and_momentum_changes_by_the_impulse(robot):
    plant = HybridPlant(robot)
    q = robot.squat_configuration()
    q[1] += 0.004
    v = np.zeros(9)
    v[0], v[1] = 0.05, -0.4
    plant.reset(q, v, contact=(False, False))
    plant.advance(0.05, HoldPD(robot.initial_pose_rad))
    kinds = [e.kind for e in plant.events]
    assert kinds.count("touchdown") == 2, plant.events
    assert not plant.fallen, plant.fall
    impact = plant.last_impact
    assert impact.cause == "touchdown" and impact.sides == ("left", "right")
    data = robot.new_data()
    terms = compute_terms(robot, data, impact.q, impact.v_plus, ModelTerms.empty(robot))
    J = np.vstack([terms.sole_jacobian["left"], terms.sole_jacobian["right"]])
    np.testing.assert_allclose(J @ impact.v_plus, 0.0, atol=1e-9)
    # Generalised momentum: D (v⁺ − v⁻) = J_hᵀ Λ; linear momentum changes by the summed impulse.
    np.testing.assert_allclose(terms.D @ (impact.v_plus - impact.v_minus), J.T @ impact.impulse, atol=1e-9)
    m = robot.total_mass
    dp = m * (terms.com_jacobian @ (impact.v_plus - impact.v_minus))
    np.testing.assert_allclose(dp, [impact.impulse[0] + impact.impulse[3], impact.impulse[1] + impact.impulse[4]], atol=1e-9)
    assert impact.impulse[1] > 0 and impact.impulse[4] > 0
    # The drop's vertical momentum (≈ m·0.4 N·s) was taken by the ground.
    assert impact.impulse[1] + impact.impulse[4] == pytest.approx(m * 0.4, rel=0.15)


def test_a_pulling_foot_lifts_off_and_the_other_stays(robot):
    plant = HybridPlant(robot)
    target = robot.initial_pose_rad.copy()
    target[3:] = [-0.6, 1.2, -0.6]  # fold the right leg: its sole is pulled up
    plant.advance(0.1, HoldPD(target))
    lift = [e for e in plant.events if e.kind == "liftoff"]
    assert lift and lift[0].side == "right" and "normal force" in lift[0].detail
    assert not plant.fallen, plant.fall
    assert plant.contact.tolist() == [True, False]
    assert plant.sole_pose("right")[1] > 0.005
    assert plant.contact_force[3:].tolist() == [0.0, 0.0, 0.0]
    assert plant.contact_force[1] > 0


def test_an_ankle_torque_pushing_the_cop_past_the_toe_is_a_tip(robot):
    plant = HybridPlant(robot)
    plant.advance(0.1, HoldPD(robot.initial_pose_rad, offset=[0, 0, 25, 0, 0, 25]))
    tips = [e for e in plant.events if e.kind == "tip"]
    assert tips and "toe" in tips[0].detail
    assert plant.fallen and plant.fall.reason.startswith("tip")


def test_tip_action_continue_reports_and_counts_but_keeps_running(robot):
    plant = HybridPlant(robot, PlantConfig(tip_action="continue"))
    plant.advance(0.02, HoldPD(robot.initial_pose_rad, offset=[0, 0, 25, 0, 0, 25]))
    assert not plant.fallen
    tips = [e for e in plant.events if e.kind == "tip"]
    assert {e.side for e in tips} == {"left", "right"} and len(tips) == 2  # onsets only
    assert plant.counters["tip_substeps"] == 2 * 40


def test_a_force_outside_the_friction_cone_is_a_slip(robot):
    plant = HybridPlant(robot, PlantConfig(friction_mu=0.05))
    target = robot.initial_pose_rad.copy()
    target[0] -= 0.3
    target[3] += 0.3
    plant.advance(0.1, HoldPD(target))
    assert any(e.kind == "slip" for e in plant.events)
    assert plant.fallen and plant.fall.reason.startswith("slip")


def test_a_push_changes_the_momentum_by_its_impulse_plus_the_ground_impulse(robot):
    plant = HybridPlant(robot, PlantConfig(push=(Push(time_s=0.05, impulse_ns=5.0),)))
    plant.advance(0.1, HoldPD(robot.initial_pose_rad))
    pushes = [e for e in plant.events if e.kind == "push"]
    assert len(pushes) == 1 and pushes[0].t == pytest.approx(0.05)
    impact = plant.last_impact
    assert impact.cause == "push"
    m = robot.total_mass
    data = robot.new_data()
    terms = compute_terms(robot, data, impact.q, impact.v_plus, ModelTerms.empty(robot))
    dv = impact.v_plus - impact.v_minus
    dpx = m * (terms.com_jacobian[0] @ dv)
    assert dpx == pytest.approx(5.0 + impact.impulse[0] + impact.impulse[3], abs=1e-9)
    pin.computeJointJacobians(robot.model, data, impact.q)
    pin.updateFramePlacements(robot.model, data)
    Jp = pin.getFrameJacobian(robot.model, data, robot.imu_frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[0]
    J = np.vstack([terms.sole_jacobian["left"], terms.sole_jacobian["right"]])
    np.testing.assert_allclose(terms.D @ dv, Jp * 5.0 + J.T @ impact.impulse, atol=1e-9)
    assert plant.describe()["pushes_applied"] == [{"t": pytest.approx(0.05), "impulse_ns": 5.0}]


def test_a_hard_push_makes_it_fall_forward(robot):
    plant = HybridPlant(robot, PlantConfig(push=(Push(time_s=0.0, impulse_ns=60.0, duration_s=0.1),)))
    plant.advance(2.0, HoldPD(robot.initial_pose_rad))
    assert plant.fallen


def test_model_mismatch_scales_the_plant_only(robot):
    plant = HybridPlant(robot, PlantConfig(mass_scale=1.2, inertia_scale=0.9))
    assert plant.robot.total_mass == pytest.approx(1.2 * robot.total_mass)
    assert robot.total_mass == pytest.approx(28.181, abs=0.01)
    assert plant.robot.model.inertias[4].inertia[1, 1] == pytest.approx(0.9 * robot.model.inertias[4].inertia[1, 1])
    plant.advance(0.2, HoldPD(robot.initial_pose_rad))
    assert plant.contact_force[[1, 4]].sum() == pytest.approx(1.2 * robot.total_mass * 9.81, rel=0.05)


def test_landing_on_a_raised_ground_anchors_at_its_height(robot):
    cfg = PlantConfig(ground_step_x_m=-1.0, ground_step_height_m=0.1)
    plant = HybridPlant(robot, cfg)
    q = robot.squat_configuration()
    q[1] += 0.102
    plant.reset(q, contact=(False, False))
    plant.advance(0.3, HoldPD(robot.initial_pose_rad))
    assert not plant.fallen, plant.fall
    assert plant.counters["touchdown"] == 2
    assert plant.sole_pose("left")[1] == pytest.approx(0.1, abs=1e-5)


def test_a_stance_foot_over_a_ground_step_edge_is_a_tip(robot):
    plant = HybridPlant(robot, PlantConfig(ground_step_x_m=0.1, ground_step_height_m=0.02))
    plant.advance(0.01, HoldPD(robot.initial_pose_rad))
    assert plant.fallen and plant.fall.reason.startswith("tip")


def test_durations_must_be_whole_substeps(robot):
    plant = HybridPlant(robot)
    with pytest.raises(ValueError, match="whole number of plant sub-steps"):
        plant.step(np.zeros(6), 0.0007)
    assert plant.t == 0.0


def test_config_from_a_table_and_its_errors():
    cfg = PlantConfig.model_validate(
        {"substep_s": 0.25e-3, "friction_mu": 0.6, "torso_pitch_range_rad": [-1.0, 1.0],
         "push": [{"time_s": 1.0, "impulse_ns": 10.0}]}
    )
    assert cfg.substep_s == 0.25e-3 and cfg.torso_pitch_range_rad == (-1.0, 1.0)
    assert cfg.pushes == (Push(time_s=1.0, impulse_ns=10.0, duration_s=0.0),)
    with pytest.raises(ValueError, match="substep_s"):
        PlantConfig.model_validate({"substep_s": 1e-3})
    with pytest.raises(ValueError, match="mu"):
        PlantConfig.model_validate({"mu": 0.5})
    with pytest.raises(ValueError, match="slip_action"):
        PlantConfig(slip_action="ignore")
    with pytest.raises(ValueError, match="torso_height_range_m"):
        PlantConfig(torso_height_range_m=(1.0, 0.5))
    with pytest.raises(ValueError, match="time_s"):
        PlantConfig(push=({"time_s": -1.0, "impulse_ns": 1.0},))
    assert math.isinf(PlantConfig().ground_step_x_m)
    with pytest.raises(ValueError, match="impact_duration_s"):
        PlantConfig(impact_duration_s=0.0)
    with pytest.raises(ValueError, match="unloaded_weight_fraction"):
        PlantConfig.model_validate({"unloaded_weight_fraction": 0.5})


def test_a_knee_on_the_ground_ends_the_run(robot):
    # Wide torso ranges and "continue" on slip/tip: the limp robot collapses until a knee is down.
    cfg = PlantConfig(torso_height_range_m=(0.0, 1.6), torso_pitch_range_rad=(-3.0, 3.0),
                      slip_action="continue", tip_action="continue")
    plant = HybridPlant(robot, cfg)
    plant.step(np.zeros(6), 3.0)
    assert plant.fallen and plant.fall.reason == "knee touched the ground"
    assert 0.0 < plant.fall.t < 3.0


def _swing_state(robot, height, vz):
    """The squat with the right sole lifted `height` (flat) and moving straight down at `vz`; left in stance."""
    q = robot.squat_configuration()
    data, terms = robot.new_data(), ModelTerms.empty(robot)
    compute_terms(robot, data, q, np.zeros(robot.nv), terms)
    goal = terms.sole_pose["right"] + [0.0, height, 0.0]
    for _ in range(20):
        compute_terms(robot, data, q, np.zeros(robot.nv), terms)
        q[6:9] += np.linalg.solve(terms.sole_jacobian["right"][:, 6:9], goal - terms.sole_pose["right"])
    v = np.zeros(robot.nv)
    v[6:9] = np.linalg.solve(terms.sole_jacobian["right"][:, 6:9], [0.0, vz, 0.0])
    return q, v


def test_a_slow_touchdown_ends_in_a_stable_double_support(robot):
    plant = HybridPlant(robot)
    q, v = _swing_state(robot, 0.0001, -0.01)  # lands at ≈ 0.025 m/s (the controller's walk: ≈ 0.02)
    plant.reset(q, v, contact=(True, False))
    hold = HoldPD(robot.initial_pose_rad)
    while plant.counters["touchdown"] == 0:
        plant.advance(0.0005, hold)
    td = [e for e in plant.events if e.kind == "touchdown"]
    assert len(td) == 1 and td[0].side == "right" and "net impulses" in td[0].detail
    assert plant.contact.all(), plant.events  # both feet stay through the impact
    impact = plant.last_impact
    assert impact.cause == "touchdown" and impact.sides == ("left", "right")
    # The rigid map alone would pull the stance foot; its load over T makes the net impulse compressive.
    assert impact.impulse[1] < 0 < impact.net_impulse[1] and impact.net_impulse[4] > 0
    stance_load = (impact.net_impulse[1] - impact.impulse[1]) / plant.config.impact_duration_s
    assert 0.5 * robot.total_mass * 9.81 < stance_load < robot.total_mass * 9.81
    # Within the impact's window the stance foot's cumulative impulse (the DS load is less than its
    # single-support load) may run out: it then lifts and re-lands at once, slowly. 20 ms later:
    plant.advance(0.02, hold)
    assert plant.contact.all(), plant.events
    assert all(e.kind != "touchdown" or "v_z -0.0" in e.detail for e in plant.events)
    n_events = len(plant.events)
    for _ in range(200):  # the following 100 ms
        plant.advance(0.0005, hold)
        assert plant.contact.all() and not plant.fallen, plant.events
        assert plant.contact_force[1] > 0 and plant.contact_force[4] > 0
        for side in ("left", "right"):
            assert abs(plant.sole_pose(side)[2]) < 1e-4 and abs(plant.sole_pose(side)[1]) < 1e-4
    assert len(plant.events) == n_events  # no lift-off, no re-landing: a stable double support


def test_a_fast_touchdown_still_lifts_the_trailing_foot(robot):
    plant = HybridPlant(robot)
    q, v = _swing_state(robot, 0.0005, -0.5)
    plant.reset(q, v, contact=(True, False))
    plant.advance(0.002, HoldPD(robot.initial_pose_rad))
    lift = [e for e in plant.events if e.kind == "liftoff"]
    assert lift and lift[0].side == "left" and "pull" in lift[0].detail
    assert plant.contact.tolist() == [False, True]
    assert plant.last_impact.sides == ("right",)


def test_a_short_impact_duration_lifts_the_stance_foot_even_on_a_slow_touchdown(robot):
    plant = HybridPlant(robot, PlantConfig(impact_duration_s=0.5e-3))
    q, v = _swing_state(robot, 0.0001, -0.01)
    plant.reset(q, v, contact=(True, False))
    plant.advance(0.02, HoldPD(robot.initial_pose_rad))
    assert [e.kind for e in plant.events][:2] == ["touchdown", "liftoff"]


def _forces_after_one_substep(plant, robot, tau):
    plant.reset(robot.squat_configuration(), contact=(True, True))
    plant.step(tau, plant.config.substep_s)
    return plant.contact_force.copy()


def _torque_for_right_foot_force(robot, want):
    """Joint torques giving the right sole the contact force `want` in double support (forces are affine in τ)."""
    plant = HybridPlant(robot)
    f0 = _forces_after_one_substep(plant, robot, np.zeros(6))
    A = np.column_stack([_forces_after_one_substep(plant, robot, e) - f0 for e in np.eye(6)])
    return np.linalg.lstsq(A[3:], np.asarray(want) - f0[3:], rcond=None)[0]


def test_a_nearly_unloaded_foot_outside_the_cone_lifts_off_instead_of_slipping(robot):
    tau = _torque_for_right_foot_force(robot, [0.6, 1.0, 0.0])  # Fz 1 N < 1 % of the weight (2.76 N)
    plant = HybridPlant(robot, PlantConfig(friction_mu=0.3))
    probe = HybridPlant(robot, PlantConfig(friction_mu=0.3, unloaded_weight_fraction=0.0, slip_action="continue"))
    np.testing.assert_allclose(_forces_after_one_substep(probe, robot, tau)[3:], [0.6, 1.0, 0.0], atol=1e-6)
    _forces_after_one_substep(plant, robot, tau)
    assert not plant.fallen
    assert plant.contact.tolist() == [True, False]
    (lift,) = [e for e in plant.events if e.kind == "liftoff"]
    assert lift.side == "right" and "nearly unloaded" in lift.detail and "friction" in lift.detail
    assert plant.contact_force[3:].tolist() == [0.0, 0.0, 0.0] and plant.counters["slip"] == 0
    # Without the unloaded threshold the same force is a slip, and ends the run.
    strict = HybridPlant(robot, PlantConfig(friction_mu=0.3, unloaded_weight_fraction=0.0))
    _forces_after_one_substep(strict, robot, tau)
    assert strict.fallen and strict.fall.reason.startswith("slip")


def test_a_loaded_foot_outside_the_cone_is_still_a_slip(robot):
    tau = _torque_for_right_foot_force(robot, [6.0, 10.0, 0.0])  # Fz 10 N > 2.76 N
    plant = HybridPlant(robot, PlantConfig(friction_mu=0.3))
    _forces_after_one_substep(plant, robot, tau)
    assert plant.fallen and plant.fall.reason.startswith("slip")
    assert plant.counters["liftoff"] == 0
