"""Realtime runs across processes: `amber-hil sim` (loop + plant process on udp_multicast) stopped by
an e-stop sent over Zenoh from a third process (`amber-hil ctl`), and by SIGINT; `amber-hil run` on
a robot file whose channels are served by a separately started plant (the loop without a plant of
its own, as on the robot). Low rate (200 Hz, with a 0.5 s stale budget: other jobs share the 2 cores):
this 2-core shared machine cannot carry a 1 kHz
realtime exchange over udp_multicast (docs/design.md §7).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from amber_hil.config import read_robot_document
from amber_hil.drivers.drive_lifecycle import SAFE_STOP_CYCLES, SAFE_STOP_S

CLI = [sys.executable, "-c", "import sys; from amber_hil.cli import main; sys.exit(main(sys.argv[1:]))"]
# This host is shared and slow: give realtime feedback most of the period and a long stale budget.
STALE_BUDGET_CYCLES = 100
LOOP_TABLE = f"[loop]\nfeedback_fraction = 0.8\nstale_budget_cycles = {STALE_BUDGET_CYCLES}\nenable_timeout_s = 3.0\n"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def env() -> dict:
    return dict(os.environ, RERUN_ANALYTICS="0")


def wait_for(predicate, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def status(endpoint: str) -> dict | None:
    r = subprocess.run(
        [*CLI, "ctl", "--endpoint", endpoint, "--timeout", "2", "status"],
        capture_output=True,
        text=True,
        env=env(),
        timeout=60,
    )
    if r.returncode != 0:
        return None
    try:
        return json.loads(r.stdout)
    except ValueError:
        return None


@pytest.fixture()
def loop_config(tmp_path: Path) -> Path:
    path = tmp_path / "rt.toml"
    path.write_text(LOOP_TABLE)
    return path


def test_estop_over_zenoh_stops_a_realtime_sim(tmp_path, loop_config):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    summary = tmp_path / "s.json"
    sim = subprocess.Popen(
        [
            *CLI,
            "sim",
            "--bus",
            "udp_multicast",
            "--mode",
            "realtime",
            "--rate",
            "200",
            "--controller",
            "hold",
            "--duration",
            "120",
            "--config",
            str(loop_config),
            "--ops",
            endpoint,
            "--summary",
            str(summary),
            "--rrd",
            str(tmp_path / "r.rrd"),
        ],
        cwd=tmp_path,
        env=env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:

        def standing():
            st = status(endpoint)
            return st is not None and st["status"].get("mode") == "STANDING"

        try:
            wait_for(standing, 120, "the sim to stand")
        except AssertionError:
            sim.kill()
            raise AssertionError("the sim did not stand: " + sim.communicate()[1][-3000:]) from None
        time.sleep(1.0)
        r = subprocess.run(
            [*CLI, "ctl", "--endpoint", endpoint, "estop"], capture_output=True, text=True, env=env(), timeout=60
        )
        if r.returncode != 0:
            sim.kill()
            raise AssertionError(f"estop not taken: {r.stdout}{r.stderr}; the sim said: {sim.communicate()[1][-3000:]}")
        out, err = sim.communicate(timeout=120)
    finally:
        if sim.poll() is None:
            sim.kill()
    assert sim.returncode == 1, err
    s = json.loads(summary.read_text())
    assert s["stopped_by"] == "estop" and s["faults"][0]["source"] == "ops"
    assert s["mode"] == "realtime" and s["bus"] == "udp_multicast"
    assert set(s["plant"]["drive_states"].values()) == {"QUICK_STOP_ACTIVE"}
    assert s["plant"]["fell"] is False


def test_sigint_stops_a_realtime_sim_the_safe_way(tmp_path, loop_config):
    summary = tmp_path / "s.json"
    sim = subprocess.Popen(
        [
            *CLI,
            "sim",
            "--bus",
            "udp_multicast",
            "--mode",
            "realtime",
            "--rate",
            "200",
            "--controller",
            "hold",
            "--duration",
            "120",
            "--config",
            str(loop_config),
            "--summary",
            str(summary),
            "--rrd",
            str(tmp_path / "r.rrd"),
        ],
        cwd=tmp_path,
        env=env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = ""
        while "plant process" not in line:  # the plant is up: the loop is running
            line = sim.stderr.readline()
            assert line, "the sim ended before its plant started"
        time.sleep(3.0)
        sim.send_signal(signal.SIGINT)
        out, err = sim.communicate(timeout=120)
    finally:
        if sim.poll() is None:
            sim.kill()
    assert summary.exists(), err[-3000:]
    s = json.loads(summary.read_text())
    assert sim.returncode == 1 and s["stopped_by"] == "signal", (s["stopped_by"], s["faults"], err[-2000:])
    assert "SIGINT" in s["modes"][-2]["reason"]
    assert set(s["plant"]["drive_states"].values()) == {"QUICK_STOP_ACTIVE"}


def test_run_drives_a_robot_on_its_own_channels(tmp_path):
    # A robot file whose channels are udp_multicast groups named for this test; a plant serves them.
    raw = read_robot_document().doc
    tag = f"t{os.getpid()}"
    names = {c["name"]: f"{tag}{c['name']}" for c in raw["can"]["channels"]}
    lines = ["[can]", "rate_hz = 200", "max_load_pct = 70.0"]
    for c in raw["can"]["channels"]:
        lines += [
            "[[can.channels]]",
            f'name = "{names[c["name"]]}"',
            'interface = "udp_multicast"',
            "fd = true",
            f"bitrate = {c['bitrate']}",
            f"dbitrate = {c['dbitrate']}",
        ]
    lines += ["[imu]", f'channel = "{names[raw["imu"]["channel"]]}"', f"node_id = {raw['imu']['node_id']}"]
    for d in raw["drives"]:
        lines.append("[[drives]]")
        for k, v in d.items():
            v = names[v] if k == "channel" else v
            lines.append(f"{k} = {json.dumps(v)}")
    robot = tmp_path / "robot.toml"
    # As on the robot PC (deploy/robot.toml): the loop on a CPU of its own; the stand-in robot on another
    # at SCHED_FIFO, as real drives are hardware that no process on the PC can starve.
    cpus = sorted(os.sched_getaffinity(0))
    pinned = os.geteuid() == 0 and len(cpus) >= 2
    robot.write_text("\n".join(lines) + "\n" + LOOP_TABLE + (f"cpu = {cpus[-1]}\n" if pinned else ""))
    plant_rt = ["--fifo-priority", "70", "--cpu", str(cpus[-2])] if pinned else []
    # The stand-in robot advances one period per SYNC (lockstep), so it cannot collapse during the
    # seconds `run` takes to start; `run` itself keeps the realtime period, as on the robot.
    plant = subprocess.Popen(
        [
            *CLI,
            "plant",
            "--bus",
            "udp_multicast",
            "--mode",
            "lockstep",
            "--config",
            str(robot),
            "--summary",
            str(tmp_path / "plant.json"),
            *plant_rt,
        ],
        cwd=tmp_path,
        env=env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = plant.stderr.readline()
        assert line.startswith("amber-hil plant:"), line
        r = subprocess.run(
            [
                *CLI,
                "run",
                "--config",
                str(robot),
                "--controller",
                "hold",
                "--duration",
                "3",
                "--summary",
                str(tmp_path / "run.json"),
                "--rrd",
                str(tmp_path / "run.rrd"),
            ],
            cwd=tmp_path,
            env=env(),
            capture_output=True,
            text=True,
            timeout=300,
        )
    finally:
        plant.send_signal(signal.SIGTERM)
        plant.communicate(timeout=60)
    s = json.loads((tmp_path / "run.json").read_text())
    assert s["mode"] == "realtime" and s["plant"] is None and s["bus"] == "udp_multicast"
    assert r.returncode == 0, (s["faults"], r.stderr[-2000:])
    assert s["stopped_by"] == "completed"
    # What the loop guarantees on a busy host: the hold ends at the first tick at or after 3 s (a stall
    # shorter than the stale budget may delay that tick), and the safe stop takes at most its cycles.
    stop_t = next(m["t"] for m in s["modes"] if m["to"] == "STOPPING")
    assert 3.0 <= stop_t <= 3.0 + STALE_BUDGET_CYCLES / 200, s["modes"]
    assert s["sim_time_s"] - stop_t <= max(SAFE_STOP_CYCLES / 200, SAFE_STOP_S) + 1e-9, s["modes"]
    plant_summary = json.loads((tmp_path / "plant.json").read_text())
    assert set(plant_summary["drive_states"].values()) == {"QUICK_STOP_ACTIVE"}


def test_realtime_hold_with_the_default_robot_file_completes(tmp_path):
    """No [loop] relaxations: sim chooses a rate and a stale budget a simulated bus on this host can
    carry, and says so in its start-up line (the robot file's 1 kHz / 5 cycles stay for socketcan)."""
    summary = tmp_path / "s.json"
    r = subprocess.run(
        [
            *CLI,
            "sim",
            "--bus",
            "udp_multicast",
            "--mode",
            "realtime",
            "--controller",
            "hold",
            "--duration",
            "1",
            "--summary",
            str(summary),
            "--rrd",
            str(tmp_path / "r.rrd"),
        ],
        capture_output=True,
        text=True,
        env=env(),
        timeout=180,
        cwd=tmp_path,
    )
    banner = r.stderr.splitlines()[0]
    assert "realtime at 250 Hz" in banner and "not the robot file's 1000 Hz" in banner, banner
    assert "stale-feedback budget 25 cycles (100 ms)" in banner, banner
    assert "feedback window 0.7 of the period" in banner, banner
    # Pinning and SCHED_FIFO are read back from the kernel; as root (this machine) they must all hold.
    if os.geteuid() == 0 and len(os.sched_getaffinity(0)) >= 2:
        assert "loop thread real-time: SCHED_FIFO 80, mlockall, CPU " in r.stderr, r.stderr[:3000]
        assert "real-time: SCHED_FIFO 70, mlockall, CPU " in r.stderr and "not applied" not in r.stderr, r.stderr[:3000]
    s = json.loads(summary.read_text())
    # On failure, what the loop and the plant saw, short enough that pytest prints it whole (a fault
    # here has so far been timing: say which frames were late or lost, on which channel).
    loop, plant = s["loop"], s["plant"] or {}
    seen = "; ".join(
        [
            f"faults {s['faults']}",
            "loop " + " ".join(f"{k}={v}" for k, v in loop.items()),
            "windows " + " ".join(f"{k}={v}" for k, v in s["can"]["feedback_windows"].items()),
            *(
                f"{name} rx={c['frames_rx']} feedback={c['feedback']} late={c['late']} "
                f"late_samples={c['late_samples']} duplicate={c['duplicate']} rx_errors={c['rx_errors']}"
                for name, c in s["can"]["channels"].items()
            ),
            "plant " + " ".join(f"{k}={plant.get(k)}" for k in ("late_periods", "step_us_p50", "step_us_p99")),
            f"plant can {(plant.get('can') or {})}",
        ]
    )
    assert r.returncode == 0, seen + "\n" + r.stderr[-1500:]
    assert s["rate_hz"] == 250.0 and s["stopped_by"] == "completed" and s["quick_stop_confirmed"] is True
