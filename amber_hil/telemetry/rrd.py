"""Reading a recording back: which entities it holds, and `rerun rrd verify` on it."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from rerun.chunk import RrdReader


def entity_rows(path: Path | str) -> dict[str, int]:
    """Entity path (without the leading '/') -> rows logged to it, over every chunk in the file."""
    rows: dict[str, int] = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        name = str(chunk.entity_path).lstrip("/")
        rows[name] = rows.get(name, 0) + int(chunk.num_rows)
    return rows


def entity_columns(path: Path | str, entity: str) -> dict[str, list]:
    """Every column of one entity's temporal rows, ordered by sim_time; sim_time in integer ns.

    Static rows (no sim_time) are left out. Component columns are lists of per-row lists
    (e.g. "Scalars:scalars", "TextLog:text").
    """
    import pyarrow as pa

    want = "/" + entity.lstrip("/")
    merged: dict[str, list] = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        if str(chunk.entity_path) != want:
            continue
        batch = chunk.to_record_batch()
        if "sim_time" not in batch.schema.names:
            continue
        for name in batch.schema.names:
            if name == "rerun.controls.RowId":
                continue
            column = batch.column(name)
            if name == "sim_time":
                column = column.cast(pa.int64())
            merged.setdefault(name, []).extend(column.to_pylist())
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
        raise FileNotFoundError("the `rerun` CLI is not installed next to this Python nor on PATH (pip install rerun-sdk)")
    return found


def verify(path: Path | str, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    """Run `rerun rrd verify PATH`; returncode 0 means the file is well formed."""
    env = dict(os.environ, RERUN_ANALYTICS="0")
    return subprocess.run(
        [rerun_cli(), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=timeout_s, env=env
    )
