"""Per-frame cost of the simulation transports: python-can's own `virtual` and `udp_multicast` buses
(the latter on the host-only socket of `drivers.bus.HostUdpMulticastBus`) against this stack's
subclasses (`drivers.transports`), measured the same way.

For each transport a sender bus and a receiver bus on one channel (in this process, one thread):
`send` of one 8-byte frame, then `recv` of it on the receiver, and (udp_multicast) the sender's
`recv` of whatever its own socket got back, which python-can hands to the caller as a frame and
`MulticastBus` drops by source address. Reported per frame: the thread's CPU time of send, of
receive, and of the sender's echo read (python-can: a decoded frame the actuator bus then
discards; subclass: nothing comes out). What a lockstep cycle pays is about 15 frames of these.
`udp_multicast_batch4`: the same for `MulticastBus.send_batch` of 4 frames in one datagram (a
drive channel's RPDOs or TPDOs in one cycle), per frame: the send and the echo over 4, the receive
of all 4 over 4.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

from amber_hil.bench import main

NAME = "transports"
DESCRIPTION = "per-frame CPU of send / receive / own echo: python-can virtual, udp_multicast vs drivers.transports"


def add_arguments(group) -> None:
    group.add_argument("--transports-frames", type=int, default=3000, help="frames per transport")


def _pairs():
    import can

    from amber_hil.drivers.bus import HostUdpMulticastBus, udp_multicast_address
    from amber_hil.drivers.transports import InProcessBus, MulticastBus

    tag = f"bench-transports-{os.getpid()}"
    yield (
        "virtual_python_can",
        1,
        lambda ch: can.Bus(interface="virtual", channel=f"{tag}-a", receive_own_messages=False),
    )
    yield "virtual_inprocess", 1, lambda ch: InProcessBus(channel=f"{tag}-b", receive_own_messages=False)
    g1, p1 = udp_multicast_address("c", f"{tag}-c")
    g2, p2 = udp_multicast_address("d", f"{tag}-d")
    g3, p3 = udp_multicast_address("e", f"{tag}-e")
    yield "udp_python_can", 1, lambda ch: HostUdpMulticastBus(channel=g1, port=p1, fd=True)
    yield "udp_multicast_bus", 1, lambda ch: MulticastBus(channel=g2, port=p2, fd=True)
    # the sender (channel 0) told its peer reads batches: send_batch puts the 4 frames in one datagram
    yield "udp_multicast_batch4", 4, lambda ch: MulticastBus(channel=g3, port=p3, fd=True, batches=ch == 0)


def _measure(make, n: int, size: int) -> dict[str, np.ndarray]:
    """Per frame: CPU of sending `size` frames (one `send`, or one `send_batch` when size > 1), of
    receiving them all, and of the sender's echo read, each over `size`."""
    import can

    tx, rx = make(0), make(1)
    msgs = [can.Message(arbitration_id=0x201 + i, data=bytearray(8), is_extended_id=False) for i in range(size)]
    send, recv, echo = np.zeros(n), np.zeros(n), np.zeros(n)
    clock = time.thread_time
    try:
        for k in range(n + 50):
            c0 = clock()
            if size == 1:
                tx.send(msgs[0])
            else:
                tx.send_batch(msgs)
            c1 = clock()
            got = [rx.recv(1.0) for _ in range(size)]
            c2 = clock()
            tx.recv(0.0)  # the loopback copy is queued by the time the receiver has the frame
            c3 = clock()
            if any(g is None for g in got):
                raise RuntimeError(f"{type(rx).__name__}: frame(s) {k} not received")
            if k >= 50:  # warm-up left out
                send[k - 50], recv[k - 50], echo[k - 50] = (c1 - c0) / size, (c2 - c1) / size, (c3 - c2) / size
    finally:
        tx.shutdown()
        rx.shutdown()
    return {"send": send, "recv": recv, "echo": echo}


def run(args) -> dict[str, float]:
    n = 500 if getattr(args, "quick", False) else int(getattr(args, "transports_frames", 3000))
    out: dict[str, float] = {}
    for name, size, make in _pairs():
        r = _measure(make, n, size)
        for part, v in r.items():
            out[f"{name}_{part}_cpu_us_p50"] = float(np.percentile(v, 50) * 1e6)
            out[f"{name}_{part}_cpu_us_p99"] = float(np.percentile(v, 99) * 1e6)
    return out


if __name__ == "__main__":
    sys.exit(main(sys.modules[__name__]))
