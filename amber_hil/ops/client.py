"""The operator side of ops: connect to a robot's endpoint, query status, send commands, watch state.

A Zenoh client session: it connects to the robot and listens on nothing. To a `tls/` endpoint it
presents the operator's certificate (an [operator] table, amber_hil.ops.security); anything but
loopback needs TLS. A refused session says whether nothing listens there or the TLS handshake failed.
"""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from amber_hil.ops.commands import encode_command
from amber_hil.ops.security import SECURE_PROTOCOL, check_connect, secure_operator_config
from amber_hil.ops.session import (
    DEFAULT_ENDPOINT,
    DEFAULT_ROBOT,
    check_endpoint,
    check_timeout,
    client_config,
    host_port,
    keys,
)
from amber_hil.ops.state import decode_state
from amber_hil.schema.ops import OperatorSection


class OpsConnectionError(RuntimeError):
    """Nothing reachable at the endpoint, or no answer from the robot within the timeout."""


@dataclass(frozen=True)
class Reply:
    ok: bool
    error: str | None = None
    body: dict = field(default_factory=dict)


class OpsClient:
    def __init__(
        self,
        endpoint: str = DEFAULT_ENDPOINT,
        robot_name: str = DEFAULT_ROBOT,
        *,
        timeout_s: float = 2.0,
        operator: OperatorSection | None = None,
    ) -> None:
        """`operator`: this operator's certificate files (amber_hil.ops.security.load_operator_file);
        used on a tls/ endpoint, which needs them."""
        self.endpoint = check_endpoint(endpoint)
        self.robot_name = robot_name
        self.keys = keys(robot_name)
        self.timeout_s = check_timeout(timeout_s)
        check_connect(endpoint, operator)
        self.secure = endpoint.startswith(SECURE_PROTOCOL + "/")
        self._subscribers: list = []
        self._session = None
        config = client_config(endpoint, self.timeout_s)
        if self.secure:
            secure_operator_config(config, operator)
        try:
            self._session = zenoh.open(config)
        except zenoh.ZError:
            raise OpsConnectionError(self._unreachable()) from None

    def _unreachable(self) -> str:
        """Why no session opened: nothing accepts TCP there, or something does and refused the session."""
        where = host_port(self.endpoint)
        if where is not None:
            try:
                with socket.create_connection(where, timeout=min(self.timeout_s, 2.0)):
                    pass
            except OSError:
                where = None
        if where is None:
            return f"nothing is listening at {self.endpoint} (no connection within {self.timeout_s:g} s)"
        if self.secure:
            return (
                f"{self.endpoint} refused the TLS session: the robot's certificate must be signed by your CA "
                f"and name {where[0]!r}, and the robot must accept your certificate (signed by its CA, "
                "a client certificate, not expired)"
            )
        return f"something listens at {self.endpoint} but opened no Zenoh session with us (a tls/ endpoint?)"

    def close(self) -> None:
        for sub in self._subscribers:
            sub.undeclare()
        self._subscribers.clear()
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> OpsClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _query(self, key: str, payload: bytes | None) -> dict:
        kwargs = {"timeout": self.timeout_s}
        if payload is not None:
            kwargs["payload"] = payload
        sent = time.monotonic()
        for reply in self._session.get(key, **kwargs):
            if reply.ok is None:
                raise OpsConnectionError(f"{key}: error reply {reply.err.payload.to_string()!r}")
            try:
                return json.loads(reply.ok.payload.to_bytes())
            except json.JSONDecodeError as exc:
                raise OpsConnectionError(f"{key}: reply is not JSON ({exc})") from None
        hint = (
            "; a secured robot answers only the certificate common names its [ops] operators (and, "
            "for status, observers) list"
            if self.secure
            else ""
        )
        # Zenoh ends a query at once when nothing it may reach serves the key (no such robot, or the
        # robot's access control hides it), and after the timeout when a server is too slow.
        waited = time.monotonic() - sent
        how = f"none within {self.timeout_s:g} s" if waited >= 0.9 * self.timeout_s else "nothing there serves it"
        raise OpsConnectionError(
            f"no answer on {key} at {self.endpoint} ({how}): "
            f"is robot {self.robot_name!r} running an ops server there?{hint}"
        )

    def status(self) -> dict:
        return self._query(self.keys["status"], None)

    def send_raw(self, payload: bytes) -> Reply:
        """Send any bytes as a command (used to check the server's validation)."""
        body = self._query(self.keys["cmd"], payload)
        return Reply(bool(body.get("ok")), body.get("error"), body)

    def command(self, name: str, **params: Any) -> Reply:
        return self.send_raw(encode_command(name, params))

    def subscribe_state(self, callback: Callable[[dict], None]) -> None:
        """Call callback(decoded state dict) for each state sample (on a Zenoh thread)."""

        def on_sample(sample: zenoh.Sample) -> None:
            callback(decode_state(sample.payload.to_bytes()))

        self._subscribers.append(self._session.declare_subscriber(self.keys["state"], on_sample))
