"""`amber-hil plot` on the recording of a short `amber-hil sim`: every figure written, with axes and data.

Any run has data, also one that falls (today's controller may stop after the first step on the
realistic plant): the figures of what happened are what is checked, not the walk.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from amber_hil.analysis.figures import PLOTS, plot_run
from amber_hil.analysis.run_data import PLANT_TRACE, RUN_SUMMARY, RunDataError, domains, load_run

CLI = [sys.executable, "-m", "amber_hil.cli"]
FILES = ("zmp.png", "joints.png", "torques.png", "grf.png", "com.png", "overview.png")


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A recording folder of `amber-hil sim --steps 4 --bus virtual` (exit 0 walked, 1 fell or faulted)."""
    tmp = tmp_path_factory.mktemp("plot")
    rrd = tmp / "walk"
    env = dict(os.environ, RERUN_ANALYTICS="0")
    r = subprocess.run(
        [*CLI, "sim", "--steps", "4", "--bus", "virtual", "--rrd", str(rrd), "--summary", str(tmp / "s.json")],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp,
        timeout=900,
    )
    assert r.returncode in (0, 1) and "result" in r.stdout, r.stdout + r.stderr
    return rrd, tmp / "s.json"


def _ink(png) -> float:
    """Share of pixels that are not the white background."""
    import matplotlib.image

    img = matplotlib.image.imread(png)[..., :3]
    return float(np.mean(np.any(img < 0.97, axis=-1)))


@pytest.mark.slow
def test_the_recording_folder_holds_the_summary_and_the_plants_truth(recording):
    rrd, summary_path = recording
    summary = json.loads((rrd / RUN_SUMMARY).read_text())
    assert summary == json.loads(summary_path.read_text())
    assert summary["mpc"]["dt_s"] == pytest.approx(0.1)
    run = load_run(rrd)
    assert run.plant is not None
    # one plant row per control period (and the start), over the run's simulated time
    assert len(run.plant["t"]) == pytest.approx(summary["sim_time_s"] * summary["rate_hz"], abs=5)
    # the plant stood on both feet at the start: the first domain after the first physics step is DS
    assert domains(run.plant["t"][1:], run.plant["loaded"][1:])[0][2] == "DS"
    t, q = run.series["q"]
    assert q.shape == (len(t), 6) and len(t) > 1000
    assert run.series["zmp_bounds"][1].shape == (len(run.series["zmp_bounds"][0]), 2)
    assert "com_planned" in run.series and run.com_estimate is not None
    # the estimated COM and the plant's agree while the robot stands (first 0.3 s): within 2 cm
    t_e, x_e = run.com_estimate
    stand = t_e < 0.3
    x_p = np.interp(t_e[stand], run.plant["t"], run.plant["com"][:, 0])
    assert np.max(np.abs(x_p - x_e[stand])) < 0.02


@pytest.mark.slow
def test_plot_writes_every_figure_with_axes_and_lines(recording, tmp_path):
    rrd, _ = recording
    out = tmp_path / "figs"
    r = subprocess.run([*CLI, "plot", str(rrd), "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    for name in FILES:
        png = out / name
        assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"{png}:" in r.stdout
        assert _ink(png) > 0.08, f"{name} is nearly blank"
    figures = {f.path.name: f for f in plot_run(load_run(rrd), tmp_path / "again")}
    assert set(figures) == set(FILES) and len(PLOTS) == len(FILES)
    for fig in figures.values():
        assert fig.axes and all(title for title, _ in fig.axes), fig
        assert all(n >= 1 for _, n in fig.axes), fig  # every axis drew data
    zmp = dict(figures["zmp.png"].axes)["ZMP and support polygon"]
    assert zmp == 5  # bounds a and b, the plant's ZMP, the loop's estimate, the MPC's
    assert len(figures["joints.png"].axes) == 6 and all(n == 2 for _, n in figures["joints.png"].axes)
    assert len(figures["torques.png"].axes) == 6 and all(n == 4 for _, n in figures["torques.png"].axes)
    assert len(figures["grf.png"].axes) == 6 and all(n == 2 for _, n in figures["grf.png"].axes)


@pytest.mark.slow
def test_plot_takes_the_summary_json_and_defaults_into_the_recording(recording):
    rrd, summary = recording
    r = subprocess.run([*CLI, "plot", str(summary)], capture_output=True, text=True, timeout=600, cwd=summary.parent)
    assert r.returncode == 0, r.stdout + r.stderr
    assert all((rrd / "figures" / name).is_file() for name in FILES)


def test_a_path_that_is_not_a_run_is_refused_with_what_would_be_right(tmp_path):
    with pytest.raises(RunDataError, match="recording folder"):
        load_run(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RunDataError, match="no closed .rrd segment"):
        load_run(tmp_path / "empty")
    bad = tmp_path / "s.json"
    bad.write_text(json.dumps({"rrd": None}))
    with pytest.raises(RunDataError, match="not recorded"):
        load_run(bad)
    r = subprocess.run([*CLI, "plot", str(tmp_path / "nothing")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "recording folder" in r.stderr and "Traceback" not in r.stderr


def test_domains_are_the_runs_of_the_load_flags():
    t = np.arange(6) * 0.1
    loaded = np.array([[1, 1], [1, 1], [0, 1], [0, 1], [1, 0], [0, 0]], dtype=bool)
    assert domains(t, loaded) == [(0.0, 0.2, "DS"), (0.2, 0.4, "SS right"), (0.4, 0.5, "SS left"), (0.5, 0.5, "none")]
    assert PLANT_TRACE == "plant_trace.npz"
