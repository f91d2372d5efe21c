"""The master's SDO set-up of the drives: the EDS, what is written and read back, and every refusal
names the drive, the object and both values. Against canopen's own LocalNode (an SDO server that is
not the project's) and against the simulated robot through `amber-hil sim`."""

from __future__ import annotations

import dataclasses
import itertools
import os
import struct

import can
import canopen
import pytest
from canopen.objectdictionary import ODVariable

from amber_hil.config import can_config as can_config_of
from amber_hil.config import load_robot, load_robot_file
from amber_hil.drivers import cia402
from amber_hil.drivers import drive_objects as obj
from amber_hil.drivers.drive_setup import DriveSetupError, configure_drives

_names = itertools.count()


@pytest.fixture(scope="module")
def robot():
    return load_robot()


@pytest.fixture(scope="module")
def cfg(robot):
    return can_config_of(load_robot_file())


def test_the_eds_loads_and_holds_every_object_the_set_up_uses(cfg, robot):
    od = canopen.import_od(str(obj.CIA402_EDS), 5)
    assert od[obj.RPDO_COMM][obj.PDO_COB_ID].default == 0x205  # $NODEID resolved
    assert od[obj.POSITION_GAINS][1].data_type == canopen.objectdictionary.REAL32
    assert od[0x6040].pdo_mappable and not od[obj.MODES_DISPLAY].pdo_mappable
    for p in obj.drive_parameters(cfg, robot.limits.torque_nm):
        for step in obj.setup_steps(p):
            entry = od[step.index]
            var = entry if isinstance(entry, ODVariable) else entry[step.sub]
            assert var.readable, step
            if step.write:
                assert var.writable, step


def test_the_mapping_written_is_the_codecs_layout(cfg, robot):
    (p, *_) = obj.drive_parameters(cfg, robot.limits.torque_nm)
    steps = {(s.index, s.sub): s.value for s in obj.setup_steps(p) if s.verify}
    fd = cia402.FD_LAYOUT
    assert steps[(obj.RPDO_MAP, 0)] == len(fd.rpdo[0].fields) == 4
    assert [steps[(obj.TPDO_MAP, j)] >> 16 for j in range(1, 5)] == [f.index for f in fd.tpdo[0].fields]
    assert steps[(obj.TPDO_COMM, 1)] == 0x180 + p.node_id and steps[(obj.TPDO_COMM + 1, 1)] & obj.COB_INVALID
    classic = dataclasses.replace(p, fd=False)
    steps = {(s.index, s.sub): s.value for s in obj.setup_steps(classic) if s.verify}
    assert steps[(obj.RPDO_MAP + 1, 0)] == 2 and steps[(obj.RPDO_COMM + 1, 1)] == 0x300 + p.node_id


class LocalDrive:
    """canopen's LocalNode on our EDS as a stand-in drive on a virtual bus: a plain object store.
    `follows_mode`: writing 0x6060 updates 0x6061 (a drive that switches mode)."""

    def __init__(self, channel: str, node_id: int, follows_mode: bool = True):
        self.network = canopen.Network()
        self.network.connect(interface="virtual", channel=channel, receive_own_messages=False)
        self.node = self.network.create_node(node_id, str(obj.CIA402_EDS))
        if follows_mode:

            def on_write(index, subindex, od, data):  # noqa: ARG001 (canopen's callback signature)
                if index == obj.MODES_OF_OPERATION:
                    self.node.data_store.setdefault(obj.MODES_DISPLAY, {})[0] = bytes(data)

            self.node.add_write_callback(on_write)

    def close(self):
        self.network.disconnect()


@pytest.fixture
def one_drive(cfg, robot):
    """(master bus, can config with one drive on one channel, its parameters, LocalDrive factory)."""
    channel = f"setup-test-{os.getpid()}-{next(_names)}"
    made = []
    master = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    ch = dataclasses.replace(cfg.channels[0], name="can0")
    one = dataclasses.replace(cfg, channels=(ch,), drives=(cfg.drives[0],), imu=None)
    (params,) = obj.drive_parameters(one, robot.limits.torque_nm[:1])

    def drive(**kw):
        d = LocalDrive(channel, params.node_id, **kw)
        made.append(d)
        return d

    yield {"can0": master}, one, params, drive
    for d in made:
        d.close()
    master.shutdown()


def test_a_standard_sdo_server_is_configured_and_every_value_reads_back(one_drive):
    buses, one, params, drive = one_drive
    d = drive()
    report = configure_drives(buses, one, (params,), timeout_s=1.0)
    row = report.drives["left_hip"]
    assert row["error"] is None
    assert row["sdo_transfers"] == sum(
        s.write + s.verify + 3 * (s.check is obj.Check.RESOLUTION) for s in obj.setup_steps(params)
    )
    store = d.node.data_store
    assert struct.unpack("<f", store[obj.POSITION_GAINS][1])[0] == 200.0
    assert store[obj.MODES_OF_OPERATION][0] == bytes([8])
    assert struct.unpack("<I", store[obj.TPDO_MAP][1])[0] == obj.mapping_entry(cia402.STATUSWORD)
    assert struct.unpack("<H", store[obj.RPDO_COMM][obj.PDO_EVENT_TIMER])[0] == params.rpdo_timeout_ms


def test_a_drive_that_does_not_switch_to_csp_is_refused(one_drive):
    buses, one, params, drive = one_drive
    drive(follows_mode=False)
    with pytest.raises(DriveSetupError) as e:
        configure_drives(buses, one, (params,), timeout_s=1.0)
    assert str(e.value) == (
        "drive left_hip (node 1): 0x6061 modes of operation display reads 0 (no mode), "
        "expected 8 (cyclic synchronous position)"
    )


def test_a_robot_file_that_disagrees_with_the_drive_is_refused_naming_both_values(one_drive):
    buses, one, params, drive = one_drive
    drive()
    wrong = dataclasses.replace(params, rated_torque_nm=25.0)
    with pytest.raises(
        DriveSetupError,
        match=r"drive left_hip \(node 1\): 0x6076 motor rated torque \(mN\*m\) "
        r"reads 30000, robot file says 25000 \(\[\[drives\]\] left_hip "
        r"rated_torque_nm = 25.0\)",
    ):
        configure_drives(buses, one, (wrong,), timeout_s=1.0)
    wrong = dataclasses.replace(params, counts_per_rad=40000.0)
    with pytest.raises(
        DriveSetupError,
        match=r"0x608F/0x6091 encoder resolution reads 8192 increments per 1 motor "
        r"rev x gear 30:1 = 39113.9188 counts/rad, robot file says 40000.0",
    ):
        configure_drives(buses, one, (wrong,), timeout_s=1.0)


def test_a_drive_that_does_not_answer_is_named(one_drive):
    buses, one, params, _ = one_drive  # no drive on the bus
    with pytest.raises(DriveSetupError, match=r"drive left_hip \(node 1\): no SDO answer for 0x1000 device type"):
        configure_drives(buses, one, (params,), timeout_s=0.05)


def _sim(tmp_path, capsys, drives: str) -> tuple[int, str]:
    """`amber-hil sim` on a plant file whose drives are the ideal profile's but for `drives` ([drives...])."""
    from amber_hil.cli import main

    plant_file = tmp_path / "plant.toml"
    plant_file.write_text('base = "ideal"\n' + drives)
    code = main(
        [
            "sim",
            "--bus",
            "virtual",
            "--steps",
            "1",
            "--plant",
            str(plant_file),
            "--rrd",
            str(tmp_path / "r.rrd"),
            "--summary",
            str(tmp_path / "s.json"),
        ]
    )
    return code, capsys.readouterr().out


def test_sim_refuses_to_start_when_a_drive_reads_back_another_gain(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("RERUN_ANALYTICS", "0")
    # The left knee's firmware clamps K_p at 150 N*m/rad; the robot file asks for 200.
    code, out = _sim(tmp_path, capsys, "[drives.joints.left_knee]\nkp_max = 150.0\n")
    assert code == 1
    assert (
        "start refused: drive left_knee (node 2): 0x60FB:01 position loop Kp reads 150.0, robot file says "
        "200.0 ([[drives]] left_knee kp = 200.0)"
    ) in out
    assert "REFUSED" in out and "not needed: NMT start never sent" in out
    import json

    s = json.loads((tmp_path / "s.json").read_text())
    assert s["stopped_by"] == "refused" and s["steps_completed"] == 0
    assert set(s["plant"]["drive_states"].values()) == {"SWITCH_ON_DISABLED"}  # never started, no torque
    assert all(d["nmt"] == "PRE_OPERATIONAL" for d in s["plant"]["drives"].values())


def test_sim_refuses_a_drive_without_csp(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("RERUN_ANALYTICS", "0")
    code, out = _sim(tmp_path, capsys, "[drives.joints.right_hip]\nsupported_modes = [1, 3]\n")
    assert code == 1
    assert (
        "drive right_hip (node 4): 0x6502 supported drive modes reads 0x00000005 (1 profile position, "
        "3 profile velocity): no cyclic synchronous position (8)"
    ) in out
