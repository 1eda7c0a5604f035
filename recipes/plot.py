"""Learning curves of runs against the published TD-MPC2 curves, as a PNG.

Each ``LABEL=GLOB`` names a set of run folders (one per seed) holding ``eval.csv``; the plot shows the mean over
seeds and the min-max spread, with the published TD-MPC2 5M curve of the task (mean and spread of 3 seeds).

    python recipes/plot.py --task walker-walk ours-1M='outputs/walker-walk/tdmpc2-1M/seed*' --out walker.png
"""

from __future__ import annotations

import argparse
import csv
import glob
import logging
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

REFERENCE = Path(__file__).resolve().parents[1] / "torchrl_sileo" / "data" / "tdmpc2_results"
log = logging.getLogger("plot")


def curve(rows_by_seed: dict[str, dict[int, float]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Steps present in every seed, and the mean, min and max return over seeds at those steps."""
    steps = sorted(set.intersection(*(set(rows) for rows in rows_by_seed.values())))
    values = np.array([[rows[s] for s in steps] for rows in rows_by_seed.values()])
    return np.array(steps), values.mean(0), values.min(0), values.max(0)


def read_runs(pattern: str) -> dict[str, dict[int, float]]:
    """``{run folder: {env step: return}}`` for the folders matching ``pattern`` that hold an eval.csv."""
    runs = {}
    for folder in sorted(glob.glob(pattern)):
        path = Path(folder) / "eval.csv"
        if path.exists():
            with path.open() as f:
                runs[folder] = {int(r["step"]): float(r["reward"]) for r in csv.DictReader(f)}
    if not runs:
        raise ValueError(f"no eval.csv under {pattern!r}")
    return runs


def read_reference(task: str) -> dict[str, dict[int, float]]:
    """The published curve of ``task`` as ``{seed: {env step: return}}``."""
    path = REFERENCE / f"{task}.csv"
    if not path.exists():
        raise ValueError(
            f"task must be one of {sorted(p.stem for p in REFERENCE.glob('*.csv'))}, got {task!r}"
        )
    seeds: dict[str, dict[int, float]] = defaultdict(dict)
    with path.open() as f:
        for r in csv.DictReader(f):
            seeds[r["seed"]][int(r["step"])] = float(r["reward"])
    return seeds


def plot(task: str, runs: dict[str, str], out: Path, max_step: int | None = None) -> None:
    """Draw the labelled run sets and the published curve of ``task`` into ``out``."""
    fig, ax = plt.subplots(figsize=(6, 4))
    ours_max = 0
    for label, pattern in runs.items():
        steps, mean, low, high = curve(read_runs(pattern))
        ours_max = max(ours_max, int(steps.max()))
        (line,) = ax.plot(steps, mean, marker="o", label=f"{label} ({len(read_runs(pattern))} seeds)")
        ax.fill_between(steps, low, high, color=line.get_color(), alpha=0.2)
    steps, mean, low, high = curve(read_reference(task))
    limit = max_step or max(2 * ours_max, 100_000)
    keep = steps <= limit
    ax.plot(steps[keep], mean[keep], color="k", ls="--", marker="s", label="TD-MPC2 5M, published (3 seeds)")
    ax.fill_between(steps[keep], low[keep], high[keep], color="k", alpha=0.1)
    ax.set(xlabel="environment steps (action repeat 2)", ylabel="episode return", title=task, ylim=(0, 1000))
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    log.info("wrote %s", out)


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
    plot(args.task, runs, args.out, args.max_step)


if __name__ == "__main__":
    main()
