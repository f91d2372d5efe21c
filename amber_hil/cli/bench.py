"""`amber-hil bench [NAME ...] [--json PATH] [--quick]`: run the benchmarks of `amber_hil.bench`.

Modules are discovered with pkgutil (see `amber_hil.bench` for the contract), so a benchmark landing
in that folder shows up without touching this file. The top-level parser only collects the words
after `bench`: importing the modules (and their options, `add_arguments`) is done here when the
command runs, so `amber-hil sim` does not pay for importing every benchmark.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
import traceback
from types import ModuleType

import amber_hil.bench as bench_pkg
from amber_hil.bench import add_common_arguments, check_result, host_reference_ms, machine, print_results, write_json


class BenchError(ValueError):
    """A user error on the bench command line (unknown benchmark name)."""


def available() -> list[str]:
    """Module names in amber_hil/bench/, without importing them."""
    return sorted(m.name for m in pkgutil.iter_modules(bench_pkg.__path__) if not m.name.startswith("_"))


def load(names: list[str]) -> tuple[dict[str, ModuleType], dict[str, str]]:
    """Import benchmark modules; returns (NAME -> module, module name -> import error)."""
    modules: dict[str, ModuleType] = {}
    broken: dict[str, str] = {}
    for name in names:
        try:
            module = importlib.import_module(f"amber_hil.bench.{name}")
            missing = [a for a in ("NAME", "DESCRIPTION", "run") if not hasattr(module, a)]
            if missing:
                raise AttributeError(f"does not follow the amber_hil.bench contract: no {', '.join(missing)}")
        except Exception as exc:  # a module under construction must not take the others down
            broken[name] = f"{type(exc).__name__}: {exc}"
            continue
        modules[module.NAME] = module
    return modules, broken


def build_parser(modules: dict[str, ModuleType], broken: dict[str, str]) -> argparse.ArgumentParser:
    lines = [
        f"  {n:<12} {m.DESCRIPTION}" + (" [only when named]" if getattr(m, "ON_REQUEST", False) else "")
        for n, m in modules.items()
    ]
    lines += [f"  {n:<12} (cannot be imported: {e})" for n, e in broken.items()]
    parser = argparse.ArgumentParser(
        prog="amber-hil bench",
        description="Run benchmarks and print median/p99 with the machine they ran on.",
        epilog="available benchmarks:\n" + ("\n".join(lines) if lines else "  (none)"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "names", nargs="*", metavar="NAME", help="benchmarks to run (default: all but the walks run on request)"
    )
    add_common_arguments(parser)
    for name, module in modules.items():
        if hasattr(module, "add_arguments"):
            try:
                module.add_arguments(parser.add_argument_group(f"{name} options"))
            except argparse.ArgumentError as exc:
                raise BenchError(f"benchmark {name}: its options clash with another module's: {exc}") from None
    return parser


def handle(args: argparse.Namespace) -> int:
    modules, broken = load(available())
    parser = build_parser(modules, broken)
    opts = parser.parse_args(args.bench_argv)
    # Campaigns of whole walks (minutes to hours) run only when named: `ON_REQUEST = True` in the module.
    names = opts.names or [n for n, m in modules.items() if not getattr(m, "ON_REQUEST", False)]
    unknown = [n for n in names if n not in modules]
    if unknown:
        why = "; ".join(f"{n}: {broken[n]}" for n in unknown if n in broken)
        raise BenchError(
            f"unknown or broken benchmark(s) {', '.join(unknown)}"
            + (f" ({why})" if why else "")
            + f"; available: {', '.join(modules) or 'none'}"
        )
    results: dict[str, dict[str, float]] = {}
    errors: dict[str, str] = {} if opts.names else dict(broken)
    before = host_reference_ms()  # the interpreter's speed around the runs (a shared host's changes by hours)
    for name in names:
        print(f"running {name} ...", file=sys.stderr, flush=True)
        try:
            results[name] = check_result(name, modules[name].run(opts))
        except Exception as exc:  # report and go on: one broken benchmark must not hide the others
            errors[name] = f"{type(exc).__name__}: {exc}"
            traceback.print_exc(file=sys.stderr)
    info = machine((before, host_reference_ms()))
    print_results(results, modules, info)
    for name, err in errors.items():
        print(f"FAILED {name}: {err}")
    if opts.json:
        write_json(opts.json, results, errors, info)
    return 1 if errors else 0


def register(subparsers: argparse._SubParsersAction) -> None:
    names = ", ".join(available()) or "none yet"
    # prefix_chars="+": every word after `bench` (options included) is kept for `handle`, which parses
    # them once the modules and their options are imported.
    parser = subparsers.add_parser(
        "bench",
        help=f"run benchmarks, print median/p99 and the machine (available: {names})",
        prefix_chars="+",
        add_help=False,
    )
    parser.add_argument("bench_argv", nargs="*", metavar="ARG")
    parser.set_defaults(func=handle)
