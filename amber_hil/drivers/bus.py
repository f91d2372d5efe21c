"""Open python-can buses from the channel configuration.

`socketcan` (real CAN and Linux vcan; FD when the channel is FD — the link's bit timing is set by
`ip link`, see deploy/), `virtual` (python-can's in-process bus, for unit tests), `udp_multicast`
(across processes without kernel CAN). An interface override runs a configured robot on another
transport (e.g. the plant and the loop over `udp_multicast`) without editing the robot file.

`udp_multicast` is `HostUdpMulticastBus`: python-can's bus on a socket that keeps the frames on this
host (python-can's own binds 0.0.0.0, joins the group on the default interface and sends with TTL 1,
so a LAN host could read the simulated robot's bus and inject frames into it). `open_bus` opens the
two simulation transports as the cheaper subclasses of `drivers.transports` (`InProcessBus`,
`MulticastBus` on the same host-only socket).
"""

from __future__ import annotations

import socket
import struct
import zlib
from collections.abc import Mapping, Sequence
from typing import Protocol, runtime_checkable

import can
from can import BusABC, CanProtocol
from can.interfaces.udp_multicast import UdpMulticastBus
from can.interfaces.udp_multicast.bus import SO_TIMESTAMPNS, GeneralPurposeUdpMulticastBus
from can.interfaces.udp_multicast.utils import is_msgpack_installed

from amber_hil.drivers.config import INTERFACES, CanConfig, CanConfigError, ChannelConfig

UDP_GROUP_PREFIX = "239.74.163."  # python-can's administrative-scope IPv4 group, last octet per channel
UDP_PORT_BASE = 43113
LOOPBACK = "127.0.0.1"
# Linux <linux/in.h>: IP_MULTICAST_ALL (Python's socket module may not name it). Off: the socket gets
# only the groups it joined itself, on the interface it joined them, not every group the host joined.
IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)


class _LoopbackMulticast(GeneralPurposeUdpMulticastBus):
    """python-can's multicast socket handler with a socket that never leaves the host (IPv4 only):

    - IP_MULTICAST_IF 127.0.0.1 and IP_MULTICAST_TTL 0: datagrams go out on lo only and are not
      forwarded beyond the host (the local copy, IP_MULTICAST_LOOP 1, is how the processes talk);
    - bound to (group, port), not 0.0.0.0: a unicast datagram sent to the port is never delivered;
    - the group joined on 127.0.0.1 only, IP_MULTICAST_ALL 0: a datagram for the group arriving on
      any other interface (a LAN host's injection) is not delivered to this socket.
    """

    def _create_socket(self, address_family: socket.AddressFamily) -> socket.socket:
        if address_family != socket.AF_INET:
            raise OSError(f"the host-only multicast bus is IPv4 only; {self.group} is not an IPv4 group")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        try:
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, struct.pack("@I", 0))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(LOOPBACK))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            sock.setsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL, 0)
            # The plant and the loop (and each of their channels' buses) share the group and port.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            self.timestamp_nanosecond = True  # python-can's recv() reads the kernel's receive time
            sock.bind((self.group, self.port))
            mreq = socket.inet_aton(self.group) + socket.inet_aton(LOOPBACK)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        except OSError:
            sock.close()
            raise
        return sock


class HostUdpMulticastBus(UdpMulticastBus):
    """python-can's `UdpMulticastBus` (same wire format, same Bus interface) on a socket that keeps
    every frame on this host (`_LoopbackMulticast`). Its own frames come back to it, as with
    python-can's: `echoes_own_frames` tells the actuator bus to expect them."""

    echoes_own_frames = True

    def __init__(self, channel: str, port: int, fd: bool = True, **kwargs) -> None:
        # UdpMulticastBus.__init__ would open python-can's own socket (0.0.0.0, TTL 1) first; the
        # same set-up with the host-only socket instead, so no such socket ever exists.
        is_msgpack_installed()
        BusABC.__init__(self, channel, **kwargs)
        self._multicast = _LoopbackMulticast(channel, port, 0)
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self.channel_info = f"{channel}:{port} on lo"

    @property
    def socket(self) -> socket.socket:
        """The underlying socket (for tests and diagnostics: read its options back)."""
        return self._multicast._socket


def udp_multicast_address(channel_name: str, namespace: str = "") -> tuple[str, int]:
    """A deterministic (IPv4 group, port) per channel name, so every process picks the same one.

    CRC-32 of the name spreads channels over 239.74.163.10–249 and ports 43113–44112; two names that
    collide still differ in port with probability 999/1000 (checked in `open_buses`).
    """
    h = zlib.crc32(f"{namespace}/{channel_name}".encode())
    return f"{UDP_GROUP_PREFIX}{10 + h % 240}", UDP_PORT_BASE + (h >> 8) % 1000


def open_bus(
    channel: ChannelConfig, interface: str | None = None, namespace: str = "", batches: bool = False
) -> can.BusABC:
    """One python-can bus for a channel; `interface` overrides the configured one.

    `namespace` keeps separate runs apart on shared transports (virtual channel names, UDP groups).
    `batches`: on udp_multicast, the peers read several frames per datagram (`transports.MulticastBus`).
    """
    kind = interface or channel.interface
    if kind not in INTERFACES:
        raise CanConfigError(f"interface {kind!r}: allowed {', '.join(INTERFACES)}")
    if kind == "socketcan":
        return can.Bus(interface="socketcan", channel=channel.name, fd=channel.fd, receive_own_messages=False)
    # The simulation transports: python-can's buses with less Python per frame (transports.py; imported
    # here because MulticastBus builds on HostUdpMulticastBus above).
    from amber_hil.drivers.transports import InProcessBus, MulticastBus

    if kind == "virtual":
        return InProcessBus(
            channel=f"{namespace}{channel.name}",
            receive_own_messages=False,
            protocol=can.CanProtocol.CAN_FD if channel.fd else can.CanProtocol.CAN_20,
        )
    group, port = udp_multicast_address(channel.name, namespace)
    return MulticastBus(channel=group, port=port, fd=channel.fd, batches=batches)


def open_buses(
    cfg: CanConfig, interface: str | None = None, namespace: str = "", batches: bool = False
) -> dict[str, can.BusABC]:
    """One bus per configured channel, by channel name. On any failure the ones opened are shut down."""
    if (interface or "") == "udp_multicast" or any(c.interface == "udp_multicast" for c in cfg.channels):
        addrs = {c.name: udp_multicast_address(c.name, namespace) for c in cfg.channels}
        if len(set(addrs.values())) != len(addrs):
            raise CanConfigError(f"channel names {sorted(addrs)} map to the same UDP group/port; rename one")
    buses: dict[str, can.BusABC] = {}
    try:
        for c in cfg.channels:
            buses[c.name] = open_bus(c, interface, namespace, batches)
    except Exception:
        close_buses(buses)
        raise
    return buses


def close_buses(buses: Mapping[str, can.BusABC]) -> None:
    for bus in buses.values():
        bus.shutdown()


@runtime_checkable
class FrameBatching(Protocol):
    """A transport that carries several frames in one transfer (`drivers.transports.MulticastBus`:
    one datagram instead of one per frame). Its `recv` then holds the rest of a batch where no
    descriptor shows it: a caller that waits on `fileno()` looks at `frames_queued` first."""

    @property
    def frames_queued(self) -> int: ...

    def send_batch(self, msgs: Sequence[can.Message], timeout: float | None = None) -> None: ...


def frames_queued(bus: can.BusABC) -> int:
    """Frames `bus.recv` will return without reading its descriptor (0 for a frame-per-read bus)."""
    return bus.frames_queued if isinstance(bus, FrameBatching) else 0


def echoes_own_frames(bus: can.BusABC) -> bool:
    """Whether the frames this bus sends come back to its own recv (python-can's udp_multicast does:
    the group's loopback copy). A bus (or wrapper) may say so itself with `echoes_own_frames`."""
    said = getattr(bus, "echoes_own_frames", None)
    if isinstance(said, bool):
        return said
    return isinstance(bus, UdpMulticastBus)
