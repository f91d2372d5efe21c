"""Run inside a fresh user + network namespace (`unshare -rn`): a LAN made of a veth pair.

veth0 (10.9.0.1/24, with a route for 239.0.0.0/8, so a socket left to the kernel's choice uses it) is
the host's LAN interface; veth1 is the LAN: what leaves veth0 is read there (AF_PACKET), and frames
written there arrive at veth0 from 10.9.0.2, a LAN host. The host-only bus and, as the control,
python-can's own UdpMulticastBus each send and listen on their own port. Prints one JSON line.
"""

from __future__ import annotations

import json
import socket
import struct
import subprocess
import sys
import time

import can
from can.interfaces.udp_multicast import UdpMulticastBus
from can.interfaces.udp_multicast.utils import pack_message

from amber_hil.drivers.bus import HostUdpMulticastBus

GROUP = "239.74.163.42"
OURS, CONTROL = 43500, 43501
ETH_P_ALL = 0x0003


def sh(*cmd: str) -> None:
    subprocess.run(cmd, check=True, capture_output=True)


def checksum(header: bytes) -> int:
    total = sum(struct.unpack(f"!{len(header) // 2}H", header))
    while total >> 16:
        total = (total & 0xFFFF) + (total >> 16)
    return ~total & 0xFFFF


def lan_frame(port: int, payload: bytes) -> bytes:
    """An Ethernet frame from LAN host 10.9.0.2 to GROUP:port (IPv4, UDP without checksum)."""
    g = socket.inet_aton(GROUP)
    eth = bytes((0x01, 0x00, 0x5E, g[1] & 0x7F, g[2], g[3])) + bytes.fromhex("020000000002") + b"\x08\x00"
    udp = struct.pack("!HHHH", 40000, port, 8 + len(payload), 0) + payload
    ip = struct.pack("!BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), 0, 0x4000, 1, 17, 0, socket.inet_aton("10.9.0.2"), g)
    ip = ip[:10] + struct.pack("!H", checksum(ip)) + ip[12:]
    return eth + ip + udp


def udp_ports_seen(capture: socket.socket) -> list[int]:
    ports = []
    while True:
        try:
            frame = capture.recv(4096)
        except BlockingIOError:
            return ports
        if (
            len(frame) >= 42
            and frame[12:14] == b"\x08\x00"
            and frame[23] == 17
            and frame[30:34] == socket.inet_aton(GROUP)
        ):
            ihl = (frame[14] & 0x0F) * 4
            ports.append(struct.unpack("!H", frame[14 + ihl + 2 : 14 + ihl + 4])[0])


def main() -> None:
    sh("ip", "link", "set", "lo", "up")
    sh("ip", "link", "add", "veth0", "type", "veth", "peer", "name", "veth1")
    sh("ip", "addr", "add", "10.9.0.1/24", "dev", "veth0")
    sh("ip", "link", "set", "veth0", "up")
    sh("ip", "link", "set", "veth1", "up")
    sh("ip", "route", "add", "239.0.0.0/8", "dev", "veth0")
    time.sleep(0.2)
    capture = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
    capture.bind(("veth1", 0))
    capture.setblocking(False)
    ours, ours_peer = HostUdpMulticastBus(GROUP, OURS), HostUdpMulticastBus(GROUP, OURS)
    control = UdpMulticastBus(GROUP, CONTROL, hop_limit=1)
    frame = can.Message(arbitration_id=0x181, data=bytes(12), is_fd=True, is_extended_id=False)
    for _ in range(10):
        ours.send(frame)
        control.send(frame)
    time.sleep(0.3)
    seen = udp_ports_seen(capture)
    local = ours_peer.recv(0.5)
    while ours_peer.recv(0.0) is not None:
        pass
    while control.recv(0.0) is not None:  # its own echoes
        pass
    while ours.recv(0.0) is not None:
        pass
    inject = socket.socket(socket.AF_PACKET, socket.SOCK_RAW)
    inject.bind(("veth1", 0))
    injected = can.Message(arbitration_id=0x000, data=b"\x02\x00", is_fd=True, is_extended_id=False)
    for port in (OURS, CONTROL):
        inject.send(lan_frame(port, pack_message(injected)))
    got_ours, got_control = ours.recv(0.5), control.recv(0.5)
    print(
        json.dumps(
            {
                "left_on_the_lan": {"ours": seen.count(OURS), "control": seen.count(CONTROL)},
                "local_peer_received": local is not None and local.arbitration_id == 0x181,
                "lan_injection_received": {
                    "ours": got_ours is not None,
                    "control": got_control is not None and bytes(got_control.data) == b"\x02\x00",
                },
            }
        )
    )
    for b in (ours, ours_peer, control):
        b.shutdown()


if __name__ == "__main__":
    sys.exit(main())
