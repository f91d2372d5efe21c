"""The simulation transports, with less Python per frame: python-can buses all the same.

- `InProcessBus`: python-can's `VirtualBus` with the per-receiver copy made directly instead of by
  `copy.deepcopy`; it shares the channel registry, so it talks to plain `VirtualBus` instances.
- `MulticastBus`: a `drivers.bus.HostUdpMulticastBus` that sends from a second socket (127.0.0.1, its
  own ephemeral port, the same host-only options), so its own loopback echoes are known by their
  source port and dropped before decoding; it reads without `select` when a datagram is queued. The
  wire format is python-can's, so plain python-can peers interoperate.

Both keep python-can's `BusABC` interface; `echoes_own_frames` says that the caller sees no echo.
Why, and the measured per-frame costs: docs/performance.md, "Lockstep speed".
"""

from __future__ import annotations

import select
import socket
import struct
import time
from typing import Any

import can
from can.interfaces.udp_multicast.utils import pack_message, unpack_message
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

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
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
        self.echoes_dropped = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._can_protocol is not can.CanProtocol.CAN_FD and msg.is_fd:
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        data = pack_message(msg)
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
        end = None if timeout is None else time.monotonic() + timeout
        remaining = timeout
        while True:
            got = self._read(remaining)
            if got is None:
                return None, False
            data, anc, sender = got
            if sender[1] == self._tx_port:  # our own frame, looped back by the group: not decoded
                self.echoes_dropped += 1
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
            try:
                message = unpack_message(data, replace={"timestamp": timestamp}, check=True)
            except Exception as exc:
                raise can.CanOperationError("could not unpack received message") from exc
            if self._can_protocol is not can.CanProtocol.CAN_FD and message.is_fd:
                return None, False
            return message, False

    def shutdown(self) -> None:
        super().shutdown()
        try:
            self._tx.close()
        except OSError:
            pass
