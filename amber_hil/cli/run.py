"""`amber-hil run --config deploy/robot.toml`: the same loop against the robot's real CAN buses.

No plant: the drives and the IMU on the configured channels answer. The default mode is realtime
(the robot's own clock); lockstep is refused, since real drives do not wait for SYNC to advance.
"""

from __future__ import annotations

import argparse

from amber_hil.cli.sim import add_common_arguments, options_from_args
from amber_hil.loop.options import OptionError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "run",
        help="run the walking loop on the robot's real CAN buses (no plant)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_common_arguments(p, modes=("realtime",))
    p.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> int:
    if args.config is None:
        raise OptionError("amber-hil run needs --config FILE (the robot's channels, e.g. deploy/robot.toml)")
    options = options_from_args(args, plant=False)
    from amber_hil.loop.session import run_session  # heavy (pinocchio, rerun): after the flags are checked

    return run_session(options)
