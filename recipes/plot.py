"""The paper's figures and a sweep's table from the CSV logs of runs (torchrl_sileo/plotting/).

Each ``LABEL=GLOB`` names a set of run folders (one per seed); curves show the mean over seeds and the min-max
spread. Subcommands::

    # reward against env steps (figure 4) or updates (figures 5-6), with the published TD-MPC2 5M curve
    python recipes/plot.py curves --task walker-walk ours='outputs/walker-walk/tdmpc2-5M/seed*' --out walker.png
    python recipes/plot.py curves --task dog-run --x updates sileo='outputs/dog-run/sileo_boosted-5M/seed*'
    # skills (primitives + composites) and composites over training, from skills.csv
    python recipes/plot.py pruning sileo='outputs/walker-walk/sileo-5M/seed*' --out pruning.png
    # the skill graph saved at a pruning
    python recipes/plot.py graph outputs/walker-walk/sileo-5M/seed1/skills/graph_00100000.json --out graph.png
    # mean +- std over seeds of the last eval reward per setting of a sweep (Markdown, CSV)
    python recipes/plot.py sweep multirun/pruning-2026-01-01_00-00-00 --skills
    # the transfer table (recipes/transfer.py) over seeds: mean +- std per task pair
    python recipes/plot.py transfer 'outputs/transfer/seed*'
    # seconds, on a run committed in the repository (the tests run it)
    python recipes/plot.py curves --task walker-walk ours='benchmarks/fidelity/walker-walk-1M-seed*' --out curves.png
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from torchrl_sileo.plotting import (
    X_COLUMNS,
    plot_learning_curves,
    plot_pruning_curves,
    plot_skill_graph,
    summarize_sweep,
    summarize_transfer,
)


def _runs(items: list[str]) -> dict[str, str]:
    runs = {}
    for item in items:
        label, sep, pattern = item.partition("=")
        if not sep or not label or not pattern:
            raise ValueError(f"runs must be LABEL=GLOB, got {item!r}")
        runs[label] = pattern
    return runs


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    commands = parser.add_subparsers(dest="command", required=True)

    curves = commands.add_parser("curves", help="reward of runs against the published TD-MPC2 curve")
    curves.add_argument("runs", nargs="+", help="LABEL=GLOB of run folders holding eval.csv")
    curves.add_argument("--task", required=True)
    curves.add_argument("--x", choices=sorted(X_COLUMNS), default="env_steps")
    curves.add_argument("--max-step", type=int, default=None, help="x limit, in the units of --x")
    curves.add_argument("--random", type=float, default=None, help="return of random actions (a line)")
    curves.add_argument("--out", type=Path, default=Path("curves.png"))

    pruning = commands.add_parser("pruning", help="skills and composites over training (skills.csv)")
    pruning.add_argument("runs", nargs="+", help="LABEL=GLOB of run folders holding skills.csv")
    pruning.add_argument("--x", choices=sorted(X_COLUMNS), default="updates")
    pruning.add_argument("--out", type=Path, default=Path("pruning.png"))

    graph = commands.add_parser("graph", help="the skill graph of a skills/graph_<step>.json")
    graph.add_argument("json", type=Path)
    graph.add_argument("--title", default=None)
    graph.add_argument("--out", type=Path, default=Path("graph.png"))

    sweep = commands.add_parser("sweep", help="mean +- std over seeds per setting of a multirun")
    sweep.add_argument("sweep_dir", type=Path)
    sweep.add_argument("--skills", action="store_true", help="also the skills at the end (SILEO runs)")
    sweep.add_argument("--out", type=Path, default=None, help="path of the .csv and .md, without suffix")

    transfer = commands.add_parser("transfer", help="Table 1 over seeds from recipes/transfer.py's table.csv")
    transfer.add_argument(
        "runs", nargs="+", help="GLOBs of transfer output folders, e.g. 'outputs/transfer/seed*'"
    )
    transfer.add_argument("--out", type=Path, default=None, help="also write the Markdown table there")

    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.command == "curves":
        plot_learning_curves(args.task, _runs(args.runs), args.out, args.max_step, args.random, x=args.x)
    elif args.command == "pruning":
        plot_pruning_curves(_runs(args.runs), args.out, x=args.x)
    elif args.command == "graph":
        plot_skill_graph(args.json, args.out, title=args.title)
    elif args.command == "sweep":
        print(summarize_sweep(args.sweep_dir, args.out, skills=args.skills).markdown)
    else:
        table = summarize_transfer(args.runs)
        print(table)
        if args.out is not None:
            args.out.write_text(table + "\n")


if __name__ == "__main__":
    main()
