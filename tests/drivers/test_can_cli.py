"""`amber-hil can budget|dbc|decode` through the real dispatcher."""

import subprocess
import sys

import can
import cantools
import pytest

from amber_hil.cli import main


def test_six_classic_drives_at_1khz_refused(capsys):
    assert main(["can", "budget", "--drives", "6", "--rate", "1000", "--bitrate", "1000000"]) == 1
    out = capsys.readouterr().out
    assert "TPDO1            x6   6 B CC  115 bits" in out and "SYNC             x1   0 B CC  55 bits" in out
    assert "295.0 % load" in out and "REFUSED" in out
    assert "at most 1 drive(s) on this bus at 1000 Hz" in out and "at <= 237 Hz" in out and "CAN FD" in out


def test_three_fd_drives_at_1khz_fit(capsys):
    rc = main(
        ["can", "budget", "--drives", "3", "--rate", "1000", "--fd", "--bitrate", "1000000", "--dbitrate", "5000000"]
    )
    out = capsys.readouterr().out
    assert rc == 0
    assert "TPDO1            x3  12 B FD  34 nominal + 153 data bits" in out
    assert "48.5 % load" in out and "fits" in out


def test_configured_robot_fits(capsys):
    assert main(["can", "budget"]) == 0
    out = capsys.readouterr().out
    assert "channel can0" in out and "channel can1" in out and "42.8 % load" in out


def test_bad_flags_are_one_clear_error(capsys):
    assert main(["can", "budget", "--drives", "3", "--rate", "1000", "--bitrate", "999"]) == 2
    assert "--bitrate 999: not a standard CAN bit rate; allowed 10000," in capsys.readouterr().err
    assert (
        main(["can", "budget", "--drives", "3", "--rate", "1000", "--bitrate", "1000000", "--dbitrate", "5000000"]) == 2
    )
    assert "--dbitrate is for CAN FD: add --fd" in capsys.readouterr().err
    assert main(["can", "budget", "--drives", "3"]) == 2
    assert "need --rate, --bitrate" in capsys.readouterr().err


def test_dbc_written_and_loadable(tmp_path, capsys):
    out = tmp_path / "amber3.dbc"
    assert main(["can", "dbc", "-o", str(out)]) == 0
    db = cantools.database.load_file(str(out))
    assert db.get_message_by_name("TPDO1_left_hip").frame_id == 0x181
    assert len(db.messages) == 2 + 6 * 4 + 1  # SYNC, NMT; TPDO, RPDO, EMCY, heartbeat per drive; IMU


def test_decode_cli(tmp_path, capsys):
    path = tmp_path / "x.log"
    with can.Logger(str(path)) as lg:
        lg(can.Message(arbitration_id=0x702, data=b"\x7f", is_extended_id=False, channel="can0", timestamp=1.0))
    assert main(["can", "decode", str(path)]) == 0
    assert "HEARTBEAT left_knee nmt_state=PRE_OPERATIONAL" in capsys.readouterr().out
    assert main(["can", "decode", str(tmp_path / "missing.log")]) == 2


LAYOUT = ["--drives", "3", "--rate", "1000", "--bitrate", "1000000"]


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--drives", "3", "--rate", "-1", "--bitrate", "1000000"], "--rate must be > 0 Hz, got -1"),
        (["--drives", "3", "--rate", "0", "--bitrate", "1000000"], "--rate must be > 0 Hz, got 0"),
        (["--drives", "3", "--rate", "nan", "--bitrate", "1000000"], "--rate must be > 0 Hz, got nan"),
        (
            LAYOUT + ["--fd"],
            "--fd needs --dbitrate (the data-phase bit rate), one of 500000, 1000000, 2000000, "
            "4000000, 5000000, 8000000",
        ),
        (LAYOUT + ["--fd", "--dbitrate", "3"], "--dbitrate 3: allowed 500000, 1000000,"),
        (
            ["--drives", "3", "--rate", "1000", "--bitrate", "1000000", "--fd", "--dbitrate", "500000"],
            "--dbitrate 500000 is below --bitrate 1000000",
        ),
        (
            ["--drives", "200", "--rate", "1000", "--bitrate", "1000000"],
            "--drives 200: need 1..126; at most 126 drives fit node ids 1..127 with the IMU "
            "(node 127; --no-imu frees it)",
        ),
        (
            ["--drives", "128", "--rate", "1000", "--bitrate", "1000000", "--no-imu"],
            "--drives 128: need 1..127; at most 127 drives fit node ids 1..127",
        ),
        (["--drives", "0", "--rate", "1000", "--bitrate", "1000000"], "--drives 0: need 1..126"),
        (LAYOUT + ["--max-load", "-5"], "--max-load must be a percentage > 0 and <= 100, got -5"),
        (["--max-load", "0"], "--max-load must be a percentage > 0 and <= 100, got 0"),
        (["--max-load", "101"], "--max-load must be a percentage > 0 and <= 100, got 101"),
        (["--max-load", "nan"], "--max-load must be a percentage > 0 and <= 100, got nan"),
    ],
)
def test_budget_flag_errors_name_the_flag_and_what_it_accepts(capsys, flags, message):
    assert main(["can", "budget", *flags]) == 2
    captured = capsys.readouterr()
    assert captured.err == f"amber-hil can: {message}" + captured.err.split(message, 1)[1]
    assert captured.err.count("\n") == 1 and captured.out == ""
    assert "[can]" not in captured.err and "[[" not in captured.err  # flag terms, not robot-file terms


def test_the_largest_flag_layouts_are_accepted(capsys):
    assert main(["can", "budget", "--drives", "126", "--rate", "10", "--bitrate", "1000000"]) == 0
    assert main(["can", "budget", "--drives", "127", "--rate", "10", "--bitrate", "1000000", "--no-imu"]) == 0
    assert main(["can", "budget", "--max-load", "100"]) == 0
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize(
    "toml, message",
    [
        ("[limits]\ntorque_nm = -3\n", "robot.toml: [limits] torque_nm = -3: must be a finite number > 0"),
        (
            "[initial_pose]\nknee_deg = 'bent'\n",
            'robot.toml: [initial_pose] knee_deg = "bent": must be a finite number',
        ),
        ("[nonsense]\nx = 1\n", "robot.toml: [nonsense]: unknown table"),
    ],
)
@pytest.mark.parametrize("tool", [["budget"], ["dbc"], ["decode", "unused.log"]])
def test_robot_file_is_validated_whole_not_just_can(tmp_path, capsys, toml, message, tool):
    robot = tmp_path / "robot.toml"
    robot.write_text(toml)
    assert main(["can", *tool, "--config", str(robot)]) == 2
    captured = capsys.readouterr()
    assert message in captured.err and str(robot) in captured.err
    assert captured.out == "" and captured.err.count("\n") == 1


@pytest.mark.parametrize(
    "where, message",
    [
        ("missing/dir/x.dbc", "cannot write it: the directory {tmp}/missing/dir does not exist (create it first)"),
        ("afile/x.dbc", "cannot write it: {tmp}/afile is a file, not a directory"),
        (".", "is a directory; give a file name, e.g. {tmp}/amber3.dbc"),
    ],
)
def test_dbc_to_an_unwritable_path_is_one_clear_error(tmp_path, capsys, where, message):
    (tmp_path / "afile").write_text("")
    target = tmp_path / where
    assert main(["can", "dbc", "-o", str(target)]) == 2
    err = capsys.readouterr().err
    assert err == f"amber-hil can: -o {target}: {message.format(tmp=tmp_path)}\n"
    assert not (tmp_path / "missing").exists()
    assert main(["can", "dbc", "-o", ""]) == 2
    assert "-o needs a file name" in capsys.readouterr().err


def test_decode_of_a_file_that_is_not_a_can_log_is_one_line(tmp_path, capsys):
    path = tmp_path / "notes.log"
    path.write_text("hello world\n")
    assert main(["can", "decode", str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1
    assert captured.err.startswith(f"amber-hil can: {path} is not a readable CAN log: line 1 'hello world'")
    assert "(ts) iface id#data" in captured.err


def test_decode_into_a_closed_pipe_stops_quietly(tmp_path):
    path = tmp_path / "long.log"
    with can.Logger(str(path)) as lg:
        for k in range(20000):
            lg(can.Message(arbitration_id=0x702, data=b"\x7f", is_extended_id=False, channel="can0", timestamp=k))
    proc = subprocess.Popen(
        [sys.executable, "-m", "amber_hil.cli", "can", "decode", str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert proc.stdout.readline().startswith(b"0.000000 can0 0x702 HEARTBEAT")
    proc.stdout.close()  # the reader goes away, as `| head -1` does
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 1
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
