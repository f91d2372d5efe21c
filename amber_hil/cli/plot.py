"""`amber-hil plot RUN [--out DIR]`: the paper's figures (Figs. 3-5) of one run, as PNG files.

RUN is a recording folder of `amber-hil sim` (runs/NAME, or the --rrd DIR of a run) or a run's
summary JSON (its `rrd` names the folder). The figures go to DIR (default RUN/figures); the command
prints one line per file. Which figures, and what each line is: amber_hil.analysis.figures.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "plot",
        help="PNG figures of a run: ZMP and bounds, joint tracking, torques, GRFs, COM (paper Figs. 3-5)",
        description="Draw the paper-style figures of a recorded run (domains SS/DS shaded from the plant's "
        "load flags).",
    )
    p.add_argument(
        "run", type=Path, metavar="RUN", help="a recording folder (runs/NAME, --rrd DIR) or its summary .json"
    )
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="where the PNGs go (default RUN/figures)")
    p.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> int:
    from amber_hil.analysis.figures import plot_run
    from amber_hil.analysis.run_data import load_run

    run = load_run(args.run)
    out = args.out if args.out is not None else run.folder / "figures"
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: is a file; give a folder for the PNGs")
    for note in run.notes:
        print(f"amber-hil plot: note: {note}")
    for fig in plot_run(run, out):
        axes = ", ".join(f"{title or '-'} ({n} lines)" for title, n in fig.axes)
        print(f"{fig.path}: {axes}")
    return 0
