"""The output disturbance observer on a plant whose acceleration the model gets wrong by a constant."""

import numpy as np
import pytest

from amber_hil.controller.disturbance import OutputDisturbanceObserver

DT = 1e-3


def run(obs, d_true, ticks, kp=400.0, kd=40.0, rows=None, contact_change_every=0):
    """ÿ = A u + Lf2 + d with A = 1, Lf2 = 0; the controller asks for ÿ = −kp y − kd ẏ using Lf2 + d̂."""
    n = len(d_true)
    y, dy = np.full(n, 0.01), np.zeros(n)
    rows = np.ones(n, dtype=bool) if rows is None else rows
    A = np.eye(n)
    for k in range(ticks):
        obs.update(dy, rows, contact_change_every > 0 and k % contact_change_every == 0)
        lf2 = np.zeros(n)
        obs.correct(lf2)
        u = -kp * y - kd * dy - lf2  # the QP's choice: μ = A u + Lf2 + d̂ = −kp y − kd ẏ
        obs.predict(A, u, np.zeros(n), rows)
        ydd = u + d_true
        dy = dy + DT * ydd
        y = y + DT * dy
    return y


def test_a_constant_model_error_is_estimated_and_the_steady_output_error_vanishes():
    d = np.array([-0.98, 0.3])  # e.g. 10 % of g on the COM height row
    without = run(OutputDisturbanceObserver(2, DT, 0.0, 5.0), d, 3000)
    obs = OutputDisturbanceObserver(2, DT, 0.05, 5.0)
    with_obs = run(obs, d, 3000)
    assert np.allclose(without, d / 400.0, rtol=0.01)  # PD alone: y = d / kp
    assert np.allclose(obs.estimate, d, atol=1e-3)
    assert np.all(np.abs(with_obs) < 1e-5)


def test_the_estimate_is_capped():
    obs = OutputDisturbanceObserver(1, DT, 0.05, 0.5)
    run(obs, np.array([2.0]), 2000)
    assert obs.estimate[0] == pytest.approx(0.5)


def test_rows_that_may_not_learn_hold_no_estimate():
    obs = OutputDisturbanceObserver(2, DT, 0.05, 5.0)
    run(obs, np.array([1.0, 1.0]), 1000, rows=np.array([True, False]))
    assert obs.estimate[0] == pytest.approx(1.0, abs=1e-3) and obs.estimate[1] == 0.0


def test_a_contact_change_is_not_learnt():
    """The tick after a contact change compares ẏ across an impact: that tick is skipped."""
    obs = OutputDisturbanceObserver(1, DT, 0.05, 5.0)
    obs.update(np.zeros(1), np.ones(1, bool), False)
    obs.predict(np.eye(1), np.zeros(1), np.zeros(1), np.ones(1, bool))
    obs.update(np.array([0.5]), np.ones(1, bool), True)  # a 0.5 m/s jump in one tick: an impact
    assert obs.estimate[0] == 0.0
    obs.predict(np.eye(1), np.zeros(1), np.zeros(1), np.ones(1, bool))
    obs.update(np.array([0.5]), np.ones(1, bool), False)  # no change of ẏ next tick: nothing to learn
    assert obs.estimate[0] == 0.0


def test_off_means_off():
    obs = OutputDisturbanceObserver(1, DT, 0.0, 5.0)
    lf2 = np.array([0.25])
    run(obs, np.array([1.0]), 100)
    obs.correct(lf2)
    assert not obs.enabled and lf2[0] == 0.25 and obs.estimate[0] == 0.0
