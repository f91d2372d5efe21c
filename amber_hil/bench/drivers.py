"""What one CAN cycle costs in the driver layer: `ActuatorBus` against six emulated CiA 402 drives and
the IMU (device side built from the same codecs) on python-can's `virtual` bus, the AMBER 3 layout
(two FD channels). Two measurements:

- ``inline``: the device answers in the master's thread (queues pre-filled), so the time is the
  master's own CPU per cycle: drain + SYNC + decode 7 frames + convert + encode/send 6 RPDOs;
- ``threaded``: the device in its own thread, the master blocking in `collect` until the last frame:
  the round trip a lockstep run sees (python-can's virtual bus hands frames across threads).
"""

from __future__ import annotations

import sys
import threading
import time

import numpy as np

from amber_hil.bench import main, percentiles_us

NAME = "drivers"
DESCRIPTION = "ActuatorBus cycle on the virtual bus: master CPU per cycle, threaded round trip"


class _Device:
    """Minimal device side: CiA 402 drives that answer SYNC and obey controlwords, and the IMU."""

    def __init__(self, cfg, buses):
        from amber_hil.drivers import cia402, imu

        self.cia402, self.buses, self.cfg = cia402, buses, cfg
        self.drives = []
        for d in cfg.drives:
            sm = cia402.Cia402StateMachine()
            sm.event(cia402.Event.INIT_DONE)
            fd = cfg.channel(d.channel).fd
            self.drives.append((d, cia402.Cia402Frames(d.node_id, fd), sm, cia402.PdoValues(), cia402.PdoValues()))
        self.imu = imu.ImuFrames(cfg.imu.node_id, cfg.channel(cfg.imu.channel).fd)

    def service(self, timeout: float) -> None:
        c = self.cia402
        for name, bus in self.buses.items():
            t = timeout
            while (msg := bus.recv(t)) is not None:
                t = 0.0
                if msg.arbitration_id == c.SYNC_ID:
                    for d, frames, sm, tx, _ in self.drives:
                        if d.channel == name:
                            tx.word = sm.statusword()
                            for m in frames.tpdo_messages(tx):
                                bus.send(m)
                    if self.cfg.imu.channel == name:
                        bus.send(self.imu.encode(0.01, 0.0))
                    continue
                for d, frames, sm, tx, rx in self.drives:
                    if d.channel == name and msg.arbitration_id in frames.rpdo_ids:
                        frames.decode_rpdo(0, msg.data, rx)
                        sm.controlword(rx.word)
                        if sm.state is c.State.OPERATION_ENABLED:
                            tx.position = rx.position
                        break


def _rig():
    from amber_hil.config import can_config, load_robot_file
    from amber_hil.drivers.actuator_bus import ActuatorBus
    from amber_hil.drivers.bus import open_buses

    cfg = can_config(load_robot_file())
    ns = f"bench-{time.monotonic_ns()}-"
    dev_buses = open_buses(cfg, "virtual", ns)
    buses = open_buses(cfg, "virtual", ns)
    return ActuatorBus(cfg, buses), _Device(cfg, dev_buses), list(buses.values()) + list(dev_buses.values())


def run(args) -> dict:
    n = 300 if args.quick else 3000
    zeros = np.zeros(6)
    out: dict[str, float] = {}

    master, dev, all_buses = _rig()
    try:
        master.enable()
        samples, stale = [], 0
        for k in range(n + 20):
            dev.service(0.0)
            t0 = time.perf_counter()
            master.send_sync()
            t1 = time.perf_counter()
            dev.service(0.0)
            t2 = time.perf_counter()
            fb = master.collect(time.monotonic() + 0.01)
            master.send_setpoints(fb.position, zeros, zeros)
            t3 = time.perf_counter()
            if k >= 20:
                samples.append((t1 - t0) + (t3 - t2))
                stale += int(not fb.all_fresh)
        out.update(percentiles_us(samples, "inline_master_cycle"))
        out["inline_stale_cycles_count"] = stale
    finally:
        for b in all_buses:
            b.shutdown()

    master, dev, all_buses = _rig()
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            dev.service(0.001)

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        master.enable()
        samples, stale = [], 0
        for k in range(n + 20):
            t0 = time.perf_counter()
            master.send_sync()
            fb = master.collect(time.monotonic() + 0.05)
            t1 = time.perf_counter()
            master.send_setpoints(fb.position, zeros, zeros)
            if k >= 20:
                samples.append(t1 - t0)
                stale += int(not fb.all_fresh)
        out.update(percentiles_us(samples, "threaded_sync_to_feedback"))
        out["threaded_stale_cycles_count"] = stale
    finally:
        stop.set()
        th.join()
        for b in all_buses:
            b.shutdown()
    return out


if __name__ == "__main__":
    sys.exit(main(sys.modules[__name__]))
