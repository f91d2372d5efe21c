"""Walk the simulated AMBER 3: the walking controller drives a simulated robot over CAN.

The simulated robot (`amber-hil plant`) runs as its own process on SocketCAN (vcan) or UDP multicast,
or as a thread on the in-process virtual bus; the controller reaches it through CAN frames only, as it
would the real drives. Lockstep mode (the default) is deterministic and runs as fast as the CPU allows;
realtime mode follows the wall clock (Ctrl-C stops it safely: every drive is quick-stopped).

Examples:
  amber-hil sim                                  walk 10 steps, recording in runs/<name>/
  amber-hil sim --controller hold --duration 3   stand in the squat for 3 s
  amber-hil sim --push 2.0,15 --summary s.json   push the torso forward at 2 s

Exit status: 0 when the run completed its steps (hold/limp: its duration) without a fall or a fault,
1 when it fell or faulted (the table says why), 2 for a bad flag or robot file (nothing was started).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from amber_hil.loop.bus_select import BUSES
from amber_hil.loop.options import (
    CONTROLLERS,
    MODES,
    STARTS,
    Disturbances,
    RunOptions,
    parse_delay,
    parse_frame_loss,
    parse_friction,
    parse_ground_step,
    parse_imu_bias,
    parse_inertia_scale,
    parse_joint_friction,
    parse_mass_scale,
    parse_push,
    parse_sensor_noise,
    validate,
)


def add_common_arguments(p: argparse.ArgumentParser, modes: tuple[str, ...] = MODES) -> None:
    """Flags shared by `sim` and `run` (the same loop; `run` has real drives instead of a plant, so
    only realtime: real drives do not wait for SYNC to advance)."""
    p.add_argument("--steps", type=int, default=10, help="steps to walk (default 10)")
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="cap on simulated seconds; for hold/limp the run length (default 5 s)",
    )
    p.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default="unified",
        help="unified (paper eq. 22), sequential (MPC then CLF-QP), hold (keep the squat), limp (drives disabled)",
    )
    tc = p.add_mutually_exclusive_group()
    tc.add_argument(
        "--terminal-constraints",
        dest="terminal_constraints",
        action="store_true",
        default=None,
        help="MPC terminal equalities on x_c, x_c' (paper eq. 17-18)",
    )
    tc.add_argument(
        "--no-terminal-constraints",
        dest="terminal_constraints",
        action="store_false",
        help="no terminal equalities (the unified QP's default, paper section IV)",
    )
    p.add_argument(
        "--mode",
        choices=modes,
        default=None,
        help="lockstep (deterministic, as fast as the CPU allows) or realtime (wall clock)"
        if len(modes) > 1
        else "realtime only (the robot's own clock)",
    )
    p.add_argument(
        "--rate", type=float, default=None, metavar="HZ", help="loop rate (default: the robot file's [can] rate_hz)"
    )
    p.add_argument(
        "--config", type=Path, default=None, metavar="FILE", help="robot file merged over the packaged amber3.toml"
    )
    p.add_argument(
        "--rrd",
        type=Path,
        default=None,
        metavar="DIR",
        help="Rerun recording folder of closed segments, open with `rerun DIR/*.rrd` (default runs/<name>/)",
    )
    p.add_argument(
        "--keep-runs",
        type=int,
        default=20,
        metavar="N",
        help="runs/ keeps the newest N runs and removes older ones (default 20; only without --rrd)",
    )
    viewer = p.add_mutually_exclusive_group()
    viewer.add_argument("--spawn", action="store_true", help="also stream to a local Rerun viewer it starts")
    viewer.add_argument(
        "--connect",
        default=None,
        metavar="URL",
        help="also stream to a Rerun viewer at URL (rerun+http://HOST:9876/proxy)",
    )
    p.add_argument(
        "--candump",
        type=Path,
        default=None,
        metavar="PATH",
        help="log every CAN frame; the suffix picks the format: .log (candump), .asc, .blf, .mf4 (asammdf)",
    )
    p.add_argument(
        "--candump-max-mb",
        type=float,
        default=None,
        metavar="MB",
        help="rotate the CAN log at this size (.log, .asc, .blf): full files become STEM_<time>_#NNN.SUFFIX",
    )
    p.add_argument("--summary", type=Path, default=None, metavar="PATH", help="write the run's JSON summary here")
    p.add_argument(
        "--ops",
        default=None,
        metavar="ENDPOINT",
        help="Zenoh listen endpoint for operator commands (default: off): tls/HOST:PORT with the robot "
        "file's [ops] certificates, or without them loopback only, e.g. tcp/127.0.0.1:7447",
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sim",
        help="walk the simulated AMBER 3 over CAN (plant + controller)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--bus",
        choices=BUSES,
        default="auto",
        help="auto: vcan if the host has it, else udp_multicast, else in-process virtual",
    )
    add_common_arguments(p)
    p.add_argument("--seed", type=int, default=0, help="seed of the plant's noise and frame loss")
    p.add_argument(
        "--plant",
        default=None,
        metavar="NAME|FILE",
        help="the simulated robot as built: a packaged profile (realistic, ideal) or a plant file "
        "(default realistic; docs/plant.md)",
    )
    p.add_argument(
        "--start",
        choices=STARTS,
        default=None,
        help="start on the floor in the squat, or hanging in the lab's support (default: the plant file's)",
    )
    d = p.add_argument_group("plant disturbances")
    d.add_argument(
        "--push",
        default=None,
        metavar="T,IMPULSE",
        help="push the torso at T s with IMPULSE N*s (+ forward, - backward; within ±200)",
    )
    d.add_argument("--mass-scale", default=None, metavar="X", help="scale the plant's masses/inertias")
    d.add_argument(
        "--inertia-scale", default=None, metavar="X", help="scale every link's inertia about its COM (masses kept)"
    )
    d.add_argument("--frame-loss", default=None, metavar="P", help="drop each CAN frame with probability P")
    d.add_argument("--sensor-noise", default=None, metavar="X", help="encoder/IMU noise factor")
    d.add_argument(
        "--imu-bias", default=None, metavar="RAD", help="constant error of the IMU's pitch (+: reads leaning forward)"
    )
    d.add_argument("--ground-step", default=None, metavar="X,H", help="ground height H m from x = X m on")
    d.add_argument("--friction", default=None, metavar="MU", help="sole-floor friction coefficient")
    d.add_argument(
        "--joint-friction", default=None, metavar="VISCOUS,COULOMB", help="every joint's friction, N*m*s/rad and N*m"
    )
    d.add_argument(
        "--delay",
        default=None,
        metavar="CYCLES",
        help="feedback latency: the drives' and IMU's answers to SYNC k carry the state of SYNC k-CYCLES",
    )
    p.set_defaults(func=handle)


def options_from_args(args: argparse.Namespace, *, plant: bool = True) -> RunOptions:
    # The disturbance flags are parsed here, not by argparse `type=`: argparse would replace their
    # messages (what was wrong, what is accepted) with "invalid parse_push value".
    def flag(name, parse, default):
        text = getattr(args, name, None)
        return default if text is None else parse(text)

    disturbances = Disturbances(
        push=flag("push", parse_push, None),
        mass_scale=flag("mass_scale", parse_mass_scale, 1.0),
        frame_loss=flag("frame_loss", parse_frame_loss, 0.0),
        sensor_noise=flag("sensor_noise", parse_sensor_noise, 0.0),
        ground_step=flag("ground_step", parse_ground_step, None),
        friction=flag("friction", parse_friction, None),
        joint_friction=flag("joint_friction", parse_joint_friction, None),
        delay_cycles=flag("delay", parse_delay, 0),
        inertia_scale=flag("inertia_scale", parse_inertia_scale, 1.0),
        imu_bias_rad=flag("imu_bias", parse_imu_bias, 0.0),
    )
    return validate(
        RunOptions(
            bus=getattr(args, "bus", "config"),
            steps=args.steps,
            duration_s=args.duration,
            controller=args.controller,
            terminal_constraints=args.terminal_constraints,
            mode=args.mode or ("lockstep" if plant else "realtime"),
            rate_hz=args.rate,
            config=args.config,
            seed=getattr(args, "seed", 0),
            disturbances=disturbances,
            rrd=args.rrd,
            spawn=args.spawn,
            connect=args.connect,
            candump=args.candump,
            candump_max_mb=args.candump_max_mb,
            keep_runs=args.keep_runs,
            summary=args.summary,
            progress=sys.stderr.isatty(),
            ops_endpoint=args.ops,
            plant=plant,
            plant_file=getattr(args, "plant", None),
            start=getattr(args, "start", None),
        )
    )


def handle(args: argparse.Namespace) -> int:
    options = options_from_args(args, plant=True)
    from amber_hil.loop.session import run_session  # heavy (pinocchio, rerun): after the flags are checked

    return run_session(options)
