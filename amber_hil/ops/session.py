"""Zenoh sessions for ops: peer mode, explicit endpoints, multicast scouting off unless asked for.

No router is needed: the robot's OpsServer listens on an endpoint, an operator's client connects to
it (docs/design.md §6 "Ops").
"""

from __future__ import annotations

import json
import math
import re
from typing import Sequence

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_ROBOT = "amber3"
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream)/\S+$")
_NETWORK_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic)/(\[[0-9a-fA-F:]+\]|[^\s:/\[\]]+):(\d{1,5})$")
_ROBOT = re.compile(r"^[A-Za-z0-9_-]+$")
# A client waits at most this long for a peer or a reply: an operator command is interactive, and
# Zenoh turns the timeout into a Rust Duration, which a huge float would overflow.
MAX_TIMEOUT_S = 3600.0


class OpsConfigError(ValueError):
    """A bad endpoint or robot name; the message says what form is expected."""


def check_endpoint(endpoint: str) -> str:
    if not _ENDPOINT.match(endpoint):
        raise OpsConfigError(
            f"endpoint {endpoint!r} is not a Zenoh locator: expected PROTO/ADDRESS, e.g. tcp/127.0.0.1:7447"
        )
    m = _NETWORK_ENDPOINT.match(endpoint)
    if endpoint.split("/", 1)[0] != "unixsock-stream":
        if m is None or not 0 < int(m.group(3)) < 65536:
            raise OpsConfigError(
                f"endpoint {endpoint!r} needs HOST:PORT with a port 1..65535, e.g. tcp/127.0.0.1:7447"
            )
    return endpoint


def check_robot(name: str) -> str:
    if not _ROBOT.match(name):
        raise OpsConfigError(f"robot name {name!r} must be letters, digits, '_' or '-' (it is a key expression chunk)")
    return name


def check_timeout(timeout_s: float, name: str = "timeout_s") -> float:
    """A client's wait in seconds: finite, > 0, at most MAX_TIMEOUT_S. `name` is what the user typed."""
    if (
        isinstance(timeout_s, bool)
        or not isinstance(timeout_s, (int, float))
        or not math.isfinite(timeout_s)
        or not 0 < timeout_s <= MAX_TIMEOUT_S
    ):
        got = f"{timeout_s:g}" if isinstance(timeout_s, (int, float)) else repr(timeout_s)
        raise OpsConfigError(f"{name} must be a number of seconds > 0 and <= {MAX_TIMEOUT_S:g}, got {got}")
    return float(timeout_s)


def keys(robot: str) -> dict[str, str]:
    """The three key expressions of one robot."""
    check_robot(robot)
    return {"state": f"amber/{robot}/state", "cmd": f"amber/{robot}/cmd", "status": f"amber/{robot}/status"}


def make_config(
    listen: Sequence[str] = (), connect: Sequence[str] = (), scouting: bool = False
) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "true" if scouting else "false")
    if listen:
        c.insert_json5("listen/endpoints", json.dumps([check_endpoint(e) for e in listen]))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps([check_endpoint(e) for e in connect]))
    return c
