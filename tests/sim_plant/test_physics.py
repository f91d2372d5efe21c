"""Physics facts of the simulated AMBER 3 on MuJoCo: the model, contact, rolling feet, energy, friction, memory.

Tolerances, and why:
- weight on the floor at rest ±1 % (the brief's), measured 1e-5 relative;
- total mass: floating-point (1e-9 kg); COM against Pinocchio: 1e-9 m (the same numbers, two codes);
- energy of a swinging leg (no contact, no friction, fixed torso): 0.3 % of the swing's energy over
  2 s, the implicitfast integrator at 0.5 ms (measured 0.1 %: first order in the step, docs/plant.md);
- a heel landing rolls flat: the sole's pitch within 2 mrad of the floor's (the heel carries more load
  than the toe and sinks deeper into the soft sole: measured 1.5 mrad realistic, 0.1 mrad ideal).
"""

from __future__ import annotations

import sys
import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from amber_hil.config import load_robot
from amber_hil.schema.plant import PlantFile
from amber_hil.sim_plant.physics import MujocoPlant, PlantError
from amber_hil.sim_plant.profile import load_plant_file


@pytest.fixture(scope="module")
def robot():
    return load_robot()


class Hold:
    """Joint PD at a target (a drive's gains), torques saturated at the joint limit; `limp` joints get none."""

    def __init__(self, target, kp=200.0, kd=5.0, limit=30.0, limp=()):
        self.target = np.asarray(target, dtype=float)
        self.kp, self.kd, self.limit = kp, kd, limit
        self.on = np.ones(6)
        self.on[list(limp)] = 0.0

    def joint_torque(self, t, q, v, out):
        np.clip(self.on * (self.kp * (self.target - q[3:]) - self.kd * v[3:]), -self.limit, self.limit, out=out)


class Limp:
    def joint_torque(self, t, q, v, out):
        out[:] = 0.0


def plant_of(robot, name="realistic", **tables) -> MujocoPlant:
    raw = load_plant_file(name).model_dump()
    for key, value in tables.items():
        raw[key] = {**raw[key], **value} if isinstance(value, dict) else value
    return MujocoPlant(robot, PlantFile.model_validate(raw))


def sole_pitch(plant: MujocoPlant, side: str) -> float:
    i = 3 if side == "left" else 6
    return float(plant.q[2] + plant.q[i] + plant.q[i + 1] + plant.q[i + 2])


@pytest.mark.parametrize("profile", ["realistic", "ideal"])
def test_a_robot_dropped_2_cm_comes_to_rest_with_its_weight_on_the_floor(robot, profile):
    plant = plant_of(robot, profile)
    q = robot.squat_configuration()
    q[1] += 0.02
    plant.reset(q)
    assert plant.ground_clearance() == pytest.approx(0.02, abs=1e-9)
    hold = Hold(robot.initial_pose_rad)
    plant.advance(2.0, hold)
    f = plant.contact_force
    assert f[1] + f[4] == pytest.approx(plant.weight_n, rel=0.01)
    assert sum(plant.monitor.force) == pytest.approx(plant.weight_n, rel=0.01)  # the touch sensors agree
    assert abs(f[0] + f[3]) < 0.01 * plant.weight_n  # at rest: no net horizontal force
    # At rest: the frictionless ideal robot still sways a little on its PD-held ankles (a lightly damped
    # mode, ~0.006 rad/s after 2 s); with the realistic joint friction it is still (< 1e-3).
    assert np.abs(plant.v).max() < (2e-2 if profile == "ideal" else 1e-3)
    assert not plant.fallen and plant.counters["touchdown"] == 2 and all(plant.contact)
    assert 0.0 < -plant.ground_clearance() < 1e-3  # soft contact: some penetration, under a millimetre


def test_a_limp_robot_falls_and_ends_lying_on_the_ground(robot):
    plant = plant_of(robot, "realistic")
    plant.advance(3.0, Limp())
    assert plant.fallen and 0.0 < plant.fall.t < 2.0
    assert plant.t == pytest.approx(3.0)  # the simulation went on after the fall
    assert np.abs(plant.v).max() < 0.05  # it lies still ...
    body = {
        plant.model.geom(n).id
        for n in (
            "torso_capsule",
            "left_thigh_capsule",
            "right_thigh_capsule",
            "left_shank_capsule",
            "right_shank_capsule",
        )
    }
    touching = {int(c.geom1) for c in plant.data.contact[: plant.data.ncon]} | {
        int(c.geom2) for c in plant.data.contact[: plant.data.ncon]
    }
    assert body & touching  # ... on the floor with more than its soles
    assert abs(plant.torso_pitch) > 1.0  # the IMU shows it lying
    mujoco.mj_kinematics(plant.model, plant.data)  # and the floor holds it up: nothing sinks into it
    lowest = min(plant.data.geom_xpos[g][2] - plant.model.geom_size[g][0] for g in body)
    assert lowest > -2e-3


def test_a_foot_placed_on_its_heel_rolls_flat_under_load(robot):
    """The robot held stiffly with both soles 0.1 rad toe-up, heels on the floor: the weight, ahead of the
    heels, rolls it forward about them until the soles are flat on the floor."""
    plant = plant_of(robot, "realistic")
    q = robot.squat_configuration()
    q[5] -= 0.1  # left ankle: sole pitch -0.1 rad (toe up)
    q[8] -= 0.1  # right ankle
    plant.reset(q)
    r = plant.plant.contact.sphere_radius_m
    mujoco.mj_kinematics(plant.model, plant.data)
    heels = [plant.model.geom(f"{s}_heel_contact").id for s in ("left", "right")]
    q[1] -= min(plant.data.geom_xpos[g][2] - r for g in heels)  # heels just on the floor
    plant.reset(q)
    assert sole_pitch(plant, "left") == pytest.approx(-0.1)
    plant.advance(0.25, Hold(q[3:]))
    for side in ("left", "right"):
        assert abs(sole_pitch(plant, side)) < 2e-3, side
    kinds = [(e.kind, e.side) for e in plant.events]
    assert ("touchdown", "left") in kinds and ("flat", "left") in kinds and ("flat", "right") in kinds
    first = next(e for e in plant.events if e.kind == "touchdown")
    assert "on heel" in first.detail
    assert not plant.fallen and all(plant.contact)


def test_the_cop_margin_is_the_measured_cops_distance_to_the_nearer_edge_of_the_support(robot):
    """Standing flat in the squat the CoP lies inside the soles (the margin now is its distance to the
    nearer of heel and toe, both feet side by side); a robot that stood on its heels alone had none."""
    plant = plant_of(robot, "realistic")
    assert plant.monitor.cop_margin_min_m == float("inf") and plant.cop_margin_min_m is None
    plant.reset(robot.squat_configuration())
    plant.advance(1.0, Hold(robot.initial_pose_rad))
    mujoco.mj_kinematics(plant.model, plant.data)
    r = plant.plant.contact.sphere_radius_m
    heel = plant.data.geom_xpos[plant.model.geom("left_heel_contact").id][0]
    toe = plant.data.geom_xpos[plant.model.geom("left_toe_contact").id][0]
    cop = 0.5 * (plant.cop("left") + plant.cop("right"))
    now = min(cop - heel, toe - cop)
    assert 0.03 < now < 0.5 * (toe - heel + 2 * r)
    assert 0.0 < plant.monitor.cop_margin_min_m <= now + 1e-6
    assert plant.cop_margin_min_m == plant.monitor.cop_margin_min_m

    on_heels = plant_of(robot, "realistic")
    q = robot.squat_configuration()
    q[5] -= 0.1
    q[8] -= 0.1
    on_heels.reset(q)
    mujoco.mj_kinematics(on_heels.model, on_heels.data)
    heels = [on_heels.model.geom(f"{s}_heel_contact").id for s in ("left", "right")]
    q[1] -= min(on_heels.data.geom_xpos[g][2] - r for g in heels)
    on_heels.reset(q)
    on_heels.advance(0.25, Hold(q[3:]))
    assert all(on_heels.contact)
    assert on_heels.monitor.cop_margin_min_m < 2e-3  # both heels at one x: the CoP on that edge

    untracked = plant_of(robot, "realistic")  # the plant process's switch: drives not all enabled
    untracked.monitor.cop_tracking = False
    untracked.reset(q)
    untracked.advance(0.25, Hold(q[3:]))
    assert untracked.cop_margin_min_m is None


def test_energy_of_a_swinging_leg_is_conserved_without_contact_or_friction(robot):
    """The ideal plant's own generated model with the torso fixed in the air: one leg swings from 0.6 rad
    under gravity, the other folds; the energy computed by Pinocchio from the URDF stays constant."""
    plant = MujocoPlant(robot, load_plant_file("ideal"))
    root = ET.fromstring(plant.mjcf)
    torso = root.find("worldbody/body")
    for joint in torso.findall("joint"):
        torso.remove(joint)
    for joint in torso.iter("joint"):  # no mechanical stops: the swing must not reach one
        joint.set("limited", "false")
    torso.set("pos", "0 0 2.0")  # feet far above the floor
    sensors = root.find("sensor")
    sensors.remove(sensors.find("jointpos"))  # it read the removed base pitch
    model = mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
    data = mujoco.MjData(model)
    data.qpos[:] = [0.6, 0.3, -0.2, -0.3, 1.0, 0.4]
    pin_model = robot.model
    pin_data = pin_model.createData()

    def energy() -> float:
        q = np.concatenate([[0.0, 2.0, 0.0], data.qpos])
        v = np.concatenate([[0.0, 0.0, 0.0], data.qvel])
        M = pin.crba(pin_model, pin_data, q)  # includes the armature
        com = pin.centerOfMass(pin_model, pin_data, q)
        return 0.5 * v @ M @ v + robot.total_mass * 9.81 * com[2]

    e0 = energy()
    # The swing's energy scale: potential energy above the hanging rest pose.
    rest = data.qpos.copy()
    data.qpos[:] = 0.0
    hanging = energy()
    data.qpos[:] = rest
    swing = e0 - hanging
    assert swing > 1.0  # J: a real swing
    worst = 0.0
    for _ in range(4000):  # 2 s
        mujoco.mj_step(model, data)
        worst = max(worst, abs(energy() - e0))
    assert np.abs(data.qvel).max() > 1.0  # it swung
    assert worst < 3e-3 * swing, (worst, swing)


def test_the_model_from_the_urdf_has_its_mass_and_pinocchios_com(robot):
    plant = MujocoPlant(robot, load_plant_file("ideal"))
    assert plant.total_mass == pytest.approx(robot.total_mass, abs=1e-9)
    assert plant.total_mass == pytest.approx(28.181, abs=1e-6)  # the URDF's documented total
    rng = np.random.default_rng(3)
    torso = plant.model.body("torso").id
    for _ in range(5):
        q = robot.squat_configuration()
        q[:3] += rng.uniform(-0.3, 0.3, 3)
        q[3:] += rng.uniform(-0.5, 0.5, 6)
        plant.data.qpos[:] = q
        mujoco.mj_kinematics(plant.model, plant.data)
        mujoco.mj_comPos(plant.model, plant.data)
        com = pin.centerOfMass(robot.model, robot.model.createData(), q)
        np.testing.assert_allclose(plant.data.subtree_com[torso], com, atol=1e-9)
        for s in ("left", "right"):  # the sole's heel and toe points where Pinocchio puts them
            data = robot.model.createData()
            pin.framesForwardKinematics(robot.model, data, q)
            for frame in (robot.heel_frame[s], robot.toe_frame[s]):
                site = plant.model.site(robot.model.frames[frame].name).id
                np.testing.assert_allclose(plant.data.site_xpos[site], data.oMf[frame].translation, atol=1e-12)


def test_the_realistic_plant_differs_from_the_model_as_its_file_says(robot):
    ideal, real = (MujocoPlant(robot, load_plant_file(n)) for n in ("ideal", "realistic"))
    spec = real.plant
    expected = sum(
        robot.model.inertias[j].mass * (spec.links[name].mass_scale if name in spec.links else 1.0)
        for j, name in (
            (3, "torso"),
            (4, "left_thigh"),
            (5, "left_shank"),
            (6, "left_foot"),
            (7, "right_thigh"),
            (8, "right_shank"),
            (9, "right_foot"),
        )
    )
    assert real.total_mass == pytest.approx(expected)
    assert 1.02 < real.total_mass / ideal.total_mass < 1.05
    knee = real.model.joint("left_knee")
    assert real.model.dof_armature[knee.dofadr[0]] == pytest.approx(1.1 * 0.4195543)
    assert real.model.dof_frictionloss[knee.dofadr[0]] == 0.5 and real.model.dof_damping[knee.dofadr[0]] == 0.2
    assert ideal.model.dof_frictionloss.max() == 0.0 and ideal.model.dof_damping.max() == 0.0
    assert real.model.opt.timestep == 0.5e-3 and 'angle="radian"' in real.mjcf


def test_joint_friction_holds_a_joint_that_gravity_alone_would_turn(robot):
    """Coulomb friction is a torque the joint must exceed: a hanging foot with no drive torque at its ankle
    (its weight about the ankle: 1.151 kg x 9.81 x 0.038 m = 0.43 N*m) stays put with 1 N*m of friction."""

    def hanging_ankle(coulomb: float) -> float:
        plant = plant_of(
            robot,
            "ideal",
            start={"mode": "support", "support": {"lower_at_s": 10.0}},
            joints={"left_ankle": {"coulomb_nm": coulomb}},
        )
        hold = Hold(plant.q[3:].copy(), limp=(2,))
        start, moved = float(plant.q[5]), 0.0
        for _ in range(100):
            plant.advance(0.01, hold)
            moved = max(moved, abs(float(plant.q[5]) - start))
        return moved

    assert hanging_ankle(1.0) < 2e-3
    assert hanging_ankle(0.0) > 0.05


def test_a_slippery_floor_lets_a_pushed_foot_slip_and_says_so(robot):
    push = [{"time_s": 0.3, "impulse_ns": 8.0, "duration_s": 0.1}]  # a hand's push: 80 N for 0.1 s
    plant = plant_of(robot, "realistic", ground={"friction": 0.05}, push=push)
    plant.advance(1.0, Hold(robot.initial_pose_rad))
    assert plant.counters["slip"] >= 1 and plant.counters["slip_steps"] > 1
    grippy = plant_of(robot, "realistic", push=push)
    grippy.advance(1.0, Hold(robot.initial_pose_rad))
    assert grippy.counters["slip"] == 0


def test_a_ground_step_is_a_ledge_the_sole_stands_on(robot):
    plant = plant_of(robot, "ideal", ground={"step": {"x_m": -1.0, "height_m": 0.05}})
    q = robot.squat_configuration()
    q[1] += 0.05
    plant.reset(q)
    plant.advance(1.0, Hold(robot.initial_pose_rad))
    assert plant.ground_height(0.0) == 0.05 and plant.ground_height(-2.0) == 0.0
    assert -1e-3 < plant.ground_clearance() < 0.0 and not plant.fallen


def test_pushes_change_the_momentum_by_their_impulses(robot):
    """In the air (no contact), a 10 N*s push for 20 ms and, overlapping it, -4 N*s for 10 ms add 6 N*s
    to the robot's horizontal momentum."""
    pushes = [
        {"time_s": 0.01, "impulse_ns": 10.0, "duration_s": 0.02},
        {"time_s": 0.015, "impulse_ns": -4.0, "duration_s": 0.01},
    ]
    plant = plant_of(robot, "ideal", push=pushes)
    q = robot.squat_configuration()
    q[1] += 1.0
    plant.reset(q)
    plant.advance(0.05, Hold(robot.initial_pose_rad))
    mujoco.mj_forward(plant.model, plant.data)
    assert plant.total_mass * _com_velocity(plant)[0] == pytest.approx(6.0, rel=1e-3)
    assert plant.counters["push"] == 2 and plant.push_log == [(pytest.approx(0.01), 10.0), (pytest.approx(0.015), -4.0)]
    assert plant.data.xfrc_applied[plant.model.body("torso").id][0] == 0.0  # over


def _com_velocity(plant: MujocoPlant) -> np.ndarray:
    jac = np.zeros((3, plant.model.nv))
    mujoco.mj_jacSubtreeCom(plant.model, plant.data, jac, plant.model.body("torso").id)
    return jac @ plant.data.qvel


def test_a_duration_that_is_not_whole_steps_is_refused(robot):
    plant = plant_of(robot, "ideal")
    with pytest.raises(PlantError, match="not a whole number of the plant's 0.5 ms physics steps"):
        plant.advance(0.7e-3, Limp())


def test_the_step_leaves_no_memory_behind(robot):
    """Allocation-free in the step: over 2000 control periods the interpreter's block count does not grow."""
    import gc

    plant = plant_of(robot, "realistic")
    hold = Hold(robot.initial_pose_rad)
    for _ in range(20):
        plant.advance(1e-3, hold)
    gc.disable()
    try:
        before = sys.getallocatedblocks()
        for _ in range(2000):
            plant.advance(1e-3, hold)
        grown = sys.getallocatedblocks() - before
    finally:
        gc.enable()
    assert grown < 20, grown  # a handful of interpreter caches at most; per step it would be ≥ 4000
