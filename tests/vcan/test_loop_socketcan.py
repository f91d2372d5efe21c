"""The whole loop over SocketCAN: `amber-hil sim --bus socketcan --mode lockstep --steps 2`, controller
and plant as two processes sharing only the kernel's CAN links.

`--bus socketcan` opens the links named as the robot file's channels (can0, can1), as on the robot PC,
so this test makes vcan links with those names (deploy/can-setup.sh --vcan) and deletes them after.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import can
import pytest

from amber_hil.drivers import cia402
from amber_hil.loop.options import RunOptions, validate
from amber_hil.loop.session import Session

pytestmark = pytest.mark.vcan

# Lockstep does not depend on wall time; these only bound a lost frame and a slow start in a TCG guest
# (about 30x slower than native), where the default 0.5 s could pass while the plant still computes.
# The plant process imports pinocchio and MuJoCo through 9p: 43 s in an idle guest, over the default
# 120 s start timeout on a loaded host (seen: the walk refused at load ~200).
PATIENT_LOOP = "[loop]\nlockstep_timeout_s = 5.0\nenable_timeout_s = 1.0\nsim_plant_start_timeout_s = 900.0\n"
CAN_SETUP = Path(__file__).resolve().parents[2] / "deploy" / "can-setup.sh"
ROBOT_LINKS = ("can0", "can1")
WALK_STEPS = 2
WALK_RATE_HZ = 250.0


@pytest.fixture
def robot_named_links(vcan_links):
    if os.geteuid() != 0:
        pytest.fail(f"making vcan links {ROBOT_LINKS} needs root: sudo {CAN_SETUP} --vcan can0 can1", pytrace=False)
    made = subprocess.run(["bash", str(CAN_SETUP), "--vcan", *ROBOT_LINKS], capture_output=True, text=True)
    assert made.returncode == 0, made.stdout + made.stderr
    yield ROBOT_LINKS
    subprocess.run(["bash", str(CAN_SETUP), "--down", "--vcan", *ROBOT_LINKS], capture_output=True, check=False)


def test_walk_over_socketcan_between_two_processes(robot_named_links, tmp_path):
    """`amber-hil sim --bus socketcan --mode lockstep --steps 2` judged by the verdict `sim` prints
    (loop.verdict: completed, no fall, no fault, every requested step seen landing), plus what the
    kernel path must show: no lost, unknown or malformed frames either way, the quick stop confirmed,
    one SYNC per cycle on each channel in the candump. The walk passes through ENABLING and STANDING,
    so it also covers what the hold this test replaces did (a second run would add a second plant
    start-up in the TCG guest). 250 Hz: a 2-step walk is 6.8 s of robot time, 1,700 cycles at 250 Hz instead
    of 6,800 at 1 kHz (250 Hz walks in lockstep: docs/robustness.md "Rates below 1 kHz"); no Rerun
    recording (the telemetry thread is the loop process's largest CPU cost after the tick)."""
    config = tmp_path / "patient.toml"
    config.write_text(PATIENT_LOOP)
    candump = tmp_path / "frames.log"
    options = validate(
        RunOptions(
            bus="socketcan",
            controller="unified",
            steps=WALK_STEPS,
            rate_hz=WALK_RATE_HZ,
            mode="lockstep",
            config=config,
            candump=candump,
            record=False,
        )
    )
    session = Session(options)
    code = session.run()
    s = session.summary_dict
    assert s["verdict"].startswith("completed"), (s["verdict"], s["faults"], s.get("plant", {}).get("error"))
    assert code == 0 and s["ok"] is True
    assert s["bus"] == "socketcan" and s["mode"] == "lockstep" and s["rate_hz"] == WALK_RATE_HZ
    assert s["stopped_by"] == "completed" and not s["fell"] and s["faults"] == []
    assert s["steps_completed"] == WALK_STEPS and s["touchdowns_seen"] == WALK_STEPS
    modes = [m["to"] for m in s["modes"]]
    assert modes[:3] == ["ENABLING", "STANDING", "WALKING"] and modes[-2:] == ["STOPPING", "DISABLED"], modes
    plant = s["plant"]
    assert plant["exit_status"] == 0 and plant["fell"] is False
    assert plant["events"]["touchdown"] >= WALK_STEPS
    assert set(plant["drive_states"].values()) == {"QUICK_STOP_ACTIVE"} and s["quick_stop_confirmed"] is True
    assert s["loop"]["late_feedback"] == 0 and s["can"]["lost"] == 0
    assert s["can"]["unknown"] == 0 and s["can"]["bad_length"] == 0
    assert plant["can"]["unknown_id"] == 0 and plant["can"]["bad_length"] == 0

    # Every frame went through the kernel: the candump shows one SYNC per cycle on each channel.
    syncs: dict[str, int] = {}
    for msg in can.LogReader(str(candump)):
        if msg.arbitration_id == cia402.SYNC_ID and not msg.is_extended_id:
            syncs[msg.channel] = syncs.get(msg.channel, 0) + 1
    cycles = round(s["sim_time_s"] * s["rate_hz"])
    assert sorted(syncs) == list(robot_named_links) and all(n >= cycles for n in syncs.values()), (syncs, cycles)
