"""The 1 kHz budget: the loop thread's own CPU per cycle (controller + CAN I/O) on real SocketCAN.

SocketCAN exists on the development machines only inside the TCG-emulated VM of deploy/vcan-vm,
where everything runs many times slower, and not by one factor: pure Python ~30x, small numpy
products ~200x, socket syscalls ~8x (docs/performance.md, "The 1 kHz budget"). So the figure is
measured in two stages with a calibration timed on both sides:

- guest (`--budget-out FILE`, a host with SocketCAN links can0/can1): a lockstep `sim` run at the
  robot file's rate (1 kHz) on socketcan with the cycle profile attached, plus the calibration.
- host (`--budget-vm FILE`): the same calibration here, the same run on udp_multicast here (the
  native compute parts), and the guest's CAN I/O parts scaled by the I/O factor below.

Calibration: `compute` = controller ticks of the unified controller from the squat (the tick's
own code: pinocchio, numpy, OSQP), `syscall` = 16-byte UDP loopback send + recv round trips,
`framing` = the Python of one frame through python-can's SocketCAN send and receive without the
socket calls (build, dissect, the received Message), and in the guest `socketcan` = one frame sent
and received through two python-can SocketCAN buses on can0. The guest's CAN I/O is scaled by the
I/O factor: that round trip in the guest over its estimate here (the framing measured here plus
the round trip's remaining socket work scaled by the syscall factor).
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from amber_hil.bench import main

NAME = "budget"
DESCRIPTION = "1 kHz budget: loop CPU per cycle on SocketCAN (in the vcan VM), calibrated and scaled to this host"

# Parts of `loop.cycle_profile.PARTS` that are CAN I/O (python-can socketcan calls: syscalls plus
# python-can's framing) and those that are computation on the loop thread.
IO_PARTS = ("sync", "feedback_wait", "decode", "send")
COMPUTE_PARTS = ("estimate", "qp_build", "solve", "setpoints", "telemetry", "ops")
TARGET_P99_US = 600.0


def add_arguments(group: argparse._ArgumentGroup) -> None:
    group.add_argument(
        "--budget-out", type=Path, default=None, help="guest stage: write the per-cycle samples (JSON) here"
    )
    group.add_argument(
        "--budget-vm", type=Path, default=None, help="host stage: the guest's --budget-out file to calibrate and scale"
    )
    group.add_argument("--budget-duration", type=float, default=1.5, help="simulated seconds of the profiled run")
    group.add_argument(
        "--budget-bus", default="socketcan", help="guest stage: the bus of the profiled run (socketcan; others to test)"
    )
    group.add_argument("--budget-ticks", type=int, default=200, help="controller ticks of the compute calibration")
    group.add_argument("--budget-roundtrips", type=int, default=2000, help="UDP round trips of the syscall calibration")


def calibrate(ticks: int, roundtrips: int) -> dict[str, float]:
    """CPU per unit of the two reference workloads, µs (median over units, after a warm-up)."""
    from amber_hil.config import load_robot
    from amber_hil.controller import make_controller
    from amber_hil.controller.config import ControllerConfig
    from amber_hil.controller.types import ControlResult, RobotState
    from amber_hil.sim_plant.physics import MujocoPlant
    from amber_hil.sim_plant.profile import load_plant_file

    robot = load_robot()
    config = ControllerConfig.build(robot).with_gait(n_steps=1)
    plant = MujocoPlant(robot, load_plant_file("ideal"))
    plant.reset(robot.squat_configuration())
    state, out = RobotState(), ControlResult()
    state.t, state.q[:], state.v[:], state.contact[:] = plant.t, plant.q, plant.v, plant.contact
    ctrl = make_controller("unified", robot, config)
    ctrl.reset(state, 0.0)
    cpu = np.zeros(ticks)
    for k in range(ticks):  # the same standing state every tick, the controller's clock advancing
        state.t = k * config.control_period_s
        c0 = time.thread_time_ns()
        ctrl.step(state, out)
        cpu[k] = (time.thread_time_ns() - c0) / 1e3
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        a.bind(("127.0.0.1", 0))
        b.bind(("127.0.0.1", 0))
        dest, payload = b.getsockname(), bytes(16)
        rt = np.zeros(roundtrips)
        for k in range(roundtrips):
            c0 = time.thread_time_ns()
            a.sendto(payload, dest)
            b.recv(64)
            rt[k] = (time.thread_time_ns() - c0) / 1e3
    finally:
        a.close()
        b.close()
    warm = ticks // 10
    return {
        "compute_us": float(np.median(cpu[warm:])),
        "syscall_us": float(np.median(rt[roundtrips // 10 :])),
        "framing_us": _framing_us(roundtrips),
    }


def _calibration_frame():
    import can

    return can.Message(arbitration_id=0x181, data=bytes(range(12)), is_fd=True, is_extended_id=False)


def _framing_us(n: int) -> float:
    """CPU µs of python-can SocketCAN's Python per frame sent and received, without the socket calls:
    `build_can_frame`, then what `capture_message` does with the bytes (dissect, timestamp, Message)."""
    import can
    from can.interfaces.socketcan import constants
    from can.interfaces.socketcan.socketcan import RECEIVED_TIMESTAMP_STRUCT, build_can_frame, dissect_can_frame

    msg = _calibration_frame()
    stamp = RECEIVED_TIMESTAMP_STRUCT.pack(1, 2)
    cpu = np.zeros(n)
    for k in range(n):
        c0 = time.thread_time_ns()
        frame = build_can_frame(msg)
        can_id, dlc, flags, data = dissect_can_frame(frame)
        seconds, nanoseconds = RECEIVED_TIMESTAMP_STRUCT.unpack_from(stamp)
        can.Message(
            timestamp=seconds + nanoseconds * 1e-9,
            channel="can0",
            arbitration_id=can_id & 0x7FF,
            is_extended_id=bool(can_id & constants.CAN_EFF_FLAG),
            is_remote_frame=bool(can_id & constants.CAN_RTR_FLAG),
            is_error_frame=bool(can_id & constants.CAN_ERR_FLAG),
            is_fd=len(frame) == constants.CANFD_MTU,
            is_rx=True,
            bitrate_switch=bool(flags & constants.CANFD_BRS),
            error_state_indicator=bool(flags & constants.CANFD_ESI),
            dlc=dlc,
            data=data,
        )
        cpu[k] = (time.thread_time_ns() - c0) / 1e3
    return float(np.median(cpu[n // 10 :]))


def socketcan_roundtrip_us(n: int, channel: str = "can0") -> float:
    """CPU µs of one FD frame sent on one python-can SocketCAN bus and received on another (guest)."""
    import can

    a = can.Bus(interface="socketcan", channel=channel, fd=True, receive_own_messages=False)
    b = can.Bus(interface="socketcan", channel=channel, fd=True, receive_own_messages=False)
    try:
        msg = _calibration_frame()
        cpu = np.zeros(n)
        for k in range(n):
            c0 = time.thread_time_ns()
            a.send(msg)
            if b.recv(1.0) is None:
                raise RuntimeError(f"calibration: a frame sent on {channel} did not arrive")
            cpu[k] = (time.thread_time_ns() - c0) / 1e3
    finally:
        a.shutdown()
        b.shutdown()
    return float(np.median(cpu[n // 10 :]))


def io_factor(vm: dict[str, float], here: dict[str, float]) -> float:
    """Guest / host for python-can's SocketCAN frame round trip: its Python (framing, measured on
    both sides) at the host's speed, the rest (socket calls) scaled by the syscall factor."""
    syscall_factor = vm["syscall_us"] / here["syscall_us"]
    socket_work_vm = max(0.0, vm["socketcan_us"] - vm["framing_us"])
    return vm["socketcan_us"] / (here["framing_us"] + socket_work_vm / syscall_factor)


def profiled_run(bus: str, duration_s: float) -> tuple[dict[str, list[float]], dict]:
    """A lockstep unified run of `duration_s` on `bus` with the cycle profile: per-cycle CPU µs of the
    I/O and compute groups (start-up cycles left out), and the run summary."""
    import contextlib
    import io

    from amber_hil.loop.cycle_profile import CycleProfile
    from amber_hil.loop.options import RunOptions, validate
    from amber_hil.loop.session import Session

    profile = CycleProfile()
    with tempfile.TemporaryDirectory(prefix="amber-bench-budget-") as tmp:
        options = validate(
            RunOptions(
                bus=bus, controller="unified", steps=1, duration_s=duration_s, mode="lockstep", rrd=Path(tmp) / "b"
            )
        )

        def attach(parts) -> None:
            parts.loop.profile = profile

        session = Session(options, on_parts=attach)
        with contextlib.redirect_stdout(io.StringIO()):
            session.run()
    cpu = profile.parts(skip=50)["cpu"]
    samples = {
        "io": sum(cpu[p] for p in IO_PARTS).tolist(),
        "compute": sum(cpu[p] for p in COMPUTE_PARTS).tolist(),
        "cycle": cpu["cycle"].tolist(),
    }
    return samples, session.summary_dict


def _p(values, q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if len(values) else float("nan")


def guest_stage(args: argparse.Namespace) -> dict[str, float]:
    cal = calibrate(args.budget_ticks, args.budget_roundtrips)
    bus = getattr(args, "budget_bus", "socketcan")
    if bus == "socketcan":
        cal["socketcan_us"] = socketcan_roundtrip_us(args.budget_roundtrips)
    samples, summary = profiled_run(bus, args.budget_duration)
    record = {
        "calibration": cal,
        "samples": samples,
        "rate_hz": summary.get("rate_hz"),
        "bus": summary.get("bus"),
        "wall_per_cycle_ms": 1e3
        * float(summary.get("wall_time_s") or 0.0)
        / max(1, int(summary.get("loop", {}).get("ticks") or 1)),
        "kernel": " ".join(Path("/proc/version").read_text().split()[:3]),
        "realtime": Path("/sys/kernel/realtime").read_text().strip() if Path("/sys/kernel/realtime").exists() else "0",
    }
    args.budget_out.write_text(json.dumps(record))
    res = {f"vm_calibration_{k}": v for k, v in cal.items()}
    for group, values in samples.items():
        res[f"vm_{group}_cpu_us_p50"] = _p(values, 50)
        res[f"vm_{group}_cpu_us_p99"] = _p(values, 99)
    res["vm_cycles_count"] = len(samples["cycle"])
    res["vm_lockstep_wall_per_cycle_ms"] = record["wall_per_cycle_ms"]
    return res


def host_stage(args: argparse.Namespace) -> dict[str, float]:
    vm = json.loads(Path(args.budget_vm).read_text())
    here = calibrate(args.budget_ticks, args.budget_roundtrips)
    cal_vm = vm["calibration"]
    for key in ("socketcan_us", "framing_us"):
        if key not in cal_vm:
            raise ValueError(
                f"{args.budget_vm}: the guest's calibration has no {key!r} (written by an older `bench budget` "
                "or with --budget-bus other than socketcan); run the guest stage again"
            )
    compute_factor = cal_vm["compute_us"] / here["compute_us"]
    syscall_factor = cal_vm["syscall_us"] / here["syscall_us"]
    io_f = io_factor(cal_vm, here)
    native, summary = profiled_run("udp_multicast", args.budget_duration)
    io_vm = np.asarray(vm["samples"]["io"])
    compute_vm = np.asarray(vm["samples"]["compute"])
    compute_here = np.asarray(native["compute"])
    res = {
        "calibration_compute_vm_us": vm["calibration"]["compute_us"],
        "calibration_compute_here_us": here["compute_us"],
        "calibration_syscall_vm_us": vm["calibration"]["syscall_us"],
        "calibration_syscall_here_us": here["syscall_us"],
        "calibration_framing_vm_us": cal_vm["framing_us"],
        "calibration_framing_here_us": here["framing_us"],
        "calibration_socketcan_vm_us": cal_vm["socketcan_us"],
        "compute_factor": compute_factor,
        "syscall_factor": syscall_factor,
        "io_factor": io_f,
        # The calibration's check: the guest's compute parts scaled down vs the same parts measured here.
        "compute_scaled_cpu_us_p50": _p(compute_vm / compute_factor, 50),
        "compute_scaled_cpu_us_p99": _p(compute_vm / compute_factor, 99),
        "compute_here_cpu_us_p50": _p(compute_here, 50),
        "compute_here_cpu_us_p99": _p(compute_here, 99),
        # CAN I/O on SocketCAN scaled by the I/O factor; by the syscall factor alone as the upper bound
        # (as if every µs of it were a socket call: the smallest factor, the largest host figure).
        "socketcan_io_scaled_cpu_us_p50": _p(io_vm / io_f, 50),
        "socketcan_io_scaled_cpu_us_p99": _p(io_vm / io_f, 99),
        "socketcan_io_upper_cpu_us_p99": _p(io_vm / syscall_factor, 99),
        "udp_multicast_io_here_cpu_us_p99": _p(native["io"], 99),
        "vm_cycles_count": int(io_vm.size),
        "here_cycles_count": int(compute_here.size),
    }
    # The budget: per cycle, compute measured here + the guest's I/O of the same cycle index scaled
    # (lockstep runs of the same length cycle alike); p99 of the sum, and the sum of the p99s as the bound.
    n = min(io_vm.size, compute_here.size)
    total = compute_here[:n] + io_vm[:n] / io_f
    res["budget_cpu_us_p50"] = _p(total, 50)
    res["budget_cpu_us_p99"] = _p(total, 99)
    res["budget_cpu_us_p99_bound"] = res["compute_here_cpu_us_p99"] + res["socketcan_io_scaled_cpu_us_p99"]
    res["budget_upper_cpu_us_p99"] = _p(compute_here[:n] + io_vm[:n] / syscall_factor, 99)
    res["budget_target_us_p99"] = TARGET_P99_US
    res["budget_met_count"] = int(res["budget_cpu_us_p99"] <= TARGET_P99_US)
    return res


def run(args: argparse.Namespace) -> dict[str, float]:
    for name, default in (("budget_duration", 1.5), ("budget_ticks", 200), ("budget_roundtrips", 2000)):
        if not hasattr(args, name):
            setattr(args, name, default)
    if getattr(args, "budget_vm", None) is not None:
        return host_stage(args)
    if getattr(args, "budget_out", None) is not None:
        return guest_stage(args)
    # Neither stage asked for (`amber-hil bench` runs all): the calibration on this host only.
    return {f"calibration_{k}": v for k, v in calibrate(args.budget_ticks, args.budget_roundtrips).items()}


if __name__ == "__main__":
    sys.exit(main(sys.modules[__name__]))
