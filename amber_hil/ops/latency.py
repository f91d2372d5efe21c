"""Benchmark: e-stop latency from an operator process to a ticking loop, over Zenoh on loopback.

    python -m amber_hil.ops.latency [--n 200] [--rate 1000] [--certs DIR] [--rounds 2]

This process runs an OpsServer and a stand-in loop thread (absolute deadlines at --rate, one
`poll_command()` per tick). A client subprocess sends --n e-stops, noting time.monotonic() just
before each request (CLOCK_MONOTONIC is system-wide on Linux, so the two processes' stamps compare).
Printed: send → server callback, send → loop poll (what matters), and the client's round trip.
With --certs (a deploy/make-certs.sh folder with one robot-*.crt and one operator-*.crt) the same
is measured with and without security (mutual TLS + access control), alternating --rounds times.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from amber_hil.ops.server import OpsServer
from amber_hil.schema.ops import OpsSection

_CLIENT = """
import json, sys, time
from amber_hil.ops.client import OpsClient
from amber_hil.schema.ops import OperatorSection
endpoint, n, files = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
operator = OperatorSection(ca_certificate=files[0], certificate=files[1], private_key=files[2]) if files else None
sent, rtt = [], []
with OpsClient(endpoint, "bench", timeout_s=5.0, operator=operator) as client:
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


def _one(n: int, rate: float, certs: tuple[Path, Path, Path, Path, str] | None) -> dict[str, list[float]] | str:
    """One server + stand-in loop + client process; the three latencies, or the client's error."""
    security, files, proto = None, [], "tcp"
    if certs is not None:
        ca, robot_crt, robot_key, op_crt, op_name = certs
        security = OpsSection(ca_certificate=ca, certificate=robot_crt, private_key=robot_key, operators=(op_name,))
        files, proto = [str(ca), str(op_crt), str(op_crt.with_suffix(".key"))], "tls"
    host = "localhost" if certs is not None else "127.0.0.1"  # the robot certificate's name
    endpoint = f"{proto}/127.0.0.1:{_free_port()}"
    server = OpsServer("bench", endpoint, security=security).start()
    polled: dict[int, tuple[float, float]] = {}
    stop = threading.Event()

    def loop() -> None:
        period, deadline = 1.0 / rate, time.monotonic()
        while not stop.is_set():
            command = server.poll_command()
            if command is not None:
                polled[command.id] = (command.received_monotonic, time.monotonic())
            deadline += period
            time.sleep(max(0.0, deadline - time.monotonic()))

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    try:
        done = subprocess.run(
            [sys.executable, "-c", _CLIENT, endpoint.replace("127.0.0.1", host), str(n), *files],
            capture_output=True,
            text=True,
            timeout=600,
        )
        time.sleep(0.1)
    finally:
        stop.set()
        thread.join(2)
        server.close()
    if done.returncode != 0:
        return done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    out: dict[str, list[float]] = {"callback": [], "loop": [], "rtt": result["rtt"], "lost": []}
    for cid, sent in result["sent"]:
        if cid not in polled:  # e-stops between two polls are one (the latest): only with rate << 50 Hz
            out["lost"].append(cid)
            continue
        received, taken = polled[cid]
        out["callback"].append(received - sent)
        out["loop"].append(taken - sent)
    return out


def _certs(folder: Path) -> tuple[Path, Path, Path, Path, str]:
    robots, operators = sorted(folder.glob("robot-*.crt")), sorted(folder.glob("operator-*.crt"))
    if len(robots) != 1 or not operators or not (folder / "ca.crt").is_file():
        raise SystemExit(
            f"--certs {folder}: expected ca.crt, one robot-*.crt and an operator-*.crt "
            "(deploy/make-certs.sh --out DIR --robot bench --san localhost --operator bench)"
        )
    op = operators[0]
    return folder / "ca.crt", robots[0], robots[0].with_suffix(".key"), op, op.stem.removeprefix("operator-")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=200, help="e-stops per round")
    parser.add_argument("--rate", type=float, default=1000.0, help="stand-in loop rate, Hz")
    parser.add_argument("--certs", type=Path, default=None, help="also measure with security (a make-certs folder)")
    parser.add_argument("--rounds", type=int, default=2, help="rounds per variant, alternating (with --certs)")
    args = parser.parse_args(argv)

    variants = [("plain tcp, no security", None)]
    if args.certs is not None:
        variants.append(("tls, mutual TLS + access control", _certs(args.certs)))
    rounds = args.rounds if args.certs is not None else 1
    merged = {name: {"callback": [], "loop": [], "rtt": [], "lost": []} for name, _ in variants}
    for _ in range(rounds):
        for name, certs in variants:
            got = _one(args.n, args.rate, certs)
            if isinstance(got, str):
                print(f"{name}: the client failed: {got}", file=sys.stderr)
                return 1
            for k, v in got.items():
                merged[name][k] += v
    print(
        f"e-stop over Zenoh, {args.n} x {rounds} samples per variant, stand-in loop at {args.rate:g} Hz, "
        "loopback, two processes"
    )
    for name, m in merged.items():
        print(f"{name}:{'  (' + str(len(m['lost'])) + ' coalesced)' if m['lost'] else ''}")
        print(f"  send -> server callback : {_pct(m['callback'])}")
        print(f"  send -> loop poll       : {_pct(m['loop'])}")
        print(f"  client round trip       : {_pct(m['rtt'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
