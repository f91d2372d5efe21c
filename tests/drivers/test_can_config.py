"""The driver layer's CAN layout from validated tables: model order, COB-ID collisions, the bus budget, MIT ranges.

Field and cross-table errors of [can], [[can.channels]], [imu] and [[drives]] are the schema's
(tests/schema/test_can.py); what needs the protocols' frame layouts is checked here.
"""

import copy

import pytest

from amber_hil.config import AppConfigError, can_config, read_robot_document, validate_robot_file
from amber_hil.drivers.budget import BusBudgetError
from amber_hil.drivers.config import CanConfigError, build_can_config

RAW = read_robot_document().doc
JOINTS = tuple(RAW["robot"]["joints"])


def raw():
    return copy.deepcopy(RAW)


def tables(doc):
    return validate_robot_file(doc, lambda loc: "robot.toml")


def test_default_robot_parses_in_model_order():
    cfg = can_config(tables(raw()))
    assert tuple(d.joint for d in cfg.drives) == JOINTS
    assert [c.name for c in cfg.channels] == ["can0", "can1"]
    assert cfg.channel("can0").brs and cfg.imu.node_id == 16 and cfg.rate_hz == 1000.0
    assert [d.node_id for d in cfg.drives_on("can1")] == [4, 5, 6]
    assert cfg.drives[3].direction == -1 and cfg.drives[3].counts_per_rad == pytest.approx(39113.9188)


def test_drives_listed_in_any_order_come_out_in_model_order():
    r = raw()
    r["drives"].reverse()
    assert tuple(d.joint for d in can_config(tables(r)).drives) == JOINTS


def test_a_missing_joint_is_refused_by_the_layer_too():
    f = tables(raw())
    with pytest.raises(CanConfigError, match="one drive per joint"):
        build_can_config(f.can, f.imu, f.drives[:5], JOINTS)


def test_over_budget_layout_refused_with_what_would_fit():
    def classic(r):
        for c in r["can"]["channels"]:
            c["fd"] = False
            c.pop("dbitrate")

    r = raw()
    classic(r)
    with pytest.raises(AppConfigError) as exc:
        can_config(tables(r))
    msg = str(exc.value)
    assert msg.startswith("amber3.toml: ")
    assert "layout over budget: channel 'can0' needs" in msg and "max_load_pct = 70 %" in msg
    assert "at most 1 drive(s) on this bus at 1000 Hz" in msg
    assert "CAN FD 1000000/5000000 bit/s (up to" in msg
    f = tables(r)
    with pytest.raises(BusBudgetError):
        build_can_config(f.can, f.imu, f.drives, JOINTS)
    assert can_config(f, check_budget=False).channels[0].fd is False


def test_mit_drive_ranges_and_reply_id_collision():
    r = raw()
    r["drives"][0].update(protocol="mit", kp=50.0, kd=1.0, p_min=-4.0, p_max=4.0, t_max=30.0, t_min=-30.0)
    for key in ("counts_per_rad", "rated_torque_nm"):
        del r["drives"][0][key]
    # reply_id defaults to 0x000, which NMT uses on a channel with CiA 402 drives.
    with pytest.raises(AppConfigError, match="COB-ID 0x000 used by both NMT and MIT replies on 0x000"):
        can_config(tables(r))
    r["drives"][0]["reply_id"] = 0x7F0
    cfg = can_config(tables(r))
    d = cfg.drives[0]
    assert d.protocol == "mit" and d.mit_ranges.p_max == 4.0 and d.reply_id == 0x7F0
    assert d.rated_torque_nm == 30.0  # the firmware's torque range is the MIT motor's rating
