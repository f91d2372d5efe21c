"""`amber-hil bench robustness`: its options are checked before anything walks (bad input: a clear error)."""

from __future__ import annotations

import argparse

import pytest

from amber_hil.bench import add_common_arguments, robustness


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_common_arguments(parser)
    robustness.add_arguments(parser.add_argument_group("robustness"))
    return parser.parse_args(list(argv))


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--robustness-cases", "nominal,bogus"], "no case bogus; cases: nominal, mass_x0.9"),
        (["--jobs", "0"], "--jobs must be >= 1"),
        (["--jobs", "2", "--cluster", "tcp://h:1"], "--jobs is for local processes"),
        (["--robustness-steps", "0"], "--robustness-steps must be 1..100"),
        (["--robustness-bisect", "-1"], "--robustness-bisect must be 0..20"),
        (["--robustness-controllers", "unified,hold"], "--robustness-controllers: hold; walking controllers"),
        (["--doc", "no/such/file.md"], "--doc no/such/file.md: no such file"),
    ],
)
def test_bad_options_are_refused_before_any_walk(argv, message):
    with pytest.raises(robustness.RobustnessArgumentError, match=message.replace(".", r"\.")):
        robustness.run(_args(*argv))


def test_the_short_and_the_prefixed_option_names_are_the_same():
    a, b = (
        _args("--jobs", "3", "--cluster", "tcp://x:1"),
        _args("--robustness-jobs", "3", "--robustness-cluster", "tcp://x:1"),
    )
    assert (a.robustness_jobs, a.robustness_cluster) == (b.robustness_jobs, b.robustness_cluster) == (3, "tcp://x:1")


def test_quick_selects_the_quick_subset_and_cases_a_given_list(tmp_path):
    assert [c.key for c in robustness._selected(_args("--quick"))] == [
        c.key for c in robustness._selected(_args()) if c.quick
    ]
    assert [c.key for c in robustness._selected(_args("--robustness-cases", "rate_250,nominal"))] == [
        "rate_250",
        "nominal",
    ]
    robustness._write_plants(robustness._selected(_args("--robustness-cases", "imu_bias")), tmp_path / "p")
    assert "imu_pitch_bias_rad = 0.01" in (tmp_path / "p" / "imu_bias.toml").read_text()


def test_a_module_with_its_own_text_is_printed_by_it_and_not_in_the_generic_table(capsys):
    import types

    from amber_hil.bench import machine, print_results

    own = types.SimpleNamespace(format_result=lambda r: f"OWN TABLE {r['x/y/z']}")
    plain = types.SimpleNamespace()
    print_results({"plain": {"tick_us_p50": 3.0}, "own": {"x/y/z": 7}}, {"plain": plain, "own": own}, machine())
    out = capsys.readouterr().out
    assert "tick" in out and "OWN TABLE 7" in out and "x/y/z" not in out


def test_the_unification_suite_selects_its_cases_and_quick_its_torque_limit_row():
    from amber_hil.campaign.runner import robot_table

    every = robustness._selected(_args("--robustness-suite", "unification"))
    keys = [c.key for c in every]
    assert keys[0] == "nominal" and {"torque_20", "mass_x1.2", "step_0.15"} <= set(keys)
    assert [c.key for c in robustness._selected(_args("--robustness-suite", "unification", "--quick"))] == ["torque_20"]
    by_key = {c.key: c for c in every}
    assert robot_table(by_key["torque_20"]) == {"limits": {"torque_nm": 20.0}}
    assert robot_table(by_key["step_0.18"]) == {"gait": {"step_length": 0.18}}
    assert robot_table(by_key["nominal"]) == {}
    with pytest.raises(robustness.RobustnessArgumentError, match="no case push_DS_fwd"):
        robustness.run(_args("--robustness-suite", "unification", "--robustness-cases", "push_DS_fwd"))


@pytest.mark.slow
def test_a_robot_file_change_reaches_the_loop_and_the_drives():
    from amber_hil.campaign.cases import unification_table
    from amber_hil.campaign.runner import Job, run_job

    case = next(c for c in unification_table() if c.key == "torque_20")
    summary = run_job(Job(case, "unified", 1, duration_s=2.0)).summary
    assert summary["torque_limit_nm"] == 20.0
    assert 5.0 < summary["torque_max_nm"] <= 20.5  # the loop commanded within the new limit
