"""`amber-hil can`: bus budget, DBC export, log decoding.

    amber-hil can budget [--config F]                       the configured robot, per channel
    amber-hil can budget --drives N --rate HZ --bitrate B [--fd --dbitrate B] [--no-imu] [--max-load PCT]
    amber-hil can dbc [--config F] [--channel NAME] [-o FILE]
    amber-hil can decode LOG [--config F]

`budget` exits 0 when every channel fits under the threshold, 1 when one does not.
"""

from __future__ import annotations

import argparse
import sys

from amber_hil.robot import read_robot_file
from drivers import budget
from drivers.config import CanConfig, parse_can_config
from drivers.dbc import dbc_text
from drivers.logs import decode_log

IMU_NODE_FOR_FLAGS = 127


def register(subparsers) -> None:
    p = subparsers.add_parser("can", help="CAN tools: bus budget, DBC export, log decoding")
    sub = p.add_subparsers(dest="can_command", metavar="TOOL", required=True)

    b = sub.add_parser("budget", help="worst-case bus load of the robot's layout or of a layout given by flags")
    b.add_argument("--config", help="robot file merged over the packaged amber3.toml")
    b.add_argument("--drives", type=int, help="CiA 402 drives on one bus (flags mode)")
    b.add_argument("--rate", type=float, help="cycle rate, Hz (flags mode)")
    b.add_argument("--bitrate", type=int, help="nominal bit rate, bit/s (flags mode)")
    b.add_argument("--fd", action="store_true", help="CAN FD: one 12-byte PDO each way per drive")
    b.add_argument("--dbitrate", type=int, help="CAN FD data-phase bit rate, bit/s")
    b.add_argument("--no-imu", action="store_true", help="leave the IMU frame off this bus")
    b.add_argument("--max-load", type=float, help="threshold, percent (default: the robot file's max_load_pct)")
    b.set_defaults(func=run_budget)

    d = sub.add_parser("dbc", help="write a DBC of every frame the stack uses")
    d.add_argument("--config", help="robot file merged over the packaged amber3.toml")
    d.add_argument("--channel", action="append", help="only this channel (repeatable; needed if ids collide)")
    d.add_argument("-o", "--output", help="file to write (default: stdout)")
    d.set_defaults(func=run_dbc)

    x = sub.add_parser("decode", help="print a candump/.asc/.blf log as named signals")
    x.add_argument("log", help="log file (.log candump -l, .asc, .blf, ...)")
    x.add_argument("--config", help="robot file merged over the packaged amber3.toml")
    x.set_defaults(func=run_decode)


def _robot_can_config(path: str | None, check_budget: bool) -> CanConfig:
    raw = read_robot_file(path)
    return parse_can_config(raw, tuple(raw["robot"]["joints"]), check_budget=check_budget)


def _flags_config(args) -> CanConfig:
    given = {k: getattr(args, k) for k in ("drives", "rate", "bitrate")}
    missing = [f"--{k}" for k, v in given.items() if v is None]
    if missing:
        raise ValueError(f"can budget: layout flags need {', '.join(missing)} (or use --config)")
    if args.drives < 1:
        raise ValueError(f"--drives {args.drives}: need at least 1")
    if args.dbitrate is not None and not args.fd:
        raise ValueError("--dbitrate is for CAN FD: add --fd")
    channel = {"name": "bus", "interface": "virtual", "fd": bool(args.fd), "bitrate": args.bitrate}
    if args.dbitrate is not None:
        channel["dbitrate"] = args.dbitrate
    joints = tuple(f"joint{i + 1}" for i in range(args.drives))
    raw = {
        "can": {"rate_hz": args.rate, "max_load_pct": args.max_load or 70.0, "channels": [channel]},
        "drives": [
            {"joint": j, "channel": "bus", "node_id": i + 1, "protocol": "cia402", "counts_per_rad": 1.0,
             "rated_torque_nm": 1.0, "kp": 0.0, "kd": 0.0}
            for i, j in enumerate(joints)
        ],
    }
    if not args.no_imu:
        raw["imu"] = {"channel": "bus", "node_id": IMU_NODE_FOR_FLAGS}
    return parse_can_config(raw, joints, check_budget=False)


def run_budget(args) -> int:
    flags = any(getattr(args, k) is not None for k in ("drives", "rate", "bitrate", "dbitrate")) or args.fd
    if flags and args.config:
        raise ValueError("can budget: give either --config or the layout flags, not both")
    cfg = _flags_config(args) if flags else _robot_can_config(args.config, check_budget=False)
    threshold = args.max_load if args.max_load is not None else cfg.max_load_pct
    fits = True
    for load in budget.layout_load(cfg):
        print(load.report())
        if load.load_pct > threshold:
            fits = False
            with_imu = any(f.name == "IMU" for f in load.frames)
            print(f"  REFUSED: {load.load_pct:.1f} % > {threshold:g} %. What would fit: "
                  f"{budget.what_would_fit(load, threshold, with_imu)}")
        else:
            print(f"  fits: {load.load_pct:.1f} % <= {threshold:g} %")
    return 0 if fits else 1


def run_dbc(args) -> int:
    cfg = _robot_can_config(args.config, check_budget=False)
    text = dbc_text(cfg, args.channel)
    if args.output:
        with open(args.output, "w") as f:
            f.write(text)
        print(f"wrote {args.output}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


def run_decode(args) -> int:
    cfg = _robot_can_config(args.config, check_budget=False)
    for frame in decode_log(args.log, cfg):
        print(frame.line())
    return 0
