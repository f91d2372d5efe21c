"""Zenoh sessions for ops: explicit endpoints, no discovery, and which endpoints need security.

No router is needed: the robot's OpsServer is a peer that listens on one endpoint; an operator's
client is a Zenoh *client*, which connects and never listens (docs/ops.md). Multicast
scouting and gossip are off: the robot learns of nobody, and nobody learns of it, by discovery.
An endpoint anyone else can reach (not loopback) carries commands only with TLS and access control
(amber_hil.ops.security, docs/ops.md "Security").
"""

from __future__ import annotations

import ipaddress
import json
import math
import re
from collections.abc import Sequence

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_ROBOT = "amber3"
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream)/\S+$")
_NETWORK_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic)/(\[[0-9a-fA-F:]+\]|[^\s:/\[\]]+):(\d{1,5})$")
_ROBOT = re.compile(r"^[A-Za-z0-9_-]+$")
# A client waits at most this long for a peer or a reply: an operator command is interactive, and
# Zenoh turns the timeout into a Rust Duration, which a huge float would overflow.
MAX_TIMEOUT_S = 3600.0
# The robot keeps at most this many operator sessions, and this many connections in their handshake.
MAX_SESSIONS = 16
MAX_PENDING = 16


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
            raise OpsConfigError(f"endpoint {endpoint!r} needs HOST:PORT with a port 1..65535, e.g. tcp/127.0.0.1:7447")
    return endpoint


def is_loopback(endpoint: str) -> bool:
    """True when only this host can reach the endpoint: a Unix socket, `localhost`, 127.0.0.0/8 or ::1.
    Any other name or address (0.0.0.0 and [::] included: every interface) is reachable from a network."""
    proto = endpoint.split("/", 1)[0]
    if proto == "unixsock-stream":
        return True
    m = _NETWORK_ENDPOINT.match(endpoint)
    if m is None:
        return False
    host = m.group(2).strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it resolves to whatever the network says
        return False


def host_port(endpoint: str) -> tuple[str, int] | None:
    """(host, port) of a tcp/udp/tls/quic endpoint, None for a Unix socket."""
    m = _NETWORK_ENDPOINT.match(endpoint)
    return None if m is None else (m.group(2).strip("[]"), int(m.group(3)))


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


def make_config(listen: Sequence[str]) -> zenoh.Config:
    """The robot's session: a peer that listens on `listen` and connects nowhere."""
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps([check_endpoint(e) for e in listen]))
    # Bounded: sessions the robot keeps, and TLS handshakes it waits for at once (docs/ops.md "Security").
    c.insert_json5("transport/unicast/max_sessions", str(MAX_SESSIONS))
    c.insert_json5("transport/unicast/accept_pending", str(MAX_PENDING))
    return c


def client_config(endpoint: str, timeout_s: float) -> zenoh.Config:
    """An operator's session: Zenoh client mode, one connect endpoint, nothing listened on.

    `zenoh.open` keeps trying the endpoint for `timeout_s` (the robot may still be starting) and then
    fails, rather than opening a session that reaches nobody."""
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps([check_endpoint(endpoint)]))
    c.insert_json5("connect/timeout_ms", str(int(check_timeout(timeout_s) * 1000)))
    retry = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}
    c.insert_json5("connect/retry", json.dumps(retry))
    return c
