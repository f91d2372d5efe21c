"""`amber-hil ctl`: the operator's client for a running robot (docs/ops.md).

Who the operator is comes from an operator file (`--operator FILE`, default
~/.config/amber-hil/operator.toml when it exists): an [operator] table naming the lab CA, the
operator's certificate and key, and optionally the robot's endpoint and name. Never a secret on the
command line. A tls/ endpoint needs the file; a non-loopback endpoint needs tls/.

Exit status: 0 the command was accepted (or status answered), 1 the command was rejected (the reason
is printed): by the robot, or before connecting when a `set` parameter breaks the robot's own rules
(`amber_hil.ops.commands.check_parameters`, the server's check and text), 2 usage error (bad K=V,
--timeout, --endpoint, --robot, operator file) or nothing answered at the endpoint.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from amber_hil.ops.commands import GAIT_PARAMETERS, CommandError, check_parameters
from amber_hil.ops.session import (
    DEFAULT_ENDPOINT,
    DEFAULT_ROBOT,
    MAX_TIMEOUT_S,
    OpsConfigError,
    check_endpoint,
    check_robot,
    check_timeout,
)

ACTIONS = ("status", "start", "stop", "estop", "set")


def register(subparsers) -> None:
    ranges = ", ".join(f"{k} ({r.describe()})" for k, r in GAIT_PARAMETERS.items())
    p = subparsers.add_parser(
        "ctl",
        help="operate a running robot over Zenoh: status, start, stop, estop, set K=V",
        description=f"Send an operator command to a running amber-hil loop. Gait parameters for set: {ranges}.",
    )
    p.add_argument(
        "--endpoint",
        default=None,
        help=f"the robot's Zenoh endpoint (default: the operator file's, else {DEFAULT_ENDPOINT})",
    )
    p.add_argument(
        "--robot",
        default=None,
        help=f"robot name in the key expressions (default: the operator file's, else {DEFAULT_ROBOT})",
    )
    p.add_argument(
        "--operator",
        type=Path,
        default=None,
        metavar="FILE",
        help=f"operator file with your certificate (default {default_operator_file()} if it exists)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=2.0,
        help=f"seconds to wait for the robot, > 0 and <= {MAX_TIMEOUT_S:g} (default 2)",
    )
    p.add_argument("action", choices=ACTIONS)
    p.add_argument("assignments", nargs="*", metavar="K=V", help="gait parameters, for set")
    p.set_defaults(func=run)


def default_operator_file() -> Path:
    config_home = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(config_home) / "amber-hil" / "operator.toml"


def parse_assignments(items: list[str]) -> dict:
    """K=V pairs → {K: value}: a value is parsed as JSON (a number), else kept as the text, so that
    check_parameters names it ("is not a number") exactly as the robot would."""
    params = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ValueError(f"expected K=V, got {item!r} (e.g. step_length=0.08)")
        if key in params:
            raise ValueError(f"parameter {key!r} given twice")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        params[key] = value
    return params


def run(args: argparse.Namespace) -> int:
    if args.action == "set" and not args.assignments:
        print("amber-hil ctl: set needs at least one K=V, e.g. set step_length=0.08", file=sys.stderr)
        return 2
    if args.action != "set" and args.assignments:
        print(f"amber-hil ctl: {args.action} takes no K=V arguments", file=sys.stderr)
        return 2
    try:
        check_timeout(args.timeout, "--timeout")
        operator = None
        path = args.operator if args.operator is not None else default_operator_file()
        if args.operator is not None or path.is_file():
            from amber_hil.ops.security import load_operator_file

            operator = load_operator_file(path)
        endpoint = args.endpoint or (operator.endpoint if operator else None) or DEFAULT_ENDPOINT
        robot = args.robot or (operator.robot if operator else None) or DEFAULT_ROBOT
        check_endpoint(endpoint)
        check_robot(robot)
        params = parse_assignments(args.assignments)
    except ValueError as exc:
        print(f"amber-hil ctl: {exc}", file=sys.stderr)
        return 2
    try:
        # Before connecting: the robot would refuse the same values with the same text (and exit 1).
        params = check_parameters(params)
    except CommandError as exc:
        print(f"amber-hil ctl: rejected: {exc}", file=sys.stderr)
        return 1
    from amber_hil.ops.client import OpsClient, OpsConnectionError  # zenoh: only once there is something to send

    try:
        with OpsClient(endpoint, robot, timeout_s=args.timeout, operator=operator) as client:
            if args.action == "status":
                print(json.dumps(client.status(), indent=2))
                return 0
            reply = client.command(args.action, **params)
    except (OpsConfigError, OpsConnectionError, ValueError) as exc:
        print(f"amber-hil ctl: {exc}", file=sys.stderr)
        return 2
    if reply.ok:
        print(json.dumps(reply.body))
        return 0
    print(f"amber-hil ctl: rejected: {reply.error}", file=sys.stderr)
    return 1
