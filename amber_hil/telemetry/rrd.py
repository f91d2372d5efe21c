"""Reading a recording back: its segments, which entities it holds, its blueprint, `rerun rrd verify`.

A recording is a folder of closed segments (`segments`); every function here also takes one .rrd
file. Used by the tests and by anyone scripting over runs/.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from rerun.chunk import RrdReader

from amber_hil.telemetry.segments import segment_files


def recording_files(path: Path | str) -> list[Path]:
    """The .rrd files of a recording: the closed segments of a folder, or the one file given."""
    path = Path(path)
    if path.is_dir():
        return segment_files(path)
    if path.is_file():
        return [path]
    raise FileNotFoundError(f"no recording at {path} (neither a folder of segments nor an .rrd file)")


def entity_rows(path: Path | str) -> dict[str, int]:
    """Entity path (without the leading '/') -> rows logged to it, over every chunk of every segment."""
    rows: dict[str, int] = {}
    for f in recording_files(path):
        for chunk in RrdReader(str(f)).stream().to_chunks():
            name = str(chunk.entity_path).lstrip("/")
            rows[name] = rows.get(name, 0) + int(chunk.num_rows)
    return rows


def temporal_rows(path: Path | str) -> dict[str, int]:
    """Like `entity_rows`, counting only rows on the sim_time timeline (static data left out)."""
    rows: dict[str, int] = {}
    for f in recording_files(path):
        for chunk in RrdReader(str(f)).stream().to_chunks():
            if "sim_time" in chunk.timeline_names:
                name = str(chunk.entity_path).lstrip("/")
                rows[name] = rows.get(name, 0) + int(chunk.num_rows)
    return rows


def component_columns(path: Path | str) -> dict[str, set[str]]:
    """Entity path -> the component columns logged to it (e.g. "Boxes3D:half_sizes"), static included."""
    out: dict[str, set[str]] = {}
    for f in recording_files(path):
        for chunk in RrdReader(str(f)).stream().to_chunks():
            names = {n for n in chunk.to_record_batch().schema.names if ":" in n}
            out.setdefault(str(chunk.entity_path).lstrip("/"), set()).update(names)
    return out


def blueprint_entities(path: Path | str) -> list[set[str]]:
    """Per file, the entity paths of its blueprint store(s) (viewport, containers, views); an empty
    set for a file without a blueprint."""
    out = []
    for f in recording_files(path):
        reader = RrdReader(str(f))
        entities: set[str] = set()
        for store in reader.blueprints():
            for chunk in reader.stream(store=store).to_chunks():
                entities.add(str(chunk.entity_path))
        out.append(entities)
    return out


def entity_columns(path: Path | str, entity: str) -> dict[str, list]:
    """Every column of one entity's temporal rows, ordered by sim_time; sim_time in integer ns.

    Static rows (no sim_time) are left out. Component columns are lists of per-row lists
    (e.g. "Scalars:scalars", "TextLog:text").
    """
    import pyarrow as pa

    want = "/" + entity.lstrip("/")
    merged: dict[str, list] = {}
    for f in recording_files(path):
        for chunk in RrdReader(str(f)).stream().to_chunks():
            if str(chunk.entity_path) != want:
                continue
            batch = chunk.to_record_batch()
            if "sim_time" not in batch.schema.names:
                continue
            n_before = len(merged.get("sim_time", []))
            for name in batch.schema.names:
                if name == "rerun.controls.RowId":
                    continue
                column = batch.column(name)
                if name == "sim_time":
                    column = column.cast(pa.int64())
                # A column this chunk lacks (e.g. "tick" on events) stays aligned with None.
                merged.setdefault(name, [None] * n_before).extend(column.to_pylist())
            n_after = n_before + batch.num_rows
            for values in merged.values():
                values.extend([None] * (n_after - len(values)))
    if not merged:
        return merged
    order = sorted(range(len(merged["sim_time"])), key=merged["sim_time"].__getitem__)
    return {name: [values[i] for i in order] for name, values in merged.items()}


def rerun_cli() -> str:
    """The `rerun` executable next to this Python (the venv's), else the one on PATH."""
    beside = Path(sys.executable).with_name("rerun")
    if beside.exists():
        return str(beside)
    found = shutil.which("rerun")
    if found is None:
        raise FileNotFoundError("the `rerun` CLI is next to neither this Python nor on PATH (pip install rerun-sdk)")
    return found


def verify(path: Path | str, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    """Run `rerun rrd verify` on every file of the recording; returncode 0 means all are well formed."""
    env = dict(os.environ, RERUN_ANALYTICS="0")
    files = [str(f) for f in recording_files(path)]
    if not files:
        return subprocess.CompletedProcess([], 1, "", f"no closed .rrd segment in {path}")
    return subprocess.run(
        [rerun_cli(), "rrd", "verify", *files], capture_output=True, text=True, timeout=timeout_s, env=env
    )
