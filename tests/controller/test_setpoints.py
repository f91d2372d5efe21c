"""Torque → setpoints: the drive's PD law fed the setpoints gives back u* (docs/design.md §3)."""

import numpy as np
import pytest

from amber_hil.config import load_robot, load_robot_file
from amber_hil.controller.setpoints import (
    SetpointConfig,
    SetpointConverter,
    drive_gains,
    drive_torque,
)
from amber_hil.controller.types import ControlResult, RobotState, Setpoints

ROBOT = load_robot()
DRIVES = load_robot_file().drives
GAINS = drive_gains(ROBOT, DRIVES)
DT = 0.001


def tick(rng, q_spread=0.2, v_scale=1.0, a_scale=20.0, u_scale=25.0):
    state = RobotState(q=ROBOT.squat_configuration(), v=np.zeros(9))
    state.q[3:] += rng.uniform(-q_spread, q_spread, 6)
    state.v[:] = rng.uniform(-v_scale, v_scale, 9)
    result = ControlResult()
    result.torque[:] = rng.uniform(-u_scale, u_scale, 6)
    result.acceleration[:] = rng.uniform(-a_scale, a_scale, 9)
    return state, result


def test_gains_come_from_the_robot_file_by_joint_name():
    drives = [d.updated(kp=100.0 + 10.0 * ROBOT.joint_index(d.joint)) for d in reversed(DRIVES)]
    kp, kd = drive_gains(ROBOT, drives)
    assert kp.tolist() == [100.0, 110.0, 120.0, 130.0, 140.0, 150.0]
    assert kd.tolist() == [5.0] * 6


def test_setpoints_mode_reproduces_u_at_the_current_state():
    rng = np.random.default_rng(1)
    kp = np.array([200.0, 150.0, 300.0, 120.0, 250.0, 180.0])
    kd = np.array([5.0, 2.0, 8.0, 0.5, 4.0, 3.0])
    conv = SetpointConverter(ROBOT, (kp, kd), DT, SetpointConfig(mode="setpoints"))
    out = Setpoints()
    for _ in range(200):
        state, result = tick(rng)
        conv.convert(state, result, out)
        tau = drive_torque(conv.kp, conv.kd, out, state.q[3:], state.v[3:])
        assert np.allclose(tau, result.torque, atol=1e-9, rtol=0)
        assert np.all(out.torque_offset == 0.0)  # never both: no feed-forward in this mode
        assert np.allclose(out.velocity, state.v[3:] + result.acceleration[3:] * DT)
    assert conv.clamp_counts.sum() == 0


def test_feedforward_mode_reproduces_u_on_the_predicted_state():
    rng = np.random.default_rng(2)
    conv = SetpointConverter(ROBOT, GAINS, DT, SetpointConfig(mode="feedforward"))
    out = Setpoints()
    for _ in range(200):
        state, result = tick(rng)
        conv.convert(state, result, out)
        assert np.array_equal(out.torque_offset, result.torque)
        q, v, a = state.q[3:], state.v[3:], result.acceleration[3:]
        q_next = q + v * DT + 0.5 * a * DT**2
        v_next = v + a * DT
        # Along the QP's prediction the PD part vanishes and the drive applies exactly u*.
        tau = drive_torque(conv.kp, conv.kd, out, q_next, v_next)
        assert np.allclose(tau, result.torque, atol=1e-9, rtol=0)
        # At the current state the PD part adds K_p(q̇Δt + ½q̈Δt²) + K_d q̈Δt: small, and exactly that.
        tau_now = drive_torque(conv.kp, conv.kd, out, q, v)
        assert np.allclose(tau_now - result.torque, conv.kp * (v * DT + 0.5 * a * DT**2) + conv.kd * a * DT)
    assert conv.clamp_counts.sum() == 0


def test_position_clamps_are_counted_per_joint():
    conv = SetpointConverter(ROBOT, GAINS, DT)
    state = RobotState(q=ROBOT.squat_configuration(), v=np.zeros(9))
    lower, upper = ROBOT.limits.position_rad.T
    state.q[4] = lower[1] + 0.01  # left knee 10 mrad above its stop
    result = ControlResult()
    result.torque[1] = -20.0  # asks for q_d 0.1 rad beyond the stop
    out = Setpoints()
    for _ in range(3):
        conv.convert(state, result, out)
    assert out.position[1] == lower[1]
    assert conv.position_clamp_counts.tolist() == [0, 3, 0, 0, 0, 0]
    assert conv.velocity_clamp_counts.sum() == 0
    assert conv.clamp_counts.tolist() == [0, 3, 0, 0, 0, 0]
    # The clamped joint no longer gets u*; the others still do.
    tau = drive_torque(conv.kp, conv.kd, out, state.q[3:], state.v[3:])
    assert tau[1] > result.torque[1] + 1.0
    assert np.allclose(np.delete(tau, 1), np.delete(result.torque, 1), atol=1e-12)
    conv.reset_counts()
    assert conv.clamp_counts.sum() == 0


def test_velocity_clamp_is_counted_and_the_position_term_keeps_the_torque():
    conv = SetpointConverter(ROBOT, GAINS, DT)
    state = RobotState(q=ROBOT.squat_configuration(), v=np.zeros(9))
    vmax = ROBOT.limits.velocity_rad_s[3]
    state.v[6] = vmax - 0.01  # right hip near its velocity limit, accelerating beyond it
    result = ControlResult()
    result.acceleration[6] = 50.0
    result.torque[3] = 5.0
    out = Setpoints()
    conv.convert(state, result, out)
    assert out.velocity[3] == vmax
    assert conv.velocity_clamp_counts.tolist() == [0, 0, 0, 1, 0, 0]
    tau = drive_torque(conv.kp, conv.kd, out, state.q[3:], state.v[3:])
    assert np.allclose(tau, result.torque, atol=1e-12)


def test_feedforward_clamps_too():
    conv = SetpointConverter(ROBOT, GAINS, DT, SetpointConfig(mode="feedforward"))
    state = RobotState(q=ROBOT.squat_configuration(), v=np.zeros(9))
    state.q[8] = ROBOT.limits.position_rad[5, 1]
    state.v[8] = 1.0
    conv.convert(state, ControlResult(), out := Setpoints())
    assert out.position[5] == ROBOT.limits.position_rad[5, 1]
    assert conv.clamp_counts.tolist() == [0, 0, 0, 0, 0, 1]


def test_convert_fills_in_place():
    conv = SetpointConverter(ROBOT, GAINS, DT)
    out = Setpoints()
    arrays = (out.position, out.velocity, out.torque_offset)
    state, result = tick(np.random.default_rng(3))
    assert conv.convert(state, result, out) is out
    assert all(a is b for a, b in zip(arrays, (out.position, out.velocity, out.torque_offset)))


def test_config_and_gain_errors():
    assert SetpointConfig().mode == "setpoints"
    with pytest.raises(ValueError, match="setpoints"):
        SetpointConfig(mode="both")
    with pytest.raises(ValueError, match="no drive for joint.*right_knee"):
        drive_gains(ROBOT, [d for d in DRIVES if d.joint != "right_knee"])
    with pytest.raises(ValueError, match="K_p > 0"):
        SetpointConverter(ROBOT, (np.zeros(6), np.ones(6)), DT)
    with pytest.raises(ValueError, match="period"):
        SetpointConverter(ROBOT, GAINS, 0.0)
