"""RES-CLF (eqs. 9, 12): the CARE, P_ε, the rate c₃/ε, V̇ under the ideal μ."""

import numpy as np
import pytest

from amber_hil.controller.clf import RapidClf


@pytest.mark.parametrize("n", [2, 5, 6])
def test_care_residual_is_zero(n):
    clf = RapidClf(n, epsilon=0.1)
    assert clf.care_residual() < 1e-10
    np.testing.assert_allclose(clf.P, clf.P.T, atol=1e-12)
    assert np.linalg.eigvalsh(clf.P).min() > 0


def test_rate_is_c3_over_epsilon_for_q_identity():
    clf = RapidClf(3, epsilon=0.1)
    assert clf.c3 == pytest.approx(1.0 / (1.0 + np.sqrt(3.0)), rel=1e-9)
    assert clf.rate == pytest.approx(clf.c3 / 0.1)


def test_p_epsilon_scaling():
    clf = RapidClf(2, epsilon=0.05)
    S = np.diag([20.0, 20.0, 1.0, 1.0])
    np.testing.assert_allclose(clf.P_eps, S @ clf.P @ S)


@pytest.mark.parametrize("eps", [0.02, 0.1, 0.3])
def test_v_decreases_at_the_commanded_rate_under_the_ideal_mu(eps):
    rng = np.random.default_rng(0)
    clf = RapidClf(5, epsilon=eps)
    for _ in range(50):
        y, dy = rng.normal(size=5), rng.normal(size=5)
        clf.evaluate(y, dy)
        mu = clf.optimal_mu()
        vdot = clf.LfV + clf.LgV @ mu
        assert vdot <= -clf.rate * clf.V + 1e-9 * clf.V
        # and V, LfV, LgV are what their definitions say
        eta = np.r_[y, dy]
        assert clf.V == pytest.approx(eta @ clf.P_eps @ eta)
        F, G = clf.F, clf.G
        assert clf.LfV == pytest.approx(eta @ (F.T @ clf.P_eps + clf.P_eps @ F) @ eta)
        np.testing.assert_allclose(clf.LgV, 2 * eta @ clf.P_eps @ G)


def test_integrated_v_follows_the_rate():
    """Simulate η̇ = Fη + Gμ with the ideal μ: V(t) ≤ V(0) e^{−γt}."""
    clf = RapidClf(2, epsilon=0.1)
    eta = np.array([0.02, -0.01, 0.1, 0.0])
    clf.evaluate(eta[:2], eta[2:])
    V0, dt = clf.V, 1e-4
    for k in range(1, 5001):
        mu = clf.optimal_mu()
        eta = eta + dt * (clf.F @ eta + clf.G @ mu)
        clf.evaluate(eta[:2], eta[2:])
        if k % 1000 == 0:
            assert clf.V <= V0 * np.exp(-clf.rate * k * dt) * 1.01


def test_zeroed_outputs_are_the_reduced_clf():
    big, small = RapidClf(5, epsilon=0.1), RapidClf(2, epsilon=0.1)
    y, dy = np.array([0.1, -0.2, 0, 0, 0]), np.array([0.3, 0.05, 0, 0, 0])
    big.evaluate(y, dy)
    small.evaluate(y[:2], dy[:2])
    assert big.V == pytest.approx(small.V)
    assert big.LfV == pytest.approx(small.LfV)
    np.testing.assert_allclose(big.LgV[:2], small.LgV)
    np.testing.assert_allclose(big.LgV[2:], 0.0)


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="epsilon"):
        RapidClf(2, epsilon=0.0)
    with pytest.raises(ValueError, match="Q weights"):
        RapidClf(2, epsilon=0.1, q_position=-1)
