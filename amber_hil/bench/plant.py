"""Speed of the simulated plant in lockstep: simulated seconds per wall second, and step times.

Three measurements, AMBER 3 (the default plant file) holding its squat with every drive enabled:
``plant`` (one lockstep cycle of `sim_plant.process` without a bus; wall and CPU-time factors),
``physics`` (`MujocoPlant.advance` alone with a PD hold, per physics step, and the memory blocks the
steps leave allocated) and ``lockstep_can`` (the whole `PlantProcess` thread on python-can's virtual
bus against a minimal master thread). What each covers, and the numbers: docs/plant.md, "Speed".
"""

from __future__ import annotations

import sys
import time

from amber_hil.bench import main, percentiles_us

NAME = "plant"
DESCRIPTION = "simulated plant in lockstep: sim s per wall s (plant alone, dynamics only, over virtual CAN)"


def add_arguments(parser) -> None:
    parser.add_argument("--plant-seconds", type=float, default=5.0, help="simulated seconds per measurement")


def _setup():
    from amber_hil.config import can_config, load_robot_file, robot_description

    file = load_robot_file()
    return robot_description(file), can_config(file)


def _enabled_bank(robot, can_config, settings):
    """Drives configured as the master's SDO set-up leaves them (written without a bus), started, enabled."""
    import can

    from amber_hil.drivers import cia402
    from amber_hil.drivers.drive_objects import drive_parameters
    from amber_hil.sim_plant.drives import DriveBank

    bank = DriveBank(robot, can_config, settings)
    bank.preconfigure(drive_parameters(can_config, robot.limits.torque_nm))
    for c in can_config.channels:
        bank.handle(
            c.name,
            can.Message(arbitration_id=0, data=cia402.encode_nmt(cia402.NmtCommand.START, 0), is_extended_id=False),
            0.0,
        )
    for d in bank.cia:
        for word in (0x06, 0x07, 0x0F):
            d.sm.controlword(word)
        d.target = float(robot.initial_pose_rad[d.index])
        d.changed = True
    bank.commit(0.0)
    return bank


def _master_frames(robot, can_config) -> list:
    """The frames a holding master sends every cycle: each drive's RPDO(s) (enabled, initial pose), SYNC."""
    import can

    from amber_hil.drivers import cia402

    frames = []
    for i, d in enumerate(can_config.drives):
        codec = cia402.Cia402Frames(d.node_id, can_config.channel(d.channel).fd)
        scaling = cia402.Cia402Scaling.from_drive(d)
        values = cia402.PdoValues(word=0x0F, position=scaling.position_to_counts(float(robot.initial_pose_rad[i])))
        frames.extend((d.channel, _owned(m)) for m in codec.rpdo_messages(values))
    sync = can.Message(arbitration_id=cia402.SYNC_ID, data=b"", is_extended_id=False)
    frames.extend((c.name, sync) for c in can_config.channels)
    return frames


def _owned(msg):
    import can

    return can.Message(
        arbitration_id=msg.arbitration_id,
        data=bytes(msg.data),
        is_extended_id=False,
        is_fd=msg.is_fd,
        bitrate_switch=msg.bitrate_switch,
    )


def _plant_alone(robot, can_config, seconds: float, period: float, profile: str) -> dict:
    import gc

    from amber_hil.schema.plant_drives import PlantDrives
    from amber_hil.sim_plant.physics import MujocoPlant
    from amber_hil.sim_plant.profile import load_plant_file

    plant = MujocoPlant(robot, load_plant_file())
    bank = _enabled_bank(robot, can_config, PlantDrives(profile=profile))
    rx = _master_frames(robot, can_config)
    out: list = []
    times = []
    n = round(seconds / period)
    collections = []

    def count_collections(phase: str, info: dict) -> None:
        if phase == "start":
            collections.append(info["generation"])

    gc.callbacks.append(count_collections)
    cpu0 = time.process_time()
    wall0 = time.perf_counter()
    for _ in range(n):
        t0 = time.perf_counter()
        for channel, msg in rx:
            bank.handle(channel, msg, plant.t)
        bank.commit(plant.t)
        plant.advance(period, bank)
        bank.set_plant_state(plant.q, plant.v, plant.torso_pitch, plant.torso_pitch_rate)
        bank.feedback(plant.t, out)
        bank.housekeeping(plant.t, out)
        out.clear()
        times.append(time.perf_counter() - t0)
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    gc.callbacks.remove(count_collections)
    if plant.fallen:
        raise RuntimeError(f"benchmark invalid: the holding plant fell ({plant.fall})")
    if any(s != "OPERATION_ENABLED" for s in bank.drive_states().values()):
        raise RuntimeError(f"benchmark invalid: a drive left operation enabled ({bank.drive_states()})")
    name = "plant" if profile == "ideal" else f"plant_{profile}_drives"
    return {
        f"{name}_sim_s_per_wall_s": plant.t / wall,
        f"{name}_sim_s_per_cpu_s": plant.t / cpu,
        **percentiles_us(times, f"{name}_cycle"),
        f"{name}_substep_us_mean": wall / (n * plant.substeps(period)) * 1e6,
        f"{name}_cycles_over_1ms_count": sum(1 for x in times if x > 1e-3),
        f"{name}_gc_collections_count": len(collections),
    }


class _PdHold:
    """A torque source holding the squat (the drives' gains, saturated), with numpy into `out`."""

    def __init__(self, target, kp: float, kd: float, limit: float) -> None:
        import numpy as np

        self.target, self.kp, self.kd, self.limit = target, kp, kd, limit
        self._e = np.zeros(6)

    def joint_torque(self, t, q, v, out) -> None:
        import numpy as np

        np.subtract(self.target, q[3:], out=self._e)
        self._e *= self.kp
        np.multiply(v[3:], -self.kd, out=out)
        out += self._e
        np.clip(out, -self.limit, self.limit, out=out)


def _physics_alone(robot, seconds: float, period: float) -> dict:
    import gc

    from amber_hil.sim_plant.physics import MujocoPlant
    from amber_hil.sim_plant.profile import load_plant_file

    plant = MujocoPlant(robot, load_plant_file())
    source = _PdHold(robot.initial_pose_rad, 200.0, 5.0, 30.0)
    n = round(seconds / period)
    for _ in range(10):  # warm-up: first calls create caches
        plant.advance(period, source)
    steps = plant.substeps(period)
    gc.disable()
    try:  # memory left behind by the steps: nothing is timed or stored in this loop
        blocks0 = sys.getallocatedblocks()
        for _ in range(n):
            plant.advance(period, source)
        blocks = sys.getallocatedblocks() - blocks0
        times = []
        cpu0 = time.thread_time()
        for _ in range(n):
            t0 = time.thread_time()
            plant.advance(period, source)
            times.append((time.thread_time() - t0) / steps)
        cpu = time.thread_time() - cpu0
    finally:
        gc.enable()
    if plant.fallen:
        raise RuntimeError(f"benchmark invalid: the holding plant fell ({plant.fall})")
    return {
        "physics_sim_s_per_cpu_s": n * period / cpu,
        **percentiles_us(times, "physics_step_cpu"),
        "physics_allocated_blocks_left_count": blocks,
        "physics_steps_count": n * steps,
    }


def _lockstep_can(robot, can_config, seconds: float) -> dict:
    import os

    import can

    from amber_hil.drivers import cia402
    from amber_hil.sim_plant.process import PlantProcess

    tag = f"bench-plant-{os.getpid()}-"
    master = {c.name: can.Bus(interface="virtual", channel=tag + c.name) for c in can_config.channels}
    plant_buses = {c.name: can.Bus(interface="virtual", channel=tag + c.name) for c in can_config.channels}
    process = PlantProcess(robot, can_config, plant_buses, mode="lockstep")
    frames = [cia402.Cia402Frames(d.node_id, can_config.channel(d.channel).fd) for d in can_config.drives]
    scaling = [cia402.Cia402Scaling.from_drive(d) for d in can_config.drives]
    cmd = [cia402.PdoValues() for _ in can_config.drives]
    expected = sum(f.n_tpdo for f in frames) + 1
    sync = can.Message(arbitration_id=cia402.SYNC_ID, data=b"", is_extended_id=False)
    process.start()
    try:
        from amber_hil.drivers.drive_objects import drive_parameters
        from amber_hil.drivers.drive_setup import configure_drives

        configure_drives(master, can_config, drive_parameters(can_config, robot.limits.torque_nm))
        for _name, bus in master.items():
            bus.send(
                can.Message(arbitration_id=0, data=cia402.encode_nmt(cia402.NmtCommand.START), is_extended_id=False)
            )
        n = round(seconds * process.rate_hz)
        times = []
        wall0 = time.perf_counter()
        for k in range(n):
            t0 = time.perf_counter()
            for bus in master.values():
                bus.send(sync)
            got = 0
            while got < expected:
                for bus in master.values():
                    msg = bus.recv(timeout=0.0005)
                    if msg is not None and (0x181 <= msg.arbitration_id <= 0x1FF):
                        got += 1
                if time.perf_counter() - t0 > 1.0:
                    raise RuntimeError("benchmark invalid: the plant stopped answering")
            word = (0x06, 0x07)[k] if k < 2 else 0x0F
            for i, (d, f) in enumerate(zip(can_config.drives, frames)):
                cmd[i].word = word
                cmd[i].position = scaling[i].position_to_counts(float(robot.initial_pose_rad[i]))
                for m in f.rpdo_messages(cmd[i]):
                    master[d.channel].send(m)
            times.append(time.perf_counter() - t0)
        wall = time.perf_counter() - wall0
    finally:
        summary = process.stop()
        for b in list(master.values()) + list(plant_buses.values()):
            b.shutdown()
    if summary["fell"]:
        raise RuntimeError(f"benchmark invalid: the holding plant fell ({summary['fall']})")
    return {
        "lockstep_can_sim_s_per_wall_s": summary["sim_time_s"] / wall,
        **percentiles_us(times, "lockstep_can_cycle"),
        "lockstep_can_plant_step_us_p50": summary["step_us_p50"],
        "lockstep_can_plant_step_us_p99": summary["step_us_p99"],
    }


def run(args) -> dict:
    robot, can_config = _setup()
    seconds = 0.5 if getattr(args, "quick", False) else float(getattr(args, "plant_seconds", 5.0))
    period = 1.0 / can_config.rate_hz
    from amber_hil.sim_plant.profile import load_plant_file

    result = {"control_rate_hz": can_config.rate_hz, "physics_step_us": load_plant_file().physics.timestep_s * 1e6}
    result.update(_plant_alone(robot, can_config, seconds, period, "ideal"))
    result.update(_plant_alone(robot, can_config, seconds, period, "realistic"))
    result.update(_physics_alone(robot, seconds, period))
    result.update(_lockstep_can(robot, can_config, min(seconds, 2.0)))
    return result


if __name__ == "__main__":
    sys.exit(main(sys.modules[__name__]))
