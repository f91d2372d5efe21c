"""drivers.transports: the cheaper simulation buses deliver the same frames as python-can's own,
interoperate with them, keep their own data buffers and never hand a bus its own frames."""

import os
import socket
import time

import can
import pytest

from amber_hil.drivers.bus import HostUdpMulticastBus, udp_multicast_address
from amber_hil.drivers.transports import InProcessBus, MulticastBus


def frame(i=0x181, data=b"\x01\x02\x03\x04", fd=False):
    return can.Message(arbitration_id=i, data=bytearray(data), is_extended_id=False, is_fd=fd)


def same_frame(a, b):
    return (a.arbitration_id, bytes(a.data), a.is_extended_id, a.is_fd, a.dlc) == (
        b.arbitration_id,
        bytes(b.data),
        b.is_extended_id,
        b.is_fd,
        b.dlc,
    )


def test_in_process_bus_delivers_to_plain_virtual_peers_with_its_own_buffer():
    channel = f"transports-{os.getpid()}"
    fast = InProcessBus(channel=channel, receive_own_messages=False)
    plain = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    other = InProcessBus(channel=channel, receive_own_messages=False)
    try:
        msg = frame()
        fast.send(msg)
        msg.data[0] = 0xFF  # the sender refills its message in place after sending
        for peer in (plain, other):
            got = peer.recv(1.0)
            assert got is not None and same_frame(got, frame())
            assert got.is_rx and got.channel == channel
        assert fast.recv(0.0) is None  # no own messages
        plain.send(frame(0x201, b"\x09"))
        got = fast.recv(1.0)
        assert got is not None and same_frame(got, frame(0x201, b"\x09"))
    finally:
        for b in (fast, plain, other):
            b.shutdown()


@pytest.fixture
def group():
    return udp_multicast_address("can0", f"transports-test-{os.getpid()}-{time.monotonic_ns()}")


def recv_until(bus, timeout=1.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        msg = bus.recv(0.05)
        if msg is not None:
            return msg
    return None


def test_multicast_bus_drops_its_own_echo_and_interoperates_with_python_can(group):
    """`plain` is python-can's UdpMulticastBus on the same host-only socket (drivers.bus)."""
    address, port = group
    a = MulticastBus(channel=address, port=port, fd=True)
    b = MulticastBus(channel=address, port=port, fd=True)
    plain = HostUdpMulticastBus(channel=address, port=port, fd=True)
    try:
        a.send(frame(0x181, bytes(range(12)), fd=True))
        for peer in (b, plain):
            got = recv_until(peer)
            assert got is not None and same_frame(got, frame(0x181, bytes(range(12)), fd=True))
            assert got.timestamp > 0
        assert a.recv(0.2) is None  # its own frame came back to its socket and was dropped undecoded
        assert a.echoes_dropped == 1 and not a.echoes_own_frames
        plain.send(frame(0x201, b"\x07"))
        got = recv_until(a)
        assert got is not None and same_frame(got, frame(0x201, b"\x07"))
        # python-can's own bus still sees its echo: the difference is the transport's, not the wire's
        assert recv_until(plain) is not None
    finally:
        for bus in (a, b, plain):
            bus.shutdown()


def test_a_batch_arrives_as_its_frames_in_order_and_waits_where_select_cannot_see_it(group):
    address, port = group
    a = MulticastBus(channel=address, port=port, fd=True, batches=True)
    b = MulticastBus(channel=address, port=port, fd=True)
    try:
        sent = [frame(0x201 + i, bytes([i]) * (i + 1)) for i in range(3)] + [frame(0x80, b"")]
        a.send_batch(sent)
        for msg in sent:
            msg.data[:] = b"\xff" * len(msg.data)  # refilled in place after sending: the batch has its copy
        first = recv_until(b)
        assert first is not None and b.frames_queued == 3
        # the rest is decoded already: the socket is empty, so a select on it would wait for nothing
        import select

        assert select.select([b.fileno()], [], [], 0.05)[0] == []
        rest = [b.recv(0.0) for _ in range(3)]
        expect = [frame(0x201 + i, bytes([i]) * (i + 1)) for i in range(3)] + [frame(0x80, b"")]
        assert all(same_frame(g, e) for g, e in zip([first, *rest], expect, strict=True))
        assert len({m.timestamp for m in [first, *rest]}) == 1  # one transfer, one receive time
        assert b.recv(0.05) is None and b.frames_queued == 0
        assert a.recv(0.1) is None and a.echoes_dropped == 4  # its own batch came back undecoded, 4 frames
    finally:
        for bus in (a, b):
            bus.shutdown()


def test_a_bus_batches_only_for_peers_that_read_batches_and_answers_in_kind(group):
    address, port = group
    plant = MulticastBus(channel=address, port=port, fd=True)  # not told: its peers may be plain python-can
    plain = HostUdpMulticastBus(channel=address, port=port, fd=True)
    master = MulticastBus(channel=address, port=port, fd=True, batches=True)
    try:
        answers = [frame(0x181), frame(0x182)]
        plant.send_batch(answers)  # no batch seen yet: frame by frame, which python-can reads
        got = [recv_until(plain), recv_until(plain)]
        assert all(g is not None and same_frame(g, e) for g, e in zip(got, answers, strict=True))
        assert all(recv_until(master) is not None for _ in answers) and master.frames_queued == 0
        master.send_batch([frame(0x201), frame(0x202)])
        assert recv_until(plant) is not None and plant.frames_queued == 1 and plant.batches
        assert recv_until(plant) is not None
        plant.send_batch(answers)  # it got a batch: it answers in one datagram
        assert recv_until(master) is not None and master.frames_queued == 1
    finally:
        for bus in (plant, plain, master):
            bus.shutdown()


def test_a_batch_with_an_fd_frame_on_a_classic_bus_is_refused_whole(group):
    address, port = group
    a = MulticastBus(channel=address, port=port, fd=False, batches=True)
    b = MulticastBus(channel=address, port=port, fd=False)
    try:
        with pytest.raises(can.CanOperationError, match="FD"):
            a.send_batch([frame(0x201), frame(0x202, fd=True)])
        assert b.recv(0.1) is None  # nothing of it was sent
    finally:
        for bus in (a, b):
            bus.shutdown()


def test_multicast_bus_refuses_fd_frames_on_a_classic_bus(group):
    address, port = group
    bus = MulticastBus(channel=address, port=port, fd=False)
    try:
        with pytest.raises(can.CanOperationError, match="FD"):
            bus.send(frame(fd=True))
        # the send socket keeps the host-only options of the receiving one (lo, TTL 0)
        rx, tx = bus.socket, bus._tx
        for opt in (socket.IP_MULTICAST_TTL, socket.IP_MULTICAST_IF, socket.IP_MULTICAST_LOOP):
            assert tx.getsockopt(socket.IPPROTO_IP, opt, 4) == rx.getsockopt(socket.IPPROTO_IP, opt, 4)
        assert tx.getsockname()[0] == "127.0.0.1"
    finally:
        bus.shutdown()


def test_bench_transports_reports_each_transport():
    import argparse

    from amber_hil.bench import transports

    out = transports.run(argparse.Namespace(quick=True, transports_frames=100))
    names = ("virtual_python_can", "virtual_inprocess", "udp_python_can", "udp_multicast_bus", "udp_multicast_batch4")
    for name in names:
        for part in ("send", "recv", "echo"):
            assert out[f"{name}_{part}_cpu_us_p50"] >= 0.0
