"""A minimal CiA 402 master for the plant's tests: NMT start, enable with the current position, SYNC."""

from __future__ import annotations

import itertools
import os
import time

import can
import numpy as np

from amber_hil.drivers import cia402
from amber_hil.drivers.cia402 import State
from amber_hil.drivers.imu import imu_cob_id, unpack_imu
from amber_hil.sim_plant.process import PlantProcess

_names = itertools.count()


class TestMaster:
    __test__ = False  # not a pytest class

    """Speaks to the plant over `buses` (channel → bus) with `can_config`'s drives, one cycle at a time."""

    def __init__(self, can_config, buses, robot):
        self.cfg = can_config
        self.buses = buses
        self.robot = robot
        self.frames = [cia402.Cia402Frames(d.node_id, can_config.channel(d.channel).fd) for d in can_config.drives]
        self.scaling = [cia402.Cia402Scaling.from_drive(d) for d in can_config.drives]
        self.fb = [cia402.PdoValues() for _ in can_config.drives]
        self.cmd = [cia402.PdoValues() for _ in can_config.drives]
        self.position = np.full(len(can_config.drives), np.nan)
        self.states = [State.UNKNOWN] * len(can_config.drives)
        self.imu = None
        self.emcy: list[tuple[str, int, int]] = []
        self.heartbeats: list[tuple[int, int]] = []
        self.received: list[tuple[str, int, bytes]] = []
        self.silent: set[int] = set()  # drive indices whose RPDOs are not sent
        self._tpdo = {}
        for i, (d, f) in enumerate(zip(can_config.drives, self.frames)):
            for part, cob in enumerate(f.tpdo_ids):
                self._tpdo[(d.channel, cob)] = (i, part)
        self._expected = sum(f.n_tpdo for f in self.frames) + (1 if can_config.imu else 0)

    def configure(self, timeout_s: float = 2.0):
        """The master's SDO set-up of every drive (drivers.drive_setup), as a run does before NMT start."""
        from amber_hil.drivers.drive_objects import drive_parameters
        from amber_hil.drivers.drive_setup import configure_drives

        return configure_drives(
            self.buses,
            self.cfg,
            drive_parameters(self.cfg, self.robot.limits.torque_nm),
            timeout_s=timeout_s,
            on_frame=self._on_frame,
        )

    def _on_frame(self, name, msg):
        if 0x701 <= msg.arbitration_id <= 0x77F:
            self.heartbeats.append((msg.arbitration_id - 0x700, msg.data[0]))

    def nmt_start(self, configure: bool = True):
        """NMT start to every node; first the SDO set-up (`configure`), as the loop does."""
        if configure:
            self.configure()
        for _name, bus in self.buses.items():
            bus.send(
                can.Message(
                    arbitration_id=cia402.NMT_ID,
                    data=cia402.encode_nmt(cia402.NmtCommand.START, 0),
                    is_extended_id=False,
                )
            )

    def cycle(self, goal=State.OPERATION_ENABLED, target=None, timeout=20.0, served=None):
        """SYNC on every channel, collect the replies, then send RPDOs toward `goal` (target: model order).

        `timeout`: a generous deadline for the replies (a loaded machine is slow, not wrong); a cycle
        normally ends as soon as every reply is in.

        `served`: a callable true once the plant has sent this cycle's answers (lockstep): then the
        replies are drained exactly, whatever was lost, instead of waiting for all of them.
        """
        for bus in self.buses.values():
            bus.send(can.Message(arbitration_id=cia402.SYNC_ID, data=b"", is_extended_id=False))
        got = 0
        end = time.monotonic() + timeout
        if served is not None:
            while not served() and time.monotonic() < end:
                time.sleep(0.0001)
        while (got < self._expected and time.monotonic() < end) or served is not None:
            drained = True
            for name, bus in self.buses.items():
                msg = bus.recv(timeout=0.0 if served is not None else 0.001)
                if msg is None:
                    continue
                drained = False
                if msg is None:
                    continue
                self.received.append((name, msg.arbitration_id, bytes(msg.data)))
                key = (name, msg.arbitration_id)
                i, part = self._tpdo.get(key, (None, 0))
                if i is not None and len(msg.data) == self.frames[i].tpdo_sizes[part]:
                    self.frames[i].decode_tpdo(part, msg.data, self.fb[i])
                    self.states[i] = cia402.decode_statusword(self.fb[i].word)
                    self.position[i] = self.scaling[i].counts_to_position(self.fb[i].position)
                    got += 1
                elif (
                    self.cfg.imu
                    and name == self.cfg.imu.channel
                    and msg.arbitration_id == imu_cob_id(self.cfg.imu.node_id)
                ):
                    self.imu = unpack_imu(msg.data)
                    got += 1
                elif 0x081 <= msg.arbitration_id <= 0x0FF:
                    code, reg, _ = cia402.decode_emcy(msg.data)
                    self.emcy.append((name, msg.arbitration_id - 0x80, code))
                elif 0x701 <= msg.arbitration_id <= 0x77F:
                    self.heartbeats.append((msg.arbitration_id - 0x700, msg.data[0]))
            if served is not None and drained:
                break
        for i, (d, f) in enumerate(zip(self.cfg.drives, self.frames)):
            if i in self.silent:
                continue
            c = self.cmd[i]
            previous = c.word
            c.word = cia402.controlword_toward(self.states[i], goal, previous, allow_fault_reset=False)
            q_d = self.position[i] if target is None else target[i]
            c.position = self.scaling[i].position_to_counts(0.0 if np.isnan(q_d) else q_d)
            c.velocity = 0
            c.torque = 0
            for m in f.rpdo_messages(c):
                self.buses[d.channel].send(m)
        return got


class Rig:
    """Plant thread + test master on a fresh pair of virtual buses per channel."""

    def __init__(self, robot, can_config, **kwargs):
        tag = f"plant-test-{os.getpid()}-{next(_names)}-"
        self.master_buses = {c.name: can.Bus(interface="virtual", channel=tag + c.name) for c in can_config.channels}
        self.plant_buses = {c.name: can.Bus(interface="virtual", channel=tag + c.name) for c in can_config.channels}
        self.process = PlantProcess(robot, can_config, self.plant_buses, **kwargs)
        self.master = TestMaster(can_config, self.master_buses, robot)
        self.process.start()

    def close(self):
        summary = self.process.stop()
        for b in itertools.chain(self.master_buses.values(), self.plant_buses.values()):
            b.shutdown()
        return summary
