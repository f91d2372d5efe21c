"""Figs. 3-5 of the paper redrawn from `amber-hil paper`'s runs: the unified QP with (left / top) and
without (right / bottom) the terminal constraints, support domains shaded from the plant's load flags.

- fig3_zmp_joints.png: the plant's ZMP and the plan's against the support bounds; the six joint angles;
- fig4_torques.png: the six joint torques u* against the limit;
- fig5_grf.png: the QP's contact forces (Fx, Fz, τy) of each foot.
`sequential_torques.png` shows the baseline's torques the same way. Each returns a `figures.Figure`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from amber_hil.analysis.figures import DOMAIN_ALPHA, DOMAIN_COLOURS, FIG_DPI, Figure, _pyplot
from amber_hil.analysis.paper import Run
from amber_hil.analysis.run_data import domains
from amber_hil.sim_plant.trace import zmp_from_forces

JOINTS = ("left hip", "left knee", "left ankle", "right hip", "right knee", "right ankle")
_JOINT_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b")


def _shade(ax, run: Run) -> None:
    tr = run.trace
    for t0, t1, kind in domains(tr["plant_t"], tr["plant_loaded"]):
        ax.axvspan(t0, t1, color=DOMAIN_COLOURS[kind], alpha=DOMAIN_ALPHA, lw=0, zorder=0)
    if run.metrics.fell and run.metrics.fall_time_s is not None:
        ax.axvline(run.metrics.fall_time_s, color="k", ls=":", lw=1.2)


def _save(fig, path: Path, axes) -> Figure:
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=FIG_DPI)
    info = tuple((ax.get_title(), len(ax.get_lines())) for ax in axes)
    plt.close(fig)
    return Figure(path, info)


def fig3(runs: tuple[Run, Run], out: Path) -> Figure:
    plt = _pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(13, 7), sharex=True, layout="constrained")
    for row, run in enumerate(runs):
        tr, m = run.trace, run.metrics
        ax = axes[row, 0]
        ax.plot(tr["t"], tr["zmp_bounds"][:, 0], color="#d62728", lw=1.0, label="bounds a, b")
        ax.plot(tr["t"], tr["zmp_bounds"][:, 1], color="#d62728", lw=1.0)
        ax.plot(tr["plant_t"], zmp_from_forces(tr["plant_grf"], tr["plant_sole_x"]), lw=1.0, label="ZMP (plant)")
        ax.plot(tr["t"] + run.mpc_dt_s, tr["zmp_plan0"], ls="--", lw=1.0, label="ZMP (plan, at t + ΔT)")
        ax.set_title(f"ZMP — {m.label}")
        ax.set_ylabel("x (m)")
        b = tr["zmp_bounds"][np.isfinite(tr["zmp_bounds"]).all(axis=1)]
        if len(b):
            ax.set_ylim(b.min() - 0.05, b.max() + 0.05)
        ax.legend(loc="upper left", fontsize=7)
        _shade(ax, run)
        ax = axes[row, 1]
        for j in range(6):
            ax.plot(tr["t"], tr["q"][:, 3 + j], color=_JOINT_COLOURS[j], lw=1.0, label=JOINTS[j])
        ax.set_title(f"joint angles — {m.label}")
        ax.set_ylabel("q (rad)")
        ax.legend(loc="upper left", fontsize=7, ncol=3)
        _shade(ax, run)
    for ax in axes[1]:
        ax.set_xlabel("time (s)")
    fig.suptitle("Fig. 3: ZMP and joint trajectories, unified QP with (top) and without (bottom) terminal constraints")
    return _save(fig, out / "fig3_zmp_joints.png", list(axes.ravel()))


def _torques(runs: tuple[Run, ...], out: Path, name: str, title: str) -> Figure:
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(runs), figsize=(6.5 * len(runs), 4.5), sharey=True, layout="constrained")
    axes = np.atleast_1d(axes)
    for ax, run in zip(axes, runs):
        tr, m = run.trace, run.metrics
        for j in range(6):
            ax.plot(tr["t"], tr["torque"][:, j], color=_JOINT_COLOURS[j], lw=0.8, label=JOINTS[j])
        ax.axhline(m.torque_limit_nm, color="#d62728", ls="--", lw=1.0, label="± limit")
        ax.axhline(-m.torque_limit_nm, color="#d62728", ls="--", lw=1.0)
        ax.set_ylim(-1.15 * m.torque_limit_nm, 1.15 * m.torque_limit_nm)
        ax.set_title(f"{m.label}\nΔu per tick RMS {m.torque_step_rms_nm:.3f} N·m, TV {m.torque_tv_nm_per_s:.0f} N·m/s")
        ax.set_xlabel("time (s)")
        _shade(ax, run)
    axes[0].set_ylabel("u* (N·m)")
    axes[0].legend(loc="lower left", fontsize=7, ncol=4)
    fig.suptitle(title)
    return _save(fig, out / name, list(axes))


def fig4(runs: tuple[Run, Run], out: Path) -> Figure:
    return _torques(runs, out, "fig4_torques.png", "Fig. 4: joint torques, unified QP with (left) and without (right)")


def sequential_torques(runs: tuple[Run, Run], out: Path) -> Figure:
    return _torques(runs, out, "sequential_torques.png", "Sequential baseline: joint torques with / without")


_GRF = (("Fx", "N"), ("Fz", "N"), ("τy", "N·m"))


def fig5(runs: tuple[Run, Run], out: Path) -> Figure:
    plt = _pyplot()
    fig, axes = plt.subplots(3, 2, figsize=(13, 8), sharex=True, layout="constrained")
    for col, run in enumerate(runs):
        tr, m = run.trace, run.metrics
        for k, (comp, unit) in enumerate(_GRF):
            ax = axes[k, col]
            ax.plot(tr["t"], tr["force_qp"][:, k], lw=0.8, label=f"left {comp}")
            ax.plot(tr["t"], tr["force_qp"][:, 3 + k], lw=0.8, label=f"right {comp}")
            ax.set_title(f"{comp} — {m.label}")
            ax.set_ylabel(f"{comp} ({unit})")
            ax.legend(loc="upper left", fontsize=7)
            _shade(ax, run)
        axes[2, col].set_xlabel("time (s)")
    fig.suptitle("Fig. 5: the QP's ground reaction forces, unified QP with (left) and without (right)")
    return _save(fig, out / "fig5_grf.png", list(axes.ravel()))
