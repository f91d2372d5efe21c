"""The robot file is read once and every package's typed config is built from it, overrides applied."""

import pytest

from amber_hil.config import AppConfigError, BusOverride, load_app_config


def test_defaults_and_overrides_reach_each_package():
    c = load_app_config(rate_hz=250, steps=3, terminal_constraints=True, bus=BusOverride("virtual"))
    assert c.rate_hz == 250.0 and c.period_s == pytest.approx(0.004)
    assert c.controller_config().control_period_s == pytest.approx(0.004)
    assert c.file.gait.n_steps == 3 and c.file.mpc.terminal_constraints is True
    assert c.controller_config().mpc.z0 == pytest.approx(0.657, abs=0.002)  # unset in the file: the squat's COM
    assert not hasattr(c, "raw") and not hasattr(c.robot, "raw")
    assert {ch.interface for ch in c.can.channels} == {"virtual"}
    assert [d.joint for d in c.can.drives] == list(c.robot.joint_names)
    assert c.loop.stale_budget_cycles >= 1


def test_the_packaged_file_is_not_modified_by_overrides():
    load_app_config(rate_hz=200, bus=BusOverride("virtual"))
    c = load_app_config()
    assert c.rate_hz == 1000.0 and {ch.interface for ch in c.can.channels} == {"socketcan"}


@pytest.mark.parametrize(
    "text, words",
    [
        ("[loop]\nstale_budget_cycles = 0\n", ("robot.toml", "stale_budget_cycles")),
        ("[limits]\ntorque_nm = -1\n", ("robot.toml", "torque_nm")),
        ("[smoothing]\nmax_jerk = 0\n", ("robot.toml", "max_jerk")),
        ("[setpoints]\nmode = 'both'\n", ("robot.toml", "mode")),
        ("[can]\nrate_hz = 'fast'\n", ("robot.toml", "rate_hz")),
        ("[[can.channels]]\nname = 'can0'\ninterface = 'pcan'\nbitrate = 1000000\n", ("robot.toml", "interface")),
        ("[can]\nrate_hz = '1000'\n", ("robot.toml", "rate_hz")),  # a string is not a number (strict)
        ("[controller]\npost_impact_com_velocity_zeroing = 'yes'\n", ("robot.toml", "zeroing")),
    ],
)
def test_one_bad_field_gives_one_error_naming_the_file_and_field(tmp_path, text, words):
    path = tmp_path / "robot.toml"
    path.write_text(text)
    with pytest.raises(AppConfigError) as exc:
        load_app_config(path)
    assert len(exc.value.lines) == 1, exc.value.lines
    for w in words:
        assert w in str(exc.value)


def test_overrides_are_typed_updates_validated_like_the_file():
    with pytest.raises(AppConfigError) as exc:
        load_app_config(steps=5000)
    assert exc.value.lines == [
        "command line: [gait] n_steps = 5000: must be an integer from 0 to 1000; steps to walk; "
        "the walk then stands in DS"
    ]
    with pytest.raises(AppConfigError, match=r"command line: \[can\] rate_hz = 0.0: must be a finite number > 0"):
        load_app_config(rate_hz=0)
    c = load_app_config(rate_hz=500)
    assert c.file.can.rate_hz == 500.0 and c.loop == load_app_config().loop


def test_a_zmp_margin_the_urdf_sole_cannot_hold_is_refused():
    # The rule is against the sole of the URDF the run loads (robot.sole), not against a number in the code.
    import dataclasses

    from amber_hil.robot import SoleGeometry

    app = load_app_config()
    small = dataclasses.replace(app, robot=dataclasses.replace(app.robot, sole=SoleGeometry(0.01, 0.005, 0.05)))
    with pytest.raises(AppConfigError) as exc:
        small.controller_config()
    assert exc.value.lines == [
        "amber3.toml: [gait] zmp_margin = 0.01: leaves no single-support region: must be "
        "< 0.0075 m (half the sole's length, from the URDF)"
    ]
    assert app.controller_config().gait.zmp_margin == 0.01


def test_a_layout_over_the_bus_budget_is_refused_at_load(tmp_path):
    # Classic CAN cannot carry three CiA 402 drives per channel at 1 kHz (docs/design.md §4).
    channels = "".join(
        f"[[can.channels]]\nname = 'can{i}'\ninterface = 'socketcan'\nfd = false\nbitrate = 1000000\n" for i in (0, 1)
    )
    path = tmp_path / "classic.toml"
    path.write_text("[can]\nrate_hz = 1000\nmax_load_pct = 70.0\n" + channels)
    with pytest.raises(AppConfigError, match="can0"):
        load_app_config(path)
    assert load_app_config(path, check_budget=False).can.channels[0].fd is False
