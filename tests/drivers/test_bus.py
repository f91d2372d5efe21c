"""The udp_multicast bus keeps the simulated robot's frames on this host.

Options read back from the socket; a unicast datagram to the port is not taken (loopback only); and
in a user + network namespace the test makes (`unshare -rn`, a veth pair as the LAN), no frame leaves
on the LAN interface and a LAN host's frame for the group is not received, while python-can's own
bus, run beside it as the control, does both.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from can.interfaces.udp_multicast import UdpMulticastBus
from can.interfaces.udp_multicast.utils import pack_message

from amber_hil.drivers.bus import IP_MULTICAST_ALL, HostUdpMulticastBus, open_bus, udp_multicast_address
from amber_hil.drivers.config import ChannelConfig

PROBE = Path(__file__).with_name("netns_multicast_probe.py")


def _channel(name="can0"):
    return ChannelConfig(name, "udp_multicast", True, 1_000_000, 5_000_000)


NAMESPACE = f"bus-test-{time.monotonic_ns()}"


@pytest.fixture
def bus():
    b = open_bus(_channel(), None, NAMESPACE)
    yield b
    b.shutdown()


def test_the_udp_multicast_bus_is_python_can_s_on_a_host_only_socket(bus):
    assert isinstance(bus, HostUdpMulticastBus) and isinstance(bus, UdpMulticastBus)
    sock = bus.socket
    assert sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) == 0
    assert socket.inet_ntoa(sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4)) == "127.0.0.1"
    assert sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP) == 1
    assert sock.getsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL) == 0
    assert sock.getsockname() == udp_multicast_address("can0", NAMESPACE)  # the group, not 0.0.0.0
    # open_bus gives drivers.transports.MulticastBus: it sends from its own socket, host-only too
    # (bound to 127.0.0.1, same TTL, interface and loopback), and drops its echoes itself
    tx = bus._tx
    assert tx.getsockname()[0] == "127.0.0.1"
    for opt in (socket.IP_MULTICAST_TTL, socket.IP_MULTICAST_IF, socket.IP_MULTICAST_LOOP):
        assert tx.getsockopt(socket.IPPROTO_IP, opt, 4) == sock.getsockopt(socket.IPPROTO_IP, opt, 4)
    assert bus.echoes_own_frames is False


def test_two_host_only_buses_exchange_frames_and_each_drops_its_own():
    ns = f"pair-{time.monotonic_ns()}"
    a, b = open_bus(_channel(), None, ns), open_bus(_channel(), None, ns)
    try:
        a.send(can.Message(arbitration_id=0x080, data=b"", is_fd=True, is_extended_id=False))
        got = b.recv(1.0)
        assert got is not None and got.arbitration_id == 0x080
        assert a.recv(0.2) is None  # its own frame came back to its socket and was dropped undecoded
        assert a.echoes_dropped == 1  # and counted (the run summary's can.echo)
    finally:
        a.shutdown()
        b.shutdown()


def test_a_unicast_datagram_to_the_port_is_not_received():
    """Bound to the group address, the socket takes only datagrams sent to the group; python-can's own
    bus (bound to 0.0.0.0) takes a unicast one to its port from anyone who can reach the host."""
    ns = f"uni-{time.monotonic_ns()}"
    ours = open_bus(_channel(), None, ns)
    group, port = ours.socket.getsockname()
    control = UdpMulticastBus(group, port + 1, hop_limit=1)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        frame = pack_message(can.Message(arbitration_id=0x000, data=b"\x02\x00", is_fd=True, is_extended_id=False))
        sender.sendto(frame, ("127.0.0.1", port))
        sender.sendto(frame, ("127.0.0.1", port + 1))
        assert ours.recv(0.3) is None
        got = control.recv(1.0)
        assert got is not None and bytes(got.data) == b"\x02\x00"
    finally:
        sender.close()
        ours.shutdown()
        control.shutdown()


def _unshare_works() -> bool:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return False
    done = subprocess.run(["unshare", "-rn", "true"], capture_output=True, check=False)
    return done.returncode == 0


@pytest.mark.skipif(not _unshare_works(), reason="needs user and network namespaces (unshare -rn)")
def test_in_a_namespace_no_frame_reaches_the_lan_and_no_lan_frame_is_received():
    done = subprocess.run(
        ["unshare", "-rn", sys.executable, str(PROBE)], capture_output=True, text=True, timeout=60, check=False
    )
    assert done.returncode == 0, done.stderr
    r = json.loads(done.stdout.strip().splitlines()[-1])
    # The control shows the namespace's LAN is real: python-can's own bus leaks and takes injections.
    assert r["left_on_the_lan"]["control"] == 10 and r["lan_injection_received"]["control"] is True
    assert r["left_on_the_lan"]["ours"] == 0 and r["lan_injection_received"]["ours"] is False
    assert r["local_peer_received"] is True  # and on the host the processes still talk
