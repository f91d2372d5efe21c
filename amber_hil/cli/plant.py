"""`amber-hil plant`: the simulated AMBER 3 as its own process on CAN (sim_plant.process).

It serves the buses until SIGINT/SIGTERM (or `--duration` of simulated time), then prints a summary
(fall, events, CAN counters, disturbances) and, with `--summary PATH`, writes it as JSON.
The robot as built comes from its plant file (`--plant NAME|FILE`: a packaged profile of
sim_plant/profiles, default `realistic`, or a file; typed by schema.plant, docs/plant.md), the CAN
layout from the robot file; the disturbance flags change the plant file's values for this run.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import signal
import sys
import threading
from pathlib import Path
from typing import Any

INTERFACES = ("socketcan", "virtual", "udp_multicast")
# Nominal sensor noise that --sensor-noise X multiplies: 1 encoder count, 0.1 mrad, 1 mrad/s.
NOMINAL_ENCODER_NOISE_COUNTS = 1.0
NOMINAL_IMU_PITCH_NOISE_RAD = 1e-4
NOMINAL_IMU_RATE_NOISE_RAD_S = 1e-3


class PlantArgumentError(ValueError):
    """A `plant` flag is wrong; the message names it and what it accepts."""


def _numbers(flag: str, text: str, names: str, count: tuple[int, ...]) -> list[float]:
    parts = text.split(",")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise PlantArgumentError(f"{flag} takes {names} (numbers separated by commas), got {text!r}") from None
    if len(values) not in count:
        raise PlantArgumentError(f"{flag} takes {names}, got {text!r}")
    return values


def _flag_value(flag: str, text: str, build):
    """A typed value made from a flag; a value outside the schema's range names the flag and what is allowed."""
    from pydantic import ValidationError

    from amber_hil.schema.errors import toml_value

    try:
        return build()
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(map(str, e['loc']))} = {toml_value(e['input'])}: {e['msg']}"
            for e in exc.errors(include_url=False)
        )
        raise PlantArgumentError(f"{flag}{' ' + text if text else ''}: {problems}") from None


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "plant",
        help="run the simulated AMBER 3 (drives + IMU) on CAN",
        description="Serve the simulated AMBER 3 on CAN buses until SIGINT/SIGTERM or --duration.",
    )
    p.add_argument("--bus", choices=INTERFACES, default="virtual", help="python-can interface")
    p.add_argument(
        "--channels",
        default=None,
        help="python-can channel per robot channel, in [[can.channels]] order, comma separated "
        "(udp_multicast: GROUP or GROUP:PORT); default: the robot file's names",
    )
    p.add_argument("--port", type=int, default=None, help="udp_multicast port for groups given without one")
    p.add_argument("--namespace", default="", help="run namespace for virtual/udp_multicast naming (drivers.bus)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--config", type=Path, default=None, help="robot file merged over the packaged amber3.toml")
    p.add_argument(
        "--plant",
        default=None,
        metavar="NAME|FILE",
        help="the robot as built: a packaged profile (realistic, ideal; default realistic) or a plant file",
    )
    p.add_argument(
        "--start",
        choices=("ground", "support"),
        default=None,
        help="start on the floor in the squat, or hanging in the lab's support (default: the plant file's)",
    )
    p.add_argument("--rate", type=float, default=None, help="control rate in Hz (default: [can] rate_hz)")
    p.add_argument(
        "--fifo-priority",
        type=int,
        default=None,
        metavar="N",
        help="run the plant at SCHED_FIFO priority N (1..99) with its memory locked (default: off)",
    )
    p.add_argument("--cpu", type=int, default=None, metavar="K", help="pin the plant to CPU K")
    p.add_argument("--seed", type=int, default=0, help="seed of noise and frame loss")
    p.add_argument("--duration", type=float, default=None, help="stop after this many simulated seconds")
    p.add_argument("--summary", type=Path, default=None, help="write the summary as JSON here")
    p.add_argument(
        "--trace",
        type=Path,
        default=None,
        metavar="PATH.npz",
        help="record the robot's truth every cycle (floor forces per foot, loaded feet, COM) and write it "
        "here when the plant stops (`amber-hil plot` reads it)",
    )
    d = p.add_argument_group("disturbances")
    d.add_argument(
        "--push",
        action="append",
        default=[],
        metavar="T,IMPULSE[,DURATION]",
        help="horizontal push on the torso COM: time s, impulse N*s (+ forward), duration s (default one "
        "physics step); repeatable",
    )
    d.add_argument("--mass-scale", type=float, default=None, help="scale every link's mass (and inertia) of the plant")
    d.add_argument("--inertia-scale", type=float, default=None, help="scale every link's inertia about its COM")
    d.add_argument("--ground-step", default=None, metavar="X,H", help="ground at height H m for x >= X m")
    d.add_argument("--friction", type=float, default=None, metavar="MU", help="sole-floor friction coefficient")
    d.add_argument(
        "--joint-friction",
        default=None,
        metavar="VISCOUS,COULOMB",
        help="every joint's friction: N*m*s/rad, N*m (replaces the plant file's)",
    )
    d.add_argument(
        "--sensor-noise",
        type=float,
        default=None,
        metavar="X",
        help="factor on the nominal encoder (1 count) and IMU (0.1 mrad, 1 mrad/s) noise",
    )
    d.add_argument(
        "--imu-bias",
        type=float,
        default=None,
        metavar="RAD",
        help="constant error of the IMU's pitch, rad (+: the torso reads as leaning further forward)",
    )
    d.add_argument("--frame-loss", type=float, default=None, metavar="P", help="probability a frame is lost (each way)")
    d.add_argument(
        "--delay",
        type=int,
        default=None,
        metavar="CYCLES",
        help="feedback latency: the TPDOs and IMU frame answering SYNC k carry the state of SYNC k-CYCLES",
    )
    p.set_defaults(func=handle)


def build(args: argparse.Namespace) -> dict[str, Any]:
    """Validate everything and build the configs (nothing is opened): robot, can, plant, drives, bus spec."""
    from amber_hil.config import (
        apply_overrides,
        can_config,
        read_robot_document,
        robot_description,
        validate_robot_file,
    )
    from amber_hil.sim_plant.process import BusSpec
    from amber_hil.sim_plant.profile import load_plant_file

    document = read_robot_document(args.config)
    file = validate_robot_file(document.doc, document.source)
    if args.rate is not None:
        if not args.rate > 0:
            raise PlantArgumentError(f"--rate must be > 0 Hz, got {args.rate}")
        file = apply_overrides(file, rate_hz=args.rate)
    robot = robot_description(file, document.name)
    can_cfg = can_config(file, document.name)
    plant = with_disturbances(load_plant_file(args.plant), args, robot.joint_names)
    period = 1.0 / can_cfg.rate_hz
    step = plant.physics.timestep_s
    substeps = period / step
    if abs(substeps - round(substeps)) > 1e-6 or round(substeps) < 1:
        fitting = ", ".join(f"{1.0 / (k * step):g}" for k in (1, 2, 4, 5, 8, 10))
        raise PlantArgumentError(
            f"a control rate of {can_cfg.rate_hz:g} Hz gives a {period * 1e3:g} ms period, not a whole number of "
            f"the plant's {step * 1e3:g} ms physics steps ([physics] timestep_s); use e.g. {fitting} Hz"
        )

    drive_over: dict[str, Any] = {}
    if args.sensor_noise is not None:
        if not args.sensor_noise >= 0:
            raise PlantArgumentError(f"--sensor-noise is a factor >= 0, got {args.sensor_noise}")
        drive_over["encoder_noise_counts"] = NOMINAL_ENCODER_NOISE_COUNTS * args.sensor_noise
        drive_over["imu_pitch_noise_rad"] = NOMINAL_IMU_PITCH_NOISE_RAD * args.sensor_noise
        drive_over["imu_rate_noise_rad_s"] = NOMINAL_IMU_RATE_NOISE_RAD_S * args.sensor_noise
    if args.frame_loss is not None:
        drive_over["tx_loss"] = drive_over["rx_loss"] = args.frame_loss
    if args.delay is not None:
        drive_over["feedback_delay_cycles"] = args.delay
    if args.imu_bias is not None:
        drive_over["imu_pitch_bias_rad"] = args.imu_bias
    drive_cfg = _flag_value(
        "--sensor-noise/--frame-loss/--delay/--imu-bias", "", lambda: plant.drives.updated(**drive_over)
    )

    names = [c.name for c in can_cfg.channels]
    channels: dict[str, str] = {}
    if args.channels:
        given = [c.strip() for c in args.channels.split(",") if c.strip()]
        if len(given) != len(names):
            raise PlantArgumentError(
                f"--channels lists {len(given)} channel(s) {given}; the robot file has {len(names)}: {names} "
                f"(give one per channel, in that order)"
            )
        channels = dict(zip(names, given, strict=True))
    if args.duration is not None and not args.duration > 0:
        raise PlantArgumentError(f"--duration must be > 0 s, got {args.duration}")
    spec = BusSpec(args.bus, channels, args.port, args.namespace)
    from amber_hil.loop.rt import RtConfigError, RtSettings

    try:  # checked here, applied in `handle` by the thread that steps the physics
        rt = RtSettings(fifo_priority=args.fifo_priority, lock_memory=args.fifo_priority is not None, cpu=args.cpu)
    except RtConfigError as exc:
        raise PlantArgumentError(
            str(exc).replace("[loop] fifo_priority", "--fifo-priority").replace("[loop] cpu", "--cpu")
        ) from None
    return {"robot": robot, "can": can_cfg, "plant": plant, "drives": drive_cfg, "spec": spec, "rt": rt}


def with_disturbances(plant, args: argparse.Namespace, joints: tuple[str, ...]):
    """The plant file with this run's physical disturbance flags applied (validated again as a whole)."""
    from amber_hil.sim_plant.profile import validate_plant_table

    table = plant.model_dump()
    pushes = list(table["push"])
    for text in args.push:
        v = _numbers("--push", text, "T,IMPULSE[,DURATION]", (2, 3))
        pushes.append({"time_s": v[0], "impulse_ns": v[1], "duration_s": v[2] if len(v) == 3 else 0.0})
    table["push"] = pushes
    for flag, value in (("--mass-scale", args.mass_scale), ("--inertia-scale", args.inertia_scale)):
        if value is not None and not 0.0 < value <= 5.0:
            raise PlantArgumentError(f"{flag} is a factor on the plant's links, within (0, 5], got {value}")
    if args.mass_scale is not None:
        table["mass_scale"] = table["inertia_scale"] = args.mass_scale
    if args.inertia_scale is not None:
        table["inertia_scale"] = args.inertia_scale
    if args.ground_step is not None:
        x, h = _numbers("--ground-step", args.ground_step, "X,H", (2,))
        table["ground"]["step"] = {"x_m": x, "height_m": h}
    if args.friction is not None:
        if not 0.0 < args.friction <= 5.0:
            raise PlantArgumentError(
                f"--friction is the sole-floor friction coefficient, within (0, 5], got {args.friction}"
            )
        table["ground"]["friction"] = args.friction
    if args.joint_friction is not None:
        viscous, coulomb = _numbers("--joint-friction", args.joint_friction, "VISCOUS,COULOMB", (2,))
        if not (viscous >= 0.0 and coulomb >= 0.0):
            raise PlantArgumentError(
                f"--joint-friction takes VISCOUS,COULOMB >= 0 (N*m*s/rad, N*m), got {args.joint_friction!r}"
            )
        for name in joints:
            table["joints"][name] = {
                **table["joints"].get(name, {}),
                "viscous_nms_per_rad": viscous,
                "coulomb_nm": coulomb,
            }
    if args.start is not None:
        table["start"]["mode"] = args.start
    try:
        return validate_plant_table(table, f"{plant.name} with the disturbance flags")
    except ValueError as exc:
        raise PlantArgumentError(str(exc)) from None


def _exit_with_parent() -> None:
    """Ask Linux to SIGTERM this process when its parent dies (prctl PR_SET_PDEATHSIG).

    A plant started by `amber-hil sim` must not outlive a sim that was killed (SIGKILL leaves no chance
    to stop it): it would keep a CPU busy and answer on the bus. The SIGTERM ends it the clean way.
    """
    if not sys.platform.startswith("linux"):
        return
    parent = os.getppid()
    pr_set_pdeathsig = 1
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0) != 0:
        return
    if os.getppid() != parent:  # the parent died before prctl took effect
        os.kill(os.getpid(), signal.SIGTERM)


def handle(args: argparse.Namespace) -> int:
    from amber_hil.loop.signals import stop_handler
    from amber_hil.sim_plant.process import PlantProcess, open_buses

    built = build(args)
    buses = open_buses(built["spec"], built["can"])
    stop = threading.Event()
    on_signal = stop_handler(stop)  # a parent-death SIGTERM may come several times (loop.signals)
    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    _exit_with_parent()
    try:
        process = PlantProcess(
            built["robot"],
            built["can"],
            buses,
            mode=args.mode,
            plant=built["plant"],
            drive_config=built["drives"],
            seed=args.seed,
            rate_hz=args.rate,
            duration_s=args.duration,
            trace_path=args.trace,
        )
        on = ", ".join(f"{k}={b.channel_info}" for k, b in buses.items())
        rt = ""
        if args.fifo_priority is not None or args.cpu is not None:
            from amber_hil.loop.rt import apply_realtime, pin_helper_threads

            # This (main) thread steps the physics; read back by apply_realtime, so the line says what holds.
            rt = "; " + apply_realtime(built["rt"]).line()
            # Any other thread (numpy's BLAS worker, unless OPENBLAS_NUM_THREADS=1) onto the plant's CPU
            # below it: left on the loop's CPU it would be starved there, and block this thread on the GIL
            # or a BLAS barrier for as long as the loop runs (the loop's own helpers get the same rule).
            helpers, _ = pin_helper_threads(
                built["rt"].cpu, 1 if args.fifo_priority is not None else None, {threading.get_native_id()}
            )
            rt += "; " + helpers
        print(
            f"amber-hil plant: {built['plant'].name}, {args.mode} on {args.bus} {on}{rt}; stop with Ctrl-C",
            file=sys.stderr,
            flush=True,
        )
        summary = process.run(stop)
        if stop.is_set() and summary["stopped_by"] == "stop":
            summary["stopped_by"] = "signal"
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        for bus in buses.values():
            bus.shutdown()
    print(_table(summary))
    if args.summary is not None:
        args.summary.parent.mkdir(parents=True, exist_ok=True)
        args.summary.write_text(json.dumps(summary, indent=2, default=str))
    return 0 if summary["error"] is None else 1


def _drives_line(s: dict[str, Any]) -> str:
    """The drive model and, per drive, the gains it ran and who set them (the master over SDO or the factory)."""
    m = s["drive_model"]
    loop = f"{m['position_loop_hz']:g} Hz" if m["position_loop_hz"] else "every physics step"
    gains = ", ".join(f"{j} Kp {d['kp']:g} Kd {d['kd']:g} ({d['gains']})" for j, d in s["drives"].items() if "kp" in d)
    return (
        f"drive model: {m['profile']} (loop {loop}, current lag {m['current_time_constant_s'] * 1e3:g} ms, "
        f"velocity {m['velocity_source']}); {gains}"
    )


def _table(s: dict[str, Any]) -> str:
    fall = "no" if not s["fell"] else f"yes, at {s['fall']['t']:.3f} s: {s['fall']['reason']}"
    ev = ", ".join(f"{k} {v}" for k, v in s["events"].items() if v)
    can = s["can"]
    lines = [
        f"simulated {s['sim_time_s']:.3f} s in {s['cycles']} cycles ({s['mode']}, {s['rate_hz']:g} Hz), "
        f"wall {s['wall_time_s']:.2f} s, stopped by {s['stopped_by']}",
        f"plant: {s['plant']}, {s['disturbances']['start']} start"
        + (f" (support {s['support']['phase']})" if s["disturbances"]["start"] == "support" else ""),
        f"fell: {fall}",
        f"events: {ev or 'none'}",
        f"CAN: rx {can['rx']}, tx {can['tx']}, unknown id {can['unknown_id']}, bad length {can['bad_length']}, "
        f"lost tx/rx {can['tx_lost']}/{can['rx_lost']}, watchdog quick stops {can['watchdog_quick_stops']}, "
        f"faults {can['faults']}",
        f"drives: {', '.join(f'{j} {st}' for j, st in s['drive_states'].items())}",
        _drives_line(s),
    ]
    if s["emcy"]:
        lines.append(
            "EMCY: "
            + "; ".join(f"{e['joint']} 0x{e['code']:04X} at {e['t']:.3f} s ({e['reason']})" for e in s["emcy"][:10])
        )
    return "\n".join(lines)
