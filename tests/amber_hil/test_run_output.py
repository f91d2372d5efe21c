"""What a run prints and keeps: the final table in words, progress on and off a terminal, runs/ retention."""

from __future__ import annotations

import io
import os
import re

import pytest

from amber_hil.loop.progress import Progress, RunProgress, progress_line
from amber_hil.loop.runs import new_run_folder, prune_runs, run_name, runs_in
from amber_hil.loop.summary import RunSummary, format_table


def _summary() -> dict:
    s = RunSummary(
        controller="unified",
        bus="udp_multicast",
        mode="lockstep",
        rate_hz=1000.0,
        steps_requested=10,
        torque_limit_nm=30.0,
    )
    s.steps_completed, s.sim_time_s, s.wall_time_s, s.stopped_by = 10, 24.7, 65.2, "completed"
    for us in (310.0, 420.0, 1800.0):
        s.qp_time.record(us)
        s.qp_solves += 1
    s.record_zmp_margin(0.0412)
    s.record_torque(22.6)
    s.can = {
        "frames_tx": 123456,
        "frames_rx": 120000,
        "unknown": 0,
        "bad_length": 0,
        "lost": 3,
        "load_pct": {"can0": 48.48, "can1": 42.82},
        "channels": {"can0": {"frames_tx": 1}},
    }
    s.rrd = "runs/20261215-101010-unified-42"
    return s.as_dict()


def test_the_final_table_has_aligned_columns_human_units_and_no_python_notation():
    table = format_table(_summary())
    lines = table.splitlines()
    assert not set("{}[]") & set(table)
    assert "None" not in table and "True" not in table and "False" not in table
    value_column = {len(re.match(r"^  (\S.*?\S)  +", line).group(0)) for line in lines}
    assert len(value_column) == 1, "the values start in one column"
    assert "can0 48.5 %, can1 42.8 %" in table
    assert "24.70 s / 1 min 05.2 s (real-time factor 0.38)" in table
    assert re.search(r"qp solve p50 / p99 +\d+ µs / 1\.\d\d ms", table)
    assert "zmp margin min" in table and "41.2 mm" in table
    assert "123,456" in table and "rerun runs/20261215-101010-unified-42/*.rrd" in table


def test_a_run_without_a_qp_shows_dashes_not_none():
    s = RunSummary(
        controller="hold", bus="virtual", mode="lockstep", rate_hz=200.0, steps_requested=0, torque_limit_nm=30.0
    ).as_dict()
    s["can"] = {k: None for k in ("frames_tx", "frames_rx", "unknown", "bad_length", "lost", "load_pct")}
    table = format_table(s)
    assert re.search(r"qp solve p50 / p99 +- / -", table) and "None" not in table and "{" not in table


def test_off_a_terminal_progress_is_one_plain_line_every_ten_seconds():
    out = io.StringIO()
    progress = Progress(live=False, stream=out, every_s=10.0)
    for wall in range(0, 36):
        progress.update(
            RunProgress(
                steps_done=wall // 4,
                steps_total=10,
                sim_s=wall * 0.4,
                sim_total_s=None,
                wall_s=float(wall),
                mode="WALKING" if wall > 3 else "STANDING",
            )
        )
    progress.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 3 == progress.lines
    assert lines[0] == "amber-hil: 10 s: steps 2/10, sim 4.00 s, real-time x0.40, WALKING"
    assert lines[2].startswith("amber-hil: 30 s: steps 7/10")
    assert "\r" not in out.getvalue()


def test_a_short_run_off_a_terminal_prints_no_progress_line():
    out = io.StringIO()
    progress = Progress(live=False, stream=out)
    progress.update(RunProgress(1, 2, 3.0, None, 4.0, "WALKING"))
    assert out.getvalue() == ""


def test_on_a_terminal_the_rich_display_shows_steps_sim_time_rate_and_mode():
    out = io.StringIO()
    progress = Progress(live=True, stream=out)
    progress.update(RunProgress(3, 10, 4.21, None, 11.0, "WALKING"))
    progress.close()
    text = out.getvalue()
    for part in ("steps 3/10", "sim 4.21 s", "real-time x0.38", "WALKING"):
        assert part in text


def test_progress_of_a_timed_run_counts_simulated_seconds():
    p = RunProgress(0, 0, 1.5, 5.0, 3.0, "STANDING")
    assert p.fraction == pytest.approx(0.3) and "1.5/5 s" in progress_line(p)


# Above any kernel's pid_max (2**22): no process has these ids.
DEAD_PID = 2**22 + 100


def test_a_run_another_live_process_is_writing_is_never_removed(tmp_path):
    import subprocess
    import sys

    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        live = tmp_path / f"20260101-120000-unified-{other.pid}"
        dead = tmp_path / f"20260102-120000-unified-{DEAD_PID}"
        for folder in (live, dead):
            folder.mkdir()
            (folder / "0000.rrd").write_bytes(b"x")
        assert prune_runs(tmp_path, keep=0) == [dead]
        assert live.is_dir()
    finally:
        other.kill()
        other.wait()
    assert prune_runs(tmp_path, keep=0) == [live]


def test_runs_keeps_the_newest_n_and_says_which_it_removed(tmp_path):
    names = sorted(f"202601{d:02d}-120000-unified-{DEAD_PID + d}" for d in range(1, 10))
    for i, name in enumerate(names):
        folder = tmp_path / name
        folder.mkdir()
        (folder / "0000.rrd").write_bytes(b"x")
        os.utime(folder, (1e9 + i, 1e9 + i))
    (tmp_path / f"20251231-235959-hold-{DEAD_PID}.rrd").write_bytes(b"old single-file recording")
    (tmp_path / "my-notes.txt").write_text("mine")
    removed = prune_runs(tmp_path, keep=4)
    assert [p.name for p in removed] == [f"20251231-235959-hold-{DEAD_PID}.rrd"] + names[:5]
    assert [p.name for p in runs_in(tmp_path)] == names[5:]
    assert (tmp_path / "my-notes.txt").read_text() == "mine"
    assert prune_runs(tmp_path, keep=4) == []


def test_run_names_sort_by_start_time():
    from datetime import datetime

    a = run_name("unified", 99999, datetime(2026, 1, 2, 3, 4, 5))
    b = run_name("hold", 1, datetime(2026, 1, 2, 3, 4, 6))
    assert a == "20260102-030405-unified-99999" and sorted([b, a]) == [a, b]


def test_two_runs_of_one_process_in_one_second_get_two_folders(tmp_path):
    from datetime import datetime

    now = datetime(2026, 1, 2, 3, 4, 5)
    first = new_run_folder(tmp_path, "hold", 42, now)
    first.mkdir()
    second = new_run_folder(tmp_path, "hold", 42, now)
    assert first.name == "20260102-030405-hold-42" and second.name == "20260102-030405-hold-42-2"
    second.mkdir()
    assert [p.name for p in runs_in(tmp_path)] == [first.name, second.name]
