"""The paper's comparisons (Chao et al. 2016, §IV, Figs. 3-5) on one walk, measured: `amber-hil paper`.

Runs of the same gait (TABLE I) in the in-process lockstep loop (`amber_hil.closed_loop`): the
unified QP (22) and the sequential baseline (MPC-QP, then CLF-QP), each with and without the MPC's
terminal equalities (17-18), and the unified QP with the post-impact COM velocity fed back. From each
run's per-tick trace, over the walk and up to a fall: chattering of ū (N·m/s, N/s, RMS per-tick
torque change in N·m), ZMP and COM tracking errors (m), the minimum ZMP margin (m), QP failures,
fallbacks, max |u|, steps landed, fall. `claims(results)` states per claim of §IV whether it
reproduces, with the numbers. The measures and claims in full: docs/paper.md, "The reproduction of
§IV".
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from amber_hil.sim_plant.trace import zmp_from_forces

VARIANTS = (
    ("unified", True),
    ("unified", False),
    ("sequential", True),
    ("sequential", False),
)
# §IV's third adjustment, checked on its own: the unified QP (no terminal constraints) with the
# post-impact COM velocity fed back to the planner as measured.
IMPACT_FED_BACK = "unified, post-impact COM velocity fed back"
IMPACT_CHANGES = {"post_impact_com_velocity_zeroing": False}
# Two runs "are similar" (§IV: "the derived joint angle trajectories and ZMP patterns are similar")
# when their ZMP differs by less than this RMS over the walk, and their joint angles likewise.
SIMILAR_ZMP_M = 0.01
SIMILAR_JOINTS_RAD = 0.05
# "Chatters more": a measure larger by at least this factor.
CHATTER_FACTOR = 1.10


def label(controller: str, terminal: bool) -> str:
    return f"{controller}, {'with' if terminal else 'without'} terminal constraints"


@dataclass
class Metrics:
    controller: str
    terminal_constraints: bool
    steps_commanded: int
    steps_landed: int
    fell: bool
    fall_time_s: float | None
    fall_reason: str | None
    duration_s: float
    torque_tv_nm_per_s: float
    force_tv_per_s: float
    plant_grf_tv_per_s: float
    torque_step_rms_nm: float
    zmp_tracking_rms_m: float
    com_tracking_rms_m: float
    zmp_margin_min_m: float
    qp_failures: int
    qp_fallbacks: int
    qp_relaxations: int
    torque_max_nm: float
    torque_limit_nm: float
    wall_s: float
    counters: dict[str, int] = field(default_factory=dict)

    @property
    def label(self) -> str:
        return label(self.controller, self.terminal_constraints)


@dataclass
class Run:
    metrics: Metrics
    trace: dict[str, np.ndarray]
    mpc_dt_s: float


def _tv_per_s(x: np.ndarray, duration: float) -> float:
    if len(x) < 2 or duration <= 0:
        return math.nan
    return float(np.abs(np.diff(x, axis=0)).sum() / duration)


def _rms_lagged(t: np.ndarray, plan: np.ndarray, dt: float, t_actual: np.ndarray, actual: np.ndarray) -> float:
    """RMS of actual(t + dt) − plan(t) over the ticks whose t + dt lies in the run and both are finite."""
    tp = t + dt
    ok = np.isfinite(plan) & (tp <= t_actual[-1])
    good = np.isfinite(actual)
    if not ok.any() or not good.any():
        return math.nan
    a = np.interp(tp[ok], t_actual[good], actual[good])
    return float(np.sqrt(np.mean((a - plan[ok]) ** 2)))


def measure(result, mpc_dt_s: float, wall_s: float, terminal: bool) -> Metrics:
    """The §IV measures of one `closed_loop.WalkResult` run with trace=True."""
    tr = result.trace
    t = tr["t"]
    walking = np.isfinite(tr["com_plan0"])  # ticks with a plan: the walk (the settle included)
    idx = np.flatnonzero(walking)
    sl = slice(idx[0], idx[-1] + 1) if len(idx) else slice(0, 0)
    duration = float(t[sl][-1] - t[sl][0]) if len(idx) > 1 else 0.0
    u = tr["torque"][sl]
    du = np.diff(u, axis=0)
    zmp_plant = zmp_from_forces(tr["plant_grf"], tr["plant_sole_x"])
    c = result.counters
    return Metrics(
        controller=result.controller,
        terminal_constraints=terminal,
        steps_commanded=result.steps_commanded,
        steps_landed=result.steps_landed,
        fell=result.fell,
        fall_time_s=result.fall_time_s,
        fall_reason=result.fall_reason,
        duration_s=float(result.duration_s),
        torque_tv_nm_per_s=_tv_per_s(u, duration),
        force_tv_per_s=_tv_per_s(tr["force_qp"][sl], duration),
        plant_grf_tv_per_s=_tv_per_s(tr["plant_grf"][sl], duration),
        torque_step_rms_nm=float(np.sqrt(np.mean(du**2))) if len(du) else math.nan,
        zmp_tracking_rms_m=_rms_lagged(t[sl], tr["zmp_plan0"][sl], mpc_dt_s, tr["plant_t"], zmp_plant),
        com_tracking_rms_m=_rms_lagged(t[sl], tr["com_plan0"][sl], mpc_dt_s, tr["plant_t"], tr["plant_com"][:, 0]),
        zmp_margin_min_m=float(result.min_zmp_margin_m),
        qp_failures=int(c.get("failures", 0)) + int(c.get("mpc_failures", 0)),
        qp_fallbacks=int(c.get("fallbacks", 0)),
        qp_relaxations=int(c.get("relaxations", 0)),
        torque_max_nm=float(result.max_abs_torque_nm),
        torque_limit_nm=float(result.torque_limit_nm),
        wall_s=wall_s,
        counters=dict(c),
    )


def run_variant(
    controller: str,
    terminal: bool,
    steps: int,
    plant: str,
    config_path: Path | None,
    qp_changes: dict[str, Any] | None = None,
) -> Run:
    """One walk; `qp_changes` replace fields of the robot file's [controller] table for this run."""
    from amber_hil.closed_loop import walk
    from amber_hil.config import load_app_config

    app = load_app_config(config_path, terminal_constraints=terminal)
    if qp_changes:
        app = app.with_tables(controller=app.file.controller.updated(**qp_changes))
    t0 = time.perf_counter()
    result = walk(controller, steps=steps, config=app.controller_config(), plant=plant, robot=app.robot, trace=True)
    wall = time.perf_counter() - t0
    dt = float(app.file.mpc.dt)
    return Run(measure(result, dt, wall, terminal), result.trace, dt)


def _similarity(a: Run, b: Run) -> tuple[float, float]:
    """RMS difference of the plant's ZMP and of the joint angles of two runs over their common time."""
    n = min(len(a.trace["t"]), len(b.trace["t"]))
    za = zmp_from_forces(a.trace["plant_grf"][:n], a.trace["plant_sole_x"][:n])
    zb = zmp_from_forces(b.trace["plant_grf"][:n], b.trace["plant_sole_x"][:n])
    ok = np.isfinite(za) & np.isfinite(zb)
    zmp = float(np.sqrt(np.mean((za[ok] - zb[ok]) ** 2))) if ok.any() else math.nan
    qa, qb = a.trace["q"][:n, 3:], b.trace["q"][:n, 3:]
    joints = float(np.sqrt(np.mean((qa - qb) ** 2)))
    return zmp, joints


def _walked(m: Metrics) -> bool:
    return not m.fell and m.steps_landed >= m.steps_commanded


def _ratio(a: float, b: float) -> float:
    if b > 0:
        return a / b
    return math.inf if a > 0 else math.nan


def claims(runs: dict[str, Run]) -> list[dict[str, Any]]:
    """Each claim of §IV: what it says, what was measured, and whether it reproduces."""
    out = []
    with_tc, without = runs[label("unified", True)], runs[label("unified", False)]
    a, b = with_tc.metrics, without.metrics
    ratios = {
        "torque total variation": _ratio(a.torque_tv_nm_per_s, b.torque_tv_nm_per_s),
        "QP force total variation": _ratio(a.force_tv_per_s, b.force_tv_per_s),
        "per-tick torque change RMS": _ratio(a.torque_step_rms_nm, b.torque_step_rms_nm),
    }
    more = all(r >= CHATTER_FACTOR for r in ratios.values())
    out.append(
        {
            "claim": "Terminal constraints on the COM over-constrain the unified QP: the control input loses "
            "continuity and chatters (Figs. 4, 5).",
            "measured": "; ".join(f"{k} with/without = {v:.3f}" for k, v in ratios.items())
            + f"; QP failures {a.qp_failures} vs {b.qp_failures}, fallbacks {a.qp_fallbacks} vs {b.qp_fallbacks}",
            "reproduces": bool(more),
            "rule": f"every chattering measure at least x{CHATTER_FACTOR:g} with terminal constraints",
        }
    )
    zmp, joints = _similarity(with_tc, without)
    similar = zmp < SIMILAR_ZMP_M and joints < SIMILAR_JOINTS_RAD
    out.append(
        {
            "claim": "With and without terminal constraints the joint angle trajectories and ZMP patterns are "
            "similar (Fig. 3).",
            "measured": f"RMS difference of the plant's ZMP {zmp * 1e3:.1f} mm, of the joint angles {joints:.4f} rad",
            "reproduces": bool(similar),
            "rule": f"ZMP RMS difference < {SIMILAR_ZMP_M * 1e3:g} mm and joint RMS difference "
            f"< {SIMILAR_JOINTS_RAD} rad",
        }
    )
    out.append(
        {
            "claim": "The unified QP walks the gait of TABLE I without the terminal constraints (§IV's setting).",
            "measured": f"{b.steps_landed} of {b.steps_commanded} steps landed, "
            + (f"fell at {b.fall_time_s:.2f} s ({b.fall_reason})" if b.fell else "no fall")
            + f", QP failures {b.qp_failures}, min ZMP margin {b.zmp_margin_min_m * 1e3:.1f} mm",
            "reproduces": bool(_walked(b)),
            "rule": "every commanded step landed, no fall",
        }
    )
    s_tc = runs[label("sequential", True)].metrics
    out.append(
        {
            "claim": "The sequential controller (MPC-QP, then CLF-QP) walks with the MPC's terminal constraints, "
            "which were there for the MPC's stability (§IV).",
            "measured": f"{s_tc.steps_landed} of {s_tc.steps_commanded} steps landed, "
            + (f"fell at {s_tc.fall_time_s:.2f} s ({s_tc.fall_reason})" if s_tc.fell else "no fall")
            + f", QP failures {s_tc.qp_failures}",
            "reproduces": bool(_walked(s_tc)),
            "rule": "every commanded step landed, no fall",
        }
    )
    if IMPACT_FED_BACK in runs:
        fed = runs[IMPACT_FED_BACK].metrics
        worse = (fed.fell and not b.fell) or fed.com_tracking_rms_m > 2.0 * b.com_tracking_rms_m
        out.append(
            {
                "claim": "Feeding the post-impact COM velocity back to the planner makes the planned COM diverge; "
                "the planner must see the COM as free of the impact (§IV).",
                "measured": f"fed back: {fed.steps_landed} of {fed.steps_commanded} steps, "
                + (f"fell at {fed.fall_time_s:.2f} s" if fed.fell else "no fall")
                + f", COM tracking RMS {fed.com_tracking_rms_m * 1e3:.2f} mm, QP failures {fed.qp_failures}; "
                f"impact removed: COM tracking RMS {b.com_tracking_rms_m * 1e3:.2f} mm",
                "reproduces": bool(worse),
                "rule": "fed back falls where the default walks, or its COM tracking error is more than twice the "
                "default's",
            }
        )
    return out


_COLUMNS = (
    ("walked", lambda m: f"{m.steps_landed}/{m.steps_commanded}" + (f", fell {m.fall_time_s:.2f} s" if m.fell else "")),
    ("torque TV (N·m/s)", lambda m: f"{m.torque_tv_nm_per_s:.1f}"),
    ("QP force TV (N/s)", lambda m: f"{m.force_tv_per_s:.0f}"),
    ("plant GRF TV (N/s)", lambda m: f"{m.plant_grf_tv_per_s:.0f}"),
    ("Δu per tick RMS (N·m)", lambda m: f"{m.torque_step_rms_nm:.3f}"),
    ("ZMP tracking RMS (mm)", lambda m: f"{m.zmp_tracking_rms_m * 1e3:.1f}"),
    ("min ZMP margin (mm)", lambda m: f"{m.zmp_margin_min_m * 1e3:.1f}"),
    ("COM tracking RMS (mm)", lambda m: f"{m.com_tracking_rms_m * 1e3:.2f}"),
    ("QP failures / fallbacks", lambda m: f"{m.qp_failures} / {m.qp_fallbacks}"),
    ("max torque (N·m)", lambda m: f"{m.torque_max_nm:.1f} / {m.torque_limit_nm:.0f}"),
)


def markdown(runs: dict[str, Run], found: list[dict[str, Any]], setting: str) -> str:
    lines = [f"# The paper's comparisons, measured ({setting})", ""]
    lines.append("| run | " + " | ".join(c for c, _ in _COLUMNS) + " |")
    lines.append("|---|" + "---|" * len(_COLUMNS))
    for name, r in runs.items():
        lines.append(f"| {name} | " + " | ".join(f(r.metrics) for _, f in _COLUMNS) + " |")
    lines += ["", "## The claims of §IV", ""]
    lines.append("| claim | measured | reproduces? |")
    lines.append("|---|---|---|")
    for c in found:
        verdict = "yes" if c["reproduces"] else "**no**"
        lines.append(f"| {c['claim']} | {c['measured']} (rule: {c['rule']}) | {verdict} |")
    lines += [
        "",
        "TV: total variation per second of the walk; Δu: the per-tick change of the six torques; the ZMP "
        "and COM tracking errors compare the plant's ZMP (from its floor forces) and COM with the plan's "
        "first sample at its own time t + ΔT. Figures: fig3_zmp_joints.png, fig4_torques.png, fig5_grf.png.",
        "",
    ]
    return "\n".join(lines)


def _jsonable(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def write_tables(runs: dict[str, Run], found: list[dict[str, Any]], out: Path, setting: dict[str, Any]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    text = ", ".join(f"{k} {v}" for k, v in setting.items())
    (out / "paper.md").write_text(markdown(runs, found, text))
    named = [{"name": name, **asdict(r.metrics)} for name, r in runs.items()]
    data = {"setting": setting, "runs": named, "claims": found}
    (out / "paper.json").write_text(json.dumps(_jsonable(data), indent=2, allow_nan=False) + "\n")
