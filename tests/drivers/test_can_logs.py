"""Logs written by python-can (candump .log, .asc, .blf) decode into named signals, state words spelled out."""

import re

import can
import pytest

from amber_hil.config import can_config, load_robot_file
from amber_hil.drivers import cia402, imu
from amber_hil.drivers.logs import ACCEPTED_FORMATS, LogFormatError, decode_log, spell_controlword, spell_statusword

CFG = can_config(load_robot_file())
COUNTS = 39113.9188


def frames():
    d1 = cia402.Cia402Frames(1, True)
    sw = cia402.encode_statusword(cia402.State.OPERATION_ENABLED)
    (tp,) = d1.tpdo_messages(cia402.PdoValues(sw, round(0.5 * COUNTS), 0, 100))
    (rp,) = d1.rpdo_messages(cia402.PdoValues(0x0F, 0, 0, 0))
    out = [
        can.Message(arbitration_id=0x080, data=b"", is_extended_id=False, is_fd=True, channel="can0"),
        can.Message(
            arbitration_id=tp.arbitration_id,
            data=bytes(tp.data),
            is_extended_id=False,
            is_fd=True,
            bitrate_switch=True,
            channel="can0",
        ),
        can.Message(
            arbitration_id=rp.arbitration_id, data=bytes(rp.data), is_extended_id=False, is_fd=True, channel="can0"
        ),
        can.Message(
            arbitration_id=0x190,
            data=bytes(imu.ImuFrames(16, True).encode(0.25, 0.0).data),
            is_extended_id=False,
            is_fd=True,
            channel="can0",
        ),
        can.Message(arbitration_id=0x000, data=cia402.encode_nmt(1, 0), is_extended_id=False, channel="can1"),
        can.Message(arbitration_id=0x704, data=b"\x05", is_extended_id=False, channel="can1"),
        can.Message(arbitration_id=0x555, data=b"\xaa", is_extended_id=False, channel="can1"),
        can.Message(arbitration_id=0x181, data=b"\x00" * 3, is_extended_id=False, channel="can0"),
    ]
    for k, m in enumerate(out):
        m.timestamp = 100.0 + k * 1e-3
    return out


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_decode_log_round_trip(tmp_path, suffix):
    path = tmp_path / f"run{suffix}"
    with can.Logger(str(path)) as logger:
        for m in frames():
            logger(m)
    lines = [f.line() for f in decode_log(path, CFG)]
    assert len(lines) == 8
    text = "\n".join(lines)
    assert " SYNC" in lines[0]
    assert "TPDO1 left_hip statusword=0x0237:OPERATION_ENABLED position_actual_rad=0.5" in lines[1]
    assert "torque_actual_nm=3" in lines[1]
    assert "RPDO1 left_hip controlword=0x000F:ENABLE_OPERATION" in lines[2]
    assert "IMU pitch_rad=0.25" in lines[3]
    assert "NMT command=START node=0" in lines[4]
    assert "HEARTBEAT right_hip nmt_state=OPERATIONAL" in lines[5]
    assert "unknown data=aa" in lines[6]
    assert "malformed" in lines[7]
    assert text.count("\n") == 7


def test_spelling():
    assert spell_statusword(0x0218 | cia402.SW_WARNING) == "0x0298:FAULT+warning"
    assert spell_controlword(0x0080) == "0x0080:FAULT_RESET"
    assert spell_controlword(0x000B) == "0x000B:QUICK_STOP"


def test_missing_log_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        list(decode_log(tmp_path / "nope.log", CFG))


def _random_bytes() -> bytes:
    return bytes([0xC9, 0x00, 0xFF, 0x13] * 64)


@pytest.mark.parametrize(
    "name, content, found",
    [
        ("noise.log", _random_bytes(), r"binary data, not text \(byte 0xc9 is not UTF-8\)"),
        ("noise.asc", _random_bytes(), r"binary data, not text \(byte 0xc9 is not UTF-8\)"),
        ("noise.blf", _random_bytes(), r"no valid BLF data"),
        ("notes.log", b"hello world\nsecond line\n", r"line 1 'hello world' is not a candump line"),
        ("notes.asc", b"hello world\nsecond line\n", r"24 bytes and no CAN frame in them"),
        ("empty.log", b"", r"an empty file"),
        (
            "late.log",
            b"(1.0) can0 702#7F\n\n(2.0) can0 12G#00\n",
            r"line 3 '\(2.0\) can0 12G#00' is not a candump line after 1 good frame\(s\)",
        ),
        ("robot.toml", b"[can]\n", r"a file name ending '.toml', which names no log format"),
    ],
)
def test_a_file_that_is_not_a_can_log_is_one_clear_error(tmp_path, name, content, found):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(LogFormatError) as caught:
        list(decode_log(path, CFG))
    message = str(caught.value)
    assert message.startswith(f"{path} is not a readable CAN log: ")
    assert re.search(found, message), message
    assert message.endswith(f"Accepted: {ACCEPTED_FORMATS}")
    assert "(ts) iface id#data" in message and ".asc" in message and ".blf" in message
    assert "codec" not in message and "unpack" not in message  # no raw Python exception text


def test_a_directory_is_not_a_can_log(tmp_path):
    (tmp_path / "run.log").mkdir()
    with pytest.raises(LogFormatError, match="run.log is not a readable CAN log: a directory"):
        list(decode_log(tmp_path / "run.log", CFG))


# --- what `--candump PATH` writes (amber_hil.loop.candump), read back by every tool -------------------------


def _write_with_candump(path, max_bytes=0, repeat=1):
    from amber_hil.loop.candump import CandumpWriter

    writer = CandumpWriter(path, max_bytes=max_bytes)
    for _ in range(repeat):
        for m in frames():
            writer.push(m.timestamp, m.channel, m, rx=m.arbitration_id in (0x181, 0x190, 0x704))
    writer.close()
    return writer


def _signals(lines):
    """Decoded lines without their timestamps (.asc and .blf readers give them relative to the first frame)."""
    return [line.split(" ", 1)[1] for line in lines]


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_candump_asc_and_blf_decode_to_the_same_signals_as_the_log_form(tmp_path, suffix):
    text, other = tmp_path / "run.log", tmp_path / f"run{suffix}"
    _write_with_candump(text)
    _write_with_candump(other)
    read_back = list(can.LogReader(str(other)))
    assert len(read_back) == 8 and read_back[1].is_fd and read_back[1].bitrate_switch
    assert [m.is_rx for m in read_back] == [m.arbitration_id in (0x181, 0x190, 0x704) for m in frames()]
    reference = [f.line() for f in decode_log(text, CFG)]
    lines = [f.line() for f in decode_log(other, CFG)]
    assert _signals(lines) == _signals(reference)
    assert " can1 0x704 HEARTBEAT right_hip" in lines[5]  # channel numbers mapped back to the channel names
    stamps = [float(line.split(" ", 1)[0]) for line in lines]
    assert stamps[-1] - stamps[0] == pytest.approx(7e-3, abs=1e-5)


def test_candump_rotates_by_size_and_every_part_decodes_in_order(tmp_path):
    from amber_hil.loop.candump import rotated_files

    path = tmp_path / "long.blf"
    writer = _write_with_candump(path, max_bytes=2000, repeat=200)
    parts = rotated_files(path)
    assert len(parts) >= 3 and parts[-1] == path
    assert all(p.name.startswith("long_") and p.name.endswith(".blf") for p in parts[:-1])
    decoded = [f for p in parts for f in decode_log(p, CFG)]
    assert len(decoded) == writer.frames == 8 * 200
    assert [f.name for f in decoded[:8]] == [f.name for f in decoded[8:16]]  # frame order kept across parts
    assert [f.name for f in decoded[:2]] == ["SYNC", "TPDO1 left_hip"]


def test_mf4_is_written_with_asammdf_or_refused_with_what_to_install(tmp_path):
    import importlib.util

    from amber_hil.loop.candump import CandumpError, check_candump

    path = tmp_path / "run.mf4"
    if importlib.util.find_spec("asammdf") is None:
        with pytest.raises(CandumpError, match=r"asammdf, which is not installed \(pip install 'amber-hil\[mf4\]'\)"):
            check_candump(path, None)
    else:
        check_candump(path, None)
        _write_with_candump(path)
        assert len(list(decode_log(path, CFG))) == 8


@pytest.mark.parametrize(
    "name, max_mb, message",
    [
        ("run.csv", None, r"suffix '.csv' names no CAN log format we write; use one of .log \(candump -L text\)"),
        ("run", None, r"suffix '\(none\)'"),
        ("run.log", 0.0, r"--candump-max-mb must be > 0"),
        ("run.mf4", 5.0, r"python-can rotates only .log, .asc, .blf logs|asammdf"),
    ],
)
def test_candump_paths_python_can_cannot_write_are_refused(tmp_path, name, max_mb, message):
    from amber_hil.loop.candump import CandumpError, check_candump

    with pytest.raises(CandumpError, match=message):
        check_candump(tmp_path / name, max_mb)


@pytest.mark.parametrize("batching_below", [True, False])
def test_candump_records_every_frame_of_a_batch_whatever_carries_it(tmp_path, batching_below):
    import os
    import time

    from amber_hil.drivers.bus import udp_multicast_address
    from amber_hil.drivers.transports import InProcessBus, MulticastBus
    from amber_hil.loop.candump import CandumpWriter, RecordingBus

    tag = f"candump-batch-{os.getpid()}-{time.monotonic_ns()}"
    if batching_below:  # the sim's udp_multicast: one datagram
        group, port = udp_multicast_address("can0", tag)
        inner, peer = (MulticastBus(channel=group, port=port, fd=True, batches=b) for b in (True, False))
    else:  # a bus without batches (virtual here, SocketCAN on the robot): frame by frame
        inner, peer = (InProcessBus(channel=tag, receive_own_messages=False) for _ in range(2))
    writer = CandumpWriter(tmp_path / "run.log")
    bus = RecordingBus(inner, "can0", writer)
    try:
        sent = [
            can.Message(arbitration_id=0x201 + i, data=bytes([i] * 12), is_fd=True, is_extended_id=False)
            for i in range(3)
        ]
        bus.send_batch(sent)
        got = [peer.recv(1.0) for _ in sent]
        assert [g.arbitration_id for g in got] == [0x201, 0x202, 0x203]
        assert peer.recv(0.05) is None
    finally:
        writer.close()
        inner.shutdown()
        peer.shutdown()
    assert writer.frames == 3
    recorded = list(can.LogReader(str(tmp_path / "run.log")))
    assert [m.arbitration_id for m in recorded] == [0x201, 0x202, 0x203] and not any(m.is_rx for m in recorded)
