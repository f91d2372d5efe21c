"""The `sim` / `run` argument surface: every flag, each bad value named."""

from pathlib import Path

import pytest

from amber_hil.cli import build_parser, main
from amber_hil.cli.sim import options_from_args
from amber_hil.loop.options import GroundStep, Push
from amber_hil.loop.settings import LoopSettings, rt_settings


def parse(*argv):
    args = build_parser().parse_args(["sim", *argv])
    return options_from_args(args, plant=True)


def test_defaults_are_the_main_job():
    o = parse()
    assert (o.bus, o.steps, o.controller, o.mode, o.seed) == ("auto", 10, "unified", "lockstep", 0)
    assert o.terminal_constraints is None and o.rate_hz is None and not o.disturbances.any
    assert o.steps_requested == 10 and o.plant


def test_every_flag_is_parsed(tmp_path):
    cfg = tmp_path / "robot.toml"
    cfg.write_text("")
    o = parse(
        "--bus",
        "virtual",
        "--steps",
        "4",
        "--duration",
        "30",
        "--controller",
        "sequential",
        "--terminal-constraints",
        "--mode",
        "realtime",
        "--rate",
        "250",
        "--config",
        str(cfg),
        "--seed",
        "3",
        "--push",
        "2.5,-8",
        "--mass-scale",
        "1.2",
        "--frame-loss",
        "0.01",
        "--sensor-noise",
        "2",
        "--ground-step",
        "0.35,0.02",
        "--delay",
        "2",
        "--inertia-scale",
        "0.8",
        "--imu-bias",
        "-0.01",
        "--rrd",
        str(tmp_path / "a.rrd"),
        "--spawn",
        "--candump",
        str(tmp_path / "c.log"),
        "--summary",
        str(tmp_path / "s.json"),
    )
    assert (o.bus, o.steps, o.duration_s, o.controller, o.terminal_constraints) == (
        "virtual",
        4,
        30.0,
        "sequential",
        True,
    )
    assert (o.mode, o.rate_hz, o.config, o.seed, o.spawn) == ("realtime", 250.0, cfg, 3, True)
    d = o.disturbances
    assert d.push == Push(2.5, -8.0) and d.ground_step == GroundStep(0.35, 0.02)
    assert (d.mass_scale, d.frame_loss, d.sensor_noise, d.delay_cycles) == (1.2, 0.01, 2.0, 2) and d.any
    assert (d.inertia_scale, d.imu_bias_rad) == (0.8, -0.01)
    assert d.as_dict()["inertia_scale"] == 0.8 and d.as_dict()["imu_bias_rad"] == -0.01
    assert o.rrd.name == "a.rrd" and o.candump.name == "c.log" and o.summary.name == "s.json"
    assert parse("--no-terminal-constraints").terminal_constraints is False
    assert parse("--connect", "rerun+http://10.0.0.2:9876/proxy").connect.endswith("/proxy")


def test_hold_and_limp_have_no_steps_and_a_default_duration():
    o = parse("--controller", "hold")
    assert o.steps_requested == 0 and o.static_duration_s == 5.0
    assert parse("--controller", "limp", "--duration", "2").static_duration_s == 2.0


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["--controller", "pid"], "--controller"),
        (["--bus", "pcan"], "--bus"),
        (["--mode", "fast"], "--mode"),
        (["--terminal-constraints", "--no-terminal-constraints"], "terminal"),
        (["--spawn", "--connect", "rerun+http://h:9876/proxy"], "connect"),
    ],
)
def test_bad_flag_values_are_argparse_errors_naming_the_flag(argv, flag, capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["sim", *argv])
    assert exc.value.code == 2
    assert flag in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, word",
    [
        (["--steps", "-1"], "--steps"),
        (["--rate", "5"], "--rate"),
        (["--duration", "0"], "--duration"),
        (["--config", "/nonexistent/robot.toml"], "--config"),
        (["--connect", "10.0.0.2"], "--connect"),
    ],
)
def test_bad_values_caught_after_parsing_exit_2_with_one_line(argv, word, capsys):
    assert main(["sim", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert word in err and "\n" not in err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--push", "1"], "--push takes T,IMPULSE (two numbers separated by a comma), got '1'"),
        (["--push", "a,b"], "--push: 'a' is not a number"),
        (["--mass-scale", "0"], "--mass-scale must be within 0.2..5"),
        (["--mass-scale", "nan"], "--mass-scale: 'nan' must be finite"),
        (["--frame-loss", "1.5"], "--frame-loss is a probability in [0, 1), got 1.5"),
        (["--ground-step", "0.3"], "--ground-step takes X,H"),
        (["--ground-step", "0.3,1"], "--ground-step: height must be within ±0.2 m"),
        (["--sensor-noise", "-1"], "--sensor-noise is a factor >= 0"),
        (["--delay", "1.5"], "--delay takes a whole number of control cycles (0..100), got '1.5'"),
        (["--delay", "101"], "--delay takes a whole number of control cycles (0..100), got 101"),
        (["--inertia-scale", "0.1"], "--inertia-scale must be within 0.2..5"),
        (["--imu-bias", "1"], "--imu-bias is the IMU pitch's constant error in rad, within ±0.5, got 1.0"),
    ],
)
def test_disturbance_flags_print_their_own_message_on_one_line(argv, message, capsys):
    """Not argparse's "invalid parse_push value": the message says what was wrong and what is accepted."""
    assert main(["sim", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err and "parse_" not in err


def test_run_needs_a_config_and_refuses_lockstep(tmp_path, capsys):
    assert main(["run"]) == 2
    assert "--config" in capsys.readouterr().err
    cfg = tmp_path / "robot.toml"
    cfg.write_text("")
    with pytest.raises(SystemExit) as exc:  # not even offered: `run --help` lists realtime only
        main(["run", "--config", str(cfg), "--mode", "lockstep"])
    assert exc.value.code == 2 and "realtime" in capsys.readouterr().err
    run_help = build_parser()._subparsers._group_actions[0].choices["run"].format_help()
    assert "lockstep" not in run_help.split("options:")[1]
    args = build_parser().parse_args(["run", "--config", str(cfg)])
    o = options_from_args(args, plant=False)
    assert o.mode == "realtime" and o.bus == "config" and not o.plant
    assert not hasattr(args, "push")  # plant disturbances belong to sim only


def test_sim_help_is_written_for_a_user():
    sim_help = build_parser()._subparsers._group_actions[0].choices["sim"].format_help()
    assert "issue" not in sim_help and "main job" not in sim_help and "Exit status" in sim_help


def test_loop_table_is_validated_field_by_field():
    assert LoopSettings.model_validate({"stale_budget_cycles": 3}).stale_budget_cycles == 3
    with pytest.raises(ValueError, match="stale_budget_cycles"):
        LoopSettings.model_validate({"stale_budget_cycles": 0})
    with pytest.raises(ValueError, match="stale_budget"):
        LoopSettings.model_validate({"stale_budget": 3})
    with pytest.raises(ValueError, match="fall_pitch_rad"):
        LoopSettings.model_validate({"fall_pitch_rad": "big"})
    assert rt_settings(LoopSettings(fifo_priority=0)).fifo_priority is None
    assert rt_settings(LoopSettings(cpu=3)).cpu == 3 and rt_settings(LoopSettings()).cpu is None
    with pytest.raises(ValueError, match="helper_fifo_priority"):  # a helper must never preempt the loop
        LoopSettings.model_validate({"fifo_priority": 10, "helper_fifo_priority": 10})
    with pytest.raises(ValueError, match="switch_interval_us"):
        LoopSettings.model_validate({"switch_interval_us": 10})


def test_a_realtime_sim_puts_loop_and_plant_on_different_cpus():
    from amber_hil.loop.preflight import sim_realtime_cpus

    loop, plant, note = sim_realtime_cpus(-1, -1, {0, 1})
    assert (loop, plant) == (1, 0) and "loop on CPU 1, plant on CPU 0" in note
    assert sim_realtime_cpus(0, -1, {0, 1})[:2] == (0, 1)  # the file's loop CPU kept, the plant elsewhere
    assert sim_realtime_cpus(3, 2, {0, 1}) == (3, 2, None)  # both chosen by the file
    loop, plant, note = sim_realtime_cpus(-1, -1, {0})
    assert (loop, plant) == (-1, -1) and "not pinned" in note


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--rate", "300"], ["--rate 300 Hz", "0.5 ms physics steps", "1000, 500, 400, 250, 200"]),
        (["--summary", "/etc/hostname/s.json"], ["--summary", "/etc/hostname is not a directory"]),
        (["--rrd", "/nonexistent-amber/x.rrd"], ["--rrd", "/nonexistent-amber does not exist"]),
        (["--candump", "/etc/hostname/c.log"], ["--candump", "not a directory"]),
        (["--ops", "garbage"], ["--ops", "not a Zenoh locator"]),
        (["--controller", "hold", "--config", "GAIT"], ["[gait]", "bogus_key"]),
        (["--controller", "limp", "--config", "SOLVER"], ["[controller] solver", "gurobi"]),
        (["--config", "IFACE"], ['interface = "foo": must be one of "socketcan"']),
    ],
)
def test_sim_refuses_before_anything_starts(argv, words, tmp_path, monkeypatch, capsys):
    """One line, exit 2, no banner, no plant, no recording: not even the default runs/ folder."""
    files = {
        "GAIT": "[gait]\nbogus_key = 1\n",
        "SOLVER": '[controller]\nsolver = "gurobi"\n',
        "IFACE": '[[can.channels]]\nname = "can0"\ninterface = "foo"\n',
    }
    for key, text in files.items():
        (tmp_path / f"{key}.toml").write_text(text)
    argv = [str(tmp_path / f"{a}.toml") if a in files else a for a in argv]
    monkeypatch.chdir(tmp_path)
    assert main(["sim", "--bus", "virtual", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert "bus virtual" not in err, err
    assert "\n" not in err or argv[-1].endswith("IFACE.toml"), err  # IFACE: the entry also lacks its bit rate
    for w in words:
        assert w in err, err
    assert not (tmp_path / "runs").exists() and not Path("/nonexistent-amber").exists()


def test_run_validates_the_whole_robot_file_before_opening_a_bus(tmp_path, capsys):
    cfg = tmp_path / "robot.toml"
    cfg.write_text("[gait]\nt_ss = -1\n")
    assert main(["run", "--config", str(cfg), "--controller", "hold", "--rrd", str(tmp_path / "r.rrd")]) == 2
    err = capsys.readouterr().err.strip()
    assert "t_ss" in err and "cannot open" not in err and not (tmp_path / "r.rrd").exists()


def test_realtime_sim_on_a_simulated_bus_gets_a_rate_and_stale_budget_the_host_can_carry():
    from amber_hil.loop.preflight import sim_realtime_feedback_fraction, sim_realtime_rate, sim_realtime_stale_budget

    rate, note = sim_realtime_rate(1000.0, "udp_multicast")
    assert rate == 250.0 and "--rate" in note and "1000" in note
    assert sim_realtime_rate(1000.0, "socketcan") == (1000.0, None)  # the robot PC / vcan keep the file's rate
    assert sim_realtime_rate(100.0, "virtual") == (100.0, None)
    cycles, note = sim_realtime_stale_budget(5, 200.0, "virtual", explicit=False)
    assert cycles == 20 and "100 ms" in note and "stale_budget_cycles" in note
    assert sim_realtime_stale_budget(5, 1000.0, "udp_multicast", explicit=False)[0] == 100
    assert sim_realtime_stale_budget(5, 1000.0, "socketcan", explicit=False) == (5, None)
    assert sim_realtime_stale_budget(5, 1000.0, "virtual", explicit=True) == (5, None)  # the file's choice wins
    assert sim_realtime_stale_budget(20, 100.0, "virtual", explicit=False) == (20, None)
    fraction, note = sim_realtime_feedback_fraction(0.5, "udp_multicast", explicit=False)
    assert fraction == 0.7 and "feedback_fraction" in note and "0.5" in note
    assert sim_realtime_feedback_fraction(0.5, "socketcan", explicit=False) == (0.5, None)
    assert sim_realtime_feedback_fraction(0.5, "virtual", explicit=True) == (0.5, None)  # the file's choice wins
    assert sim_realtime_feedback_fraction(0.8, "virtual", explicit=False) == (0.8, None)
