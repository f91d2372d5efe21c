"""`--bus auto|socketcan|udp_multicast|virtual`: which python-can interface a sim run uses, and why.

auto picks, in order: SocketCAN on vcan when the host has AF_CAN and enough vcan
interfaces up (the real kernel path), else udp_multicast when a multicast datagram loops back on this
host (two processes, no kernel CAN), else the in-process virtual bus (plant as a thread). The choice
and the reason are returned so the run can say it.

Channel names are per run: several runs (tests, people) share one host, so udp_multicast runs get
their own port (`sim_namespace`: one no socket on the host is bound to) and virtual runs their own
bus names, and nobody hears another run's SYNC.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

BUSES = ("auto", "socketcan", "udp_multicast", "virtual")
ARPHRD_CAN = 280  # /sys/class/net/<if>/type of CAN and vcan links
MULTICAST_GROUP_PREFIX = "239.74.163."  # python-can's IPv4 default group is 239.74.163.2
MULTICAST_PORT_BASE = 43200


class BusSelectError(ValueError):
    """The requested bus cannot be used on this host; the message says why and what would work."""


@dataclass(frozen=True)
class BusChoice:
    interface: str  # python-can interface: socketcan | udp_multicast | virtual
    reason: str
    channels: dict[str, str]  # robot channel name -> python-can channel
    port: int | None = None  # udp_multicast only

    @property
    def separate_process(self) -> bool:
        """The plant runs as its own process except on the in-process virtual bus."""
        return self.interface != "virtual"


def can_interfaces(sys_net: Path = Path("/sys/class/net")) -> list[str]:
    """Names of CAN-type links that are up (vcan0, can0, ...)."""
    found = []
    if not sys_net.is_dir():
        return found
    for link in sorted(sys_net.iterdir()):
        try:
            kind = int((link / "type").read_text().strip())
            flags = int((link / "flags").read_text().strip(), 16)
        except (OSError, ValueError):
            continue
        if kind == ARPHRD_CAN and flags & 0x1:  # IFF_UP
            found.append(link.name)
    return found


def af_can_available() -> str | None:
    """None if the kernel has SocketCAN, else why not."""
    family = getattr(socket, "AF_CAN", None)
    if family is None:
        return "this Python has no socket.AF_CAN"
    try:
        socket.socket(family, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        return f"the kernel has no SocketCAN ({exc})"
    return None


def multicast_loops_back(
    group: str = MULTICAST_GROUP_PREFIX + "250", port: int = 43199, timeout_s: float = 0.3
) -> str | None:
    """None if a frame sent on the host-only multicast bus (`drivers.bus.HostUdpMulticastBus`, the
    socket a udp_multicast run uses: loopback only) comes back to a member of the group, else why not."""
    import can

    from amber_hil.drivers.bus import HostUdpMulticastBus

    rx = tx = None
    try:
        rx = HostUdpMulticastBus(channel=group, port=port, fd=False)
        tx = HostUdpMulticastBus(channel=group, port=port, fd=False)
        token = os.urandom(8)
        tx.send(can.Message(arbitration_id=0x7FF, data=token, is_extended_id=False))
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            msg = rx.recv(left)
            if msg is not None and bytes(msg.data) == token:
                return None
        return "a multicast datagram on the loopback interface did not come back (IP multicast on lo disabled?)"
    except (OSError, can.CanError) as exc:
        return f"multicast on the loopback interface is not usable here ({exc})"
    finally:
        for b in (rx, tx):
            if b is not None:
                b.shutdown()


def _channels(interface: str, names: Sequence[str], run_id: int, can_links: Sequence[str]) -> dict[str, str]:
    if interface == "socketcan":
        return {name: name for name in names}
    if interface == "udp_multicast":
        return {name: f"{MULTICAST_GROUP_PREFIX}{10 + i}" for i, name in enumerate(names)}
    return {name: f"amber-{run_id}-{name}" for name in names}


def select_bus(
    requested: str,
    channel_names: Sequence[str],
    run_id: int | None = None,
    *,
    af_can: Callable[[], str | None] = af_can_available,
    links: Callable[[], list[str]] = can_interfaces,
    multicast: Callable[[], str | None] = multicast_loops_back,
) -> BusChoice:
    """Resolve `requested` for a robot with `channel_names`; raise BusSelectError if it cannot work."""
    if requested not in BUSES:
        raise BusSelectError(f"--bus must be one of {', '.join(BUSES)}, got {requested!r}")
    if not channel_names:
        raise BusSelectError("the robot file lists no [[can.channels]]")
    run_id = os.getpid() if run_id is None else run_id
    port = MULTICAST_PORT_BASE + run_id % 20000

    def socketcan_problem() -> tuple[str | None, list[str]]:
        why = af_can()
        if why is not None:
            return why, []
        up = links()
        # The driver layer opens SocketCAN links by the robot file's channel names (drivers.bus).
        missing = [n for n in channel_names if n not in up]
        if missing:
            first = missing[0]
            return (
                f"no CAN link up named {', '.join(missing)} (up: {up or 'none'}); for a simulation create vcan "
                f"links with those names: ip link add dev {first} type vcan; ip link set up {first}",
                up,
            )
        return None, list(channel_names)

    if requested == "socketcan":
        why, up = socketcan_problem()
        if why is not None:
            raise BusSelectError(f"--bus socketcan: {why}; use --bus udp_multicast or --bus virtual on this host")
        return BusChoice("socketcan", "requested", _channels("socketcan", channel_names, run_id, up))
    if requested == "udp_multicast":
        why = multicast()
        if why is not None:
            raise BusSelectError(f"--bus udp_multicast: {why}; use --bus virtual on this host")
        return BusChoice("udp_multicast", "requested", _channels("udp_multicast", channel_names, run_id, []), port)
    if requested == "virtual":
        return BusChoice(
            "virtual", "requested; plant in-process, as a thread", _channels("virtual", channel_names, run_id, [])
        )

    why_not_can, up = socketcan_problem()
    if why_not_can is None:
        return BusChoice(
            "socketcan",
            f"auto: SocketCAN links {', '.join(up[: len(channel_names)])} are up",
            _channels("socketcan", channel_names, run_id, up),
        )
    why_not_mc = multicast()
    if why_not_mc is None:
        return BusChoice(
            "udp_multicast",
            f"auto: no SocketCAN, {why_not_can}; IPv4 multicast works on this host",
            _channels("udp_multicast", channel_names, run_id, []),
            port,
        )
    return BusChoice(
        "virtual",
        f"auto: no SocketCAN, {why_not_can}; no multicast, {why_not_mc}; plant in-process",
        _channels("virtual", channel_names, run_id, []),
    )


def bound_udp_ports(proc_net: Path = Path("/proc/net")) -> set[int]:
    """Local ports of every UDP socket on this host (Linux /proc/net/udp{,6}); empty where unreadable."""
    ports: set[int] = set()
    for name in ("udp", "udp6"):
        try:
            lines = (proc_net / name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if len(fields) > 1 and ":" in fields[1]:
                ports.add(int(fields[1].rsplit(":", 1)[1], 16))
    return ports


def sim_namespace(
    interface: str,
    channel_names: Sequence[str],
    run_id: int,
    address: Callable[[str, str], tuple[str, int]] | None = None,
    in_use: Callable[[], set[int]] = bound_udp_ports,
    tries: int = 64,
) -> str:
    """The channel namespace of one sim run (loop and plant open their buses under it).

    On udp_multicast only the port keeps runs apart: Linux hands a multicast datagram to every socket
    bound to its port whatever group that socket joined (IP_MULTICAST_ALL is on by default; measured
    here: a python-can bus on 239.74.163.21:43500 receives the SYNC sent to 239.74.163.20:43500). A
    run whose port another run already uses walks the other's SYNCs (seen: the plant stepping twice
    per loop period, 62k unknown frames, a fall). So the namespace is the first of amber<id>-,
    amber<id>-1-, ... whose ports are distinct and bound by no socket on this host.
    """
    base = f"amber{run_id}-"
    if interface != "udp_multicast":
        return base
    if address is None:
        from amber_hil.drivers.bus import udp_multicast_address as address
    used = in_use()
    for k in range(tries):
        namespace = base if k == 0 else f"{base}{k}-"
        ports = {address(name, namespace)[1] for name in channel_names}
        if len(ports) == len(channel_names) and not ports & used:
            return namespace
    raise BusSelectError(
        f"no free UDP ports for the channels {list(channel_names)} after {tries} namespaces "
        "(udp_multicast); stop other runs or use --bus virtual"
    )
