"""Benchmarks: measurements, not tests (speed and quality targets are measured here and quoted with
the machine, never asserted in the test suite).

A benchmark module `amber_hil/bench/<name>.py` (found by `amber-hil bench` with pkgutil) defines
``NAME``, ``DESCRIPTION`` and ``run(args) -> dict`` (a flat dict of named numbers, timings as
``<what>_us_p50`` / ``_us_p99``, other numbers with their unit in the name), optionally
``add_arguments(parser)`` (options prefixed with the module's name) and ``format_result(result)``;
it keeps heavy work out of import time and ends with
``if __name__ == "__main__": sys.exit(main(sys.modules[__name__]))``. The contract in full:
docs/performance.md, "Writing a benchmark". Helpers here are stdlib-only so importing stays light.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from collections.abc import Iterable, Mapping, Sequence
from types import ModuleType
from typing import Any

_GROUPED = ("_p50", "_median", "_p99", "_max", "_mean")


def machine(reference_ms: Sequence[float] = ()) -> dict[str, Any]:
    """The facts a timing needs next to it; `reference_ms`: `host_reference_ms()` taken around the runs."""
    info: dict[str, Any] = {
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "python": platform.python_version(),
    }
    if reference_ms:
        info["host_reference_ms"] = [round(r, 1) for r in reference_ms]
    return info


def host_reference_ms(runs: int = 3) -> float:
    """Median wall time of a fixed pure-Python workload (10⁶ integer additions), ms.

    A shared host's speed changes severalfold between hours: taken before and after the runs, it
    brackets the interpreter's speed then (not cache or memory contention; docs/performance.md).
    """
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        total = 0
        for i in range(1_000_000):
            total += i
        times.append((time.perf_counter() - t0) * 1e3)
    return sorted(times)[runs // 2]


def percentiles_us(samples_s: Sequence[float], prefix: str) -> dict[str, float]:
    """`<prefix>_us_p50`, `_us_p99`, `_us_max` of durations given in seconds."""
    values = sorted(samples_s)
    if not values:
        raise ValueError(f"percentiles_us: no samples for {prefix!r}")

    def pick(p: float) -> float:
        return values[min(len(values) - 1, max(0, math.ceil(p / 100.0 * len(values)) - 1))] * 1e6

    return {f"{prefix}_us_p50": pick(50), f"{prefix}_us_p99": pick(99), f"{prefix}_us_max": values[-1] * 1e6}


def check_result(name: str, result: Any) -> dict[str, float]:
    """The module's result, verified to be a flat dict of named numbers."""
    if not isinstance(result, Mapping):
        raise TypeError(f"benchmark {name}: run() must return a dict of named numbers, got {type(result).__name__}")
    bad = {
        k: v
        for k, v in result.items()
        if not isinstance(k, str) or isinstance(v, bool) or not isinstance(v, (int, float))
    }
    if bad:
        raise TypeError(f"benchmark {name}: run() returned non-numbers (flat dict of numbers expected): {bad!r}")
    return dict(result)


def _fmt(value: float | None) -> str:
    if value is None:
        return ""
    if isinstance(value, int):
        return str(value)
    if value != 0 and (abs(value) >= 1e6 or abs(value) < 1e-3):
        return f"{value:.3e}"
    return f"{value:.4g}"


def format_table(results: Mapping[str, Mapping[str, float]], info: Mapping[str, Any]) -> str:
    """One row per metric; `<stem>_p50/_median/_p99/_max/_mean` share a row (columns p50, p99, max, mean)."""
    ref = info.get("host_reference_ms")
    speed = f"; host reference {' → '.join(f'{r:.0f}' for r in ref)} ms (host_reference_ms)" if ref else ""
    lines = [
        f"machine: {info['cpu_count']} CPUs, {info['platform']}, Python {info['python']}{speed}",
        "",
    ]
    header = ("benchmark", "metric", "p50", "p99", "max", "mean", "value")
    rows: list[tuple[str, ...]] = []
    for bench, metrics in results.items():
        grouped: dict[str, dict[str, float]] = {}
        order: list[str] = []
        for key, value in metrics.items():
            stem, col = key, "value"
            for suffix in _GROUPED:
                if key.endswith(suffix):
                    stem, col = key[: -len(suffix)], "p50" if suffix == "_median" else suffix[1:]
                    break
            if stem not in grouped:
                grouped[stem] = {}
                order.append(stem)
            grouped[stem][col] = value
        for stem in order:
            g = grouped[stem]
            rows.append((bench, stem, *(_fmt(g.get(c)) for c in header[2:])))
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines.append("  ".join(h.ljust(w) for h, w in zip(header, widths)).rstrip())
    lines.append("  ".join("-" * w for w in widths))
    lines.extend("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)
    return "\n".join(lines)


def print_results(
    results: Mapping[str, Mapping[str, float]], modules: Mapping[str, ModuleType], info: Mapping[str, Any]
) -> None:
    """The generic table of every result, then the own text of modules that have `format_result`."""
    own = {n for n in results if hasattr(modules.get(n), "format_result")}
    generic = {n: r for n, r in results.items() if n not in own}
    if generic or not own:
        print(format_table(generic, info))
    for name in own:
        print(f"\n{name}:" if generic else f"{name}:")
        print(modules[name].format_result(results[name]))


def write_json(
    path: str,
    results: Mapping[str, Mapping[str, float]],
    errors: Mapping[str, str],
    info: Mapping[str, Any] | None = None,
) -> None:
    with open(path, "w", encoding="utf-8") as f:
        facts = machine() if info is None else dict(info)
        json.dump({"machine": facts, "results": results, "errors": dict(errors)}, f, indent=2)
        f.write("\n")


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true", help="short runs (smoke check; numbers are noisier)")
    parser.add_argument("--json", metavar="PATH", help="also write the results and the machine as JSON")


def main(module: ModuleType, argv: Iterable[str] | None = None) -> int:
    """Run one benchmark module on its own: parse its options, run, print the table (and JSON)."""
    parser = argparse.ArgumentParser(prog=f"python -m {module.__name__}", description=module.DESCRIPTION)
    add_common_arguments(parser)
    if hasattr(module, "add_arguments"):
        module.add_arguments(parser.add_argument_group(module.NAME))
    args = parser.parse_args(None if argv is None else list(argv))
    before = host_reference_ms()
    results = {module.NAME: check_result(module.NAME, module.run(args))}
    info = machine((before, host_reference_ms()))
    print_results(results, {module.NAME: module}, info)
    if args.json:
        write_json(args.json, results, {}, info)
    return 0


__all__ = [
    "machine",
    "host_reference_ms",
    "percentiles_us",
    "check_result",
    "format_table",
    "print_results",
    "write_json",
    "add_common_arguments",
    "main",
]
