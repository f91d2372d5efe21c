"""python-can's `socketcan` interface on the kernel's vcan links: framing, FD, kernel filters.

vcan has no bit timing or bus-off: these prove kernel I/O, framing, filters and FD, not electrical
behaviour (deploy/README.md). Every receive has a timeout, so a lost frame fails instead of hanging.
"""

from __future__ import annotations

import socket
import struct

import can
import pytest

pytestmark = pytest.mark.vcan

RX_TIMEOUT_S = 2.0
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


@pytest.fixture
def open_socketcan(vcan_links):
    buses: list[can.BusABC] = []

    def open_(channel: str = "vcan0", **kwargs) -> can.BusABC:
        bus = can.Bus(interface="socketcan", channel=channel, **kwargs)
        buses.append(bus)
        return bus

    yield open_
    for bus in buses:
        bus.shutdown()


def _recv(bus: can.BusABC) -> can.Message:
    msg = bus.recv(timeout=RX_TIMEOUT_S)
    assert msg is not None, f"no frame on {bus.channel_info} within {RX_TIMEOUT_S} s"
    return msg


def _drain(bus: can.BusABC) -> list[can.Message]:
    got = []
    while (msg := bus.recv(timeout=0.2)) is not None:
        got.append(msg)
    return got


def test_classic_frames_round_trip_every_length_and_both_id_widths(open_socketcan):
    tx, rx = open_socketcan(), open_socketcan()
    sent = []
    for length in range(9):
        sent.append(can.Message(arbitration_id=0x123 + length, is_extended_id=False, data=bytes(range(length))))
        sent.append(
            can.Message(
                arbitration_id=0x1ABCDE00 + length, is_extended_id=True, data=bytes(0xF0 + i for i in range(length))
            )
        )
    for msg in sent:
        tx.send(msg)
    for msg in sent:
        got = _recv(rx)
        assert (got.arbitration_id, got.is_extended_id, got.dlc, bytes(got.data), got.is_fd) == (
            msg.arbitration_id,
            msg.is_extended_id,
            msg.dlc,
            bytes(msg.data),
            False,
        )
        assert got.channel == "vcan0"
    assert _drain(rx) == []


def test_fd_frames_round_trip_every_fd_length_with_and_without_brs(open_socketcan):
    tx, rx = open_socketcan(fd=True), open_socketcan(fd=True)
    sent = [
        can.Message(
            arbitration_id=0x200 + i,
            is_extended_id=False,
            is_fd=True,
            bitrate_switch=brs,
            data=bytes((7 * j + i) & 0xFF for j in range(length)),
        )
        for i, length in enumerate(FD_LENGTHS)
        for brs in (True, False)
    ]
    for msg in sent:
        tx.send(msg)
    for msg in sent:
        got = _recv(rx)
        assert got.is_fd and got.bitrate_switch == msg.bitrate_switch
        assert (got.arbitration_id, len(got.data), bytes(got.data)) == (
            msg.arbitration_id,
            len(msg.data),
            bytes(msg.data),
        )


def test_a_socket_without_fd_does_not_receive_fd_frames_but_classic_ones(open_socketcan):
    tx = open_socketcan(fd=True)
    classic_rx = open_socketcan(fd=False)
    tx.send(can.Message(arbitration_id=0x181, is_extended_id=False, is_fd=True, bitrate_switch=True, data=bytes(12)))
    tx.send(can.Message(arbitration_id=0x182, is_extended_id=False, data=b"\x01\x02"))
    got = _recv(classic_rx)
    assert (got.arbitration_id, bytes(got.data), got.is_fd) == (0x182, b"\x01\x02", False)
    assert _drain(classic_rx) == []


def test_vcan0_and_vcan1_are_separate_buses(open_socketcan):
    tx0, rx0, rx1 = open_socketcan("vcan0"), open_socketcan("vcan0"), open_socketcan("vcan1")
    tx0.send(can.Message(arbitration_id=0x080, is_extended_id=False, data=b""))
    assert _recv(rx0).arbitration_id == 0x080
    assert _drain(rx1) == []


def test_python_can_filters_are_applied_by_the_kernel(open_socketcan):
    # One drive's TPDO1 (0x181) and every heartbeat (0x700-0x77F, mask 0x780); extended 0x18FF0000-FF.
    filters = [
        {"can_id": 0x181, "can_mask": 0x7FF, "extended": False},
        {"can_id": 0x700, "can_mask": 0x780, "extended": False},
        {"can_id": 0x18FF0000, "can_mask": 0x1FFFFF00, "extended": True},
    ]
    tx = open_socketcan()
    rx = open_socketcan(can_filters=filters)
    assert rx._is_filtered, "python-can fell back to filtering in user space"
    traffic = [
        (0x181, False),
        (0x182, False),
        (0x701, False),
        (0x77F, False),
        (0x681, False),
        (0x18FF0042, True),
        (0x18FE0042, True),
        (0x181, True),
    ]
    for arb_id, ext in traffic:
        tx.send(can.Message(arbitration_id=arb_id, is_extended_id=ext, data=b"\x00"))
    got = [(m.arbitration_id, m.is_extended_id) for m in _drain(rx)]
    assert got == [(0x181, False), (0x701, False), (0x77F, False), (0x18FF0042, True)]


def test_raw_can_filter_sockopt_drops_frames_in_the_kernel(open_socketcan):
    # Below python-can: a bare CAN_RAW socket with CAN_RAW_FILTER, so the kernel is what drops frames.
    tx = open_socketcan()
    sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    try:
        # SYNC only: standard id 0x080; CAN_EFF_FLAG in the mask keeps the extended 0x080 out.
        sock.setsockopt(
            socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, struct.pack("=II", 0x080, 0x7FF | socket.CAN_EFF_FLAG)
        )
        sock.bind(("vcan0",))
        sock.settimeout(RX_TIMEOUT_S)
        for arb_id, ext in ((0x081, False), (0x080, True), (0x080, False), (0x100, False)):
            tx.send(can.Message(arbitration_id=arb_id, is_extended_id=ext, data=b"\xaa"))
        can_id, dlc, data = struct.unpack("=IB3x8s", sock.recv(16))
        assert (can_id, dlc, data[:dlc]) == (0x080, 1, b"\xaa")
        sock.settimeout(0.2)
        with pytest.raises(TimeoutError):
            sock.recv(16)
    finally:
        sock.close()
