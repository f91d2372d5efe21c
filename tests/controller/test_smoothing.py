"""Ruckig setpoint filter: limits respected, converges to a reachable target, switchable, validated."""

import numpy as np
import pytest
import ruckig

from controller.smoothing import SetpointSmoother, SmoothingConfig, SmoothingConfigError, SmoothingError
from controller.types import Setpoints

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
    "table, message",
    [
        ({"max_jerk": 0}, r"max_jerk must be a finite number > 0 rad/s\^3"),
        ({"max_acceleration": -5.0}, "max_acceleration must be"),
        ({"max_velocity": [1, 2, 3]}, "list of 6"),
        ({"max_velocity": float("inf")}, "max_velocity must be a finite number"),
        ({"max_velocity": True}, "max_velocity"),
        ({"enabled": "yes"}, "enabled must be true or false"),
        ({"jerk": 1.0}, "unknown field.*jerk.*allowed: enabled, max_velocity"),
    ],
)
def test_invalid_config_is_rejected_with_the_field_named(table, message):
    with pytest.raises(SmoothingConfigError, match=message):
        SmoothingConfig.from_toml(table)


def test_config_from_toml():
    cfg = SmoothingConfig.from_toml({"enabled": False, "max_velocity": [1, 2, 3, 4, 5, 6], "max_jerk": 1000})
    assert not cfg.enabled
    assert cfg.max_velocity == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    assert cfg.max_jerk == (1000.0,) * 6
    assert SmoothingConfig.from_toml(None) == SmoothingConfig()
    with pytest.raises(SmoothingConfigError, match="period"):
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
