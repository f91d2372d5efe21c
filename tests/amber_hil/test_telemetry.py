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
from amber_hil.telemetry.rrd import (  # noqa: E402
    blueprint_entities,
    component_columns,
    entity_columns,
    entity_rows,
    recording_files,
    rerun_cli,
    temporal_rows,
    verify,
)
from amber_hil.telemetry.segments import RecordingFolderError, check_folder, segment_files  # noqa: E402
from amber_hil.telemetry.snapshot import Snapshot, snapshot_dtype, snapshot_fields  # noqa: E402

DOC = Path(__file__).resolve().parents[2] / "docs" / "telemetry.md"
MODES = {0: "INIT", 1: "STANDING", 2: "WALKING", 6: "FAULT"}
N_ROWS = 2500


@pytest.fixture(scope="module")
def robot():
    return load_robot()


BASE_JOINTS = ("base_x", "base_z", "base_pitch")
DRAWN_LINKS = ("torso", "left_thigh", "left_shank", "left_foot", "right_thigh", "right_shank", "right_foot")


def documented_paths(robot) -> set[str]:
    """Entity paths in the docs table, with {joint}, {q_joint}, {link} and {channel} expanded."""
    channels = [c.name for c in load_robot_file().can.channels]
    expand = {
        "joint": robot.joint_names,
        "q_joint": BASE_JOINTS + robot.joint_names,
        "link": DRAWN_LINKS,
        "channel": channels,
    }
    section = DOC.read_text().split("\n## Entity paths\n", 1)[1].split("\n## ", 1)[0]
    paths = set()
    for line in section.splitlines():
        m = re.match(r"^\| `([A-Za-z0-9_{}/]+)` \|", line)
        if m is None:
            continue
        names = [m.group(1)]
        for key, values in expand.items():
            if "{" + key + "}" in names[0]:
                names = [n.replace("{" + key + "}", v) for n in names for v in values]
        paths.update(names)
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
    """2.5 s of ticks in five bursts, so the telemetry thread closes several .rrd segments."""
    path = tmp_path_factory.mktemp("telemetry") / "run"
    rec = TelemetryRecorder(
        robot,
        TelemetrySinks(rrd=path),
        TelemetryConfig(block_rows=700, segment_s=0.05, max_latency_s=0.02),
        mode_names=MODES,
        period_s=1e-3,
    )
    snap = rec.new_snapshot()
    q0 = robot.squat_configuration()
    rec.start()
    for k in range(N_ROWS):
        fill(snap, k, q0)
        assert rec.record(snap)
        if k == 2000:
            rec.event(2.0, "FAULT: drive left_knee reported a fault", "ERROR")
        if k % 500 == 499:
            time.sleep(0.2)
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
        snap.qq  # noqa: B018 (the attribute access is what is tested)


def test_recording_holds_exactly_the_documented_entity_paths(robot, recording):
    path, stats, _ = recording
    assert stats.error is None
    assert stats.rows_logged == N_ROWS and stats.rows_dropped == 0
    recorded = set(entity_rows(path)) - {"__properties"}
    documented = documented_paths(robot)
    assert len(documented) > 80
    assert recorded - documented == set(), "recorded but not in docs/telemetry.md"
    assert documented - recorded == set(), "documented in docs/telemetry.md but not recorded"


def test_recorded_values_and_timelines_match_what_the_loop_recorded(robot, recording):
    path, _, _ = recording
    q0 = robot.squat_configuration()
    knee = entity_columns(path, "joints/left_knee/q/actual")
    assert knee["tick"] == list(range(N_ROWS))  # every tick, across every segment
    assert knee["sim_time"][1500] == pytest.approx(1.5e9, abs=1)
    assert knee["Scalars:scalars"][1500][0] == pytest.approx(q0[4] + 0.01 * np.sin(1.5))
    grf = entity_columns(path, "grf/right")
    assert grf["Scalars:scalars"][10] == [0.0, 150.0, -0.5]
    cycle = entity_columns(path, "loop/cycle_time_us")
    assert cycle["Scalars:scalars"][0][0] == pytest.approx(400.0)
    overruns = entity_columns(path, "loop/overruns")
    assert overruns["Scalars:scalars"][-1][0] == 5  # ticks 0, 500, ..., 2000
    limit = entity_columns(path, "joints/left_hip/torque/limit")["Scalars:scalars"]
    assert limit[0] == pytest.approx([-robot.limits.torque_nm[0], robot.limits.torque_nm[0]])
    assert entity_columns(path, "loop/period_us")["Scalars:scalars"][0][0] == pytest.approx(1000.0)
    zmp = entity_columns(path, "world/zmp/measured")
    assert len(zmp["sim_time"]) == 75  # 30 Hz of simulated time over 2.5 s
    assert zmp["Points3D:positions"][0][0] == pytest.approx([0.02, 0.0, 0.0])


def test_the_robot_is_posed_in_3d_by_the_recorded_joint_angles(robot, recording):
    """Each moving URDF joint gets one transform per tick: a rotation about +y by the recorded angle
    (revolute) or a translation along its axis (the planar base), from its parent to its child frame."""
    path, _, _ = recording
    q0 = robot.squat_configuration()
    knee = entity_columns(path, "world/amber3/joints/left_knee")
    assert knee["tick"] == list(range(N_ROWS))
    angle = q0[4] + 0.01 * np.sin(1.5)
    assert knee["Transform3D:quaternion"][1500][0] == pytest.approx(
        [0.0, np.sin(angle / 2), 0.0, np.cos(angle / 2)], abs=1e-6
    )
    # Every row names its frames (the viewer needs them with the motion) and holds the joint's origin.
    assert knee["Transform3D:parent_frame"][0] == ["left_thigh"]
    assert knee["Transform3D:child_frame"][-1] == ["left_shank"]
    assert knee["Transform3D:translation"][7][0] == pytest.approx([0.0, 0.0, -0.4064], abs=1e-6)
    base_x = entity_columns(path, "world/amber3/joints/base_x")
    assert base_x["Transform3D:translation"][1500][0] == pytest.approx([0.15, 0.0, 0.0], abs=1e-6)
    static = component_columns(path)
    for link in DRAWN_LINKS:
        kinds = static[f"world/amber3/visual_geometries/{link}/visual_0"]
        assert {"Boxes3D:half_sizes", "Cylinders3D:lengths"} & kinds, link


def test_every_segment_is_closed_verified_and_carries_the_blueprint(recording):
    path, stats, _ = recording
    files = recording_files(path)
    assert len(files) >= 3 and files == stats.segments
    assert not list(path.glob("*.part"))
    result = verify(path)
    assert result.returncode == 0, result.stdout + result.stderr
    for entities in blueprint_entities(path):
        assert "/viewport" in entities
        assert sum(e.startswith("/view/") and e.count("/") == 2 for e in entities) >= 20  # the views of the layout


def test_loop_mode_and_drive_states_are_named_state_lanes(recording):
    path, _, _ = recording
    assert entity_columns(path, "loop/mode")["StateChange:state"] == [["STANDING"], ["WALKING"], ["FAULT"]]
    assert entity_columns(path, "drives/left_knee/state")["StateChange:state"] == [["operation_enabled"], ["fault"]]
    assert entity_columns(path, "drives/left_hip/state")["StateChange:state"] == [["operation_enabled"]]


def test_events_hold_mode_transitions_drive_faults_and_loop_events(recording):
    path, stats, _ = recording
    text = [row[0] for row in entity_columns(path, "events")["TextLog:text"]]
    assert "mode STANDING" in text
    assert "mode STANDING -> WALKING" in text
    assert "mode WALKING -> FAULT" in text
    assert "drive left_knee: operation_enabled -> fault" in text
    assert "FAULT: drive left_knee reported a fault" in text
    assert stats.events == len(text)


def test_a_folder_that_holds_a_recording_is_refused(recording, tmp_path):
    path, _, _ = recording
    with pytest.raises(RecordingFolderError, match="already holds a recording"):
        check_folder(path)
    (tmp_path / "f").write_text("x")
    with pytest.raises(RecordingFolderError, match="is a file"):
        check_folder(tmp_path / "f")
    check_folder(tmp_path / "new")  # absent: fine


def test_scalar_decimation_keeps_every_nth_tick_and_all_transitions(robot, tmp_path):
    path = tmp_path / "decimated"
    rec = TelemetryRecorder(
        robot, TelemetrySinks(rrd=path), TelemetryConfig(block_rows=333, scalar_every=10), mode_names=MODES
    )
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
    assert len(entity_columns(path, "world/zmp/measured")["tick"]) == 75
    assert entity_columns(path, "world/amber3/joints/right_knee")["tick"] == list(range(0, N_ROWS, 10))


def test_full_ring_drops_rows_counts_them_and_reports(robot, tmp_path):
    path = tmp_path / "drops"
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


def test_bad_sinks_and_settings_are_refused_with_a_reason():
    with pytest.raises(TelemetryError, match="needs a sink"):
        TelemetrySinks()
    with pytest.raises(TelemetryError, match="rerun\\+http://"):
        TelemetrySinks(connect="http://laptop:9876")
    with pytest.raises(TelemetryError, match="block_rows"):
        TelemetryConfig(capacity=100, block_rows=200)
    with pytest.raises(TelemetryError, match="world_rate_hz"):
        TelemetryConfig(world_rate_hz=0)
    with pytest.raises(TelemetryError, match="segment_s"):
        TelemetryConfig(segment_s=0)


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
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=dict(os.environ, RERUN_ANALYTICS="0"),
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
        # The server writes what it receives as it comes: wait for it (not a fixed sleep, which a
        # loaded machine outlasts), reading the file while it grows.
        deadline = time.monotonic() + 30
        while True:
            try:
                rows = entity_rows(saved) if saved.exists() else {}
            except Exception:  # a chunk half written: read again
                rows = {}
            if rows.get("joints/right_ankle/torque/desired", 0) >= 300 or time.monotonic() > deadline:
                break
            time.sleep(0.2)
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(20)
    rows = entity_rows(saved)
    assert rows.get("joints/right_ankle/torque/desired", 0) >= 300
    assert rows.get("world/amber3/joints/left_knee", 0) >= 300


def test_an_absent_viewer_does_not_break_the_run_or_the_file(robot, tmp_path):
    path = tmp_path / "both"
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
    assert temporal_rows(path)["qp/status"] == 200


def test_segment_rotations_do_not_leave_threads_behind(robot, tmp_path):
    """Every rotation finishes a segment file with the layout in it; none leaves native threads
    behind (a RecordingStream, or rerun's send_blueprint, per segment would leave two each: a long
    run's recording would grow the process by thousands)."""
    import os

    def threads() -> int:
        return len(os.listdir("/proc/self/task"))

    path = tmp_path / "run"
    rec = TelemetryRecorder(
        robot, TelemetrySinks(rrd=path), TelemetryConfig(block_rows=50, segment_s=0.02, max_latency_s=0.01)
    )
    snap = rec.new_snapshot()
    q0 = robot.squat_configuration()
    before = threads()
    rec.start()
    # Rows at the loop's 1 kHz until six segments are closed: how long that takes depends on the
    # machine's load (logging a 50-row block took 30-80 ms on a busy one), the deadline only on
    # rotation going wrong.
    deadline = time.monotonic() + 30.0
    k = 0
    while len(segment_files(path)) < 6 and time.monotonic() < deadline:
        for _ in range(100):
            fill(snap, k, q0)
            rec.record(snap)
            k += 1
        time.sleep(0.1)  # the telemetry thread drains and rotates
    stats = rec.close()
    grown = threads() - before
    assert len(stats.segments) >= 6
    assert grown <= 8, f"{grown} threads more after {len(stats.segments)} segments"
    assert verify(path).returncode == 0
    for entities in blueprint_entities(path):
        assert "/viewport" in entities
