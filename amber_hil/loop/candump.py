"""`--candump PATH`: every frame the loop sends or receives, in the log format PATH's suffix names.

`.log` candump -L text, `.asc` Vector ASCII, `.blf` Vector binary logging format, `.mf4` ASAM MDF 4
(python-can's MF4 writer needs asammdf: `pip install 'amber-hil[mf4]'`): written by python-can's own
writers (`can.Logger`), so candump, CANalyzer/CANoe, asammdf and `amber-hil can decode` read them.
With `--candump-max-mb N` the log rotates by size (`can.SizedRotatingLogger`: the full file is renamed
`STEM_<time>_#NNN.SUFFIX` and a new PATH is begun; python-can rotates .log, .asc and .blf).

Each open python-can bus is wrapped: `send` and `recv` append (time, channel, frame fields) to a deque,
the only per-frame cost on the hot path (one tuple and a copy of the payload, since the driver layer
refills its preallocated messages in place); a writer thread drains the deque into the writer.
docs/telemetry.md ("CAN logs") has the measured costs.
"""

from __future__ import annotations

import collections
import importlib.util
import re
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import can

from amber_hil.drivers.bus import FrameBatching, frames_queued

FORMATS = {
    ".log": "candump -L text",
    ".asc": "Vector ASCII",
    ".blf": "Vector BLF",
    ".mf4": "ASAM MDF 4 (needs asammdf)",
}
ROTATING = (".log", ".asc", ".blf")  # what can.SizedRotatingLogger rotates
MAX_MB_LIMIT = 100_000


class CandumpError(ValueError):
    """A --candump path or size python-can cannot write; the message says what would work."""


def check_candump(path: Path, max_mb: float | None) -> None:
    """The suffix names a format we write (and can rotate, when a size is given); one-line errors."""
    suffix = path.suffix.lower()
    accepted = ", ".join(f"{s} ({what})" for s, what in FORMATS.items())
    if suffix not in FORMATS:
        raise CandumpError(
            f"--candump {path}: the suffix {suffix or '(none)'!r} names no CAN log format we write; "
            f"use one of {accepted}"
        )
    if suffix == ".mf4" and importlib.util.find_spec("asammdf") is None:
        raise CandumpError(
            f"--candump {path}: python-can writes MF4 through asammdf, which is not installed "
            "(pip install 'amber-hil[mf4]'), or use .blf"
        )
    if max_mb is not None:
        if not 0 < max_mb <= MAX_MB_LIMIT:
            raise CandumpError(f"--candump-max-mb must be > 0 and <= {MAX_MB_LIMIT} (MB per file), got {max_mb:g}")
        if suffix not in ROTATING:
            raise CandumpError(
                f"--candump-max-mb: python-can rotates only {', '.join(ROTATING)} logs, "
                f"not {suffix}; log to .blf to rotate"
            )


def rotated_files(path: Path | str) -> list[Path]:
    """Every file of a (possibly rotated) log, oldest first: STEM_<time>_#NNN.SUFFIX..., then PATH itself."""
    path = Path(path)
    stem, suffix = path.stem.split(".")[0], "".join(path.suffixes[-2:])  # as python-can's _default_name
    pattern = re.compile(re.escape(stem) + r"_.*_#(\d+)" + re.escape(suffix) + "$")
    parts = [(int(m.group(1)), p) for p in path.parent.glob(f"{stem}_*") if (m := pattern.match(p.name))]
    return [p for _, p in sorted(parts)] + ([path] if path.exists() else [])


class RecordingBus:
    """A python-can bus that records what passes through it; everything else is the wrapped bus."""

    def __init__(self, bus: can.BusABC, channel: str, sink: CandumpWriter) -> None:
        self._bus = bus
        self._channel = channel
        self._push = sink.push

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._bus.send(msg, timeout=timeout)
        self._push(time.time(), self._channel, msg, False)

    def send_batch(self, msgs: Sequence[can.Message], timeout: float | None = None) -> None:
        """The wrapped bus's batch (every frame recorded), or frame by frame where it has none."""
        if isinstance(self._bus, FrameBatching):
            self._bus.send_batch(msgs, timeout=timeout)
        else:
            for msg in msgs:
                self._bus.send(msg, timeout=timeout)
        now = time.time()
        for msg in msgs:
            self._push(now, self._channel, msg, False)

    @property
    def frames_queued(self) -> int:
        return frames_queued(self._bus)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self._bus.recv(timeout)
        if msg is not None:
            self._push(msg.timestamp or time.time(), self._channel, msg, True)
        return msg

    @property
    def echoes_own_frames(self) -> bool:
        from amber_hil.drivers.bus import echoes_own_frames

        return echoes_own_frames(self._bus)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)


class CandumpWriter:
    def __init__(self, path: Path | str, max_bytes: int = 0) -> None:
        self.path = Path(path)
        self._queue: collections.deque = collections.deque()
        self._append = self._queue.append
        if max_bytes > 0:
            self._writer: can.Listener = can.SizedRotatingLogger(str(self.path), max_bytes=max_bytes)
        else:
            self._writer = can.Logger(str(self.path))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._drain_loop, name="candump-writer", daemon=True)
        self.frames = 0
        self._thread.start()

    def push(self, t: float, channel: str, msg: can.Message, rx: bool) -> None:
        self._append(
            (
                t,
                channel,
                msg.arbitration_id,
                bytes(msg.data),
                msg.is_fd,
                msg.bitrate_switch,
                msg.is_extended_id,
                msg.is_error_frame,
                msg.is_remote_frame,
                rx,
            )
        )

    def wrap(self, buses: Mapping[str, can.BusABC]) -> dict[str, RecordingBus]:
        return {name: RecordingBus(bus, name, self) for name, bus in buses.items()}

    def _drain(self) -> None:
        q = self._queue
        write = self._writer.on_message_received
        while q:
            t, ch, cob, data, fd, brs, ext, err, rtr, rx = q.popleft()
            write(
                can.Message(
                    timestamp=t,
                    channel=ch,
                    arbitration_id=cob,
                    data=data,
                    is_fd=fd,
                    bitrate_switch=brs,
                    is_extended_id=ext,
                    is_error_frame=err,
                    is_remote_frame=rtr,
                    is_rx=rx,
                )
            )
            self.frames += 1

    def _drain_loop(self) -> None:
        while not self._stop.wait(0.05):
            self._drain()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self._drain()
        self._writer.stop()
