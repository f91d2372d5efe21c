"""How long the drives' SDO set-up at start takes: six emulated drives, the master's full write and
read-back (`drivers.drive_setup`), repeated.

The plant (`sim_plant.process.PlantProcess`, lockstep, before its first SYNC) serves the SDO requests
as a thread on python-can's virtual bus; the master's canopen client runs in this process. Each
repetition resets every node (NMT reset node: factory values again) so every repetition configures
from scratch. Reported: wall time per set-up (median, p99) and per SDO transfer, and the CPU time of
this process per set-up (both sides share it: it bounds what the set-up costs the machine). On the
robot the transfer time is the bus's and the drives' (an expedited SDO is two 8-byte frames).
"""

from __future__ import annotations

import sys
import time

from amber_hil.bench import main, percentiles_us

NAME = "drive_setup"
DESCRIPTION = "SDO set-up of six drives at start (write + read back), against the plant on virtual CAN"


def add_arguments(parser) -> None:
    parser.add_argument("--drive-setup-repeats", type=int, default=20, help="set-ups to time")


def run(args) -> dict:
    import os

    import can

    from amber_hil.config import can_config, load_robot_file, robot_description
    from amber_hil.drivers import cia402
    from amber_hil.drivers.drive_objects import drive_parameters
    from amber_hil.drivers.drive_setup import configure_drives
    from amber_hil.sim_plant.process import PlantProcess

    file = load_robot_file()
    robot, cfg = robot_description(file), can_config(file)
    params = drive_parameters(cfg, robot.limits.torque_nm)
    repeats = 3 if getattr(args, "quick", False) else int(getattr(args, "drive_setup_repeats", 20))
    tag = f"bench-setup-{os.getpid()}-"
    master = {c.name: can.Bus(interface="virtual", channel=tag + c.name) for c in cfg.channels}
    plant_buses = {c.name: can.Bus(interface="virtual", channel=tag + c.name) for c in cfg.channels}
    process = PlantProcess(robot, cfg, plant_buses, mode="lockstep")
    process.start()
    walls, cpus, transfers = [], [], 0
    reset = can.Message(arbitration_id=0, data=cia402.encode_nmt(cia402.NmtCommand.RESET_NODE, 0), is_extended_id=False)
    try:
        for _ in range(repeats):
            for bus in master.values():
                bus.send(reset)
            time.sleep(0.05)  # the plant takes the reset before the first request
            cpu0, wall0 = time.process_time(), time.perf_counter()
            report = configure_drives(master, cfg, params, timeout_s=5.0)
            walls.append(time.perf_counter() - wall0)
            cpus.append(time.process_time() - cpu0)
            transfers = report.transfers
    finally:
        process.stop()
        for b in list(master.values()) + list(plant_buses.values()):
            b.shutdown()
    walls.sort()
    return {
        "drives_count": len(params),
        "sdo_transfers_count": transfers,
        **percentiles_us(walls, "setup_wall"),
        **percentiles_us(cpus, "setup_cpu"),
        "transfer_wall_us_median": walls[len(walls) // 2] / transfers * 1e6,
    }


if __name__ == "__main__":
    sys.exit(main(sys.modules[__name__]))
