"""`amber-hil paper [--quick] [--out DIR]`: the paper's §IV comparisons on one walk, measured and drawn.

Runs the unified QP and the sequential baseline, each with and without the MPC's terminal
constraints, and the unified QP with the post-impact COM velocity fed back to the planner, in the
in-process lockstep loop on the same gait (TABLE I), and writes to DIR (default
runs/paper): paper.md and paper.json (the table and, per claim of §IV, whether it reproduces, with
the numbers) and the figures fig3_zmp_joints.png, fig4_torques.png, fig5_grf.png,
sequential_torques.png. What is measured and how: amber_hil.analysis.paper.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

QUICK_STEPS = 4
FULL_STEPS = 10


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "paper",
        help="the paper's comparisons (unified/sequential, with/without terminal constraints): table + figures",
        description="Reproduce the comparisons of the paper's section IV on one walk and say per claim whether "
        "it reproduces.",
    )
    p.add_argument("--quick", action="store_true", help=f"{QUICK_STEPS} steps per run instead of {FULL_STEPS}")
    p.add_argument("--steps", type=int, default=None, help="steps per run (overrides --quick)")
    p.add_argument("--out", type=Path, default=Path("runs/paper"), metavar="DIR", help="output folder")
    p.add_argument(
        "--plant",
        default="ideal",
        metavar="NAME|FILE",
        help="the simulated robot: ideal (the controller's own model, as the paper's simulation; default), "
        "realistic, or a plant file",
    )
    p.add_argument("--config", type=Path, default=None, help="robot file merged over the packaged amber3.toml")
    p.set_defaults(func=handle)


def _say_done(m) -> None:
    print(
        f"amber-hil paper:   {m.steps_landed}/{m.steps_commanded} steps"
        + (f", FELL at {m.fall_time_s:.2f} s" if m.fell else "")
        + f", {m.wall_s:.0f} s",
        file=sys.stderr,
        flush=True,
    )


def handle(args: argparse.Namespace) -> int:
    steps = args.steps if args.steps is not None else (QUICK_STEPS if args.quick else FULL_STEPS)
    if not 1 <= steps <= 1000:
        raise ValueError(f"--steps must be 1..1000, got {steps}")
    if args.out.exists() and not args.out.is_dir():
        raise ValueError(f"--out {args.out}: is a file; give a folder for the table and figures")
    from amber_hil.analysis import paper, paper_figures
    from amber_hil.config import load_app_config
    from amber_hil.sim_plant.profile import load_plant_file

    load_app_config(args.config).controller_config()  # a bad robot file fails here, before any run
    load_plant_file(args.plant)
    runs: dict[str, paper.Run] = {}
    t0 = time.perf_counter()
    for controller, terminal in paper.VARIANTS:
        name = paper.label(controller, terminal)
        print(f"amber-hil paper: {name}, {steps} steps on the {args.plant} plant ...", file=sys.stderr, flush=True)
        runs[name] = r = paper.run_variant(controller, terminal, steps, args.plant, args.config)
        _say_done(r.metrics)
    name = paper.IMPACT_FED_BACK
    print(f"amber-hil paper: {name}, {steps} steps on the {args.plant} plant ...", file=sys.stderr, flush=True)
    runs[name] = r = paper.run_variant("unified", False, steps, args.plant, args.config, paper.IMPACT_CHANGES)
    _say_done(r.metrics)
    found = paper.claims(runs)
    setting = {
        "steps": steps,
        "plant": args.plant,
        "config": None if args.config is None else str(args.config),
        "loop": "in-process lockstep (amber_hil.closed_loop), 1 kHz",
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    paper.write_tables(runs, found, args.out, setting)
    unified = (runs[paper.label("unified", True)], runs[paper.label("unified", False)])
    sequential = (runs[paper.label("sequential", True)], runs[paper.label("sequential", False)])
    figs = [
        paper_figures.fig3(unified, args.out),
        paper_figures.fig4(unified, args.out),
        paper_figures.fig5(unified, args.out),
        paper_figures.sequential_torques(sequential, args.out),
    ]
    print((args.out / "paper.md").read_text())
    for f in figs:
        print(f"{f.path}")
    print(f"{args.out / 'paper.json'}")
    return 0
