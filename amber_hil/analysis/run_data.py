"""A finished run as arrays: the recording's series, the plant's truth and the summary, for figures and metrics.

A run of `amber-hil sim` leaves a recording folder (`runs/NAME/` or `--rrd DIR`) holding the .rrd
segments (telemetry: what the loop measured, estimated and commanded), `summary.json` (the final
table's data) and, from the simulated plant, `plant_trace.npz` (`sim_plant.trace`: the floor's
forces per foot, which feet carry load, the true COM). `load_run(PATH)` takes that folder, or a
summary JSON (its `rrd` names the folder), and returns a `RunData`.

Series are (t, values) pairs: t in s of the loop's `sim_time`, values (n,) or (n, k).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from amber_hil.sim_plant.trace import load_trace
from amber_hil.telemetry.rrd import recording_files

RUN_SUMMARY = "summary.json"
PLANT_TRACE = "plant_trace.npz"

# name in RunData.series -> recorded entity (or per-joint template) and how many columns it has.
_PER_JOINT = {
    "q": "joints/{joint}/q/actual",
    "q_desired": "joints/{joint}/q/desired",
    "torque_desired": "joints/{joint}/torque/desired",
    "torque_actual": "joints/{joint}/torque/actual",
}
_WHOLE = {
    "base_q": "base/q",
    "grf_estimate": None,  # grf/left and grf/right side by side
    "zmp_estimate": "zmp/measured",
    "zmp_planned": "zmp/planned",
    "zmp_bounds": "zmp/bounds",
    "com_planned": "com/planned",
}


class RunDataError(ValueError):
    """The path is not a run (no recording folder, no segments, a summary without a recording)."""


Series = tuple[np.ndarray, np.ndarray]


@dataclass
class RunData:
    name: str
    folder: Path
    joint_names: tuple[str, ...]
    torque_limit_nm: np.ndarray
    series: dict[str, Series]
    summary: dict[str, Any] | None = None
    plant: dict[str, np.ndarray] | None = None  # sim_plant.trace columns + "zmp"; None for a robot run
    com_estimate: Series | None = None  # COM x from the estimated q (the robot model), world
    mpc_dt_s: float = 0.1
    notes: list[str] = field(default_factory=list)

    @property
    def fall_time_s(self) -> float | None:
        return None if not self.summary else self.summary.get("fall_time_s")

    def title(self) -> str:
        s = self.summary or {}
        if not s:
            return self.name
        result = "OK" if s.get("ok") else f"FAILED ({s.get('stopped_by')})"
        return (
            f"{s.get('controller')} controller, {s.get('steps_completed')} of {s.get('steps_requested')} steps, "
            f"{result} — {self.name}"
        )


def read_scalars(folder: Path | str, entities: set[str]) -> dict[str, Series]:
    """The Scalars of each entity over the recording's segments, sorted by sim_time (one pass over the chunks)."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    parts: dict[str, list[Series]] = {e: [] for e in entities}
    for f in recording_files(folder):
        for chunk in RrdReader(str(f)).stream().to_chunks():
            name = str(chunk.entity_path).lstrip("/")
            if name not in parts or "sim_time" not in chunk.timeline_names:
                continue
            batch = chunk.to_record_batch()
            if "Scalars:scalars" not in batch.schema.names:
                continue
            t = batch.column("sim_time").cast(pa.int64()).to_numpy(zero_copy_only=False) * 1e-9
            values = batch.column("Scalars:scalars").flatten().to_numpy(zero_copy_only=False)
            parts[name].append((t, values.reshape(len(t), -1)))
    out: dict[str, Series] = {}
    for name, chunks in parts.items():
        if not chunks:
            continue
        t = np.concatenate([c[0] for c in chunks])
        v = np.concatenate([c[1] for c in chunks])
        order = np.argsort(t, kind="stable")
        v = v[order]
        out[name] = (t[order], v[:, 0] if v.shape[1] == 1 else v)
    return out


def _resolve(path: Path) -> tuple[Path, dict[str, Any] | None]:
    """The recording folder and the summary for a folder or a summary JSON."""
    if path.is_dir():
        summary_file = path / RUN_SUMMARY
        summary = json.loads(summary_file.read_text()) if summary_file.is_file() else None
        return path, summary
    if path.is_file() and path.suffix == ".json":
        try:
            summary = json.loads(path.read_text())
        except ValueError as exc:
            raise RunDataError(f"{path}: not a JSON run summary ({exc})") from None
        if not isinstance(summary, dict) or "rrd" not in summary:
            raise RunDataError(f"{path}: not a run summary of amber-hil sim (no 'rrd' key)")
        if not summary["rrd"]:
            raise RunDataError(f"{path}: the run was not recorded (rrd is null); run it with a recording folder")
        rrd = Path(summary["rrd"])
        for candidate in (rrd, path.parent / rrd, path.parent / rrd.name):
            if candidate.is_dir():
                return candidate, summary
        raise RunDataError(f"{path}: its recording {rrd} is not there (looked from . and from {path.parent})")
    raise RunDataError(
        f"{path}: give a recording folder of amber-hil sim (runs/NAME or --rrd DIR) or its summary .json"
    )


def load_run(path: Path | str) -> RunData:
    from amber_hil.config import load_robot

    folder, summary = _resolve(Path(path))
    if not recording_files(folder):
        raise RunDataError(f"{folder}: holds no closed .rrd segment (is it a recording folder of amber-hil sim?)")
    robot = load_robot()
    joints = tuple(robot.joint_names)
    wanted = {t.format(joint=j) for t in _PER_JOINT.values() for j in joints}
    wanted |= {e for e in _WHOLE.values() if e} | {"grf/left", "grf/right"}
    raw = read_scalars(folder, wanted)
    notes: list[str] = []
    series: dict[str, Series] = {}
    for name, template in _PER_JOINT.items():
        cols = [raw.get(template.format(joint=j)) for j in joints]
        if any(c is None for c in cols):
            notes.append(f"the recording has no {template.format(joint='<joint>')}")
            continue
        n = min(len(c[0]) for c in cols)
        series[name] = (cols[0][0][:n], np.column_stack([c[1][:n] for c in cols]))
    for name, entity in _WHOLE.items():
        if entity is not None and entity in raw:
            series[name] = raw[entity]
    if "grf/left" in raw and "grf/right" in raw:
        n = min(len(raw["grf/left"][0]), len(raw["grf/right"][0]))
        series["grf_estimate"] = (raw["grf/left"][0][:n], np.hstack([raw["grf/left"][1][:n], raw["grf/right"][1][:n]]))
    if "q" not in series:
        raise RunDataError(f"{folder}: the recording has no joint series (joints/*/q/actual); {'; '.join(notes)}")
    com_estimate = None
    if "base_q" in series:
        import pinocchio as pin

        t_b, base = series["base_q"]
        t_q, q = series["q"]
        n = min(len(t_b), len(t_q))
        data = robot.model.createData()
        com = np.empty(n)
        full = np.empty(robot.nq)
        for i in range(n):  # post-processing, not the loop: one pinocchio call per recorded tick
            full[:3], full[3:] = base[i], q[i]
            com[i] = pin.centerOfMass(robot.model, data, full)[0]
        com_estimate = (t_q[:n], com)
    plant = None
    trace = folder / PLANT_TRACE
    if trace.is_file():
        plant = load_trace(trace)
    else:
        notes.append("no plant trace (a robot run, or a recording made before plant traces): no truth, no domains")
    limit = np.asarray(robot.limits.torque_nm, float)
    mpc_dt = float((summary or {}).get("mpc", {}).get("dt_s") or 0.1)
    return RunData(
        name=folder.name,
        folder=folder,
        joint_names=joints,
        torque_limit_nm=limit,
        series=series,
        summary=summary,
        plant=plant,
        com_estimate=com_estimate,
        mpc_dt_s=mpc_dt,
        notes=notes,
    )


def domains(t: np.ndarray, loaded: np.ndarray) -> list[tuple[float, float, str]]:
    """(start, end, kind) intervals of the support domains from per-sample load flags (left, right).

    kind: "DS" both feet loaded, "SS left" / "SS right" the loaded foot, "none" neither (in the air, fallen).
    """
    if len(t) == 0:
        return []
    code = loaded[:, 0].astype(int) + 2 * loaded[:, 1].astype(int)
    names = {0: "none", 1: "SS left", 2: "SS right", 3: "DS"}
    change = np.flatnonzero(np.diff(code)) + 1
    starts = np.concatenate(([0], change))
    ends = np.concatenate((change, [len(t) - 1]))
    return [(float(t[s]), float(t[e]), names[int(code[s])]) for s, e in zip(starts, ends)]
