"""The exported DBC, loaded by cantools, decodes frames our codecs encoded to the same values."""

import copy

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from amber_hil.config import can_config, read_robot_document, validate_robot_file
from amber_hil.drivers import cia402, imu, mit
from amber_hil.drivers.dbc import DbcError, dbc_text

RAW = read_robot_document().doc
JOINTS = tuple(RAW["robot"]["joints"])


def parse_can_config(doc, check_budget=True):
    """The CAN layout of a robot-file document (the packaged one, changed by a test)."""
    return can_config(validate_robot_file(doc, lambda loc: "robot.toml"), check_budget=check_budget)


def config(fd=True, mit_ankle=True):
    raw = copy.deepcopy(RAW)
    if not fd:
        raw["can"]["rate_hz"] = 100
        for c in raw["can"]["channels"]:
            c["fd"] = False
            c.pop("dbitrate")
    if mit_ankle:
        raw["drives"][5].update(
            protocol="mit",
            reply_id=0x7F0,
            kp=50.0,
            kd=1.0,
            p_min=-4.0,
            p_max=4.0,
            direction=-1,
            t_min=-30.0,
            t_max=30.0,
            offset_rad=0.1,
        )
        del raw["drives"][5]["counts_per_rad"], raw["drives"][5]["rated_torque_nm"]
    return parse_can_config(raw)


DBS = {fd: cantools.database.load_string(dbc_text(config(fd)), database_format="dbc") for fd in (True, False)}
i32 = st.integers(-(1 << 31), (1 << 31) - 1)
i16 = st.integers(-(1 << 15), (1 << 15) - 1)


@settings(max_examples=50)
@given(fd=st.booleans(), i=st.integers(0, 4), word=st.integers(0, 0xFFFF), pos=i32, vel=i32, tq=i16)
def test_pdos_decode_to_codec_values(fd, i, word, pos, vel, tq):
    cfg, db = config(fd), DBS[fd]
    d = cfg.drives[i]
    frames, s = cia402.Cia402Frames(d.node_id, fd), cia402.Cia402Scaling.from_drive(d)
    vals = cia402.PdoValues(word, pos, vel, tq)
    for side, msgs in (("tx", frames.tpdo_messages(vals)), ("rx", frames.rpdo_messages(vals))):
        decoded = {}
        for m in msgs:
            msg = db.get_message_by_frame_id(m.arbitration_id)
            assert msg.length == len(m.data) and msg.is_fd == fd
            decoded.update(db.decode_message(m.arbitration_id, bytes(m.data), decode_choices=False))
        j = d.joint
        if side == "tx":
            assert decoded[f"{j}_statusword"] == word
            assert decoded[f"{j}_position_actual"] == pytest.approx(s.counts_to_position(pos), rel=1e-12, abs=1e-12)
            assert decoded[f"{j}_velocity_actual"] == pytest.approx(s.counts_to_velocity(vel), rel=1e-12, abs=1e-12)
            assert decoded[f"{j}_torque_actual"] == pytest.approx(s.permille_to_torque(tq), rel=1e-12, abs=1e-12)
        else:
            assert decoded[f"{j}_controlword"] == word
            assert decoded[f"{j}_target_position"] == pytest.approx(s.counts_to_position(pos), rel=1e-12, abs=1e-12)
            assert decoded[f"{j}_torque_offset"] == pytest.approx(s.permille_to_torque(tq), rel=1e-12, abs=1e-12)


unit = st.floats(0, 1, allow_nan=False)


@settings(max_examples=50)
@given(a=unit, b=unit, c=unit, k=unit, e=unit)
def test_mit_command_and_multiplexed_reply_decode_to_codec_values(a, b, c, k, e):
    cfg, db = config(), DBS[True]
    d = cfg.drives[5]
    r, s = d.mit_ranges, mit.MitScaling.from_drive(d)
    frames = mit.MitFrames(d.node_id, d.reply_id)
    p, v, t = r.p_min + a * (r.p_max - r.p_min), r.v_min + b * (r.v_max - r.v_min), r.t_min + c * (r.t_max - r.t_min)
    kp, kd = k * r.kp_max, e * r.kd_max
    cmd = frames.command(p, v, kp, kd, t, r)
    got = db.decode_message(cmd.arbitration_id, bytes(cmd.data))
    mp, mv, mkp, mkd, mt = mit.unpack_command(bytes(cmd.data), r)
    assert got["right_ankle_position"] == pytest.approx(s.motor_to_position(mp), abs=1e-9)
    assert got["right_ankle_velocity"] == pytest.approx(s.motor_to_velocity(mv), abs=1e-9)
    assert got["right_ankle_kp"] == pytest.approx(mkp, abs=1e-9)
    assert got["right_ankle_kd"] == pytest.approx(mkd, abs=1e-9)
    assert got["right_ankle_torque"] == pytest.approx(s.motor_to_torque(mt), abs=1e-9)
    rep = frames.reply(p, v, t, r)
    got = db.decode_message(rep.arbitration_id, bytes(rep.data))
    _, rp, rv, rt = mit.unpack_reply(bytes(rep.data), r)
    assert got["motor_id"] == d.node_id
    assert got["right_ankle_position"] == pytest.approx(s.motor_to_position(rp), abs=1e-9)
    assert got["right_ankle_torque"] == pytest.approx(s.motor_to_torque(rt), abs=1e-9)


def test_imu_emcy_heartbeat_nmt():
    db = DBS[True]
    m = imu.ImuFrames(16, True).encode(0.123456, -1.5)
    got = db.decode_message(m.arbitration_id, bytes(m.data))
    assert got["imu_pitch"] == pytest.approx(0.123456) and got["imu_pitch_rate"] == pytest.approx(-1.5)
    got = db.decode_message(0x081, cia402.encode_emcy(0x8611, 0x81, b"\x01"))
    assert got["left_hip_error_code"] == 0x8611 and got["left_hip_error_register"] == 0x81
    assert str(db.decode_message(0x702, cia402.encode_heartbeat(5))["left_knee_nmt_state"]) == "operational"
    got = db.decode_message(0x000, cia402.encode_nmt(cia402.NmtCommand.START, 3))
    assert str(got["nmt_command"]) == "start" and got["nmt_node"] == 3
    assert str(db.decode_message(0x201, bytes(12))["left_hip_controlword"]) == "disable_voltage"


def test_colliding_ids_across_channels_need_one_channel_at_a_time():
    raw = copy.deepcopy(RAW)
    raw["drives"][3]["node_id"] = 1  # right_hip on can1 reuses node 1 of can0
    cfg = parse_can_config(raw)
    with pytest.raises(DbcError, match="export one channel at a time"):
        dbc_text(cfg)
    db = cantools.database.load_string(dbc_text(cfg, ["can1"]), database_format="dbc")
    assert db.get_message_by_frame_id(0x181).name == "TPDO1_right_hip"


@pytest.mark.parametrize("fmt", ["kcd", "sym"])
def test_kcd_and_sym_written_by_cantools_decode_like_the_dbc(fmt):
    from amber_hil.drivers.dbc import export

    cfg = config(True)
    db = cantools.database.load_string(export(cfg, None, fmt), database_format=fmt)
    assert {m.frame_id for m in db.messages} == {m.frame_id for m in DBS[True].messages}
    d = cfg.drives[1]
    frames = cia402.Cia402Frames(d.node_id, True)
    (m,) = frames.tpdo_messages(cia402.PdoValues(0x0237, 123456, -789, 250))
    want = DBS[True].decode_message(m.arbitration_id, bytes(m.data), decode_choices=False)
    got = db.decode_message(m.arbitration_id, bytes(m.data), decode_choices=False)
    assert got == pytest.approx(want, rel=1e-12)
    rep = mit.MitFrames(cfg.drives[5].node_id, cfg.drives[5].reply_id).reply(0.5, 1.0, 2.0, cfg.drives[5].mit_ranges)
    assert db.decode_message(rep.arbitration_id, bytes(rep.data)) == pytest.approx(
        DBS[True].decode_message(rep.arbitration_id, bytes(rep.data)), rel=1e-12
    )


def test_the_dbc_marks_the_fd_bus_and_its_frames():
    from amber_hil.drivers.dbc import export

    text = export(config(True), None, "dbc")
    assert 'BA_ "BusType" "CAN FD";' in text
    assert all(m.is_fd for m in DBS[True].messages if not m.name.startswith("MIT_"))
    assert not any(m.is_fd for m in DBS[False].messages)


def test_cli_writes_each_format_and_refuses_an_unknown_one(tmp_path, capsys):
    from amber_hil.cli import main

    for fmt in ("dbc", "kcd", "sym"):
        out = tmp_path / f"amber3.{fmt}"
        assert main(["can", "dbc", "--format", fmt, "-o", str(out)]) == 0
        assert len(cantools.database.load_file(str(out), database_format=fmt).messages) > 20
    err = capsys.readouterr().err
    assert "KCD as cantools writes it does not mark CAN FD frames" in err
    with pytest.raises(SystemExit):
        main(["can", "dbc", "--format", "arxml"])
