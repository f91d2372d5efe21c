"""Ruckig setpoint filter: limits respected, converges to a reachable target, switchable, validated."""

import numpy as np
import pytest
import ruckig

from amber_hil.controller.smoothing import SetpointSmoother, SmoothingConfig, SmoothingError
from amber_hil.controller.types import Setpoints

DT = 0.001


def run(smoother, targets_p, targets_v):
    """Filter a stream; returns the filtered positions and velocities (n, 6)."""
    n = len(targets_p)
    pos, vel = np.zeros((n, 6)), np.zeros((n, 6))
    sp = Setpoints()
    for k in range(n):
        sp.position[:] = targets_p[k]
        sp.velocity[:] = targets_v[k]
        smoother.filter(sp)
        pos[k], vel[k] = sp.position, sp.velocity
    return pos, vel


def test_a_step_is_smoothed_within_velocity_acceleration_and_jerk_limits():
    cfg = SmoothingConfig(max_velocity=2.0, max_acceleration=[50.0, 50.0, 50.0, 20.0, 20.0, 20.0], max_jerk=5000.0)
    f = SetpointSmoother(cfg, DT)
    f.reset(np.zeros(6), np.zeros(6))
    target = np.array([0.3, -0.2, 0.1, 0.3, -0.2, 0.1])
    pos, vel = run(f, np.tile(target, (1500, 1)), np.zeros((1500, 6)))
    # The position stream as the drives see it, sampled every period, with its finite differences.
    p = np.vstack([np.zeros(6), pos])
    v = np.diff(p, axis=0) / DT
    acc = np.diff(v, axis=0) / DT
    jerk = np.diff(acc, axis=0) / DT
    amax = np.array(cfg.max_acceleration)
    assert np.all(np.abs(v) <= 2.0 + 1e-9)
    assert np.all(np.abs(acc) <= amax * (1 + 1e-6) + 1e-6)
    assert np.all(np.abs(jerk) <= 5000.0 * (1 + 1e-6) + 1e-3)
    assert np.abs(pos[0] - target).min() > 0.09  # it did not jump to the target
    assert np.allclose(pos[-1], target, atol=1e-9)
    assert np.all(vel == 0.0)  # the velocity setpoint is passed on (here within its limit)
    assert f.updates == 1500 and f.failures == 0


def test_a_smooth_reachable_stream_is_tracked_closely():
    """A 0.2 rad, 0.5 Hz swing, well inside the limits: the filter, started one period before the first
    target, stays within 2 mrad of it, 0.5 mrad RMS (0.4 and 0.1 N·m at K_p = 200). Its target velocity
    is the stream's backward difference, half a period late, hence not exact."""
    f = SetpointSmoother(SmoothingConfig(), DT)
    t = np.arange(3001) * DT
    w = 2 * np.pi * 0.5
    p = 0.2 * np.sin(w * t)[:, None] * np.ones(6)
    v = 0.2 * w * np.cos(w * t)[:, None] * np.ones(6)
    f.reset(p[0], v[0])
    pos, vel = run(f, p[1:], v[1:])
    assert np.abs(pos - p[1:]).max() < 2e-3
    assert np.sqrt(np.mean((pos - p[1:]) ** 2)) < 5e-4
    assert np.array_equal(vel, v[1:])
    assert f.failures == 0


def test_a_stream_whose_velocity_is_not_its_derivative_is_not_distorted():
    """Mode "setpoints": q_d = q + u*/K_p moves with u̇*/K_p, q̇_d does not. The filter follows the q_d
    stream as a trajectory and passes q̇_d on, so neither channel is bent toward the other."""
    f = SetpointSmoother(SmoothingConfig(), DT)
    t = np.arange(2001) * DT
    p = (0.1 * np.sin(2 * np.pi * t) + 0.05 * np.sin(2 * np.pi * 1.5 * t))[:, None] * np.ones(6)
    v = np.zeros_like(p)  # the velocity channel, deliberately not the derivative of p
    f.reset(p[0], np.full(6, 0.1 * 2 * np.pi + 0.05 * 3 * np.pi))  # the filter starts moving with p
    pos, vel = run(f, p[1:], v[1:])
    assert np.abs(pos - p[1:]).max() < 2e-3
    assert np.all(vel == 0.0)


def test_disabled_is_a_pass_through():
    f = SetpointSmoother(SmoothingConfig(enabled=False), DT)
    sp = Setpoints(np.full(6, 0.5), np.full(6, 9.0), np.full(6, 1.0))
    assert f.filter(sp) is sp
    assert sp.position.tolist() == [0.5] * 6 and sp.velocity.tolist() == [9.0] * 6
    assert f.updates == 0


def test_filter_in_place_and_velocity_clipped_and_counted():
    f = SetpointSmoother(SmoothingConfig(max_velocity=1.0), DT)
    f.reset(np.zeros(6), np.zeros(6))
    sp = Setpoints()
    arrays = (sp.position, sp.velocity)
    sp.velocity[:] = [0.0, 3.0, -3.0, 0.5, 0.0, 0.0]
    sp.torque_offset[:] = 7.0
    assert f.filter(sp) is sp
    assert sp.position is arrays[0] and sp.velocity is arrays[1]
    assert sp.velocity.tolist() == [0.0, 1.0, -1.0, 0.5, 0.0, 0.0]
    assert f.velocity_clip_counts.tolist() == [0, 1, 1, 0, 0, 0]
    assert np.all(sp.torque_offset == 7.0)


def test_filter_before_reset_is_an_error():
    f = SetpointSmoother(SmoothingConfig(), DT)
    with pytest.raises(SmoothingError, match=r"reset\(q, v\)"):
        f.filter(Setpoints())


@pytest.mark.parametrize(
    "table, field",
    [
        ({"max_jerk": 0}, "max_jerk"),
        ({"max_acceleration": -5.0}, "max_acceleration"),
        ({"max_velocity": [1, 2, 3]}, "max_velocity"),
        ({"max_velocity": float("inf")}, "max_velocity"),
        ({"max_velocity": True}, "max_velocity"),
        ({"enabled": "yes"}, "enabled"),
        ({"jerk": 1.0}, "jerk"),
    ],
)
def test_invalid_config_is_rejected_with_the_field_named(table, field):
    with pytest.raises(ValueError, match=field):
        SmoothingConfig.model_validate(table)


def test_config_from_a_table():
    cfg = SmoothingConfig.model_validate({"enabled": False, "max_velocity": [1, 2, 3, 4, 5, 6], "max_jerk": 1000})
    assert not cfg.enabled
    assert cfg.max_velocity == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    assert cfg.max_jerk == (1000.0,) * 6
    assert SmoothingConfig.model_validate({}) == SmoothingConfig()
    with pytest.raises(ValueError, match="period"):
        SetpointSmoother(cfg, 0.0)


class _FailingRuckig:
    def update(self, inp, out):
        raise ruckig.RuckigError("[ruckig] error in step 1")


def test_a_ruckig_calculation_failure_falls_back_to_a_counted_rate_limit():
    cfg = SmoothingConfig(max_velocity=2.0, max_acceleration=100.0)
    f = SetpointSmoother(cfg, DT)
    f.reset(np.zeros(6), np.zeros(6))
    f._ruckig = _FailingRuckig()
    sp = Setpoints(np.full(6, 0.5), np.full(6, 1.0), np.zeros(6))
    f.filter(sp)
    assert f.failures == 1
    # One acceleration-limited step from rest: velocity 100·Δt, position 100·Δt².
    assert np.allclose(sp.position, 100.0 * DT * DT)
    assert np.allclose(sp.velocity, 1.0)
    sp.position[:], sp.velocity[:] = 0.5, 1.0
    f.filter(sp)
    assert f.failures == 2
    assert np.allclose(sp.position, 3 * 100.0 * DT * DT)


def test_a_stream_inside_the_limits_goes_out_unchanged():
    """Bit for bit, also with encoder-count jitter on it (1 count ≈ 2.6e-5 rad) when the jerk limit
    admits it: the filter only acts on a stream that breaks a limit."""
    cfg = SmoothingConfig(max_velocity=200.0, max_acceleration=2.0e5, max_jerk=1.0e9)
    f = SetpointSmoother(cfg, DT)
    t = np.arange(2001) * DT
    rng = np.random.default_rng(3)
    p = 0.2 * np.sin(2 * np.pi * t)[:, None] * np.ones(6) + rng.integers(-1, 2, (len(t), 6)) * 2.6e-5
    f.reset(p[0], np.zeros(6))
    pos, _ = run(f, p[1:], np.zeros((2000, 6)))
    assert np.array_equal(pos, p[1:])
    assert f.passed == f.updates == 2000 and f.failures == 0


def test_a_jump_beyond_the_limits_is_replanned_then_the_stream_passes_again():
    cfg = SmoothingConfig(max_velocity=2.0, max_acceleration=100.0, max_jerk=1.0e4)
    f = SetpointSmoother(cfg, DT)
    f.reset(np.zeros(6), np.zeros(6))
    stream = np.zeros((1000, 6))
    stream[10:] = 0.05  # a 0.05 rad step: 50 rad/s in one period
    pos, _ = run(f, stream, np.zeros((1000, 6)))
    assert np.array_equal(pos[:10], stream[:10])  # passed while inside the limits
    assert 0.0 < pos[10, 0] < 0.001  # not the jump
    v = np.diff(np.vstack([np.zeros(6), pos]), axis=0) / DT
    assert np.all(np.abs(v) <= 2.0 + 1e-9)
    assert np.allclose(pos[-1], 0.05, atol=1e-12)
    assert f.passed >= 10 and f.passed < f.updates


def test_the_robot_file_limits_admit_the_touchdown_torque_step():
    """Mode "setpoints": a 24 N·m step of u* at K_p = 200 is a 0.12 rad step of q_d in one period;
    the robot file's [smoothing] passes it (the package defaults ramp it, which fails the walk)."""
    from amber_hil.config import load_robot_file

    step = np.zeros((3, 6))
    step[1:, 1] = 24.0 / 200.0
    robot_file = load_robot_file().smoothing
    for cfg, unchanged in ((robot_file, True), (SmoothingConfig(), False)):
        f = SetpointSmoother(cfg, DT)
        f.reset(np.zeros(6), np.zeros(6))
        pos, _ = run(f, step, np.zeros((3, 6)))
        assert np.array_equal(pos, step) is unchanged
