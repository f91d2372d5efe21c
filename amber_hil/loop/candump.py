"""`--candump PATH`: every frame the loop sends or receives, in candump -L format, written off the tick.

Each open python-can bus is wrapped: `send` and `recv` append (time, channel, frame bytes) to a deque
(the only per-frame cost on the hot path: one tuple and a copy of the payload, since the driver
layer refills its preallocated messages in place); a writer thread drains the deque into the file
through python-can's own candump writer (`can.io.CanutilsLogWriter`), so `amber-hil can decode` and
`candump`-reading tools read it back.
"""

from __future__ import annotations

import collections
import threading
import time
from pathlib import Path
from typing import Any, Mapping

import can


class RecordingBus:
    """A python-can bus that records what passes through it; everything else is the wrapped bus."""

    def __init__(self, bus: can.BusABC, channel: str, sink: "CandumpWriter") -> None:
        self._bus = bus
        self._channel = channel
        self._sink = sink

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._bus.send(msg, timeout=timeout)
        self._sink.push(time.time(), self._channel, msg, False)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self._bus.recv(timeout)
        if msg is not None:
            self._sink.push(msg.timestamp or time.time(), self._channel, msg, True)
        return msg

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)


class CandumpWriter:
    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self._queue: collections.deque = collections.deque()
        self._writer = can.io.CanutilsLogWriter(str(self.path))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._drain_loop, name="candump-writer", daemon=True)
        self.frames = 0
        self._thread.start()

    def push(self, t: float, channel: str, msg: can.Message, rx: bool) -> None:
        self._queue.append((t, channel, msg.arbitration_id, bytes(msg.data), msg.is_fd, msg.bitrate_switch,
                            msg.is_extended_id, msg.is_error_frame, msg.is_remote_frame, rx))

    def wrap(self, buses: Mapping[str, can.BusABC]) -> dict[str, RecordingBus]:
        return {name: RecordingBus(bus, name, self) for name, bus in buses.items()}

    def _drain(self) -> None:
        q = self._queue
        while q:
            t, ch, cob, data, fd, brs, ext, err, rtr, rx = q.popleft()
            self._writer.on_message_received(can.Message(
                timestamp=t, channel=ch, arbitration_id=cob, data=data, is_fd=fd, bitrate_switch=brs,
                is_extended_id=ext, is_error_frame=err, is_remote_frame=rtr, is_rx=rx))
            self.frames += 1

    def _drain_loop(self) -> None:
        while not self._stop.wait(0.05):
            self._drain()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self._drain()
        self._writer.stop()
