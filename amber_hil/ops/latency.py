"""Benchmark: e-stop latency from an operator process to a ticking loop, over Zenoh on loopback.

    python -m amber_hil.ops.latency [--n 200] [--rate 1000]

This process runs an OpsServer and a stand-in loop thread (absolute deadlines at --rate, one
`poll_command()` per tick). A client subprocess sends --n e-stops, noting time.monotonic() just
before each request (CLOCK_MONOTONIC is system-wide on Linux, so the two processes' stamps compare).
Printed: send → server callback, send → loop poll (what matters), and the client's round trip.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import threading
import time

import numpy as np

from amber_hil.ops.server import OpsServer

_CLIENT = """
import json, sys, time
from amber_hil.ops.client import OpsClient
endpoint, n = sys.argv[1], int(sys.argv[2])
sent, rtt = [], []
with OpsClient(endpoint, "bench", timeout_s=5.0) as client:
    time.sleep(0.3)
    for _ in range(n):
        t0 = time.monotonic()
        reply = client.command("estop")
        rtt.append(time.monotonic() - t0)
        sent.append([reply.body["id"], t0])
        time.sleep(0.02)
print(json.dumps({"sent": sent, "rtt": rtt}))
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pct(values_s: list[float]) -> str:
    us = np.asarray(values_s) * 1e6
    return f"p50 {np.percentile(us, 50):7.0f} us   p99 {np.percentile(us, 99):7.0f} us   max {us.max():7.0f} us"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=200)
    parser.add_argument("--rate", type=float, default=1000.0, help="stand-in loop rate, Hz")
    args = parser.parse_args(argv)

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    server = OpsServer("bench", endpoint).start()
    polled: dict[int, tuple[float, float]] = {}
    stop = threading.Event()

    def loop() -> None:
        period, deadline = 1.0 / args.rate, time.monotonic()
        while not stop.is_set():
            command = server.poll_command()
            if command is not None:
                polled[command.id] = (command.received_monotonic, time.monotonic())
            deadline += period
            time.sleep(max(0.0, deadline - time.monotonic()))

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    try:
        done = subprocess.run([sys.executable, "-c", _CLIENT, endpoint, str(args.n)], capture_output=True, text=True, timeout=600)
        if done.returncode != 0:
            print(done.stderr, file=sys.stderr)
            return 1
        time.sleep(0.1)
    finally:
        stop.set()
        thread.join(2)
        server.close()
    result = json.loads(done.stdout.strip().splitlines()[-1])
    to_callback, to_loop = [], []
    for cid, sent in result["sent"]:
        if cid not in polled:
            print(f"e-stop {cid} never reached the loop (polled ids: {sorted(polled)[:5]}...)")
            continue
        received, taken = polled[cid]
        to_callback.append(received - sent)
        to_loop.append(taken - sent)
    print(f"e-stop over Zenoh, {args.n} samples, stand-in loop at {args.rate:g} Hz, loopback, two processes")
    print(f"  send -> server callback : {_pct(to_callback)}")
    print(f"  send -> loop poll       : {_pct(to_loop)}")
    print(f"  client round trip       : {_pct(result['rtt'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
