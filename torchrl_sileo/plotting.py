"""Learning curves of runs against the published TD-MPC2 curves (packaged under ``data/tdmpc2_results``)."""

from __future__ import annotations

import csv
import glob
import logging
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["curve", "plot_learning_curves", "read_reference", "read_runs"]

REFERENCE = Path(__file__).resolve().parent / "data" / "tdmpc2_results"
log = logging.getLogger(__name__)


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


def plot_learning_curves(
    task: str, runs: dict[str, str], out: Path, max_step: int | None = None, random: float | None = None
) -> None:
    """Draw the labelled run sets, the published curve of ``task`` and (optionally) the return of random
    actions into the PNG ``out``.

    Args:
        task: the DMControl task, a key of the packaged published curves.
        runs: ``{label: glob}`` of run folders (one per seed) holding ``eval.csv``.
        out: the PNG path.
        max_step: x limit in env steps (default: twice the longest run, at least 100k).
        random: the mean return of uniformly random actions, drawn as a horizontal line.
    """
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
    if random is not None:
        ax.axhline(random, color="grey", ls=":", label=f"random actions ({random:.0f})")
    ax.set(xlabel="environment steps (action repeat 2)", ylabel="episode return", title=task, ylim=(0, 1000))
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    log.info("wrote %s", out)
