"""`amber-hil paper`: the §IV measures on traces whose answers are known, the claims' verdicts, and the
command's table and figures on a short walk."""

from __future__ import annotations

import json
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from amber_hil.analysis import paper

CLI = [sys.executable, "-m", "amber_hil.cli"]


def _result(torque: np.ndarray, dt: float = 1e-3, **over) -> SimpleNamespace:
    n = len(torque)
    t = np.arange(n) * dt
    grf = np.zeros((n, 6))
    grf[:, 1] = 300.0  # all weight on the left foot, CoP 0.02 m ahead of its sole point at x = 0.1
    grf[:, 2] = -0.02 * 300.0
    trace = {
        "t": t,
        "torque": torque,
        "force_qp": grf.copy(),
        "com_plan0": np.full(n, 0.05),
        "zmp_plan0": np.full(n, 0.12),
        "q": np.zeros((n, 9)),
        "plant_t": t,
        "plant_grf": grf,
        "plant_sole_x": np.tile([0.1, 0.3], (n, 1)),
        "plant_com": np.tile([0.05, 0.6], (n, 1)),
        "plant_loaded": np.tile([True, False], (n, 1)),
    }
    base = dict(
        controller="unified",
        steps_commanded=2,
        steps_landed=2,
        fell=False,
        fall_time_s=None,
        fall_reason=None,
        duration_s=t[-1],
        counters={"failures": 3, "mpc_failures": 1, "fallbacks": 2, "relaxations": 0},
        min_zmp_margin_m=0.01,
        max_abs_torque_nm=float(np.abs(torque).max()),
        torque_limit_nm=30.0,
        trace=trace,
    )
    base.update(over)
    return SimpleNamespace(**base)


def test_chattering_and_tracking_measures_have_their_known_values():
    n = 1001  # 1 s at 1 kHz
    u = np.zeros((n, 6))
    u[1::2, 0] = 1.0  # joint 0 flips 0 <-> 1 N*m every tick: 1000 changes of 1 N*m in 1 s
    m = paper.measure(_result(u), mpc_dt_s=0.1, wall_s=1.0, terminal=True)
    assert m.torque_tv_nm_per_s == pytest.approx(1000.0)
    assert m.torque_step_rms_nm == pytest.approx(np.sqrt(1 / 6))  # one of six joints changes by 1 each tick
    assert m.force_tv_per_s == 0.0 and m.plant_grf_tv_per_s == 0.0
    assert m.zmp_tracking_rms_m == pytest.approx(0.0, abs=1e-12)  # plant ZMP 0.12 = the plan's
    assert m.com_tracking_rms_m == pytest.approx(0.0, abs=1e-12)
    assert m.qp_failures == 4 and m.qp_fallbacks == 2  # CLF/unified QP plus the sequential MPC's
    smooth = paper.measure(_result(np.zeros((n, 6))), mpc_dt_s=0.1, wall_s=1.0, terminal=False)
    assert smooth.torque_tv_nm_per_s == 0.0 and smooth.torque_step_rms_nm == 0.0


def _run(torque, force_chatter: float = 0.0, **over) -> paper.Run:
    r = _result(torque, **over)
    r.trace["force_qp"][1::2, 1] += force_chatter
    return paper.Run(paper.measure(r, 0.1, 1.0, over.get("terminal", True)), r.trace, 0.1)


def test_the_claims_say_yes_only_when_the_numbers_do():
    n = 1001
    rough = np.zeros((n, 6))
    rough[1::2, :] = 1.0
    smooth = np.tile(np.linspace(0, 1, n)[:, None], (1, 6))
    runs = {
        paper.label("unified", True): _run(rough, force_chatter=10.0),  # the forces chatter too
        paper.label("unified", False): _run(smooth),
        paper.label("sequential", True): _run(smooth, controller="sequential", fell=True, fall_time_s=0.5),
        paper.label("sequential", False): _run(smooth, controller="sequential"),
    }
    found = paper.claims(runs)
    assert [c["reproduces"] for c in found] == [True, True, True, False]
    assert "fell at 0.50 s" in found[3]["measured"]
    # the impact fed back: a fall where the default walks reproduces §IV's third adjustment
    runs[paper.IMPACT_FED_BACK] = _run(smooth, fell=True, fall_time_s=0.7)
    found = paper.claims(runs)
    assert len(found) == 5 and found[4]["reproduces"] is True and "fell at 0.70 s" in found[4]["measured"]
    runs[paper.IMPACT_FED_BACK] = _run(smooth)
    assert paper.claims(runs)[4]["reproduces"] is False  # same tracking, no fall: not reproduced
    # the same chattering on both sides: not reproduced
    runs[paper.label("unified", False)] = _run(rough, force_chatter=10.0)
    assert paper.claims(runs)[0]["reproduces"] is False


@pytest.mark.slow
def test_the_command_writes_the_table_the_claims_and_the_figures(tmp_path):
    out = tmp_path / "paper"
    r = subprocess.run([*CLI, "paper", "--steps", "1", "--out", str(out)], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    data = json.loads((out / "paper.json").read_text())
    names = [paper.label(c, tc) for c, tc in paper.VARIANTS] + [paper.IMPACT_FED_BACK]
    assert [x["name"] for x in data["runs"]] == names
    assert [(x["controller"], x["terminal_constraints"]) for x in data["runs"][:4]] == list(paper.VARIANTS)
    for x in data["runs"]:
        assert x["steps_commanded"] == 1 and x["torque_limit_nm"] == 30.0
        assert x["torque_tv_nm_per_s"] > 0 and x["torque_step_rms_nm"] > 0 and 0 < x["torque_max_nm"] <= 30.0
        assert x["zmp_tracking_rms_m"] is not None and x["com_tracking_rms_m"] is not None
    assert len(data["claims"]) == 5 and all(isinstance(c["reproduces"], bool) for c in data["claims"])
    md = (out / "paper.md").read_text()
    assert md.count("\n| unified, with terminal constraints |") == 1 and "reproduces?" in md and md in r.stdout
    rows = [line for line in md.splitlines() if line.startswith("| ")]
    assert len({line.count("|") for line in rows[:5]}) == 1  # the table's rows have its columns
    for name in ("fig3_zmp_joints.png", "fig4_torques.png", "fig5_grf.png", "sequential_torques.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"


def test_bad_arguments_are_named(tmp_path):
    (tmp_path / "f").write_text("")
    r = subprocess.run([*CLI, "paper", "--out", str(tmp_path / "f")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "is a file" in r.stderr
    r = subprocess.run([*CLI, "paper", "--steps", "0"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--steps must be 1..1000" in r.stderr
