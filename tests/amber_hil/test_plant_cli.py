"""`amber-hil plant` as a process: bad rates refused up front, and it never outlives its parent."""

import os
import signal
import subprocess
import sys
import textwrap
import time

PLANT = [sys.executable, "-m", "amber_hil.cli", "plant"]


def test_a_rate_that_is_not_a_whole_number_of_substeps_is_refused():
    res = subprocess.run(PLANT + ["--rate", "300"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert "300 Hz gives a 3.33333 ms period, not a whole number" in res.stderr
    assert "use e.g. 2000, 1000, 500" in res.stderr


def test_a_bad_fifo_priority_is_refused_naming_the_flag():
    res = subprocess.run(PLANT + ["--fifo-priority", "100"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "--fifo-priority must be an integer 1..99" in res.stderr, res.stderr


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie has exited; only its parent's wait is missing
        return f.read().split(") ", 1)[1][0] != "Z"


def test_the_plant_exits_when_its_parent_is_killed(tmp_path):
    pid_file = tmp_path / "plant.pid"
    parent = textwrap.dedent(f"""
        import subprocess, sys, time
        child = subprocess.Popen({PLANT + ["--bus", "virtual"]!r}, stderr=subprocess.PIPE, text=True)
        open({str(pid_file)!r}, "w").write(str(child.pid))
        child.stderr.readline()  # the plant's start-up line: it is serving
        open({str(pid_file)!r} + ".ready", "w").write("ready")
        time.sleep(600)
    """)
    proc = subprocess.Popen([sys.executable, "-c", parent])
    ready = tmp_path / "plant.pid.ready"
    deadline = time.monotonic() + 120
    while not ready.exists():
        assert proc.poll() is None, "the parent script died before the plant started"
        assert time.monotonic() < deadline, "the plant never reported that it is serving"
        time.sleep(0.1)
    child = int(pid_file.read_text())
    assert _alive(child)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 60
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.1)
    still = _alive(child)
    if still:
        os.kill(child, signal.SIGKILL)
    assert not still, "the plant kept running after its parent was killed"
