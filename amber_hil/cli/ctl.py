"""`amber-hil ctl`: the operator's client for a running robot (docs/ops.md).

Exit status: 0 the command was accepted (or status answered), 1 the command was rejected (the reason
is printed): by the robot, or before connecting when a `set` parameter breaks the robot's own rules
(`amber_hil.ops.commands.check_parameters`, the server's check and text), 2 usage error (bad K=V,
--timeout, --endpoint, --robot) or nothing answered at the endpoint.
"""

from __future__ import annotations

import argparse
import json
import sys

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
    p.add_argument("--endpoint", default=DEFAULT_ENDPOINT, help=f"the robot's Zenoh endpoint (default {DEFAULT_ENDPOINT})")
    p.add_argument("--robot", default=DEFAULT_ROBOT, help=f"robot name in the key expressions (default {DEFAULT_ROBOT})")
    p.add_argument("--timeout", type=float, default=2.0, help=f"seconds to wait for the robot, > 0 and <= {MAX_TIMEOUT_S:g} (default 2)")
    p.add_argument("action", choices=ACTIONS)
    p.add_argument("assignments", nargs="*", metavar="K=V", help="gait parameters, for set")
    p.set_defaults(func=run)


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
        check_endpoint(args.endpoint)
        check_robot(args.robot)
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
        with OpsClient(args.endpoint, args.robot, timeout_s=args.timeout) as client:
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
