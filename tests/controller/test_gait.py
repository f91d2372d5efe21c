"""controller.gait: the TABLE I schedule from the squat, its end in DS, and the three-domain horizon."""

from __future__ import annotations

import math

import numpy as np
import pytest

from amber_hil.config import load_robot
from amber_hil.controller.gait import DS, SS, GaitParams
from amber_hil.controller.gait import GaitSchedule as _GaitSchedule

SOLE = load_robot().sole  # the URDF's sole
SOLE_HEEL_M, SOLE_TOE_M = SOLE.heel_m, SOLE.toe_m


def GaitSchedule(params, **kw):  # noqa: N802 (the schedule on the robot's sole)
    return _GaitSchedule(params, heel=SOLE_HEEL_M, toe=SOLE_TOE_M, **kw)


N, DT = 30, 0.1


def test_table_one_defaults():
    p = GaitParams()
    assert (p.t_ss, p.t_ds, p.step_length, p.stride_height) == (2.0, 1.0, 0.10, 0.05)
    assert (p.t_ss + p.t_ds) / DT == pytest.approx(N)


def test_phase_sequence_alternates_and_ends_finished_in_ds():
    p = GaitParams(n_steps=5)
    g = GaitSchedule(p)
    assert g.t_end == pytest.approx(p.t_start_ds + 5 * p.t_ss + 4 * p.t_ds)
    assert g.n_phases == 11
    seen = []
    for t in np.arange(0.0, g.t_end + 5.0, 0.01):
        ph = g.phase(float(t))
        if not seen or seen[-1].index != ph.index:
            seen.append(ph)
        assert 0.0 <= ph.t_in_phase < ph.duration
        assert ph.finished == (t >= g.t_end - 1e-9)
    assert [s.domain for s in seen] == ["DS", "SS"] * 5 + ["DS"]
    assert [s.swing for s in seen if s.domain == "SS"] == ["left", "right", "left", "right", "left"]
    last = g.phase(g.t_end + 100.0)
    assert last.domain == "DS" and last.finished and math.isinf(last.duration)
    assert last.stance == ("left", "right") and last.swing is None
    assert not g.phase(g.t_end - 0.01).finished


def test_zero_steps_stands_in_ds():
    g = GaitSchedule(GaitParams(n_steps=0))
    ph = g.phase(50.0)
    assert ph.domain == "DS" and ph.finished and ph.left_x == ph.right_x == 0.0


def test_feet_advance_by_step_length_from_side_by_side():
    p = GaitParams(n_steps=6, step_length=0.12)
    g = GaitSchedule(p)
    first = g.phase(0.0)
    assert first.left_x == first.right_x == 0.0  # the squat: side by side at x = 0
    stance_x = []
    for k in range(6):
        t_mid = p.t_start_ds + k * (p.t_ss + p.t_ds) + 0.5 * p.t_ss
        ph = g.phase(t_mid)
        assert ph.domain == "SS" and ph.step_index == k + 1
        xs = ph.foot_x(ph.stance[0])
        assert ph.swing_target_x - xs == pytest.approx(p.step_length)
        assert ph.swing_start_x == ph.foot_x(ph.swing)
        stance_x.append(xs)
        after = g.phase(t_mid + 0.5 * p.t_ss + 0.5 * p.t_ds)  # the DS after it
        assert after.domain == "DS"
        assert after.foot_x(ph.swing) == pytest.approx(ph.swing_target_x)
        assert abs(after.left_x - after.right_x) == pytest.approx(p.step_length)
    np.testing.assert_allclose(np.diff(stance_x), p.step_length)
    end = g.phase(g.t_end + 1.0)
    assert max(end.left_x, end.right_x) == pytest.approx(6 * p.step_length)
    assert abs(end.left_x - end.right_x) == pytest.approx(p.step_length)  # documented: left apart


def expected_bounds(ph, margin):
    if ph.domain == "SS":
        xs = ph.foot_x(ph.stance[0])
        return xs - SOLE_HEEL_M + margin, xs + SOLE_TOE_M - margin
    rear, front = min(ph.left_x, ph.right_x), max(ph.left_x, ph.right_x)
    return rear - SOLE_HEEL_M + margin, front + SOLE_TOE_M - margin


def test_horizon_three_domains_sum_to_n_and_bounds_follow_each_sample_phase():
    p = GaitParams(n_steps=4)
    g = GaitSchedule(p)
    h = g.new_horizon(N, DT)
    for t in np.arange(0.0, g.t_end + 4.0, 0.0137):
        g.horizon(float(t), h)
        n1, n2, n3 = h.lengths
        assert n1 + n2 + n3 == N
        assert np.all(np.diff(h.domain) >= 0) and set(np.unique(h.domain)) <= {1, 2, 3}
        assert (np.count_nonzero(h.domain == 1), np.count_nonzero(h.domain == 2)) == (n1, n2)
        now = g.phase(float(t))
        for k in range(N):
            tk = t + (k + 1) * DT
            ph = g.phase(float(tk))
            assert h.support[k] == (SS if ph.domain == "SS" else DS)
            assert (h.a[k], h.b[k]) == pytest.approx(expected_bounds(ph, p.zmp_margin))
            assert h.a[k] < h.zmp_goal[k] < h.b[k]
            assert h.zmp_goal[k] == pytest.approx(g.zmp_goal(float(tk)))
            assert h.domain[k] == min(ph.index - now.index, 2) + 1


@pytest.mark.parametrize("t_in", [0.05, 0.55, 1.25, 1.95])
def test_steady_single_support_domain_lengths_match_paper_formula(t_in):
    p = GaitParams(n_steps=6)
    g = GaitSchedule(p)
    h = g.new_horizon(N, DT)
    t0 = p.t_start_ds + 2 * (p.t_ss + p.t_ds)  # start of SS 3: a steady phase
    g.horizon(t0 + t_in, h)
    # paper §III-D.2: N1,SS = (T_SS − t)/ΔT, N2,DS = T_DS/ΔT, N3,SS = t/ΔT (rounded to samples)
    assert h.lengths[0] == math.floor((p.t_ss - t_in) / DT)
    assert h.lengths[1] == round(p.t_ds / DT)
    assert h.lengths[2] == N - h.lengths[0] - h.lengths[1] == math.ceil(t_in / DT)
    assert np.all(h.support[: h.lengths[0]] == SS)
    assert np.all(h.support[h.lengths[0] : h.lengths[0] + h.lengths[1]] == DS)
    assert np.all(h.support[h.lengths[0] + h.lengths[1] :] == SS)
    # the third domain's stance sole is the next stance: shifted by one step length
    assert h.a[-1] - h.a[0] == pytest.approx(p.step_length)


def test_zmp_goal_is_continuous_inside_bounds_and_moves_forward():
    p = GaitParams(n_steps=4)
    g = GaitSchedule(p)
    ts = np.arange(0.0, g.t_end + 3.0, 0.001)
    goal = np.array([g.zmp_goal(float(t)) for t in ts])
    bounds = np.array([g.zmp_bounds(float(t)) for t in ts])
    assert np.abs(np.diff(goal)).max() < 2 * p.step_length * 0.001 / p.t_ds + 1e-9  # ramps, no jumps
    assert np.all(np.diff(goal) >= -1e-12)
    assert np.all((bounds[:, 0] < goal) & (goal < bounds[:, 1]))
    assert goal[-1] == pytest.approx(4 * p.step_length - p.step_length / 2 + (SOLE_TOE_M - SOLE_HEEL_M) / 2)


def test_bad_config_is_rejected_with_the_field_named():
    with pytest.raises(ValueError, match="t_swing"):
        GaitParams.model_validate({"t_swing": 1.0})
    with pytest.raises(ValueError, match="t_ss"):
        GaitParams(t_ss=-1.0)
    with pytest.raises(ValueError, match="n_steps"):
        GaitParams(n_steps=True)
    with pytest.raises(ValueError, match="n_steps"):
        GaitParams(n_steps=2.5)
    with pytest.raises(ValueError, match="first_swing"):
        GaitParams(first_swing="middle")
    with pytest.raises(ValueError, match="zmp_margin"):
        GaitParams(zmp_margin=0.2)
    with pytest.raises(ValueError, match="no single-support region"):
        _GaitSchedule(GaitParams(zmp_margin=0.05), heel=0.04, toe=0.05)
    assert GaitParams.model_validate({"n_steps": 30, "t_ss": 2.0}) == GaitParams(n_steps=30)
    g = GaitSchedule(GaitParams())
    with pytest.raises(ValueError, match="gait time must be >= 0"):
        g.phase(-0.1)
    with pytest.raises(ValueError, match="horizon needs"):
        g.new_horizon(0, 0.1)
