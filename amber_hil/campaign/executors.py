"""Where the walks run: worker processes on this machine, or the workers of a Dask cluster.

Both are a `concurrent.futures.Executor` (Dask's `Client.get_executor()` is one), so the campaign's
scheduler is the same code for both and a case runs unchanged on either: `runner.walk(job)` with a
picklable `Job`. Processes, not threads: a walk is a Python loop, plant and controller holding the
GIL, so one walk per core. Worker processes are spawned (not forked): a fresh interpreter per worker
never inherits a lock or thread of the parent.

Why Dask distributed and not Ray: a walk is a plain function call on plain data, which is exactly
Dask's `submit`; `distributed` is a pure-Python wheel (Ray brings a 60 MB+ binary with its own
object store, dashboard and raylet services), a cluster is `dask scheduler` plus `dask worker ADDRESS`
on each machine, and its futures are `concurrent.futures` ones, so local and cluster runs share the
scheduler code. Ray's strengths (actors, a shared object store for large arrays, GPU scheduling)
are not used by independent walks that return a dozen numbers.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


class ClusterError(RuntimeError):
    """The cluster cannot be reached, or its workers cannot run the campaign; the message says why."""


@dataclass
class Pool:
    """An executor and what to say about it; `close()` shuts it down (and disconnects from a cluster)."""

    executor: cf.Executor
    description: str
    workers: int
    _close: Callable[[], None]

    def close(self) -> None:
        self._close()


def default_jobs() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def local_pool(jobs: int | None = None) -> Pool:
    n = jobs or default_jobs()
    if n < 1:
        raise ValueError(f"--jobs must be >= 1, got {n}")
    executor = cf.ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"))
    return Pool(executor, f"{n} local worker process(es)", n, lambda: executor.shutdown(wait=True, cancel_futures=True))


def _worker_versions() -> dict[str, Any]:
    """Runs on each Dask worker: can it run a walk, and which version would it run?"""
    from importlib.metadata import version

    import amber_hil.campaign.runner  # noqa: F401  (importable: the case code is there)

    return {"amber_hil": version("amber-hil")}


def cluster_pool(address: str, timeout_s: float = 10.0) -> Pool:
    """An executor on the Dask cluster whose scheduler is at `address` (tcp://HOST:PORT)."""
    try:
        from distributed import Client
    except ImportError:
        raise ClusterError(
            "--cluster needs Dask distributed: pip install 'amber-hil[cluster]' (or pip install distributed)"
        ) from None
    if "://" not in address and ":" not in address:
        raise ClusterError(f"--cluster takes the scheduler's address, tcp://HOST:PORT or HOST:PORT, got {address!r}")
    try:
        client = Client(address, timeout=timeout_s)
    except (OSError, TimeoutError) as exc:
        raise ClusterError(f"--cluster {address}: no Dask scheduler answered within {timeout_s:g} s ({exc})") from None
    try:
        versions = client.run(_worker_versions)
    except Exception as exc:  # a worker without amber-hil fails the import: say which and what to do
        client.close()
        raise ClusterError(
            f"--cluster {address}: a worker cannot import amber_hil.campaign ({type(exc).__name__}: {exc}); "
            "install amber-hil in every worker's environment"
        ) from None
    if not versions:
        client.close()
        raise ClusterError(f"--cluster {address}: the scheduler has no workers (start `dask worker {address}`)")
    threads = sum(client.nthreads().values())
    executor = client.get_executor(pure=False)  # every walk runs, even two identical ones (a re-run)

    def close() -> None:
        client.close()

    return Pool(
        executor,
        f"Dask cluster {address}: {len(versions)} worker(s), {threads} thread(s)",
        threads,
        close,
    )
