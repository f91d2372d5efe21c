"""`amber-hil can budget|dbc|decode` through the real dispatcher."""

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
    rc = main(["can", "budget", "--drives", "3", "--rate", "1000", "--fd", "--bitrate", "1000000",
               "--dbitrate", "5000000"])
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
    assert "bitrate = 999: not a standard CAN bit rate" in capsys.readouterr().err
    assert main(["can", "budget", "--drives", "3", "--rate", "1000", "--bitrate", "1000000", "--dbitrate", "5000000"]) == 2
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
    import can
    path = tmp_path / "x.log"
    with can.Logger(str(path)) as lg:
        lg(can.Message(arbitration_id=0x702, data=b"\x7f", is_extended_id=False, channel="can0", timestamp=1.0))
    assert main(["can", "decode", str(path)]) == 0
    assert "HEARTBEAT left_knee nmt_state=PRE_OPERATIONAL" in capsys.readouterr().out
    assert main(["can", "decode", str(tmp_path / "missing.log")]) == 2
