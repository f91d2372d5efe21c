"""`amber-hil` command line: one sub-command per module of this package.

Each sub-command module defines `register(subparsers)`, which adds its parser and sets
`func=handler`; a handler returns the process exit status. Errors a user can fix (config, arguments)
are raised as ValueError subclasses and printed as one line, exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Sub-command modules, in the order `--help` lists them.
COMMANDS = ("sim", "plant", "run", "ctl", "can", "config", "bench", "plot", "paper")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="amber-hil",
        description="AMBER 3 walking stack: unified CLF-QP + LIP-MPC over CAN, its simulated plant and tools.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        importlib.import_module(f"amber_hil.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ValueError as exc:  # a config error lists every problem of the file, one per line
        print(f"amber-hil {args.command}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
