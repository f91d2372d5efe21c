"""Config errors name the field and the allowed values."""

import copy

import pytest

from amber_hil.robot import read_robot_file
from amber_hil.drivers.budget import BusBudgetError
from amber_hil.drivers.config import CanConfigError, parse_can_config

RAW = read_robot_file()
JOINTS = tuple(RAW["robot"]["joints"])


def raw():
    return copy.deepcopy(RAW)


def test_default_robot_parses_in_model_order():
    cfg = parse_can_config(raw(), JOINTS)
    assert tuple(d.joint for d in cfg.drives) == JOINTS
    assert [c.name for c in cfg.channels] == ["can0", "can1"]
    assert cfg.channel("can0").brs and cfg.imu.node_id == 16 and cfg.rate_hz == 1000.0
    assert [d.node_id for d in cfg.drives_on("can1")] == [4, 5, 6]


def test_drives_listed_in_any_order_come_out_in_model_order():
    r = raw()
    r["drives"].reverse()
    assert tuple(d.joint for d in parse_can_config(r, JOINTS).drives) == JOINTS


def _err(mutate):
    r = raw()
    mutate(r)
    with pytest.raises(CanConfigError) as exc:
        parse_can_config(r, JOINTS)
    return str(exc.value)


def set_(path, value):
    def f(r):
        t = r
        for k in path[:-1]:
            t = t[k]
        t[path[-1]] = value
    return f


@pytest.mark.parametrize(
    "mutate,fragments",
    [
        (set_(("can", "channels", 0, "interface"), "pcan"),
         ["[[can.channels]] 'can0'.interface = 'pcan'", "allowed socketcan, virtual, udp_multicast"]),
        (set_(("drives", 2, "channel"), "can7"),
         ["[[drives]] 'left_ankle'.channel = 'can7'", "not declared", "declared: can0, can1"]),
        (set_(("imu", "channel"), "can9"), ["[imu].channel = 'can9'", "declared: can0, can1"]),
        (set_(("drives", 0, "node_id"), 128), ["[[drives]] 'left_hip'.node_id = 128", "outside 1..127"]),
        (set_(("drives", 0, "node_id"), 0), ["node_id = 0", "outside 1..127"]),
        (set_(("drives", 1, "node_id"), 1),
         ["'left_knee'.node_id = 1", "already used by 'left_hip'", "unique per channel"]),
        (set_(("imu", "node_id"), 2), ["[imu].node_id = 2", "already used by drive 'left_knee'"]),
        (set_(("can", "channels", 1, "bitrate"), 1_200_000),
         ["'can1'.bitrate = 1200000", "not a standard CAN bit rate", "125000, 250000, 500000, 800000, 1000000"]),
        (set_(("can", "channels", 0, "dbitrate"), 3_000_000), ["dbitrate = 3000000", "allowed 500000, 1000000, 2000000"]),
        (lambda r: r["can"]["channels"][0].update(bitrate=1_000_000, dbitrate=500_000),
         ["dbitrate = 500000 is below bitrate = 1000000"]),
        (lambda r: r["can"]["channels"][0].update(fd=False),
         ["'can0'.dbitrate = 5000000 on a classic channel", "remove dbitrate or set fd = true"]),
        (lambda r: r["can"]["channels"][0].pop("dbitrate"), ["fd = true needs dbitrate"]),
        (set_(("drives", 0, "protocol"), "canopen"), ["'left_hip'.protocol = 'canopen'", "allowed cia402, mit"]),
        (lambda r: r["drives"].pop(4), ["no drive for joint(s) right_knee"]),
        (lambda r: r["drives"].append(dict(r["drives"][0], node_id=9)), ["joint = 'left_hip': listed twice"]),
        (set_(("drives", 0, "joint"), "tail"), ["joint = 'tail': unknown", "left_hip, left_knee"]),
        (lambda r: r["can"]["channels"].__setitem__(1, dict(r["can"]["channels"][0])), ["'can0': declared twice"]),
        (lambda r: r["can"].pop("channels"), ["[can]: missing field 'channels'"]),
        (lambda r: r.pop("can"), ["missing table [can]"]),
        (set_(("drives", 0, "direction"), 2), ["direction = 2: allowed 1, -1"]),
        (set_(("drives", 0, "counts_per_rad"), -1.0), ["counts_per_rad = -1.0: must be > 0"]),
        (set_(("can", "rate_hz"), "fast"), ["[can].rate_hz = 'fast': expected a number"]),
        (set_(("can", "max_load_pct"), 120.0), ["max_load_pct = 120.0", "0 < max_load_pct <= 100"]),
    ],
)
def test_config_error_messages(mutate, fragments):
    msg = _err(mutate)
    for frag in fragments:
        assert frag in msg, msg


def test_over_budget_layout_refused_with_what_would_fit():
    def classic(r):
        for c in r["can"]["channels"]:
            c["fd"] = False
            c.pop("dbitrate")
    msg = _err(classic)
    assert "layout over budget: channel 'can0' needs" in msg and "max_load_pct = 70 %" in msg
    assert "at most 1 drive(s) on this bus at 1000 Hz" in msg
    assert "CAN FD 1000000/5000000 bit/s (up to" in msg
    r = raw()
    classic(r)
    with pytest.raises(BusBudgetError):
        parse_can_config(r, JOINTS)
    assert parse_can_config(r, JOINTS, check_budget=False).channels[0].fd is False


def test_mit_drive_ranges_and_reply_id_collision():
    r = raw()
    r["drives"][0].update(protocol="mit", kp=50.0, kd=1.0, p_min=-4.0, p_max=4.0, t_max=30.0, t_min=-30.0)
    # reply_id defaults to 0x000, which NMT uses on a channel with CiA 402 drives.
    msg = _err(lambda x: x.update(r))
    assert "COB-ID 0x000 used by both NMT and MIT replies on 0x000" in msg
    r["drives"][0]["reply_id"] = 0x7F0
    cfg = parse_can_config(r, JOINTS)
    d = cfg.drives[0]
    assert d.protocol == "mit" and d.mit_ranges.p_max == 4.0 and d.reply_id == 0x7F0
    r["drives"][0]["kp"] = 600.0
    assert "kp = 600.0: outside the motor's range" in _err(lambda x: x.update(r))
