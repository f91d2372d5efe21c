"""The robot side of ops: Zenoh queryables for commands and status, a state publisher.

Everything Zenoh does happens on Zenoh's threads or this module's publisher thread. The loop only
touches three non-blocking calls: `poll_command()` once per tick, `publish_state(msg)` (a copy into
one of two preallocated slots) and, at low rate, `set_status(dict)`. Commands are validated in the
Zenoh callback, before they reach the loop: a bad command is answered with the reason and never
queued. Memory is bounded: at most `queue_size` commands wait (more are refused `busy` and counted);
an e-stop is not queued at all but latched (a sequence number and the latest e-stop), so it is
never refused, never dropped and always the first thing the loop's next poll returns. Who may send
what is Zenoh's job, with mutual TLS and access control (amber_hil.ops.security).
"""

from __future__ import annotations

import collections
import json
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import zenoh

from amber_hil.ops.commands import GAIT_PARAMETERS, Command, CommandError, ParameterRange, parse_command
from amber_hil.ops.security import check_credentials, check_listen, secure_robot_config
from amber_hil.ops.session import (
    DEFAULT_ENDPOINT,
    DEFAULT_ROBOT,
    OpsConfigError,
    check_endpoint,
    check_robot,
    keys,
    make_config,
)
from amber_hil.ops.state import STATE_DTYPE, decode_state
from amber_hil.schema.ops import OpsSection


class OpsServer:
    def __init__(
        self,
        robot_name: str = DEFAULT_ROBOT,
        endpoint: str = DEFAULT_ENDPOINT,
        *,
        state_rate_hz: float = 100.0,
        gait_ranges: Mapping[str, ParameterRange] = GAIT_PARAMETERS,
        queue_size: int = 16,
        security: OpsSection | None = None,
    ) -> None:
        """`security`: the robot file's [ops] (amber_hil.ops.security.ops_security_for); None or an
        empty one is no security, which only a loopback `endpoint` may have (OpsSecurityError)."""
        if not state_rate_hz > 0:
            raise OpsConfigError(f"state_rate_hz must be > 0, got {state_rate_hz}")
        if queue_size < 1:
            raise OpsConfigError(f"queue_size must be >= 1, got {queue_size}")
        self.robot_name = check_robot(robot_name)
        self.endpoint = check_endpoint(endpoint)
        self.keys = keys(robot_name)
        self.security = security if security is not None else OpsSection()
        check_listen(endpoint, self.security)
        self._config = make_config(listen=[endpoint])
        if self.security.secure:
            s = self.security
            check_credentials(s.ca_certificate, s.certificate, s.private_key)
            secure_robot_config(self._config, s, self.keys)
        self.state_period_s = 1.0 / state_rate_hz
        self.gait_ranges = dict(gait_ranges)
        self.queue_size = queue_size
        self._queue: collections.deque[Command] = collections.deque()  # at most queue_size (under _lock)
        # The e-stop latch: callbacks store the e-stop, then count it; the loop takes it when the count
        # moved since its last take. Two e-stops between two polls are one (the latest); none is lost.
        self._estop: Command | None = None
        self._estops_received = 0  # written under _lock
        self._estops_taken = 0  # loop thread only
        self._next_id = 1
        self._lock = threading.Lock()  # Zenoh may run two callbacks at once; never taken by the loop
        self.accepted = 0
        self.rejected = 0
        self.refused_busy = 0  # commands refused because queue_size were waiting (counted in rejected too)
        self.last_rejection: str | None = None
        self._status: Mapping[str, Any] = {}
        self._slots = np.zeros(2, dtype=STATE_DTYPE)
        self._seq = 0  # states published by the loop (loop thread only)
        self._session: zenoh.Session | None = None
        self._declared: list = []
        self._publisher = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self) -> OpsServer:
        try:
            self._session = zenoh.open(self._config)
        except Exception as exc:  # zenoh.ZError: the port is taken, the address is not local, ...
            raise OpsConfigError(f"ops: could not listen on {self.endpoint}: {exc}") from exc
        s = self._session
        self._declared.append(s.declare_queryable(self.keys["cmd"], self._on_command))
        self._declared.append(s.declare_queryable(self.keys["status"], self._on_status))
        self._publisher = s.declare_publisher(self.keys["state"], express=True)
        self._declared.append(self._publisher)
        self._thread = threading.Thread(target=self._publish_loop, name="ops-state", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        for entity in reversed(self._declared):
            entity.undeclare()
        self._declared.clear()
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> OpsServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- loop side (non-blocking) ---------------------------------------------------------------
    def poll_command(self) -> Command | None:
        """The next command for the loop, e-stop first; None when there is none. Never blocks."""
        received = self._estops_received
        if received != self._estops_taken:
            self._estops_taken = received
            return self._estop  # stored before the count moved: this e-stop or a later one
        # deque.popleft is atomic under the GIL: a command arriving meanwhile is never lost.
        try:
            return self._queue.popleft()
        except IndexError:
            return None

    def publish_state(self, msg: np.ndarray) -> None:
        """Hand the latest state (a 0-d STATE_DTYPE record) to the publisher thread: one copy."""
        seq = self._seq + 1
        self._slots[seq & 1] = msg
        self._seq = seq

    def set_status(self, status: Mapping[str, Any]) -> None:
        """Replace the status the queryable answers with (a JSON-able dict; pass a new one, don't mutate)."""
        self._status = status

    # -- Zenoh callbacks ------------------------------------------------------------------------
    def _reply(self, query: zenoh.Query, body: Mapping[str, Any]) -> None:
        # default=str: a status value the loop passed that JSON cannot hold still gets an answer.
        query.reply(query.key_expr, json.dumps(body, default=str).encode("utf-8"))

    def submit(self, payload: bytes) -> dict:
        """Validate one command payload and hand it to the loop; returns the reply body. What the cmd
        queryable does with every query (Zenoh threads; tests call it directly)."""
        try:
            name, params = parse_command(payload, self.gait_ranges)
        except CommandError as exc:
            return self._rejected(str(exc))
        with self._lock:
            busy = name != "estop" and len(self._queue) >= self.queue_size
            if busy:
                self.refused_busy += 1
                waiting = len(self._queue)
            else:
                command = Command(name, params, self._next_id, time.monotonic())
                self._next_id += 1
                self.accepted += 1
                if name == "estop":
                    self._estop = command  # stored, then counted: a poll that sees the count sees it
                    self._estops_received += 1
                else:
                    self._queue.append(command)
        if busy:
            return self._rejected(f"busy: {waiting} commands are waiting for the loop (limit {self.queue_size}); retry")
        return {"ok": True, "id": command.id, "cmd": name, "params": params}

    def _rejected(self, reason: str) -> dict:
        with self._lock:
            self.rejected += 1
            self.last_rejection = reason
        return {"ok": False, "error": reason}

    def _on_command(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        self._reply(query, self.submit(payload))

    def _on_status(self, query: zenoh.Query) -> None:
        state = None
        if self._seq:
            try:
                state = decode_state(self._read_latest())
            except ValueError as exc:
                state = {"error": str(exc)}
        self._reply(
            query,
            {
                "robot": self.robot_name,
                "status": dict(self._status),
                "state": state,
                "ops": {
                    "secure": self.security.secure,
                    "commands_accepted": self.accepted,
                    "commands_rejected": self.rejected,
                    "commands_refused_busy": self.refused_busy,
                    "commands_pending": len(self._queue) + (self._estops_received != self._estops_taken),
                    "estops_received": self._estops_received,
                    "last_rejection": self.last_rejection,
                },
            },
        )

    # -- publisher thread -----------------------------------------------------------------------
    def _read_latest(self) -> bytes:
        while True:
            seq = self._seq
            data = self._slots[seq & 1].tobytes()
            if self._seq - seq < 2:  # the loop did not lap the slot while we copied it
                return data

    def _publish_loop(self) -> None:
        sent = 0
        while not self._stop.wait(self.state_period_s):
            if self._seq != sent:
                sent = self._seq
                self._publisher.put(self._read_latest())
