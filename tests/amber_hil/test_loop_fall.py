"""Fall detection from the loop's own estimate: each rule trips within its documented bound."""

from __future__ import annotations

import numpy as np
import pytest

from amber_hil.config import load_robot
from amber_hil.controller.types import RobotState
from amber_hil.loop.fall import FallDetector
from amber_hil.loop.settings import LoopSettings

PERIOD = 0.001


@pytest.fixture(scope="module")
def robot():
    return load_robot()


def _detector(robot, **settings):
    return FallDetector(robot, LoopSettings(**settings), PERIOD)


def _standing(robot) -> RobotState:
    s = RobotState()
    s.q[:] = robot.squat_configuration()
    return s


BOTH, NONE = np.array([True, True]), np.array([False, False])
FLAT = np.zeros(2)


def _first_trip(detector, states) -> int | None:
    """Index of the first tick whose check reports a fall."""
    for k, (state, contact, tilt) in enumerate(states):
        if detector.check(k * PERIOD, state, contact, tilt) is not None:
            return k
    return None


def test_standing_still_is_not_a_fall(robot):
    d = _detector(robot)
    s = _standing(robot)
    assert _first_trip(d, [(s, BOTH, FLAT)] * 1000) is None


def test_pitch_trips_in_the_tick_it_crosses_the_limit(robot):
    d = _detector(robot, fall_pitch_rad=0.6)
    states = []
    for k in range(100):
        s = _standing(robot)
        s.q[2] = 0.01 * k  # tipping over forward at 10 rad/s
        states.append((s, BOTH, FLAT))
    k = _first_trip(d, states)
    assert k == 61 and "torso pitch" in d.check(0.0, states[k][0], BOTH, FLAT)


def test_hip_height_drop_trips_in_the_tick_it_crosses_the_limit(robot):
    d = _detector(robot, fall_height_drop_m=0.15)
    states = []
    for k in range(300):
        s = _standing(robot)
        s.q[1] -= 0.001 * k
        states.append((s, BOTH, FLAT))
    assert _first_trip(d, states) == 151


def test_a_sole_on_the_ground_tilting_over_its_edge_is_a_fall_a_lifted_one_is_not(robot):
    d = _detector(robot, fall_sole_tilt_rad=0.35)
    s = _standing(robot)
    tilted = np.array([0.0, 0.4])
    assert d.check(0.0, s, np.array([True, False]), tilted) is None  # the right foot is in the air
    why = d.check(0.0, s, BOTH, tilted)
    assert why is not None and "right sole" in why


def test_both_feet_off_the_ground_trips_after_the_airborne_bound_and_no_later(robot):
    d = _detector(robot, fall_airborne_s=0.2)
    s = _standing(robot)
    k = _first_trip(d, [(s, BOTH, FLAT)] * 10 + [(s, NONE, FLAT)] * 1000)
    assert k is not None
    assert (k - 10) * PERIOD == pytest.approx(0.2)
    assert (k - 10) * PERIOD <= d.bound_s


def test_a_short_flight_is_forgiven_once_a_foot_is_back(robot):
    d = _detector(robot, fall_airborne_s=0.2)
    s = _standing(robot)
    seq = ([(s, NONE, FLAT)] * 150 + [(s, BOTH, FLAT)]) * 5
    assert _first_trip(d, seq) is None
