"""[gait], [mpc], [smoothing], [controller]: the walk's ranges are ops' `set` ranges; the tables' own rules."""

import pytest
from robot_files import problems

from amber_hil.ops.commands import GAIT_PARAMETERS, CommandError, check_parameters
from amber_hil.schema.controller import GAIT_SET_FIELDS, GaitParams, MpcParams, SmoothingConfig


@pytest.mark.parametrize("name", GAIT_SET_FIELDS)
def test_the_file_and_ops_accept_the_same_gait_values(doc, name):
    rng = GAIT_PARAMETERS[name]
    step = 1 if rng.integer else 1e-6
    for value, ok in ((rng.low, True), (rng.high, True), (rng.low - step, False), (rng.high + step, False)):
        doc["gait"] = {name: value}
        assert (problems(doc) == []) is ok, (name, value)
        if ok:
            assert check_parameters({name: value}) == {name: value}
        else:
            with pytest.raises(CommandError, match="out of range"):
                check_parameters({name: value})


def test_a_gait_set_is_validated_like_the_file():
    g = GaitParams()
    assert g.updated(step_length=0.15).step_length == 0.15 and g.step_length == 0.10
    with pytest.raises(ValueError, match="less than or equal to 4"):
        g.updated(t_ss=9.0)
    with pytest.raises(ValueError):
        GaitParams(n_steps=2.5)
    with pytest.raises(ValueError):
        GaitParams(first_swing="middle")


def test_mpc_bridge_sample_within_the_sample_time(doc):
    doc["mpc"] = {"bridge_lead": 0.5}
    assert problems(doc) == ["robot.toml: [mpc] bridge_lead = 0.5: must be <= dt = 0.1 s"]
    assert MpcParams(z0=0.65).omega == pytest.approx((9.81 / 0.65) ** 0.5)
    with pytest.raises(ValueError, match="z0 is unset"):
        _ = MpcParams().omega


def test_smoothing_limit_is_one_number_or_six(doc):
    assert SmoothingConfig(max_velocity=3).max_velocity == (3.0,) * 6
    assert SmoothingConfig(max_jerk=[1, 2, 3, 4, 5, 6]).max_jerk == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    doc["smoothing"] = {"max_velocity": [1, 2]}
    lines = problems(doc)
    assert len(lines) == 1 and lines[0].startswith(
        "robot.toml: [smoothing] max_velocity = [1, 2]: must be a finite "
        "number > 0 or a list of 6, each a finite number > 0"
    )
    doc["smoothing"] = {"max_jerk": 0}
    assert len(problems(doc)) == 1  # one line, not one per joint


def test_controller_solver_and_period_not_a_key(doc):
    doc["controller"] = {"solver": "gurobi", "control_period_s": 0.002}
    lines = problems(doc)
    assert 'robot.toml: [controller] solver = "gurobi": must be one of "osqp", "daqp"' in lines[0]
    # the period is 1 / [can] rate_hz, not a key
    assert lines[1].startswith("robot.toml: [controller] control_period_s: unknown field")
