"""A joint (or the IMU's pitch) whose frame is lost is carried forward at its last rate, not frozen."""

import numpy as np
import pytest

from amber_hil.loop.stale_joints import StaleImuPredictor, StaleJointPredictor

DT = 1e-3


def test_a_lost_frame_is_predicted_at_the_last_velocity_and_replaced_by_the_next_frame():
    p = StaleJointPredictor(2, DT)
    v = np.array([0.5, -1.0])  # rad/s: a swing leg
    q = np.array([0.1, 0.2])
    all_fresh = np.ones(2, dtype=bool)
    p.update(q, v, all_fresh)
    p.update(q + v * DT, v, all_fresh)
    # drive 1's frame lost for 3 cycles; what the master still holds for it is the old angle
    stale_q = q + v * DT
    for k in range(2, 5):
        true_q = q + v * DT * k
        p.update(np.array([true_q[0], stale_q[1]]), v, np.array([True, False]))
        assert p.predicted.tolist() == [False, True]
        np.testing.assert_allclose(p.position, true_q, atol=1e-12)  # constant velocity: exact
    assert p.predicted_count == 3
    p.update(q + v * DT * 5, v, all_fresh)
    np.testing.assert_allclose(p.position, q + v * DT * 5, atol=1e-12)
    assert not p.predicted.any()


def test_the_prediction_error_of_a_decelerating_joint_stays_within_a_drive_quantum_over_a_few_cycles():
    """A joint braking at 20 rad/s² (a hard swing stop): 3 lost cycles cost 0.09 mrad with the
    prediction and 3 mrad frozen."""
    p = StaleJointPredictor(1, DT)
    a = -20.0
    qs = [0.5 * a * (k * DT) ** 2 + 1.0 * k * DT for k in range(10)]
    vs = [1.0 + a * k * DT for k in range(10)]
    fresh = np.ones(1, dtype=bool)
    for k in range(5):
        p.update(np.array([qs[k]]), np.array([vs[k]]), fresh)
    for _ in range(5, 8):
        p.update(np.array([qs[4]]), np.array([vs[4]]), ~fresh)
    err_predicted = abs(p.position[0] - qs[7])
    err_frozen = abs(qs[4] - qs[7])
    assert err_predicted < 1e-4 < 2e-3 < err_frozen


def test_before_the_first_complete_cycle_nothing_is_predicted():
    p = StaleJointPredictor(2, DT)
    p.update(np.array([1.0, 0.0]), np.array([5.0, 5.0]), np.array([True, False]))
    p.update(np.array([1.0, 2.0]), np.array([5.0, 5.0]), np.array([True, False]))
    assert p.position.tolist() == [1.0, 2.0] and p.predicted_count == 0


def test_a_lost_imu_frame_carries_the_pitch_forward_at_its_rate():
    """The torso pitching at 0.4 rad/s: three lost IMU frames cost 1.2 mrad frozen, nothing predicted;
    before the first frame nothing is predicted."""
    p = StaleImuPredictor(DT)
    p.update(0.0, 0.0, False)
    assert (p.pitch, p.predicted_count) == (0.0, 0)
    rate = 0.4
    p.update(0.01, rate, True)
    for k in range(1, 4):
        p.update(0.01, rate, False)  # what the master still holds: the last frame
        assert p.pitch == pytest.approx(0.01 + rate * DT * k, abs=1e-15)
    assert p.predicted_count == 3 and p.rate == rate
    p.update(0.0125, rate, True)
    assert p.pitch == 0.0125
