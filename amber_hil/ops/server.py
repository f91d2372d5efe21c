"""The robot side of ops: Zenoh queryables for commands and status, a state publisher.

Everything Zenoh does happens on Zenoh's threads or this module's publisher thread. The loop only
touches three non-blocking calls: `poll_command()` once per tick (a deque pop), `publish_state(msg)`
(a copy into one of two preallocated slots) and, at low rate, `set_status(dict)`. Commands are
validated in the Zenoh callback, before they reach the loop: a bad command is answered with the
reason and never queued. An e-stop jumps the queue and is never refused for a full queue.
"""

from __future__ import annotations

import collections
import json
import threading
import time
from typing import Any, Mapping, Sequence

import numpy as np
import zenoh

from amber_hil.ops.commands import GAIT_PARAMETERS, Command, CommandError, ParameterRange, parse_command
from amber_hil.ops.session import DEFAULT_ENDPOINT, DEFAULT_ROBOT, OpsConfigError, check_robot, keys, make_config
from amber_hil.ops.state import STATE_DTYPE, decode_state


class OpsServer:
    def __init__(
        self,
        robot_name: str = DEFAULT_ROBOT,
        endpoint: str = DEFAULT_ENDPOINT,
        *,
        connect: Sequence[str] = (),
        scouting: bool = False,
        state_rate_hz: float = 100.0,
        gait_ranges: Mapping[str, ParameterRange] = GAIT_PARAMETERS,
        queue_size: int = 16,
    ) -> None:
        if not state_rate_hz > 0:
            raise OpsConfigError(f"state_rate_hz must be > 0, got {state_rate_hz}")
        if queue_size < 1:
            raise OpsConfigError(f"queue_size must be >= 1, got {queue_size}")
        self.robot_name = check_robot(robot_name)
        self.endpoint = endpoint
        self.keys = keys(robot_name)
        self._config = make_config(listen=[endpoint], connect=connect, scouting=scouting)
        self.state_period_s = 1.0 / state_rate_hz
        self.gait_ranges = dict(gait_ranges)
        self.queue_size = queue_size
        self._queue: collections.deque[Command] = collections.deque()
        self._estops: collections.deque[Command] = collections.deque()  # jumps the queue
        self._next_id = 1
        self._id_lock = threading.Lock()  # Zenoh may run two callbacks at once
        self.accepted = 0
        self.rejected = 0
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
    def start(self) -> "OpsServer":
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

    def __enter__(self) -> "OpsServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- loop side (non-blocking) ---------------------------------------------------------------
    def poll_command(self) -> Command | None:
        """The next command for the loop, e-stop first; None when there is none. Never blocks."""
        # deque.popleft is atomic under the GIL: a command arriving meanwhile is never lost.
        try:
            return self._estops.popleft()
        except IndexError:
            pass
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

    def _on_command(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            name, params = parse_command(payload, self.gait_ranges)
            if name != "estop" and len(self._queue) >= self.queue_size:
                raise CommandError(
                    f"busy: {len(self._queue)} commands are waiting for the loop (limit {self.queue_size}); retry"
                )
        except CommandError as exc:
            self.rejected += 1
            self.last_rejection = str(exc)
            self._reply(query, {"ok": False, "error": str(exc)})
            return
        with self._id_lock:
            cid = self._next_id
            self._next_id += 1
        command = Command(name, params, cid, time.monotonic())
        if name == "estop":
            self._estops.append(command)
        else:
            self._queue.append(command)
        self.accepted += 1
        self._reply(query, {"ok": True, "id": cid, "cmd": name, "params": params})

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
                    "commands_accepted": self.accepted,
                    "commands_rejected": self.rejected,
                    "commands_pending": len(self._queue) + len(self._estops),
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
