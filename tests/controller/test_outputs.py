"""Outputs of §III-C: Jacobians and drifts against finite differences, the swing polynomials, eq. (8)."""

import math

import numpy as np
import pytest

from amber_hil.config import load_robot
from amber_hil.controller.outputs import (
    N_UBAR,
    AffineDynamics,
    SwingProfile,
    SwingTrajectory,
    WalkingOutputs,
)
from amber_hil.robot import ModelTerms, compute_terms, constrained_dynamics

ROBOT = load_robot()
RNG = np.random.default_rng(3)


def state(rng=RNG):
    q = ROBOT.squat_configuration()
    q[2] += rng.uniform(-0.2, 0.2)
    q[3:] += rng.uniform(-0.3, 0.3, 6)
    return q, rng.uniform(-1.0, 1.0, 9)


def outputs_at(q, v, side="left", com_x=True, t=0.7):
    data, terms = ROBOT.new_data(), ModelTerms.empty(ROBOT)
    compute_terms(ROBOT, data, q, v, terms)
    swing = SwingTrajectory(SwingProfile())
    swing.start(-0.05, 0.0, 0.1, 2.0)
    swing.evaluate(t)
    out = WalkingOutputs(ROBOT, z0=0.64, com_x_output=com_x)
    out.com_x_desired[:] = (0.01, 0.02, 0.3)
    out.evaluate(terms, q, v, side, swing)
    return out, terms, swing


@pytest.mark.parametrize("side", ["left", "right"])
def test_output_jacobian_matches_finite_differences(side):
    q, v = state()
    out, _, _ = outputs_at(q, v, side)
    h = 1e-6
    J_fd = np.zeros_like(out.J)
    for i in range(9):
        e = np.zeros(9)
        e[i] = h
        a, _, _ = outputs_at(q + e, v, side)
        b, _, _ = outputs_at(q - e, v, side)
        J_fd[:, i] = (a.y - b.y) / (2 * h)
    np.testing.assert_allclose(out.J, J_fd, atol=1e-6)


@pytest.mark.parametrize("side", ["left", "right"])
def test_output_drift_is_jdot_qdot(side):
    q, v = state()
    out, _, _ = outputs_at(q, v, side)
    h = 1e-6
    a, _, _ = outputs_at(q + h * v, v, side)
    b, _, _ = outputs_at(q - h * v, v, side)
    np.testing.assert_allclose(out.drift, (a.J - b.J) @ v / (2 * h), atol=1e-5)


def test_output_velocity_is_jacobian_times_v_minus_desired():
    q, v = state()
    out, _, swing = outputs_at(q, v)
    desired = np.r_[0.02, 0.0, 0.0, swing.vel]
    np.testing.assert_allclose(out.dy, out.J @ v - desired, atol=1e-12)


def test_double_support_zeroes_the_swing_rows():
    q, v = state()
    out, _, _ = outputs_at(q, v, side=None, com_x=False)
    assert out.n == 5
    assert out.active.tolist() == [True, True, False, False, False]
    assert not out.J[2:].any() and not out.y[2:].any() and not out.dy[2:].any()


def test_swing_polynomial_boundaries_and_peak():
    profile = SwingProfile(stride_height=0.05, touchdown_depth=0.003, x_fraction=0.8)
    swing = SwingTrajectory(profile)
    swing.start(-0.1, 0.0, 0.1, 2.0)
    swing.evaluate(1.6)
    assert swing.pos[0] == pytest.approx(0.1) and swing.vel[0] == pytest.approx(0.0, abs=1e-12)
    for t in (0.0, 2.0):
        swing.evaluate(t)
        np.testing.assert_allclose(swing.vel, 0.0, atol=1e-12)
        np.testing.assert_allclose(swing.acc, 0.0, atol=1e-12)
    swing.evaluate(0.0)
    np.testing.assert_allclose(swing.pos, [-0.1, 0.0, 0.0], atol=1e-12)
    swing.evaluate(2.0)
    np.testing.assert_allclose(swing.pos, [0.1, -0.003, 0.0], atol=1e-12)
    swing.evaluate(1.0)
    assert swing.pos[1] == pytest.approx(0.05 - 0.0015, abs=1e-12)
    # derivatives are consistent with the positions
    h = 1e-5
    for t in (0.3, 1.1, 1.5, 1.7):
        swing.evaluate(t + h)
        p1, v1 = swing.pos.copy(), swing.vel.copy()
        swing.evaluate(t - h)
        p0, v0 = swing.pos.copy(), swing.vel.copy()
        swing.evaluate(t)
        np.testing.assert_allclose(swing.vel, (p1 - p0) / (2 * h), atol=1e-7)
        np.testing.assert_allclose(swing.acc, (v1 - v0) / (2 * h), atol=1e-5)


def test_a_late_swing_foot_goes_on_down_to_find_the_ground():
    """Past T_SS the foot is not down (the ground is lower than planned): z goes on down from the
    polynomial's end at search_velocity, to search_depth below the ground, then holds. Without a search
    velocity it holds at the end (the behaviour that left the foot 19 mm above a -2 cm step)."""
    profile = SwingProfile(
        stride_height=0.05, touchdown_depth=0.003, x_fraction=0.8, search_velocity=0.05, search_depth=0.04
    )
    swing = SwingTrajectory(profile)
    swing.start(-0.1, 0.0, 0.1, 2.0)
    swing.evaluate(2.2)  # 0.2 s late: 10 mm further down, still descending
    np.testing.assert_allclose(swing.pos, [0.1, -0.013, 0.0], atol=1e-12)
    assert swing.vel[1] == pytest.approx(-0.05) and swing.acc[1] == 0.0
    for t in (2.0 + 0.037 / 0.05 + 0.01, math.inf):  # past the depth: held 40 mm below the ground
        swing.evaluate(t)
        assert swing.pos[1] == pytest.approx(-0.04) and swing.vel[1] == 0.0
    waiting = SwingTrajectory(SwingProfile(touchdown_depth=0.003))
    waiting.start(-0.1, 0.0, 0.1, 2.0)
    waiting.evaluate(2.5)
    assert waiting.pos[1] == pytest.approx(-0.003) and waiting.vel[1] == pytest.approx(0.0, abs=1e-12)


def test_output_acceleration_is_affine_in_ubar():
    """ÿ from constrained dynamics equals A ū + L_f²y with ū = (u, F) of that solution (eq. 8)."""
    q, v = state()
    out, terms, _ = outputs_at(q, v)
    dyn = AffineDynamics(ROBOT)
    dyn.update(terms)
    out.affine(dyn)
    tau = RNG.uniform(-20, 20, 6)
    qdd, F = constrained_dynamics(ROBOT, ROBOT.new_data(), q, v, tau, terms, ["right"])
    ubar = np.zeros(N_UBAR)
    ubar[:6] = tau
    ubar[9:12] = F
    np.testing.assert_allclose(dyn.M_bar @ ubar - dyn.M_h, qdd, atol=1e-9)
    ydd = out.J @ qdd + out.drift - out.ydd_d
    np.testing.assert_allclose(out.A @ ubar + out.Lf2, ydd, atol=1e-8)
