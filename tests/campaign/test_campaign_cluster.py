"""The same cases, unchanged, on local worker processes and on a Dask cluster (a LocalCluster here):
real lockstep runs over virtual CAN, kept tiny (0.5 s of holding the squat) so the test takes seconds.
"""

from __future__ import annotations

import pytest

from amber_hil.campaign.campaign import run_campaign
from amber_hil.campaign.cases import table
from amber_hil.campaign.executors import ClusterError, cluster_pool, local_pool

CASES = [c for c in table() if c.key in ("nominal", "mass_x1.1")]
HOLD_S = 0.5


def _rows(pool):
    try:
        result = run_campaign(
            CASES, pool.executor, steps=0, controllers=("hold",), duration_s=HOLD_S, say=lambda _: None
        )
    finally:
        pool.close()
    assert not result.errors
    # wall and CPU time differ; NaN (no QP in a hold run, no push) is left out: NaN != NaN
    return {k: {f: v for f, v in r.items() if f not in ("wall_s", "cpu_s") and v == v} for k, r in result.rows.items()}


@pytest.fixture(autouse=True)
def _no_rerun_analytics(monkeypatch, tmp_path):
    monkeypatch.setenv("RERUN_ANALYTICS", "0")
    monkeypatch.chdir(tmp_path)


@pytest.mark.slow
def test_cases_run_the_same_on_local_processes_and_on_a_dask_cluster(tmp_path):
    from distributed import LocalCluster

    local = _rows(local_pool(2))
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        pool = cluster_pool(cluster.scheduler_address)
        assert "1 worker(s)" in pool.description
        remote = _rows(pool)
    assert local == remote  # lockstep with one seed: the same walk wherever it runs
    nominal, heavy = local[("nominal", "hold")], local[("mass_x1.1", "hold")]
    for r in (nominal, heavy):
        assert r["survived"] == 1 and r["fell"] == 0 and r["sim_s"] == pytest.approx(HOLD_S, abs=0.01)
        assert r["cop_margin_min_mm"] > 10.0  # standing flat on both soles
    # the case reached the plant: holding 10 % more mass takes more torque
    assert heavy["torque_max_nm"] > nominal["torque_max_nm"] > 1.0
    assert list(tmp_path.iterdir()) == []  # no recording, no runs/ folder


def test_a_cluster_that_does_not_answer_or_a_bad_address_is_a_clear_error():
    with pytest.raises(ClusterError, match="tcp://HOST:PORT"):
        cluster_pool("localhost")
    with pytest.raises(ClusterError, match="no Dask scheduler answered"):
        cluster_pool("tcp://127.0.0.1:9", timeout_s=1.0)


def test_a_walk_that_stops_advancing_is_ended_by_the_wall_time_watchdog(monkeypatch):
    from amber_hil.campaign import runner

    monkeypatch.setattr(runner, "wall_limit_s", lambda cap_s: 2.0)  # a 30 s hold takes far longer
    r = runner.walk(runner.Job(CASES[0], "hold", 0, 0, 30.0))
    assert r["timed_out"] == 1 and r["survived"] == 0 and r["sim_s"] < 30.0
    assert runner.describe_end(r, 0).startswith("timed out at")
