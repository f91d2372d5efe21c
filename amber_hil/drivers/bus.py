"""Open python-can buses from the channel configuration.

`socketcan` (real CAN and Linux vcan; FD when the channel is FD — the link's bit timing is set by
`ip link`, see deploy/), `virtual` (python-can's in-process bus, for unit tests), `udp_multicast`
(across processes without kernel CAN). An interface override runs a configured robot on another
transport (e.g. the plant and the loop over `udp_multicast`) without editing the robot file.
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping

import can

from amber_hil.drivers.config import INTERFACES, CanConfig, CanConfigError, ChannelConfig

UDP_GROUP_PREFIX = "239.74.163."  # python-can's administrative-scope IPv4 group, last octet per channel
UDP_PORT_BASE = 43113


def udp_multicast_address(channel_name: str, namespace: str = "") -> tuple[str, int]:
    """A deterministic (IPv4 group, port) per channel name, so every process picks the same one.

    CRC-32 of the name spreads channels over 239.74.163.10–249 and ports 43113–44112; two names that
    collide still differ in port with probability 999/1000 (checked in `open_buses`).
    """
    h = zlib.crc32(f"{namespace}/{channel_name}".encode())
    return f"{UDP_GROUP_PREFIX}{10 + h % 240}", UDP_PORT_BASE + (h >> 8) % 1000


def open_bus(channel: ChannelConfig, interface: str | None = None, namespace: str = "") -> can.BusABC:
    """One python-can bus for a channel; `interface` overrides the configured one.

    `namespace` keeps separate runs apart on shared transports (virtual channel names, UDP groups).
    """
    kind = interface or channel.interface
    if kind not in INTERFACES:
        raise CanConfigError(f"interface {kind!r}: allowed {', '.join(INTERFACES)}")
    if kind == "socketcan":
        return can.Bus(interface="socketcan", channel=channel.name, fd=channel.fd, receive_own_messages=False)
    if kind == "virtual":
        return can.Bus(
            interface="virtual",
            channel=f"{namespace}{channel.name}",
            receive_own_messages=False,
            protocol=can.CanProtocol.CAN_FD if channel.fd else can.CanProtocol.CAN_20,
        )
    group, port = udp_multicast_address(channel.name, namespace)
    return can.Bus(interface="udp_multicast", channel=group, port=port, fd=channel.fd)


def open_buses(cfg: CanConfig, interface: str | None = None, namespace: str = "") -> dict[str, can.BusABC]:
    """One bus per configured channel, by channel name. On any failure the ones opened are shut down."""
    if (interface or "") == "udp_multicast" or any(c.interface == "udp_multicast" for c in cfg.channels):
        addrs = {c.name: udp_multicast_address(c.name, namespace) for c in cfg.channels}
        if len(set(addrs.values())) != len(addrs):
            raise CanConfigError(f"channel names {sorted(addrs)} map to the same UDP group/port; rename one")
    buses: dict[str, can.BusABC] = {}
    try:
        for c in cfg.channels:
            buses[c.name] = open_bus(c, interface, namespace)
    except Exception:
        close_buses(buses)
        raise
    return buses


def close_buses(buses: Mapping[str, can.BusABC]) -> None:
    for bus in buses.values():
        bus.shutdown()


def echoes_own_frames(bus: can.BusABC) -> bool:
    """Whether the frames this bus sends come back to its own recv (python-can's udp_multicast does:
    the group's loopback copy). A bus (or wrapper) may say so itself with `echoes_own_frames`."""
    said = getattr(bus, "echoes_own_frames", None)
    if isinstance(said, bool):
        return said
    from can.interfaces.udp_multicast import UdpMulticastBus

    return isinstance(bus, UdpMulticastBus)
