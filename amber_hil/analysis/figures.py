"""The paper's figures (Chao et al. 2016, Figs. 3-5) of one run, as PNG files (matplotlib, Agg backend).

`plot_run(run, out_dir) -> list[Figure]` writes
- `zmp.png`: the ZMP over time — from the plant's floor forces (the truth), as the loop estimates it
  from the drives' torques, and as the MPC plans it — between the support-polygon bounds (eq. 1);
- `joints.png`: joint tracking, q (estimated) against the drive's setpoint q_d, all six joints (in
  the default setpoint mode q_d also carries u*, through the drive's PD law: controller.setpoints);
- `torques.png`: joint torques, the QP's u* and the drives' report, against the ±limit;
- `grf.png`: ground reaction forces per foot (Fx, Fz, τy): the plant's and the loop's estimate;
- `com.png`: COM x planned (the plan's first sample, drawn at its time t + ΔT) against actual (the
  plant's and the estimate from q), and the tracking error;
- `overview.png`: ZMP, COM, normal forces and knee tracking on one page (the README's picture).
Every axis of time is shaded by support domain from the plant's load flags (DS grey, SS left blue,
SS right green, no foot loaded red) and marks a fall. Each `Figure` returned names its file and,
per axis, its title and number of lines (the tests read both).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from amber_hil.analysis.run_data import RunData, domains

DOMAIN_COLOURS = {"DS": "#9e9e9e", "SS left": "#6baed6", "SS right": "#74c476", "none": "#fb6a4a"}
DOMAIN_ALPHA = 0.18
FIG_DPI = 110
_TRUTH, _ESTIMATE, _PLAN, _BOUND = "#1f77b4", "#9467bd", "#ff7f0e", "#d62728"


@dataclass(frozen=True)
class Figure:
    path: Path
    axes: tuple[tuple[str, int], ...]  # (title, lines drawn) per axis


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only: no display on a robot PC or CI
    import matplotlib.pyplot as plt

    return plt


def _shade(ax, run: RunData, legend: bool = False) -> None:
    """Support domains behind the data, and the fall."""
    if run.plant is not None:
        seen = set()
        for t0, t1, kind in domains(run.plant["t"], run.plant["loaded"]):
            label = kind if legend and kind not in seen else None
            seen.add(kind)
            ax.axvspan(t0, t1, color=DOMAIN_COLOURS[kind], alpha=DOMAIN_ALPHA, lw=0, label=label, zorder=0)
    if run.fall_time_s is not None:
        ax.axvline(run.fall_time_s, color="k", ls=":", lw=1.2, label="fall" if legend else None)


def _lines(ax) -> int:
    return len(ax.get_lines())


def _finish(fig, path: Path, axes) -> Figure:
    fig.savefig(path, dpi=FIG_DPI)
    info = tuple((ax.get_title(), _lines(ax)) for ax in axes)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return Figure(path, info)


def _zmp_axes(ax, run: RunData, legend: bool = True) -> None:
    s = run.series
    if "zmp_bounds" in s:
        t, b = s["zmp_bounds"]
        ax.plot(t, b[:, 0], color=_BOUND, lw=1.0, label="support bounds a, b")
        ax.plot(t, b[:, 1], color=_BOUND, lw=1.0)
        ax.fill_between(t, b[:, 0], b[:, 1], color=_BOUND, alpha=0.06, lw=0)
    if run.plant is not None:
        ax.plot(run.plant["t"], run.plant["zmp"], color=_TRUTH, lw=1.1, label="measured (plant floor forces)")
    if "zmp_estimate" in s:
        ax.plot(*s["zmp_estimate"], color=_ESTIMATE, lw=0.8, alpha=0.8, label="estimated (drive torques)")
    if "zmp_planned" in s:
        ax.plot(*s["zmp_planned"], color=_PLAN, lw=1.1, ls="--", label="controller (MPC plan)")
    _shade(ax, run, legend=legend)
    ax.set_title("ZMP and support polygon")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("x (m, world)")
    _ylim_from_bounds(ax, run)
    if legend:
        ax.legend(loc="upper left", fontsize=7, ncol=2)


def _ylim_from_bounds(ax, run: RunData) -> None:
    """Keep the view on the walk: a fall's ZMP excursions would squash everything else."""
    s = run.series
    if "zmp_bounds" not in s:
        return
    b = s["zmp_bounds"][1]
    finite = b[np.isfinite(b)]
    if finite.size:
        lo, hi = float(finite.min()), float(finite.max())
        pad = 0.25 * max(hi - lo, 0.05)
        ax.set_ylim(lo - pad, hi + pad)


def _com_axes(ax, run: RunData, legend: bool = True) -> None:
    s = run.series
    if run.plant is not None:
        ax.plot(run.plant["t"], run.plant["com"][:, 0], color=_TRUTH, lw=1.1, label="actual (plant)")
    if run.com_estimate is not None:
        ax.plot(*run.com_estimate, color=_ESTIMATE, lw=0.8, alpha=0.8, label="estimated (from q)")
    if "com_planned" in s:
        t, x = s["com_planned"]
        ax.plot(
            t + run.mpc_dt_s, x, color=_PLAN, lw=1.1, ls="--", label=f"planned (MPC, drawn at t + {run.mpc_dt_s:g} s)"
        )
    _shade(ax, run)
    ax.set_title("COM x, planned vs actual")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("x (m, world)")
    if legend:
        ax.legend(loc="upper left", fontsize=7)


def plot_zmp(run: RunData, out: Path) -> Figure:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 4.2), layout="constrained")
    _zmp_axes(ax, run)
    fig.suptitle(run.title(), fontsize=9)
    return _finish(fig, out / "zmp.png", [ax])


def _per_joint(run: RunData, out: Path, name: str, draw, ylabel: str, title: str) -> Figure:
    plt = _pyplot()
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), sharex=True, layout="constrained")
    flat = list(axes.ravel())
    for j, ax in enumerate(flat):
        draw(ax, j)
        _shade(ax, run, legend=(j == 0))
        ax.set_title(run.joint_names[j].replace("_", " "))
        ax.set_ylabel(ylabel)
        if j >= 3:
            ax.set_xlabel("time (s)")
    flat[0].legend(loc="best", fontsize=7)
    fig.suptitle(f"{title} — {run.title()}", fontsize=9)
    return _finish(fig, out / name, flat)


def plot_joints(run: RunData, out: Path) -> Figure:
    s = run.series

    def draw(ax, j):
        if "q_desired" in s:
            t, qd = s["q_desired"]
            ax.plot(t, qd[:, j], color=_PLAN, lw=1.1, ls="--", label="drive setpoint q_d")
        t, q = s["q"]
        ax.plot(t, q[:, j], color=_TRUTH, lw=1.0, label="actual q")

    return _per_joint(run, out, "joints.png", draw, "angle (rad)", "Joint tracking")


def plot_torques(run: RunData, out: Path) -> Figure:
    s = run.series
    limit = run.torque_limit_nm

    def draw(ax, j):
        if "torque_desired" in s:
            t, u = s["torque_desired"]
            ax.plot(t, u[:, j], color=_PLAN, lw=0.9, label="QP u*")
        if "torque_actual" in s:
            t, u = s["torque_actual"]
            ax.plot(t, u[:, j], color=_TRUTH, lw=0.7, alpha=0.8, label="drive (actual)")
        ax.axhline(limit[j], color=_BOUND, lw=1.0, ls="--", label="± limit")
        ax.axhline(-limit[j], color=_BOUND, lw=1.0, ls="--")
        ax.set_ylim(-1.15 * limit[j], 1.15 * limit[j])

    return _per_joint(run, out, "torques.png", draw, "torque (N·m)", "Joint torques")


_GRF_AXES = (("Fx", "N"), ("Fz", "N"), ("τy", "N·m"))


def plot_grf(run: RunData, out: Path) -> Figure:
    plt = _pyplot()
    fig, axes = plt.subplots(3, 2, figsize=(12, 7.5), sharex=True, layout="constrained")
    est = run.series.get("grf_estimate")
    for side in (0, 1):
        for k, (comp, unit) in enumerate(_GRF_AXES):
            ax = axes[k, side]
            col = 3 * side + k
            if run.plant is not None:
                ax.plot(run.plant["t"], run.plant["grf"][:, col], color=_TRUTH, lw=1.0, label="plant")
            if est is not None:
                ax.plot(est[0], est[1][:, col], color=_ESTIMATE, lw=0.7, alpha=0.8, label="loop estimate")
            _shade(ax, run, legend=(k == 0 and side == 0))
            ax.set_title(f"{('left', 'right')[side]} foot {comp}")
            ax.set_ylabel(f"{comp} ({unit})")
            if k == 2:
                ax.set_xlabel("time (s)")
            if comp == "Fz" and run.plant is not None:
                ax.set_ylim(-20, 1.3 * max(1.0, float(np.nanmax(run.plant["grf"][:, [1, 4]]))))
    axes[0, 0].legend(loc="best", fontsize=7)
    fig.suptitle(f"Ground reaction forces — {run.title()}", fontsize=9)
    return _finish(fig, out / "grf.png", list(axes.ravel()))


def plot_com(run: RunData, out: Path) -> Figure:
    plt = _pyplot()
    fig, (ax, ax_err) = plt.subplots(2, 1, figsize=(10, 6), sharex=True, layout="constrained", height_ratios=(2, 1))
    _com_axes(ax, run)
    err = com_tracking_error(run)
    if err is not None:
        ax_err.plot(err[0], err[1] * 1e3, color=_BOUND, lw=1.0, label="actual − planned")
    _shade(ax_err, run)
    ax_err.axhline(0.0, color="k", lw=0.5)
    ax_err.set_title("COM tracking error")
    ax_err.set_xlabel("time (s)")
    ax_err.set_ylabel("error (mm)")
    fig.suptitle(run.title(), fontsize=9)
    return _finish(fig, out / "com.png", [ax, ax_err])


def com_tracking_error(run: RunData) -> tuple[np.ndarray, np.ndarray] | None:
    """Actual COM x (the plant's, else the estimate) minus the plan's first sample, at the sample's time."""
    if "com_planned" not in run.series:
        return None
    t, x = run.series["com_planned"]
    t_plan = t + run.mpc_dt_s
    if run.plant is not None:
        ta, xa = run.plant["t"], run.plant["com"][:, 0]
    elif run.com_estimate is not None:
        ta, xa = run.com_estimate
    else:
        return None
    ok = np.isfinite(x) & (t_plan <= ta[-1])
    return t_plan[ok], np.interp(t_plan[ok], ta, xa) - x[ok]


def plot_overview(run: RunData, out: Path) -> Figure:
    plt = _pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(12, 6.5), sharex=True, layout="constrained")
    _zmp_axes(axes[0, 0], run)
    _com_axes(axes[0, 1], run)
    ax = axes[1, 0]
    if run.plant is not None:
        ax.plot(run.plant["t"], run.plant["grf"][:, 1], color=_TRUTH, lw=1.0, label="left Fz (plant)")
        ax.plot(run.plant["t"], run.plant["grf"][:, 4], color="#2ca02c", lw=1.0, label="right Fz (plant)")
    est = run.series.get("grf_estimate")
    if est is not None and run.plant is None:
        ax.plot(est[0], est[1][:, 1], color=_TRUTH, lw=1.0, label="left Fz (estimate)")
        ax.plot(est[0], est[1][:, 4], color="#2ca02c", lw=1.0, label="right Fz (estimate)")
    _shade(ax, run, legend=True)
    ax.set_title("Normal force per foot")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("Fz (N)")
    ax.legend(loc="upper left", fontsize=7, ncol=2)
    ax = axes[1, 1]
    t, q = run.series["q"]
    qd = run.series.get("q_desired")
    for j, colour in ((1, _TRUTH), (4, "#2ca02c")):
        name = run.joint_names[j].replace("_", " ")
        if qd is not None:
            ax.plot(qd[0], qd[1][:, j], color=colour, lw=1.0, ls="--", label=f"{name} q_d")
        ax.plot(t, q[:, j], color=colour, lw=1.0, label=f"{name} q")
    _shade(ax, run)
    ax.set_title("Knee tracking")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("angle (rad)")
    ax.legend(loc="upper left", fontsize=7, ncol=2)
    fig.suptitle(run.title(), fontsize=9)
    return _finish(fig, out / "overview.png", list(axes.ravel()))


PLOTS = (plot_zmp, plot_joints, plot_torques, plot_grf, plot_com, plot_overview)


def plot_run(run: RunData, out: Path | str) -> list[Figure]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return [plot(run, out) for plot in PLOTS]
