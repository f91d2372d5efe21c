"""The simulation transports, with less Python per frame: python-can buses all the same.

- `InProcessBus`: python-can's `VirtualBus` with the per-receiver copy made directly instead of by
  `copy.deepcopy`; it shares the channel registry, so it talks to plain `VirtualBus` instances.
- `MulticastBus`: a `drivers.bus.HostUdpMulticastBus` that sends from a second socket (127.0.0.1, its
  own ephemeral port, the same host-only options), so its own loopback echoes are known by their
  source port and dropped before decoding; it reads without `select` when a datagram is queued. A
  frame's wire format is python-can's, so plain python-can peers interoperate. `send_batch`
  (`drivers.bus.FrameBatching`) puts several frames in one datagram, a msgpack array of python-can's
  frame maps, which only a `MulticastBus` reads: so a bus batches only when told its peers read
  batches (`batches=True`: the sim's loop, which starts its own plant) or once it has received a
  batch itself (the plant answers in kind); otherwise `send_batch` sends frame by frame.

Both keep python-can's `BusABC` interface; `echoes_own_frames` says that the caller sees no echo.
Why, and the measured per-frame costs: docs/performance.md, "Lockstep speed".
"""

from __future__ import annotations

import collections
import select
import socket
import struct
import time
from collections.abc import Sequence
from typing import Any

import can
import msgpack
from can.interfaces.udp_multicast.utils import pack_message
from can.interfaces.virtual import VirtualBus

from amber_hil.drivers.bus import LOOPBACK, HostUdpMulticastBus

_SO_TIMESTAMPNS = 35  # Linux: receive timestamps as ancillary data (python-can sets it on the socket)
_TIMESPEC = struct.Struct("@ll")


class InProcessBus(VirtualBus):
    """python-can's virtual bus with a direct per-receiver copy instead of `copy.deepcopy`."""

    echoes_own_frames = False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        all_sent = True
        for bus_queue in self.channel:
            if bus_queue is self.queue and not self.receive_own_messages:
                continue
            copy = can.Message(
                timestamp=timestamp,
                arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame,
                channel=self.channel_id,
                dlc=msg.dlc,
                data=msg.data[:],  # its own buffer: the sender may refill its message in place
                is_fd=msg.is_fd,
                is_rx=bus_queue is not self.queue,
                bitrate_switch=msg.bitrate_switch,
                error_state_indicator=msg.error_state_indicator,
            )
            try:
                bus_queue.put(copy, block=True, timeout=timeout)
            except Exception:  # queue.Full
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")


class MulticastBus(HostUdpMulticastBus):
    """The host-only udp_multicast bus whose own frames never reach its `recv`."""

    echoes_own_frames = False

    def __init__(self, *args: Any, batches: bool = False, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.batches = batches  # whether send_batch sends one datagram (see the module docstring)
        rx = self._multicast._socket
        family = rx.family
        tx = socket.socket(family, socket.SOCK_DGRAM)
        try:
            # The same multicast behaviour as the receiving socket (hop limit / TTL, interface,
            # loopback), whatever it was configured with.
            if family == socket.AF_INET:
                opts = (socket.IP_MULTICAST_TTL, socket.IP_MULTICAST_IF, socket.IP_MULTICAST_LOOP)
                level = socket.IPPROTO_IP
            else:
                opts = (socket.IPV6_MULTICAST_HOPS, socket.IPV6_MULTICAST_IF, socket.IPV6_MULTICAST_LOOP)
                level = socket.IPPROTO_IPV6
            for opt in opts:
                tx.setsockopt(level, opt, rx.getsockopt(level, opt, 4))
            tx.bind((LOOPBACK if family == socket.AF_INET else "", 0))
        except OSError as exc:
            tx.close()
            super().shutdown()
            raise can.CanInitializationError(f"could not set up the multicast send socket: {exc}") from exc
        self._tx = tx
        self._tx_port = tx.getsockname()[1]
        self._tx_timeout: float | None = None
        self._rx = rx
        self._anc = socket.CMSG_SPACE(_TIMESPEC.size) if self._multicast.timestamp_nanosecond else 0
        self._dest = (self._multicast.group, self._multicast.port)
        self.echoes_dropped = 0  # own frames come back (a batch counts its frames)
        self._queued: collections.deque[can.Message] = collections.deque()

    @property
    def frames_queued(self) -> int:
        """Frames of a received batch that `recv` has not returned yet (no descriptor shows them)."""
        return len(self._queued)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._can_protocol is not can.CanProtocol.CAN_FD and msg.is_fd:
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        self._sendto(pack_message(msg), timeout)

    def send_batch(self, msgs: Sequence[can.Message], timeout: float | None = None) -> None:
        """The frames in order: one datagram (a msgpack array of python-can's message maps) where the
        peers read batches, else one per frame."""
        fd = self._can_protocol is can.CanProtocol.CAN_FD
        if not fd and any(msg.is_fd for msg in msgs):
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        if not self.batches:
            for msg in msgs:
                self._sendto(pack_message(msg), timeout)
            return
        self._sendto(msgpack.packb([_as_map(msg) for msg in msgs], use_bin_type=True), timeout)

    def _sendto(self, data: bytes, timeout: float | None) -> None:
        if timeout != self._tx_timeout:
            self._tx_timeout = timeout
            self._tx.settimeout(timeout)
        try:
            if self._tx.sendto(data, self._dest) < len(data):
                raise TimeoutError()
        except TimeoutError:
            raise can.CanTimeoutError() from None
        except OSError as exc:
            raise can.CanOperationError("failed to send via socket") from exc

    def _read(self, timeout: float | None):
        """One datagram (data, ancillary, sender) or None when none came within `timeout`."""
        try:
            data, anc, _, sender = self._rx.recvmsg(self._multicast.max_buffer, self._anc, socket.MSG_DONTWAIT)
            return data, anc, sender
        except BlockingIOError:
            pass
        except OSError as exc:
            raise can.CanOperationError(f"Failed to read the IP/UDP socket: {exc}") from exc
        if timeout is not None and timeout <= 0.0:
            return None
        try:
            ready, _, _ = select.select([self._rx], [], [], timeout)
        except OSError as exc:
            raise can.CanOperationError(f"Failed to wait for IP/UDP socket: {exc}") from exc
        if not ready:
            return None
        try:
            data, anc, _, sender = self._rx.recvmsg(self._multicast.max_buffer, self._anc, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return None
        return data, anc, sender

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._queued:
            return self._queued.popleft(), False
        end = None if timeout is None else time.monotonic() + timeout
        remaining = timeout
        while True:
            got = self._read(remaining)
            if got is None:
                return None, False
            data, anc, sender = got
            if sender[1] == self._tx_port:  # our own frame, looped back by the group: not decoded
                self.echoes_dropped += _frames_in(data)
                if end is not None:
                    remaining = max(0.0, end - time.monotonic())
                continue
            if anc:
                level, kind, raw = anc[0]
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
                    seconds, nanoseconds = _TIMESPEC.unpack(raw)
                    timestamp = seconds + nanoseconds * 1.0e-9
                else:
                    timestamp = time.time()
            else:
                timestamp = time.time()
            fd = self._can_protocol is can.CanProtocol.CAN_FD
            try:
                unpacked = msgpack.unpackb(data, raw=False)
                if not isinstance(unpacked, list):  # one frame, as python-can sends it
                    message = _message(unpacked, timestamp)
                    return (None if message.is_fd and not fd else message), False
                messages = [_message(m, timestamp) for m in unpacked]  # a batch, in the order sent
            except Exception as exc:
                raise can.CanOperationError("could not unpack received message") from exc
            self.batches = True  # the peer reads batches too: answer in kind
            self._queued.extend(m for m in messages if fd or not m.is_fd)
            return (self._queued.popleft() if self._queued else None), False

    def shutdown(self) -> None:
        super().shutdown()
        try:
            self._tx.close()
        except OSError:
            pass


def _frames_in(datagram: bytes) -> int:
    """Frames in a datagram without decoding it: a batch's msgpack array header, else one."""
    head = datagram[0] if datagram else 0
    if 0x90 <= head <= 0x9F:  # fixarray: up to 15 elements
        return head & 0x0F
    if head == 0xDC and len(datagram) >= 3:  # array 16
        return int.from_bytes(datagram[1:3], "big")
    return 1


def _as_map(msg: can.Message) -> dict[str, Any]:
    """python-can's udp_multicast wire map of a frame (`pack_message` before msgpack)."""
    return {
        "timestamp": msg.timestamp,
        "arbitration_id": msg.arbitration_id,
        "is_extended_id": msg.is_extended_id,
        "is_remote_frame": msg.is_remote_frame,
        "is_error_frame": msg.is_error_frame,
        "channel": msg.channel,
        "dlc": msg.dlc,
        "data": msg.data,
        "is_fd": msg.is_fd,
        "bitrate_switch": msg.bitrate_switch,
        "error_state_indicator": msg.error_state_indicator,
    }


def _message(fields: dict[str, Any], timestamp: float) -> can.Message:
    fields["timestamp"] = timestamp
    return can.Message(check=True, **fields)
