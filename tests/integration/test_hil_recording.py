"""What `amber-hil sim` leaves behind: a recording with its layout and the robot in 3-D, CAN logs any
tool reads, and after `kill -9` mid-walk closed segments that verify and no plant temp files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from amber_hil.telemetry.rrd import (
    blueprint_entities,
    component_columns,
    entity_columns,
    recording_files,
    temporal_rows,
    verify,
)

CLI = [sys.executable, "-m", "amber_hil.cli"]
LINKS = ("torso", "left_thigh", "left_shank", "left_foot", "right_thigh", "right_shank", "right_foot")


@pytest.fixture
def env(tmp_path):
    private_tmp = tmp_path / "tmp"
    private_tmp.mkdir()
    # TMPDIR: any temporary file the run (or its plant) makes lands here, where the test can see it.
    return dict(os.environ, RERUN_ANALYTICS="0", TMPDIR=str(private_tmp))


def test_a_two_step_recording_holds_the_blueprint_and_the_3d_robot(tmp_path, env):
    rrd, log = tmp_path / "walk", tmp_path / "walk.blf"
    summary = tmp_path / "s.json"
    r = subprocess.run(
        [*CLI, "sim", "--steps", "2", "--rrd", str(rrd), "--candump", str(log), "--summary", str(summary)],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=900,
    )
    # Exit 1 is a fall or fault of the walk (checked by the walk tests; seen here under heavy machine
    # load): the recording is what this test is about, and it must be whole either way.
    assert r.returncode in (0, 1) and "result" in r.stdout, r.stdout + r.stderr
    assert "{" not in r.stdout and f"rerun {rrd}/*.rrd" in r.stdout
    files = recording_files(rrd)
    assert files and verify(rrd).returncode == 0
    for entities in blueprint_entities(rrd):  # every segment opens alone with the layout
        assert "/viewport" in entities and sum(e.count("/") == 2 and e.startswith("/view/") for e in entities) >= 20
    static = component_columns(rrd)
    for link in LINKS:
        assert {"Boxes3D:half_sizes", "Cylinders3D:lengths"} & static[f"world/amber3/visual_geometries/{link}/visual_0"]
    rows = temporal_rows(rrd)
    ticks = rows["joints/left_knee/q/actual"]
    run = json.loads(summary.read_text())
    assert ticks == pytest.approx(run["sim_time_s"] * run["rate_hz"], abs=2)  # every tick of the run
    for joint in ("base_x", "base_z", "base_pitch", "left_hip", "right_knee"):
        assert rows[f"world/amber3/joints/{joint}"] == ticks
    modes = [s[0] for s in entity_columns(rrd, "loop/mode")["StateChange:state"]]
    assert modes[:3] == ["ENABLING", "STANDING", "WALKING"] and modes[-1] in ("STOPPING", "FAULT")
    lane = [s[0] for s in entity_columns(rrd, "drives/left_knee/state")["StateChange:state"]]
    assert lane[0] != "operation_enabled" and "operation_enabled" in lane  # enabled by the loop, by name
    frames = list(can.LogReader(str(log)))
    assert len(frames) > 50000 and any(m.is_fd for m in frames)
    assert not list(Path(env["TMPDIR"]).iterdir())


def _stderr_lines(proc: subprocess.Popen, into: list[str]) -> None:
    for line in proc.stderr:
        into.append(line)


@pytest.mark.slow
def test_kill_9_mid_walk_leaves_closed_segments_that_verify_and_no_plant_files(tmp_path, env):
    rrd = tmp_path / "killed"
    proc = subprocess.Popen(
        [*CLI, "sim", "--steps", "10", "--rrd", str(rrd)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    lines: list[str] = []
    reader = threading.Thread(target=_stderr_lines, args=(proc, lines), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 600
        walking, ticks = False, 0
        while not (walking and ticks >= 2500):  # closed segments hold the walk's start and 2.5 s of ticks
            assert proc.poll() is None, "".join(lines)
            assert time.monotonic() < deadline, f"after 600 s: walking {walking}, {ticks} ticks recorded"
            time.sleep(0.5)
            if rrd.is_dir() and recording_files(rrd):
                walking = ["WALKING"] in entity_columns(rrd, "loop/mode").get("StateChange:state", [])
                ticks = temporal_rows(rrd).get("joints/left_knee/q/actual", 0)
        proc.send_signal(signal.SIGKILL)  # mid-walk: 10 steps take about 25 s of simulated time
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    reader.join(10)
    plant_pid = next(
        int(line.split("plant process pid ")[1].split(":")[0]) for line in lines if "plant process pid" in line
    )
    for _ in range(300):  # the plant follows its parent (PR_SET_PDEATHSIG), and removes nothing: it made nothing
        if not Path(f"/proc/{plant_pid}").exists():
            break
        time.sleep(0.1)
    assert not Path(f"/proc/{plant_pid}").exists(), "the plant outlived the killed sim"
    assert proc.returncode == -signal.SIGKILL
    result = verify(rrd)
    assert result.returncode == 0, result.stdout + result.stderr
    assert len(list(rrd.glob("*.rrd.part"))) <= 1  # only the segment open at the kill is lost
    rows = temporal_rows(rrd)
    assert rows["joints/left_knee/q/actual"] >= ticks and rows["world/amber3/joints/left_knee"] >= ticks
    assert not [p for p in Path(env["TMPDIR"]).iterdir() if p.name.startswith("amber-plant-")]
