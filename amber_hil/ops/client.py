"""The operator side of ops: connect to a robot's endpoint, query status, send commands, watch state."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import zenoh

from amber_hil.ops.commands import encode_command
from amber_hil.ops.session import DEFAULT_ENDPOINT, DEFAULT_ROBOT, check_endpoint, check_timeout, keys, make_config
from amber_hil.ops.state import decode_state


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
        scouting: bool = False,
    ) -> None:
        self.endpoint = check_endpoint(endpoint)
        self.robot_name = robot_name
        self.keys = keys(robot_name)
        self.timeout_s = check_timeout(timeout_s)
        self._session = zenoh.open(make_config(connect=[endpoint], scouting=scouting))
        self._subscribers: list = []
        deadline = time.monotonic() + timeout_s
        while not list(self._session.info.peers_zid()):
            if time.monotonic() > deadline:
                self.close()
                raise OpsConnectionError(f"nothing is listening at {endpoint} (no peer within {timeout_s:g} s)")
            time.sleep(0.01)

    def close(self) -> None:
        for sub in self._subscribers:
            sub.undeclare()
        self._subscribers.clear()
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> "OpsClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _query(self, key: str, payload: bytes | None) -> dict:
        kwargs = {"timeout": self.timeout_s}
        if payload is not None:
            kwargs["payload"] = payload
        for reply in self._session.get(key, **kwargs):
            if reply.ok is None:
                raise OpsConnectionError(f"{key}: error reply {reply.err.payload.to_string()!r}")
            try:
                return json.loads(reply.ok.payload.to_bytes())
            except json.JSONDecodeError as exc:
                raise OpsConnectionError(f"{key}: reply is not JSON ({exc})") from None
        raise OpsConnectionError(
            f"no answer on {key} at {self.endpoint} within {self.timeout_s:g} s: "
            f"is robot {self.robot_name!r} running an ops server there?"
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
