"""`amber-hil bench robustness`: the robustness campaign (amber_hil.campaign, docs/robustness.md).

Each case of the table is a lockstep walk over CAN (in-process virtual bus) on the realistic plant
with one change of the robot as built, for the unified and the sequential controller; the
bisections find the largest push and mass error each survives. Walks run in `--jobs` worker
processes here, or on the Dask cluster at `--cluster ADDRESS`.

--quick: the 14 cases marked quick (cases.quick_table), 4-step walks, no bisection: 28 walks. The
full table: every case, 10-step walks, 4 bisection walks per search (10 searches per controller).
--robustness-cases runs the rows named, without bisection unless --robustness-bisect is given.
--robustness-suite unification: the cases where a limit binds (cases.unification_table; docs/paper.md
"Where unification pays"), no bisection; --quick: its torque-limit row.
"""

from __future__ import annotations

import argparse
import datetime
import sys
from pathlib import Path

NAME = "robustness"
DESCRIPTION = "disturbed 10-step walks, unified vs sequential, with bisection (--quick: subset, 4 steps)"
ON_REQUEST = True  # whole walks: run only when named

QUICK_STEPS = 4
FULL_STEPS = 10
FULL_BISECT = 4


def add_arguments(group: argparse._ArgumentGroup) -> None:
    group.add_argument(
        "--jobs",
        "--robustness-jobs",
        dest="robustness_jobs",
        type=int,
        default=None,
        metavar="N",
        help="robustness: walks in parallel, one process each (default: the CPUs this process may use)",
    )
    group.add_argument(
        "--cluster",
        "--robustness-cluster",
        dest="robustness_cluster",
        default=None,
        metavar="ADDRESS",
        help="robustness: run the walks on the Dask cluster whose scheduler is at ADDRESS (tcp://HOST:PORT)",
    )
    group.add_argument(
        "--doc",
        "--robustness-doc",
        dest="robustness_doc",
        type=Path,
        default=None,
        metavar="PATH",
        help="robustness: replace the generated table of PATH (docs/robustness.md) with this run's",
    )
    group.add_argument(
        "--robustness-steps",
        type=int,
        default=None,
        metavar="N",
        help=f"steps per walk (default {FULL_STEPS}; --quick {QUICK_STEPS})",
    )
    group.add_argument(
        "--robustness-bisect",
        type=int,
        default=None,
        metavar="N",
        help=f"walks per bisection search (default {FULL_BISECT}; with --quick or --robustness-cases 0: none)",
    )
    group.add_argument(
        "--robustness-cases",
        default=None,
        metavar="KEY,...",
        help="only these cases (keys as in the JSON: nominal, mass_x1.1, ...; default: the table)",
    )
    group.add_argument(
        "--robustness-plants",
        type=Path,
        default=None,
        metavar="DIR",
        help="also write each case's plant file to DIR/<case>.toml (re-run a row: amber-hil sim --plant FILE)",
    )
    group.add_argument(
        "--robustness-suite",
        default="robustness",
        choices=("robustness", "unification"),
        help="robustness: the case table (default: the robustness campaign; unification: where a limit binds)",
    )
    group.add_argument(
        "--robustness-controllers",
        default="unified,sequential",
        metavar="NAME,...",
        help="controllers to walk (default unified,sequential)",
    )


class RobustnessArgumentError(ValueError):
    """A robustness option is wrong; the message names it and what it accepts."""


def _selected(args: argparse.Namespace):
    from amber_hil.campaign.cases import quick_table, table, unification_table
    from amber_hil.campaign.runner import timing

    unification = getattr(args, "robustness_suite", "robustness") == "unification"
    every = unification_table(timing()) if unification else table(timing())
    if args.robustness_cases:
        keys = [k.strip() for k in args.robustness_cases.split(",") if k.strip()]
        by_key = {c.key: c for c in every}
        unknown = [k for k in keys if k not in by_key]
        if unknown:
            raise RobustnessArgumentError(
                f"--robustness-cases: no case {', '.join(unknown)}; cases: {', '.join(by_key)}"
            )
        return [by_key[k] for k in keys]
    if args.quick:
        return [c for c in every if c.quick] if unification else quick_table(timing())
    return every


def _write_plants(cases, folder: Path) -> None:
    from amber_hil.campaign.runner import plant_table, write_plant

    folder.mkdir(parents=True, exist_ok=True)
    for case in cases:
        write_plant(plant_table(case, case.rate_hz), folder / f"{case.key}.toml")


def run(args: argparse.Namespace) -> dict[str, float]:
    from amber_hil.campaign.campaign import CONTROLLERS, run_campaign
    from amber_hil.campaign.executors import cluster_pool, local_pool
    from amber_hil.campaign.report import flatten, markdown, update_doc
    from amber_hil.campaign.runner import timing
    from amber_hil.campaign.search import searches

    unification = getattr(args, "robustness_suite", "robustness") == "unification"
    steps = args.robustness_steps if args.robustness_steps is not None else (QUICK_STEPS if args.quick else FULL_STEPS)
    if args.robustness_bisect is not None:
        bisect = args.robustness_bisect
    else:  # a subset of cases (--quick, --robustness-cases) is a check of those rows: no searches
        bisect = 0 if args.quick or args.robustness_cases or unification else FULL_BISECT
    if not 1 <= steps <= 100:
        raise RobustnessArgumentError(f"--robustness-steps must be 1..100, got {steps}")
    if not 0 <= bisect <= 20:
        raise RobustnessArgumentError(f"--robustness-bisect must be 0..20 walks per search, got {bisect}")
    if args.robustness_jobs is not None and args.robustness_jobs < 1:
        raise RobustnessArgumentError(f"--jobs must be >= 1, got {args.robustness_jobs}")
    if args.robustness_jobs is not None and args.robustness_cluster:
        raise RobustnessArgumentError("--jobs is for local processes; with --cluster the cluster's workers run")
    controllers = tuple(c.strip() for c in args.robustness_controllers.split(",") if c.strip())
    bad = [c for c in controllers if c not in CONTROLLERS]
    if bad or not controllers:
        raise RobustnessArgumentError(
            f"--robustness-controllers: {', '.join(bad) or 'none given'}; walking controllers: {', '.join(CONTROLLERS)}"
        )
    if args.robustness_doc is not None and not Path(args.robustness_doc).is_file():
        raise RobustnessArgumentError(f"--doc {args.robustness_doc}: no such file (docs/robustness.md in the repo)")
    cases = _selected(args)
    if args.robustness_plants is not None:
        _write_plants(cases, Path(args.robustness_plants))
    found = searches(controllers, bisect, timing())
    pool = cluster_pool(args.robustness_cluster) if args.robustness_cluster else local_pool(args.robustness_jobs)
    walks = len(cases) * len(controllers) + sum(s.iterations for s in found)
    print(
        f"amber-hil bench robustness: {len(cases)} case(s) x {len(controllers)} controller(s), {steps}-step walks"
        f"{f', {len(found)} searches of {bisect} walks' if found else ''}: up to {walks} walks on {pool.description}",
        file=sys.stderr,
        flush=True,
    )
    try:
        result = run_campaign(cases, pool.executor, steps=steps, controllers=controllers, searches=found)
    finally:
        pool.close()
    info = {"campaign/quick": int(bool(args.quick)), "campaign/workers": pool.workers}
    if unification:
        info["campaign/suite_unification"] = 1
    flat = flatten(result, **info)
    if args.robustness_doc is not None:
        from amber_hil.bench import machine
        from amber_hil.campaign.report import UNIFICATION_BEGIN, UNIFICATION_END

        markers = (UNIFICATION_BEGIN, UNIFICATION_END) if unification else ()
        update_doc(Path(args.robustness_doc), markdown(flat, machine(), datetime.date.today().isoformat()), *markers)
    for (key, controller), text in result.errors.items():
        print(f"robustness: case {key}, {controller}: {text}", file=sys.stderr)
    return flat


def format_result(result: dict[str, float]) -> str:
    from amber_hil.campaign.report import text_table

    return text_table(result)


if __name__ == "__main__":
    from amber_hil.bench import main

    sys.exit(main(sys.modules[__name__]))
