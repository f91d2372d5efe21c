"""The master `ActuatorBus` and the simulated AMBER 3's emulated drives, cycle by cycle over vcan0/vcan1.

The plant (`sim_plant.process.PlantProcess`, lockstep: one control period per SYNC pair) runs in a
thread with its own SocketCAN sockets; the master has its own. Every frame between them goes through
the kernel: SYNC, NMT, the CiA 402 enable sequence, TPDOs, RPDOs, IMU, heartbeats and EMCY.
The robot's channels can0/can1 are mapped onto vcan0/vcan1; the robot file is otherwise the packaged one.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from amber_hil.config import can_config, read_robot_document, robot_description, validate_robot_file
from amber_hil.drivers import cia402
from amber_hil.drivers.actuator_bus import ActuatorBus
from amber_hil.drivers.bus import close_buses, open_bus
from amber_hil.drivers.cia402 import State
from amber_hil.sim_plant.process import BusSpec, PlantProcess
from amber_hil.sim_plant.process import open_buses as open_plant_buses

pytestmark = pytest.mark.vcan

LINKS = {"can0": "vcan0", "can1": "vcan1"}
# Lockstep has no real-time budget; the deadline only bounds a lost frame (TCG guests are ~30x slower).
DEADLINE_S = 2.0
ENABLE_CYCLES_MAX = 6
LAYOUTS = {
    "fd-1kHz": {"fd": True, "rate_hz": 1000},
    # Classic CAN carries 3 drives per bus with the split PDOs only up to ~445 Hz (drivers.budget).
    "classic-250Hz": {"fd": False, "rate_hz": 250},
}


def robot_file(fd: bool, rate_hz: int) -> dict:
    raw = read_robot_document().doc
    raw["can"]["rate_hz"] = rate_hz
    for channel in raw["can"]["channels"]:
        channel["interface"] = "socketcan"
        if not fd:
            channel["fd"] = False
            channel.pop("dbitrate", None)
    return raw


class Rig:
    """Plant thread + master on two sets of sockets on the same vcan links."""

    def __init__(self, raw: dict, interface: str = "socketcan", **plant_kwargs) -> None:
        file = validate_robot_file(raw, lambda loc: "robot.toml")
        self.robot = robot_description(file)
        self.cfg = can_config(file)
        links = LINKS if interface == "socketcan" else {n: f"rig-{time.monotonic_ns()}-{n}" for n in LINKS}
        self.plant_buses = open_plant_buses(BusSpec(interface, links), self.cfg)
        self.master_buses = {
            c.name: open_bus(dataclasses.replace(c, name=links[c.name]), interface) for c in self.cfg.channels
        }
        self.plant = PlantProcess(self.robot, self.cfg, self.plant_buses, mode="lockstep", seed=3, **plant_kwargs)
        self.master = ActuatorBus(self.cfg, self.master_buses, served_frames=True)
        self.squat = self.robot.squat_configuration()[3:].copy()
        self.zeros = np.zeros(len(self.squat))
        self.plant.start()

    def cycle(self, send_setpoints: bool = True):
        self.master.send_sync()
        fb = self.master.collect(time.monotonic() + DEADLINE_S)
        if send_setpoints:
            self.master.send_setpoints(self.squat, self.zeros, self.zeros)
        return fb

    def enable(self) -> int:
        from amber_hil.drivers.drive_objects import drive_parameters

        self.master.configure_drives(drive_parameters(self.cfg, self.robot.limits.torque_nm))  # as the loop does
        self.master.enable()
        for k in range(1, ENABLE_CYCLES_MAX + 1):
            self.cycle()
            if self.master.all_enabled:
                return k
        pytest.fail(f"drives not enabled after {ENABLE_CYCLES_MAX} cycles: {self.master.states()}")

    def close(self) -> dict:
        summary = self.plant.stop(timeout=10.0)
        close_buses(self.master_buses)
        close_buses(self.plant_buses)
        return summary


@pytest.fixture
def rig(request):
    made = []

    def build(raw, **kwargs):
        made.append(Rig(raw, **kwargs))
        return made[-1]

    yield build
    for r in made:
        if not r.plant.done.is_set():
            r.close()


@pytest.mark.parametrize("layout", LAYOUTS, ids=list(LAYOUTS))
def test_master_enables_the_emulated_drives_and_holds_the_squat(vcan_links, rig, layout):
    r = rig(robot_file(**LAYOUTS[layout]))
    # The drives answer a SYNC with the joint state at it, and the plant then steps the period: keep
    # the state each step starts from, the state of the SYNC just answered.
    at_sync = []
    step = r.plant._advance

    def advance():
        at_sync[:] = [r.plant.plant.q[3:].copy()]
        step()

    r.plant._advance = advance
    enable_cycles = r.enable()
    hold_cycles = 40
    fresh = imu_fresh = 0
    for _ in range(hold_cycles):
        fb = r.cycle()
        fresh += fb.all_fresh
        imu_fresh += fb.imu_fresh
    position = fb.position.copy()
    summary = r.close()
    plant_q = at_sync[0]

    assert summary["error"] is None, summary["error"]
    assert summary["cycles"] == enable_cycles + hold_cycles  # lockstep: exactly one period per SYNC pair
    assert (fresh, imu_fresh) == (hold_cycles, hold_cycles)
    assert all(s is State.OPERATION_ENABLED for s in r.master.states())
    assert set(summary["drive_states"].values()) == {State.OPERATION_ENABLED.name}, summary["drive_states"]
    # The feedback the master decoded is the plant's joint state at the last SYNC, to one encoder count.
    np.testing.assert_allclose(position, plant_q, atol=1.0 / 39113.9188)
    # Holding the squat target with the drives' own PD (kp 200 N*m/rad against gravity): the robot
    # stands, sagging by a few centiradians at most over these 0.04-0.18 s.
    assert not summary["fell"], summary["fall"]
    np.testing.assert_allclose(position, r.squat, atol=0.1)
    assert summary["can"]["unknown_id"] == summary["can"]["bad_length"] == 0
    for name in r.master.channel_names:
        c = r.master.counters[name]
        assert c.unknown == c.bad_length == c.late == c.tx_errors == c.rx_errors == 0, (name, c.as_dict())
        assert c.frames_rx > 0 and c.frames_tx > 0


def test_silent_master_trips_the_drive_watchdog_and_the_emcy_arrives(vcan_links, rig):
    r = rig(robot_file(fd=True, rate_hz=1000))
    r.enable()
    for _ in range(3):
        r.cycle()
    # SYNC keeps coming but no RPDOs: the drives' command watchdog (20 ms of plant time) must quick stop.
    watchdog_cycles = int(np.ceil(r.cfg.rpdo_timeout_ms / 1000.0 * r.cfg.rate_hz)) + 5
    for _ in range(watchdog_cycles):
        fb = r.cycle(send_setpoints=False)
    fb = r.cycle(send_setpoints=False)
    summary = r.close()
    assert summary["error"] is None, summary["error"]
    assert summary["can"]["watchdog_quick_stops"] == len(r.squat)
    assert all(s is State.QUICK_STOP_ACTIVE for s in r.master.states()), r.master.states()
    np.testing.assert_array_equal(fb.emcy_code, np.full(len(r.squat), cia402.EMCY_COMMUNICATION_TIMEOUT))
    assert (fb.emcy_count >= 1).all()
