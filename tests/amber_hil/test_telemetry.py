"""Telemetry: the ring never blocks, the recording holds exactly the documented entity paths."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

os.environ["RERUN_ANALYTICS"] = "0"

from amber_hil.config import load_robot, load_robot_file  # noqa: E402
from amber_hil.telemetry.recorder import (  # noqa: E402
    TelemetryConfig,
    TelemetryError,
    TelemetryRecorder,
    TelemetrySinks,
)
from amber_hil.telemetry.ring import TelemetryBuffer  # noqa: E402
from amber_hil.telemetry.rrd import entity_columns, entity_rows, rerun_cli, verify  # noqa: E402
from amber_hil.telemetry.snapshot import Snapshot, snapshot_dtype, snapshot_fields  # noqa: E402
from amber_hil.telemetry.stick_figure import StickFigure  # noqa: E402

DOC = Path(__file__).resolve().parents[2] / "docs" / "telemetry.md"
MODES = {0: "INIT", 1: "STANDING", 2: "WALKING", 6: "FAULT"}
N_ROWS = 2500


@pytest.fixture(scope="module")
def robot():
    return load_robot()


def documented_paths(robot) -> set[str]:
    """Entity paths in the docs table, with {joint} and {channel} expanded."""
    channels = [c.name for c in load_robot_file().can.channels]
    section = DOC.read_text().split("\n## Entity paths\n", 1)[1].split("\n## ", 1)[0]
    paths = set()
    for line in section.splitlines():
        m = re.match(r"^\| `([A-Za-z_{}/]+)` \|", line)
        if m is None:
            continue
        template = m.group(1)
        for joint in robot.joint_names if "{joint}" in template else [None]:
            for channel in channels if "{channel}" in template else [None]:
                paths.add(template.format(joint=joint, channel=channel))
    return paths


def fill(snap: Snapshot, k: int, q0: np.ndarray) -> None:
    """A synthetic run: standing, then walking, then a drive fault and FAULT mode."""
    t = k * 1e-3
    snap.t[...] = t
    snap.tick[...] = k
    snap.mode[...] = 1 if k < 1000 else (2 if k < 2000 else 6)
    snap.q[:] = q0
    snap.q[0] = 0.1 * t
    snap.q[4] = q0[4] + 0.01 * np.sin(t)
    snap.q_desired[:] = q0[3:]
    snap.torque_desired[:] = np.arange(6) + t
    snap.grf[:] = (1.0, 150.0, 0.5, 0.0, 150.0, -0.5)
    snap.zmp_measured[...] = 0.02
    snap.zmp_bounds[:] = (-0.05, 0.15)
    snap.com_plan[:] = np.linspace(0.0, 0.3, snap.com_plan.size) + 0.1 * t
    snap.zmp_plan[:] = np.linspace(0.0, 0.3, snap.zmp_plan.size)
    snap.cycle_s[...] = 400e-6
    snap.overrun[...] = k % 500 == 0
    snap.drive_state[:] = 4
    if k >= 2000:
        snap.drive_state[1] = 7
    snap.bus_load[:] = (41.0, 39.5)


@pytest.fixture(scope="module")
def recording(robot, tmp_path_factory):
    path = tmp_path_factory.mktemp("telemetry") / "run.rrd"
    rec = TelemetryRecorder(robot, TelemetrySinks(rrd=path), TelemetryConfig(block_rows=700), mode_names=MODES)
    snap = rec.new_snapshot()
    q0 = robot.squat_configuration()
    rec.start()
    for k in range(N_ROWS):
        fill(snap, k, q0)
        assert rec.record(snap)
        if k == 2000:
            rec.event(2.0, "FAULT: drive left_knee reported a fault", "ERROR")
    stats = rec.close()
    return path, stats, rec


def test_ring_copies_rows_and_drops_when_full_without_blocking():
    dtype = snapshot_dtype(snapshot_fields(["a", "b"], ["can0"], 3))
    ring = TelemetryBuffer(dtype, capacity=4)
    snap = Snapshot(dtype)
    for k in range(6):
        snap.tick[...] = k
        snap.q[:] = k
        ring.record(snap.values)
    assert ring.dropped == 2 and ring.available() == 4
    snap.q[:] = 99  # the ring holds copies, not views of the snapshot
    rows = ring.peek(10)
    assert list(rows["tick"]) == [0, 1, 2, 3] and rows["q"][3, 0] == 3.0
    ring.release(3)
    snap.tick[...] = 10
    assert ring.record(snap.values)
    # peek stops at the wrap: row 3 at the end of the array, then the new row at index 0
    assert list(ring.peek(10)["tick"]) == [3]
    ring.release(1)
    assert list(ring.peek(10)["tick"]) == [10]


def test_snapshot_names_unknown_fields():
    snap = Snapshot(snapshot_dtype(snapshot_fields(["a"], ["can0"], 2)))
    with pytest.raises(AttributeError, match="no field 'qq'.*q_desired"):
        snap.qq


def test_recording_holds_exactly_the_documented_entity_paths(robot, recording):
    path, stats, _ = recording
    assert stats.error is None
    assert stats.rows_logged == N_ROWS and stats.rows_dropped == 0
    recorded = set(entity_rows(path)) - {"__properties"}
    documented = documented_paths(robot)
    assert len(documented) > 60
    assert recorded - documented == set(), "recorded but not in docs/telemetry.md"
    assert documented - recorded == set(), "documented in docs/telemetry.md but not recorded"


def test_recorded_values_and_timelines_match_what_the_loop_recorded(robot, recording):
    path, _, _ = recording
    q0 = robot.squat_configuration()
    knee = entity_columns(path, "joints/left_knee/q/actual")
    assert knee["tick"] == list(range(N_ROWS))
    assert knee["sim_time"][1500] == pytest.approx(1.5e9, abs=1)
    assert knee["Scalars:scalars"][1500][0] == pytest.approx(q0[4] + 0.01 * np.sin(1.5))
    grf = entity_columns(path, "grf/right")
    assert grf["Scalars:scalars"][10] == [0.0, 150.0, -0.5]
    cycle = entity_columns(path, "loop/cycle_time_us")
    assert cycle["Scalars:scalars"][0][0] == pytest.approx(400.0)
    overruns = entity_columns(path, "loop/overruns")
    assert overruns["Scalars:scalars"][-1][0] == 5  # ticks 0, 500, ..., 2000
    stick = entity_columns(path, "world/robot")
    assert len(stick["sim_time"]) == 75  # 30 Hz of simulated time over 2.5 s
    assert len(stick["LineStrips2D:strips"][0]) == 3  # torso, left, right


def test_events_hold_mode_transitions_drive_faults_and_loop_events(recording):
    path, stats, _ = recording
    text = [row[0] for row in entity_columns(path, "events")["TextLog:text"]]
    assert "mode STANDING" in text
    assert "mode STANDING -> WALKING" in text
    assert "mode WALKING -> FAULT" in text
    assert "drive left_knee: operation_enabled -> fault" in text
    assert "FAULT: drive left_knee reported a fault" in text
    assert stats.events == len(text)


def test_rerun_rrd_verify_accepts_the_recording(recording):
    path, _, _ = recording
    result = verify(path)
    assert result.returncode == 0, result.stdout + result.stderr


def test_scalar_decimation_keeps_every_nth_tick_and_all_transitions(robot, tmp_path):
    path = tmp_path / "decimated.rrd"
    rec = TelemetryRecorder(robot, TelemetrySinks(rrd=path), TelemetryConfig(block_rows=333, scalar_every=10), mode_names=MODES)
    snap = rec.new_snapshot()
    q0 = robot.squat_configuration()
    rec.start()
    for k in range(N_ROWS):
        fill(snap, k, q0)
        rec.record(snap)
    rec.close()
    knee = entity_columns(path, "joints/left_knee/q/actual")
    assert knee["tick"] == list(range(0, N_ROWS, 10))
    assert entity_columns(path, "loop/overruns")["Scalars:scalars"][-1][0] == 5
    text = [row[0] for row in entity_columns(path, "events")["TextLog:text"]]
    assert "mode WALKING -> FAULT" in text
    assert len(entity_columns(path, "world/robot")["tick"]) == 75


def test_full_ring_drops_rows_counts_them_and_reports(robot, tmp_path):
    path = tmp_path / "drops.rrd"
    rec = TelemetryRecorder(robot, TelemetrySinks(rrd=path), TelemetryConfig(capacity=64, block_rows=32))
    snap = rec.new_snapshot()
    q0 = robot.squat_configuration()
    # The telemetry thread is not running yet: the ring fills and the loop side must not wait.
    accepted = 0
    for k in range(100):
        fill(snap, k, q0)
        accepted += rec.record(snap)
    assert accepted == 64
    rec.start()
    stats = rec.close()
    assert stats.rows_dropped == 36 and stats.rows_logged == 64
    dropped = entity_columns(path, "telemetry/dropped_rows")["Scalars:scalars"]
    assert dropped[-1][0] == 36
    text = [row[0] for row in entity_columns(path, "events")["TextLog:text"]]
    assert any("36 rows dropped" in line for line in text)


def test_stick_figure_of_the_squat_stands_on_the_ground(robot):
    stick = StickFigure(robot)
    torso, left, right = stick.strips(robot.squat_configuration())
    for leg in (left, right):
        hip, knee, ankle, heel, toe = leg[:5]
        assert heel[1] == pytest.approx(0.0, abs=1e-6) and toe[1] == pytest.approx(0.0, abs=1e-6)
        assert toe[0] - heel[0] == pytest.approx(0.1524 + 0.0508, abs=1e-6)
        assert hip[1] > knee[1] > ankle[1] > 0.0
        assert knee[0] > hip[0]  # a squat bends the knees forward
    assert torso[1][1] > torso[0][1]  # the torso points up from the hip


def test_bad_sinks_and_settings_are_refused_with_a_reason():
    with pytest.raises(TelemetryError, match="needs a sink"):
        TelemetrySinks()
    with pytest.raises(TelemetryError, match="rerun\\+http://"):
        TelemetrySinks(connect="http://laptop:9876")
    with pytest.raises(TelemetryError, match="block_rows"):
        TelemetryConfig(capacity=100, block_rows=200)
    with pytest.raises(TelemetryError, match="stick_rate_hz"):
        TelemetryConfig(stick_rate_hz=0)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# The viewer server writes its --save file without a footer; that file is the server's, not ours.
@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_connect_sink_streams_to_a_remote_viewer_server(robot, tmp_path):
    """A headless `rerun --serve-grpc` stands in for the operator's viewer."""
    port = _free_port()
    saved = tmp_path / "viewer.rrd"
    server = subprocess.Popen(
        [rerun_cli(), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port), "--save", str(saved)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=dict(os.environ, RERUN_ANALYTICS="0"),
    )
    try:
        deadline = time.monotonic() + 20
        while True:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            assert time.monotonic() < deadline, "rerun --serve-grpc did not start listening"
            time.sleep(0.1)
        rec = TelemetryRecorder(robot, TelemetrySinks(connect=f"rerun+http://127.0.0.1:{port}/proxy"))
        snap = rec.new_snapshot()
        q0 = robot.squat_configuration()
        rec.start()
        for k in range(300):
            fill(snap, k, q0)
            rec.record(snap)
        stats = rec.close()
        assert stats.error is None and stats.rows_logged == 300
        time.sleep(0.5)
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(20)
    rows = entity_rows(saved)
    assert rows.get("joints/right_ankle/torque/desired", 0) >= 300
    assert "world/robot" in rows


def test_an_absent_viewer_does_not_break_the_run_or_the_file(robot, tmp_path):
    path = tmp_path / "both.rrd"
    url = f"rerun+http://127.0.0.1:{_free_port()}/proxy"  # nothing listens there
    rec = TelemetryRecorder(robot, TelemetrySinks(rrd=path, connect=url))
    snap = rec.new_snapshot()
    q0 = robot.squat_configuration()
    rec.start()
    for k in range(200):
        fill(snap, k, q0)
        assert rec.record(snap)
    stats = rec.close(flush_timeout_s=1.0)
    assert stats.rows_logged == 200
    assert "flush to the viewer failed" in stats.error
    assert verify(path).returncode == 0
    assert entity_rows(path)["qp/status"] == 201  # 200 rows + the static series names
