"""The emulated drive's object dictionary over SDO (canopen's client against the plant on virtual CAN):
the gains the master writes are the gains the drive runs, and the firmware's rules for PDO parameters."""

from __future__ import annotations

import sys
from pathlib import Path

import can
import canopen
import pytest

from amber_hil.drivers import cia402
from amber_hil.drivers import drive_objects as obj
from amber_hil.drivers.cia402 import State
from amber_hil.schema.plant_drives import PlantDrives

sys.path.insert(0, str(Path(__file__).parent))
from can_master import Rig  # noqa: E402


class Sdo:
    """canopen's SDO client on the test master's bus of one channel (its notifier stopped on close)."""

    def __init__(self, bus, node_id):
        self.network = canopen.Network(bus)
        self.network.NOTIFIER_CYCLE = 0.02
        self.network.connect()
        self.node = self.network.add_node(node_id, canopen.import_od(str(obj.CIA402_EDS), node_id))
        self.node.sdo.RESPONSE_TIMEOUT = 2.0

    def __getitem__(self, key):
        index, sub = key
        o = self.node.sdo[index]
        return o if sub is None else o[sub]

    def close(self):
        self.network.notifier.stop(1.0)


@pytest.fixture
def rig(robot, can_config):
    made = []

    def make(**kwargs):
        r = Rig(robot, can_config, **kwargs)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def _torque_step(r, robot, joint, delta):
    """Torque actual of `joint` one cycle after its target steps by `delta` (others hold the squat)."""
    target = robot.initial_pose_rad.copy()
    for _ in range(20):
        r.master.cycle(target=target)
    r.master.cycle(target=target)
    before = r.master.fb[joint].torque
    target[joint] += delta
    r.master.cycle(target=target)  # the new target goes out after this SYNC's answers ...
    r.master.cycle(target=robot.initial_pose_rad)  # ... is committed at this SYNC and acts after it,
    r.master.cycle(target=robot.initial_pose_rad)  # ... so this SYNC's answer, 1 ms later, shows it
    return r.master.scaling[joint].permille_to_torque(r.master.fb[joint].torque - before)


def test_the_gains_the_master_writes_are_the_gains_the_drive_runs(rig, robot, can_config):
    r = rig(drive_config=PlantDrives.realistic(torque_noise_nm=0.0))
    r.master.nmt_start()  # the SDO set-up writes the robot file's K_p = 200 first
    for _ in range(8):
        r.master.cycle(target=None)
    assert all(s is State.OPERATION_ENABLED for s in r.master.states)
    assert r.process.bank.drives[0].gains() == (200.0, 5.0)
    with_200 = _torque_step(r, robot, 0, 0.02)
    sdo = Sdo(r.master_buses["can0"], can_config.drives[0].node_id)
    try:
        sdo[obj.POSITION_GAINS, 1].raw = 100.0  # 0x60FB:01 may change in operation
        assert sdo[obj.POSITION_GAINS, 1].raw == 100.0
    finally:
        sdo.close()
    with_100 = _torque_step(r, robot, 0, 0.02)
    assert with_200 > 1.0  # 200 N*m/rad x 0.02 rad through the current lag
    assert with_100 / with_200 == pytest.approx(0.5, abs=0.03)


def test_an_unconfigured_drive_runs_its_factory_gains_and_mapping(rig, robot, can_config):
    r = rig()
    bank = r.process.bank
    assert bank.drives[1].gains() == (PlantDrives().factory_kp, PlantDrives().factory_kd)
    # Factory mapping: the classic split on both channels, so a master expecting the FD layout
    # without configuring the drive gets frames it cannot use (as on the robot).
    r.master.nmt_start(configure=False)
    r.master.cycle(target=None, served=lambda: r.process.cycles_served >= 1)
    ids = {cob for ch, cob, data in r.master.received if ch == "can0" and 0x181 <= cob <= 0x2FF}
    node = can_config.drives[0].node_id
    assert {0x180 + node, 0x280 + node} <= ids
    sizes = {len(data) for ch, cob, data in r.master.received if cob == 0x180 + node}
    assert sizes == {6}


def test_pdo_parameters_follow_cia301_rules(rig, robot, can_config):
    r = rig()
    node = can_config.drives[0].node_id
    sdo = Sdo(r.master_buses["can0"], node)
    try:
        with pytest.raises(canopen.SdoAbortedError) as e:  # a valid PDO's COB-ID cannot change
            sdo[obj.TPDO_COMM, 1].raw = 0x190 + node
        assert e.value.code == 0x06090030
        sdo[obj.TPDO_COMM, 1].raw = (0x180 + node) | obj.COB_INVALID
        with pytest.raises(canopen.SdoAbortedError) as e:  # entries only while the count is 0
            sdo[obj.TPDO_MAP, 1].raw = obj.mapping_entry(cia402.TORQUE_ACTUAL)
        assert e.value.code == 0x08000022
        sdo[obj.TPDO_MAP, 0].raw = 0
        sdo[obj.TPDO_MAP, 1].raw = 0x60610008  # modes of operation display: not mappable here
        with pytest.raises(canopen.SdoAbortedError) as e:
            sdo[obj.TPDO_MAP, 0].raw = 1
        assert e.value.code == 0x06040041
        sdo[obj.TPDO_MAP, 1].raw = obj.mapping_entry(cia402.TARGET_POSITION)  # an RPDO object in a TPDO
        with pytest.raises(canopen.SdoAbortedError) as e:
            sdo[obj.TPDO_MAP, 0].raw = 1
        assert e.value.code == 0x06040041
        with pytest.raises(canopen.SdoAbortedError) as e:  # this firmware has no event-driven TPDOs
            sdo[obj.TPDO_COMM, 2].raw = 255
        assert e.value.code == 0x06090030
        with pytest.raises(canopen.SdoAbortedError) as e:  # CSP is supported, "homing" 6 too; 2 is no mode
            sdo[obj.MODES_OF_OPERATION, None].raw = 2
        assert e.value.code == 0x06090030
        with pytest.raises(canopen.SdoAbortedError) as e:
            sdo[obj.MOTOR_RATED_TORQUE, None].raw = 1
        assert e.value.code == 0x06010002  # read only
    finally:
        sdo.close()
    # In operational the PDO parameters are locked.
    r.master.nmt_start()
    r.master.cycle(target=None)
    sdo = Sdo(r.master_buses["can0"], node)
    try:
        with pytest.raises(canopen.SdoAbortedError) as e:
            sdo[obj.RPDO_COMM, 5].raw = 100
        assert e.value.code == 0x08000022
    finally:
        sdo.close()


def test_a_gain_above_the_firmware_range_is_clamped_and_reads_back_clamped(rig, can_config):
    r = rig(drive_config=PlantDrives.realistic(joints={"left_knee": {"kp_max": 150.0}}))
    sdo = Sdo(r.master_buses["can0"], can_config.drives[1].node_id)
    try:
        sdo[obj.POSITION_GAINS, 1].raw = 200.0
        assert sdo[obj.POSITION_GAINS, 1].raw == 150.0
    finally:
        sdo.close()
    assert r.process.bank.drives[1].gains()[0] == 150.0


def test_reset_node_restores_the_factory_values_and_the_master_must_configure_again(rig, robot, can_config):
    r = rig()
    r.master.nmt_start()
    r.master.cycle(target=None)
    d = r.process.bank.drives[3]
    assert d.gains() == (200.0, 5.0) and d.heartbeat_s == pytest.approx(0.1)
    bus = r.master_buses["can1"]
    bus.send(
        can.Message(
            arbitration_id=0, data=cia402.encode_nmt(cia402.NmtCommand.RESET_NODE, d.node_id), is_extended_id=False
        )
    )
    r.master.cycle(target=None, served=lambda: r.process.cycles_served >= 2)
    assert d.gains() == (PlantDrives().factory_kp, PlantDrives().factory_kd) and not d.gains_written
    assert d.nmt == cia402.NmtState.PRE_OPERATIONAL
    report = r.master.configure()  # the set-up again (in pre-operational)
    assert report.drives[robot.joint_names[3]]["error"] is None and d.gains() == (200.0, 5.0)
    assert d.objects.get(obj.RPDO_MAP, 0) == 4  # the FD layout: one RPDO with all four objects ...
    assert d.objects.get(obj.RPDO_COMM + 1, obj.PDO_COB_ID) & obj.COB_INVALID  # ... and RPDO2 disabled


def test_an_sdo_segment_without_a_transfer_is_answered_with_an_abort_not_an_exception(robot, can_config):
    """canopen's server cannot abort a transfer it never started (found by the fuzz test): the drive
    answers CiA 301's 'command specifier not valid' itself and keeps running."""
    import can
    import numpy as np

    from amber_hil.sim_plant.drives import DriveBank

    bank = DriveBank(robot, can_config)
    bank.set_plant_state(robot.squat_configuration(), np.zeros(robot.nv), 0.0, 0.0)
    node = can_config.drives[0].node_id
    segment = bytes((0x00, 0xB8, 0x5D, 0xE4, 0xD4, 0xBA, 0xB5, 0xB9))  # download segment, none initiated
    assert (
        bank.handle("can0", can.Message(arbitration_id=0x600 + node, data=segment, is_extended_id=False), 0.0) == "sdo"
    )
    out: list = []
    bank.housekeeping(0.0, out)
    aborts = [m for _, m in out if m.arbitration_id == 0x580 + node]
    assert [bytes(m.data) for m in aborts] == [bytes((0x80, 0, 0, 0, 0x01, 0x00, 0x04, 0x05))]
    assert bank.cia[0].objects.aborts == 1
