"""Learning curves of runs against the published TD-MPC2 curves, as a PNG.

Each ``LABEL=GLOB`` names a set of run folders (one per seed) holding ``eval.csv``; the plot shows the mean over
seeds and the min-max spread, with the published TD-MPC2 5M curve of the task (mean and spread of 3 seeds).

    python recipes/plot.py --task walker-walk ours-1M='outputs/walker-walk/tdmpc2-1M/seed*' --out walker.png
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from torchrl_sileo.plotting import plot_learning_curves


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", nargs="+", help="LABEL=GLOB of run folders")
    parser.add_argument("--task", required=True)
    parser.add_argument("--out", type=Path, default=Path("curves.png"))
    parser.add_argument("--max-step", type=int, default=None, help="x limit in env steps")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    runs = {}
    for item in args.runs:
        label, sep, pattern = item.partition("=")
        if not sep:
            raise ValueError(f"runs must be LABEL=GLOB, got {item!r}")
        runs[label] = pattern
    plot_learning_curves(args.task, runs, args.out, args.max_step)


if __name__ == "__main__":
    main()
