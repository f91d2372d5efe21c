"""`amber-hil can`: bus budget, CAN database export (DBC, KCD, SYM), log decoding.

    amber-hil can budget [--config F]                       the configured robot, per channel
    amber-hil can budget --drives N --rate HZ --bitrate B [--fd --dbitrate B] [--no-imu] [--max-load PCT]
    amber-hil can dbc [--config F] [--channel NAME] [--format dbc|kcd|sym] [-o FILE]
    amber-hil can decode LOG [LOG ...] [--config F]

`budget` exits 0 when every channel fits under the threshold, 1 when one does not; every tool exits
2 for a bad flag, robot file, log or output path (one line naming it and what would be right).
"""

from __future__ import annotations

import functools
import math
import os
import sys
from pathlib import Path

from amber_hil.config import can_config, read_robot_document, robot_description, validate_robot_file
from amber_hil.drivers import budget
from amber_hil.drivers.cia402 import NODE_ID_MAX, NODE_ID_MIN
from amber_hil.drivers.config import BITRATES, DATA_BITRATES, CanConfig, build_can_config
from amber_hil.drivers.dbc import FD_MARKED, FORMATS, export
from amber_hil.drivers.logs import decode_log

# Flags mode puts the IMU on the last node id, the drives on 1, 2, ... below it.
IMU_NODE_FOR_FLAGS = NODE_ID_MAX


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

    d = sub.add_parser("dbc", help="write a CAN database (DBC, KCD or SYM) of every frame the stack uses")
    d.add_argument("--config", help="robot file merged over the packaged amber3.toml")
    d.add_argument("--channel", action="append", help="only this channel (repeatable; needed if ids collide)")
    d.add_argument(
        "--format",
        choices=FORMATS,
        default="dbc",
        help="dbc (Vector; marks CAN FD frames), kcd (Kayak) or sym (PEAK); written by cantools",
    )
    d.add_argument("-o", "--output", help="file to write (default: stdout)")
    d.set_defaults(func=run_dbc)

    x = sub.add_parser("decode", help="print a candump/.asc/.blf/.mf4 log as named signals")
    x.add_argument(
        "log",
        nargs="+",
        help="log file(s), read in the order given (.log candump -l, .asc, .blf, .mf4, "
        "...; a rotated log: its parts oldest first, e.g. run_*.blf run.blf)",
    )
    x.add_argument("--config", help="robot file merged over the packaged amber3.toml")
    x.set_defaults(func=run_decode)


def _robot_can_config(path: str | None, check_budget: bool) -> CanConfig:
    """The [can] layout of the robot file, after the whole file is validated the way sim/run load it
    (every table, the URDF), so a broken file never reads as "fits"."""
    document = read_robot_document(path)
    file = validate_robot_file(document.doc, document.source)
    robot_description(file, document.name)
    return can_config(file, document.name, check_budget=check_budget)


def _allowed(values) -> str:
    return ", ".join(map(str, values))


def _check_max_load(value: float | None) -> None:
    if value is not None and not (math.isfinite(value) and 0 < value <= 100):
        raise ValueError(f"--max-load must be a percentage > 0 and <= 100, got {value:g}")


def _check_flags(args) -> None:
    """Each layout flag against what the [can] schema would accept, named as the user typed it."""
    if not (math.isfinite(args.rate) and args.rate > 0):
        raise ValueError(f"--rate must be > 0 Hz, got {args.rate:g}")
    with_imu = not args.no_imu
    most = NODE_ID_MAX - NODE_ID_MIN + 1 - (1 if with_imu else 0)
    if not 1 <= args.drives <= most:
        raise ValueError(
            f"--drives {args.drives}: need 1..{most}; at most {most} drives fit node ids {NODE_ID_MIN}..{NODE_ID_MAX}"
            + (f" with the IMU (node {IMU_NODE_FOR_FLAGS}; --no-imu frees it)" if with_imu else "")
        )
    if args.bitrate not in BITRATES:
        raise ValueError(f"--bitrate {args.bitrate}: not a standard CAN bit rate; allowed {_allowed(BITRATES)}")
    if args.dbitrate is not None and not args.fd:
        raise ValueError("--dbitrate is for CAN FD: add --fd")
    if args.fd:
        if args.dbitrate is None:
            raise ValueError(f"--fd needs --dbitrate (the data-phase bit rate), one of {_allowed(DATA_BITRATES)}")
        if args.dbitrate not in DATA_BITRATES:
            raise ValueError(f"--dbitrate {args.dbitrate}: allowed {_allowed(DATA_BITRATES)}")
        if args.dbitrate < args.bitrate:
            raise ValueError(
                f"--dbitrate {args.dbitrate} is below --bitrate {args.bitrate}: the data phase must be at least as fast"
            )


def _flags_config(args) -> CanConfig:
    given = {k: getattr(args, k) for k in ("drives", "rate", "bitrate")}
    missing = [f"--{k}" for k, v in given.items() if v is None]
    if missing:
        raise ValueError(f"layout flags need {', '.join(missing)} (or use --config)")
    _check_flags(args)
    from amber_hil.schema.can import CanBus, Channel, Drive, Imu

    channel = Channel(name="bus", interface="virtual", fd=bool(args.fd), bitrate=args.bitrate, dbitrate=args.dbitrate)
    can = CanBus(rate_hz=args.rate, max_load_pct=70.0 if args.max_load is None else args.max_load, channels=(channel,))
    joints = tuple(f"joint{i + 1}" for i in range(args.drives))
    # Scale and gains do not change a frame's length: placeholders of the right type.
    drives = [
        Drive(joint=j, channel="bus", node_id=i + 1, counts_per_rad=1.0, rated_torque_nm=1.0, kp=1.0, kd=0.0)
        for i, j in enumerate(joints)
    ]
    imu = None if args.no_imu else Imu(channel="bus", node_id=IMU_NODE_FOR_FLAGS)
    return build_can_config(can, imu, drives, joints, check_budget=False)


def _write_text(path: str, text: str) -> None:
    """Write `text` to `path`; a path that cannot be written is a user error naming it and why."""
    if not path:
        raise ValueError("-o needs a file name, e.g. -o amber3.dbc (leave -o out to write to stdout)")
    target = Path(path)
    if target.is_dir():
        raise ValueError(f"-o {path}: is a directory; give a file name, e.g. {target / 'amber3.dbc'}")
    parent = target.parent
    if not parent.exists():
        raise ValueError(f"-o {path}: cannot write it: the directory {parent} does not exist (create it first)")
    if not parent.is_dir():
        raise ValueError(f"-o {path}: cannot write it: {parent} is a file, not a directory")
    try:
        with open(target, "w") as f:
            f.write(text)
    except OSError as exc:
        raise ValueError(f"-o {path}: cannot write it: {exc.strerror or exc}") from None


def _stdout_may_close(handler):
    """A reader of our stdout that goes away (`| head`) stops the tool quietly, exit 1, as cat would,
    instead of a BrokenPipeError traceback; stdout then points at /dev/null so the interpreter's
    final flush has somewhere to go."""

    @functools.wraps(handler)
    def run(args) -> int:
        try:
            rc = handler(args)
            sys.stdout.flush()
            return rc
        except BrokenPipeError:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            return 1

    return run


@_stdout_may_close
def run_budget(args) -> int:
    flags = any(getattr(args, k) is not None for k in ("drives", "rate", "bitrate", "dbitrate")) or args.fd
    if flags and args.config:
        raise ValueError("give either --config or the layout flags (--drives, --rate, --bitrate, ...), not both")
    _check_max_load(args.max_load)
    cfg = _flags_config(args) if flags else _robot_can_config(args.config, check_budget=False)
    threshold = args.max_load if args.max_load is not None else cfg.max_load_pct
    fits = True
    for load in budget.layout_load(cfg):
        print(load.report())
        if load.load_pct > threshold:
            fits = False
            with_imu = any(f.name == "IMU" for f in load.frames)
            print(
                f"  REFUSED: {load.load_pct:.1f} % > {threshold:g} %. What would fit: "
                f"{budget.what_would_fit(load, threshold, with_imu)}"
            )
        else:
            print(f"  fits: {load.load_pct:.1f} % <= {threshold:g} %")
    return 0 if fits else 1


@_stdout_may_close
def run_dbc(args) -> int:
    cfg = _robot_can_config(args.config, check_budget=False)
    text = export(cfg, args.channel, args.format)
    names = args.channel or [c.name for c in cfg.channels]
    if not FD_MARKED[args.format] and any(cfg.channel(n).fd for n in names):
        print(
            f"note: {args.format.upper()} as cantools writes it does not mark CAN FD frames; "
            "tell the tool the bus is CAN FD (or use --format dbc)",
            file=sys.stderr,
        )
    if args.output is not None:
        _write_text(args.output, text)
        print(f"wrote {args.output}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


@_stdout_may_close
def run_decode(args) -> int:
    cfg = _robot_can_config(args.config, check_budget=False)
    for log in args.log:
        for frame in decode_log(log, cfg):
            print(frame.line())
    return 0
