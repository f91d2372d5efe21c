"""`amber-hil bench`: discovery, errors a user can act on, and a JSON of named numbers."""

import json
import subprocess
import sys

from amber_hil.cli.bench import available


def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "amber_hil.cli", "bench", *args], capture_output=True, text=True, timeout=300
    )


def test_every_benchmark_module_is_discovered():
    assert {"controller", "drivers", "plant", "setpoints", "solvers"} <= set(available())


def test_help_lists_the_benchmarks_and_none_is_broken():
    res = run_cli("--help")
    assert res.returncode == 0, res.stderr
    for name in ("controller", "drivers", "plant", "setpoints", "solvers"):
        assert name in res.stdout
    assert "cannot be imported" not in res.stdout


def test_the_walk_campaigns_run_only_when_named():
    from amber_hil.cli.bench import load

    modules, broken = load(available())
    assert not broken
    on_request = {n for n, m in modules.items() if getattr(m, "ON_REQUEST", False)}
    assert {"robustness", "bridge", "endurance"} <= on_request
    assert not on_request & {"controller", "cycle", "loop", "plant", "setpoints", "solvers"}
    assert "[only when named]" in run_cli("--help").stdout


def test_unknown_benchmark_is_refused_with_the_available_names():
    res = run_cli("no-such-bench")
    assert res.returncode == 2
    assert "unknown or broken benchmark(s) no-such-bench" in res.stderr
    assert "available:" in res.stderr and "setpoints" in res.stderr


def test_a_quick_run_writes_named_numbers_and_the_machine(tmp_path):
    out = tmp_path / "bench.json"
    res = run_cli("setpoints", "--quick", "--json", str(out))
    assert res.returncode == 0, res.stderr
    doc = json.loads(out.read_text())
    text = json.dumps(doc)
    assert "cpu" in text or "machine" in text
    assert "setpoints" in text


def test_bench_loop_times_the_loop_part_of_real_hold_ticks():
    import argparse

    from amber_hil.bench import loop as bench_loop

    out = bench_loop.run(argparse.Namespace(quick=True, loop_ticks=0))
    assert out["ticks_count"] > 400  # 500 quick ticks, the first ones skipped
    assert 0 < out["tick_cpu_us_p50"] <= out["tick_cpu_us_p99"] <= out["tick_cpu_us_max"]
