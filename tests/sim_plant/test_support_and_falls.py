"""The start in the lab's support, pushes that knock the robot over, and falls that leave it lying on the floor."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from amber_hil.config import can_config, load_robot, load_robot_file
from amber_hil.drivers import cia402
from amber_hil.sim_plant.drives import DriveBank

sys.path.insert(0, str(Path(__file__).parent))
from test_physics import Hold, Limp, plant_of  # noqa: E402


@pytest.fixture(scope="module")
def robot():
    return load_robot()


def test_a_holding_robot_is_lowered_onto_its_feet_and_released_standing(robot):
    plant = plant_of(robot, "realistic", start={"mode": "support"})
    spec = plant.plant.start.support
    assert plant.support.phase == "hanging" and plant.ground_clearance() == pytest.approx(spec.clearance_m, abs=1e-9)
    hold = Hold(plant.q[3:].copy())
    plant.advance(spec.lower_at_s - 0.1, hold)
    assert plant.support.phase == "hanging" and not any(plant.contact)
    assert plant.support.tension_n == pytest.approx(plant.weight_n, rel=0.02)  # the rope carries the robot
    assert plant.ground_clearance() == pytest.approx(spec.clearance_m, abs=3e-3)
    plant.advance(3.0, hold)
    phases = [(round(t, 4), phase) for t, phase, _ in plant.support.phase_log]
    assert [p for _, p in phases] == ["hanging", "lowering", "released"]
    assert phases[1][0] == pytest.approx(spec.lower_at_s)
    touchdown = next(e.t for e in plant.events if e.kind == "touchdown")
    # the feet meet the floor when the anchor has come down the clearance (a little earlier: the rope stretches)
    assert touchdown == pytest.approx(spec.lower_at_s + spec.clearance_m / spec.lower_speed_m_s, abs=0.15)
    assert phases[2][0] > touchdown
    assert plant.counters["support"] == 3
    assert not plant.fallen and all(plant.contact)
    assert sum(plant.monitor.force) == pytest.approx(plant.weight_n, rel=0.01)  # the feet carry all of it


def test_a_limp_robot_in_the_support_sinks_to_the_floor_and_is_released_there(robot):
    plant = plant_of(robot, "realistic", start={"mode": "support"})
    plant.advance(6.0, Limp())
    assert plant.support.phase == "released"
    released = plant.support.phase_log[-1][0]
    assert plant.fallen  # a limp robot cannot stand: once let go (or already sunk) it is on the floor
    assert np.abs(plant.v).max() < 0.05
    assert plant.fall.t <= released + 2.0


def test_a_support_start_is_not_engaged_when_the_state_is_given(robot):
    plant = plant_of(robot, "realistic", start={"mode": "support"})
    plant.reset(robot.squat_configuration())
    assert not plant.support.holding
    plant.advance(0.5, Hold(robot.initial_pose_rad))
    assert all(plant.contact) and plant.counters["support"] == 0


def _holding_drives(robot):
    """The drives as the master's set-up leaves them, started and enabled on the squat. No RPDO
    deadline (0x1400:05 = 0): the targets are held as if sent every cycle."""
    import dataclasses

    import can

    from amber_hil.drivers.drive_objects import drive_parameters

    cfg = can_config(load_robot_file())
    bank = DriveBank(robot, cfg)
    bank.preconfigure(
        [dataclasses.replace(p, rpdo_timeout_ms=0) for p in drive_parameters(cfg, robot.limits.torque_nm)]
    )
    for c in cfg.channels:
        bank.handle(
            c.name,
            can.Message(arbitration_id=0, data=cia402.encode_nmt(cia402.NmtCommand.START, 0), is_extended_id=False),
            0.0,
        )
    for d in bank.cia:
        for word in (0x06, 0x07, 0x0F):
            d.sm.controlword(word)
        d.target = float(robot.initial_pose_rad[d.index])
        d.changed = True
    bank.commit(0.0)
    return bank


def test_a_40_ns_push_knocks_the_held_robot_over_onto_the_floor(robot):
    """The emulated drives holding the squat (their own PD, encoder counts); at 4.5 s a 40 N*s push on the
    torso: the robot goes over and ends lying on the floor, at rest, the encoders and IMU showing it."""
    plant = plant_of(robot, "realistic", push=[{"time_s": 4.5, "impulse_ns": 40.0}])
    bank = _holding_drives(robot)
    plant.advance(4.5, bank)
    assert not plant.fallen and all(plant.contact)
    plant.advance(3.0, bank)
    assert plant.fallen and 4.5 < plant.fall.t < 5.5
    assert abs(plant.torso_pitch) > 1.2 and plant.q[1] < 0.3  # lying, torso almost horizontal
    assert np.abs(plant.v).max() < 0.05
    assert plant.counters["push"] == 1 and plant.push_log[0][0] == pytest.approx(4.5)


def test_a_small_push_is_survived_by_the_held_robot(robot):
    plant = plant_of(robot, "realistic", push=[{"time_s": 0.5, "impulse_ns": 3.0, "duration_s": 0.1}])
    bank = _holding_drives(robot)
    plant.advance(3.0, bank)
    assert not plant.fallen and all(plant.contact)
