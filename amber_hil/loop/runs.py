"""The default output folder runs/: one entry per run, named `<YYYYmmdd-HHMMSS>-<controller>-<pid>`,
the newest N kept.

Before a run that records into runs/ (no --rrd given) the oldest runs are removed so that, with the
new one, `--keep-runs` (default 20) remain; the run says which it removed. Only entries named like a
run are ever touched (a run's recording folder, or a single .rrd of an older version), so files of
one's own in runs/ stay. A run whose process is still alive (another `sim` recording in the same
folder) is never removed, and a run another process removes at the same moment is no error.
"""

from __future__ import annotations

import os
import re
import shutil
from datetime import datetime
from pathlib import Path

RUN_NAME = re.compile(r"^\d{8}-\d{6}-[A-Za-z0-9_]+-\d+(-\d+)?(\.rrd)?$")


def run_name(controller: str, pid: int, now: datetime | None = None) -> str:
    return f"{(now or datetime.now()).strftime('%Y%m%d-%H%M%S')}-{controller}-{pid}"


def new_run_folder(folder: Path, controller: str, pid: int, now: datetime | None = None) -> Path:
    """A run folder name not yet taken: a second run of one process in the same second gets `-2`, ..."""
    base = run_name(controller, pid, now)
    path, n = folder / base, 1
    while path.exists():
        n += 1
        path = folder / f"{base}-{n}"
    return path


def runs_in(folder: Path) -> list[Path]:
    """The runs in a folder, oldest first (the name starts with its start time)."""
    if not folder.is_dir():
        return []
    runs = [p for p in folder.iterdir() if RUN_NAME.match(p.name)]
    return sorted(runs, key=lambda p: (p.name[:15], p.stat().st_mtime, len(p.name), p.name))


def _in_progress(run: Path) -> bool:
    """True when the run's process (the pid in its name) is alive and is not this process."""
    pid = int(run.name.removesuffix(".rrd").split("-")[3])
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _gone_already(function, path, exc_info) -> None:
    if not issubclass(exc_info[0], FileNotFoundError):
        raise exc_info[1]


def prune_runs(folder: Path, keep: int) -> list[Path]:
    """Remove the oldest runs so that at most `keep` remain; returns what was removed, oldest first.

    Runs still being written by another live process are skipped (they count towards `keep`)."""
    runs = runs_in(folder)
    doomed = [p for p in runs[: max(len(runs) - keep, 0)] if not _in_progress(p)]
    for p in doomed:
        if p.is_dir():
            shutil.rmtree(p, onerror=_gone_already)
        else:
            p.unlink(missing_ok=True)
    return doomed
