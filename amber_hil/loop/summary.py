"""The run's JSON summary and the final table printed after a run.

`RunSummary` is filled by the loop as the run goes (counters, extremes) and turned into a plain
dict at the end: every key of the issue is always present (null when a quantity does not apply, e.g.
the QP of a `hold` run), so a script reading summaries never has to guess.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from amber_hil.loop.timing import LatencyHistogram, LoopTiming
from amber_hil.loop.verdict import StepCount, Verdict, verdict

# Why a run ended. "duration" (the --duration cap came before the requested steps) and "operator"
# (a stop command over ops) are this project's additions to the list; only "completed" is a
# success.
STOPPED_BY = ("completed", "fall", "fault", "estop", "signal", "duration", "operator")

REQUIRED_KEYS = (
    "controller",
    "bus",
    "mode",
    "rate_hz",
    "steps_requested",
    "steps_completed",
    "steps_seen",
    "steps_planned",
    "verdict",
    "sim_time_s",
    "wall_time_s",
    "fell",
    "fall_reason",
    "stopped_by",
    "faults",
    "qp",
    "loop",
    "zmp_margin_min_m",
    "torque_max_nm",
    "torque_limit_nm",
    "can",
    "disturbances",
    "rrd",
)
QP_KEYS = ("solves", "failures", "fallbacks", "solve_us_p50", "solve_us_p99")
LOOP_KEYS = ("cycle_us_p50", "cycle_us_p99", "overruns", "late_feedback")
CAN_KEYS = (
    "frames_tx",
    "frames_rx",
    "unknown",
    "bad_length",
    "lost",
    "load_pct",
    # the master's checks of what it received (drivers.actuator_bus): frames not used, intruders, EMCYs
    "duplicate",
    "bad_statusword",
    "position_jump",
    "foreign_nmt",
    "foreign_sync",
    "foreign_command",
    "emcy",
)


@dataclass(frozen=True)
class Fault:
    time: float  # controller time, s
    source: str  # e.g. "drive left_knee", "feedback", "qp", "limits", "estimator", "ops", "loop"
    reason: str


@dataclass
class RunSummary:
    controller: str
    bus: str
    mode: str
    rate_hz: float
    steps_requested: int
    torque_limit_nm: float
    bus_reason: str = ""
    seed: int | None = None
    terminal_constraints: bool | None = None
    duration_s: float | None = None
    disturbances: dict[str, Any] = field(default_factory=dict)
    rrd: str | None = None
    steps_completed: int = 0  # min(steps_seen, steps_planned)
    steps_seen: int = 0  # swing-foot landings the loop's contact estimate saw (capped at steps_requested)
    steps_planned: int = 0  # steps the gait schedule passed (the clock's count)
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    fell: bool = False
    fall_reason: str | None = None
    fall_time_s: float | None = None
    stopped_by: str | None = None
    faults: list[Fault] = field(default_factory=list)
    # Every tick's QP that gave a torque: the primary solved (qp_counters.solves) plus those solved only
    # by the ZMP-slack problem (qp_counters.relaxations, also given here as qp.relaxed).
    qp_solves: int = 0
    qp_relaxed: int = 0
    qp_failures: int = 0
    qp_fallbacks: int = 0
    qp_time: LatencyHistogram = field(default_factory=lambda: LatencyHistogram(bin_us=2.0, max_us=50_000.0))
    timing: LoopTiming = field(default_factory=LoopTiming)
    zmp_margin_min_m: float = math.inf
    torque_max_nm: float = 0.0
    can: dict[str, Any] = field(default_factory=dict)
    modes: list[dict[str, Any]] = field(default_factory=list)
    realtime_note: str = ""
    plant: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def record_torque(self, abs_max: float) -> None:
        if abs_max > self.torque_max_nm:
            self.torque_max_nm = abs_max

    def record_zmp_margin(self, margin_m: float) -> None:
        if margin_m < self.zmp_margin_min_m:
            self.zmp_margin_min_m = margin_m

    def add_fault(self, time: float, source: str, reason: str) -> None:
        self.faults.append(Fault(time, source, reason))

    def note(self, key: str, value: object) -> None:
        """A named result of a part of the run (the drives' lifecycle: `drivers.seams.LifecycleRecord`)."""
        self.extra[key] = value

    @property
    def verdict(self) -> Verdict:
        return verdict(
            stopped_by=self.stopped_by,
            fell=self.fell,
            fall_reason=self.fall_reason,
            faults=[f"{f.source}: {f.reason}" for f in self.faults],
            steps=StepCount(self.steps_requested, self.steps_seen, self.steps_planned),
        )

    @property
    def ok(self) -> bool:
        return self.verdict.ok

    def as_dict(self) -> dict[str, Any]:
        t = self.timing
        qp_ran = self.qp_solves > 0
        v = self.verdict
        return {
            "controller": self.controller,
            "bus": self.bus,
            "bus_reason": self.bus_reason,
            "mode": self.mode,
            "rate_hz": self.rate_hz,
            "seed": self.seed,
            "terminal_constraints": self.terminal_constraints,
            "duration_s": self.duration_s,
            "steps_requested": self.steps_requested,
            "steps_completed": self.steps_completed,
            "steps_seen": self.steps_seen,
            "steps_planned": self.steps_planned,
            "sim_time_s": round(self.sim_time_s, 6),
            "wall_time_s": round(self.wall_time_s, 3),
            "realtime_factor": round(self.sim_time_s / self.wall_time_s, 3) if self.wall_time_s > 0 else None,
            "fell": self.fell,
            "fall_reason": self.fall_reason,
            "fall_time_s": self.fall_time_s,
            "stopped_by": self.stopped_by,
            "ok": v.ok,
            "verdict": v.reason,
            "faults": [{"time": round(f.time, 6), "source": f.source, "reason": f.reason} for f in self.faults],
            "qp": {
                "solves": self.qp_solves,
                "relaxed": self.qp_relaxed,
                "failures": self.qp_failures,
                "fallbacks": self.qp_fallbacks,
                "solve_us_p50": self.qp_time.percentile(50) if qp_ran else None,
                "solve_us_p99": self.qp_time.percentile(99) if qp_ran else None,
            },
            "loop": t.as_dict(),
            "zmp_margin_min_m": None if math.isinf(self.zmp_margin_min_m) else round(self.zmp_margin_min_m, 5),
            "torque_max_nm": round(self.torque_max_nm, 4),
            "torque_limit_nm": self.torque_limit_nm,
            "can": {k: self.can.get(k) for k in CAN_KEYS} | {k: v for k, v in self.can.items() if k not in CAN_KEYS},
            "disturbances": self.disturbances,
            "rrd": self.rrd,
            "modes": self.modes,
            "realtime": self.realtime_note,
            "plant": self.plant,
            **self.extra,
        }


def write_summary(path: Path | str, summary: dict[str, Any]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary, indent=2, sort_keys=False) + "\n")


def _fmt(value: Any) -> str:
    """A plain value in words: no Python reprs (None is '-', containers are spelled out)."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, dict):
        return ", ".join(f"{k} {_fmt(v)}" for k, v in value.items()) or "-"
    if isinstance(value, (list, tuple)):
        return ", ".join(_fmt(v) for v in value) or "-"
    return str(value)


def _us(value: float | None) -> str:
    """A duration given in µs, in µs below a millisecond and in ms above."""
    if value is None:
        return "-"
    return f"{value:.0f} µs" if value < 1000 else f"{value / 1000:.2f} ms"


def _seconds(value: float | None) -> str:
    if value is None:
        return "-"
    if value < 60:
        return f"{value:.2f} s"
    minutes, seconds = divmod(value, 60)
    return f"{int(minutes)} min {seconds:04.1f} s"


def _percent_per_channel(loads: Any) -> str:
    if isinstance(loads, dict):
        return ", ".join(f"{name} {pct:.1f} %" for name, pct in loads.items()) or "-"
    return "-" if loads is None else f"{loads:.1f} %"


def _stopped_text(stopped_by: str | None) -> str:
    if stopped_by is None:
        return "not finished"
    return "completed" if stopped_by == "completed" else f"stopped by {stopped_by}"


def _quick_stop_text(s: dict[str, Any]) -> str:
    """The safe stop's outcome at the drives: confirmed by all, or which were not and what they last said."""
    drives = s.get("quick_stop_drives") or {}
    if drives and all("never started" in state for state in drives.values()):
        return "not needed: NMT start never sent (drives pre-operational, no torque)"
    if s.get("quick_stop_confirmed"):
        return f"confirmed by all {len(drives)} drives" if drives else "confirmed"
    if not drives:
        return "NOT confirmed (the bus failed)" if "quick_stop_confirmed" in s else "-"
    bad = [f"{j} {state.split()[-1]}" for j, state in drives.items() if not state.startswith("confirmed")]
    nmt = s.get("nmt_stop_sent") or {}
    return f"NOT confirmed by {', '.join(bad)}" + (
        "; NMT stop sent to node(s) " + ", ".join(str(v) for v in sorted(set(nmt.values()))) if nmt else ""
    )


def _setup_text(s: dict[str, Any]) -> str:
    """The drives' SDO set-up at start: how many, how long, or why the start was refused."""
    setup = s.get("drive_setup")
    if not setup:
        return "-"
    if "refused" in setup:
        return "REFUSED (see faults)"
    return (
        f"{len(setup['drives'])} drive(s), {setup['sdo_transfers']} SDO transfers read back, "
        f"{setup['wall_s'] * 1e3:.0f} ms"
    )


def _moves_text(s: dict[str, Any]) -> str:
    """What the Ruckig moves did: each move's kind and duration, and a controlled stop's hold."""
    r = s.get("ruckig") or {}
    moves = [f"{m['kind'].replace('_', '-')} {m['duration_s']:.3f} s" for m in r.get("moves", ())]
    c = s.get("controlled_stop")
    if c and c.get("held_s") is not None:
        moves.append(f"crouch held {c['held_s']:.2f} s (drives enabled)")
    return ", ".join(moves) or "-"


def _filter_text(s: dict[str, Any]) -> str:
    f = (s.get("ruckig") or {}).get("filter")
    if not f:
        return "-"
    clips = sum((f.get("velocity_clips") or {}).values())
    return (
        f"{_fmt(f['replanned'])} / {_fmt(f['updates'])} ticks re-planned, {_fmt(f['failures'])} rate-limited, "
        f"{_fmt(clips)} velocity clips"
    )


def format_table(s: dict[str, Any]) -> str:
    """The human-readable end-of-run table (the JSON has everything; this has what one looks at).

    Two aligned columns, values in words and units (s, µs / ms, N·m, %): nothing of Python's own
    notation (no dicts, None or True)."""
    qp, lp, can = s["qp"], s["loop"], s["can"]
    rtf = s.get("realtime_factor")
    fell = "no" if not s["fell"] else "yes" + (f": {s['fall_reason']}" if s["fall_reason"] else "")
    rows = [
        ("result", f"{'OK' if s['ok'] else 'FAILED'} ({s.get('verdict') or _stopped_text(s['stopped_by'])})"),
        ("controller / bus / mode", f"{s['controller']} / {s['bus']} / {s['mode']} at {_fmt(s['rate_hz'])} Hz"),
        (
            "steps requested / seen / planned",
            f"{s['steps_requested']} / {s.get('steps_seen', '-')} / {s.get('steps_planned', '-')}",
        ),
        (
            "sim time / wall time",
            f"{_seconds(s['sim_time_s'])} / {_seconds(s['wall_time_s'])}"
            + ("" if rtf is None else f" (real-time factor {rtf:.2f})"),
        ),
        ("fell", fell),
        ("quick stop", _quick_stop_text(s)),
        ("drive set-up", _setup_text(s)),
        ("faults", "; ".join(f"{f['time']:.3f} s {f['source']}: {f['reason']}" for f in s["faults"]) or "none"),
        (
            "qp solves / failures / fallbacks",
            f"{_fmt(qp['solves'])} / {_fmt(qp['failures'])} / {_fmt(qp['fallbacks'])}",
        ),
        ("qp solve p50 / p99", f"{_us(qp['solve_us_p50'])} / {_us(qp['solve_us_p99'])}"),
        ("cycle p50 / p99", f"{_us(lp['cycle_us_p50'])} / {_us(lp['cycle_us_p99'])}"),
        ("overruns / late feedback", f"{_fmt(lp['overruns'])} / {_fmt(lp['late_feedback'])}"),
        ("zmp margin min", "-" if s["zmp_margin_min_m"] is None else f"{s['zmp_margin_min_m'] * 1000:.1f} mm"),
        ("torque max / limit", f"{_fmt(s['torque_max_nm'])} / {_fmt(s['torque_limit_nm'])} N·m"),
        ("ruckig moves", _moves_text(s)),
        ("ruckig filter", _filter_text(s)),
        ("can frames tx / rx / lost", f"{_fmt(can['frames_tx'])} / {_fmt(can['frames_rx'])} / {_fmt(can['lost'])}"),
        ("can unknown / bad length", f"{_fmt(can['unknown'])} / {_fmt(can['bad_length'])}"),
        (
            "can duplicate / late / used late",
            f"{_fmt(can.get('duplicate'))} / {_fmt(can.get('late'))} / {_fmt(can.get('late_samples'))}",
        ),
        (
            "can bad statusword / position jump",
            f"{_fmt(can.get('bad_statusword'))} / {_fmt(can.get('position_jump'))}",
        ),
        (
            "can foreign nmt / sync / command",
            f"{_fmt(can.get('foreign_nmt'))} / {_fmt(can.get('foreign_sync'))} / {_fmt(can.get('foreign_command'))}",
        ),
        ("can emcy", _fmt(can.get("emcy"))),
        ("can load (layout, worst case)", _percent_per_channel(can["load_pct"])),
        ("recording", _recording_text(s["rrd"])),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k.ljust(width)}  {v}" for k, v in rows)


def _recording_text(rrd: str | None) -> str:
    return "-" if rrd is None else f"{rrd}  (open: rerun {rrd}/*.rrd)"
