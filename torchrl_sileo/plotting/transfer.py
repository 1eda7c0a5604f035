"""The transfer recipe's figure and its Table 1 over seeds."""

from __future__ import annotations

import glob
import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
from matplotlib.figure import Figure

from torchrl_sileo.plotting._common import _mean_std, _read_csv, _save


class TransferPanel(NamedTuple):
    """One pair of :func:`plot_transfer`: its label, matched distances, chance level and the evaluation returns."""

    label: str
    distances: Sequence[float]
    chance: float
    uncoupled: Sequence[float]
    coupled: Sequence[float]


def plot_transfer(panels: Sequence[TransferPanel], out: str | Path) -> Figure:
    """Draw, per task pair of ``recipes/transfer.py``, the matched skill distances (histogram, with their mean
    and the chance level of Haar-random skills) and the returns before and after the coupling (mean and
    standard error over episodes), into the PNG ``out``.

    Returns:
        the figure, with two axes per pair, the histogram first.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> panel = TransferPanel("walker", [4.0, 5.0, 6.0], 8.6, [20.0, 24.0], [14.0, 18.0])
        >>> fig = plot_transfer([panel], Path(tempfile.mkdtemp()) / "transfer.png")
        >>> [float(bar.get_height()) for bar in fig.axes[1].patches]
        [22.0, 16.0]
    """
    if not panels:
        raise ValueError("panels must hold at least one task pair.")
    fig = Figure(figsize=(9, 3.2 * len(panels)))
    axes = fig.subplots(len(panels), 2, squeeze=False)
    for (hist, bars), p in zip(axes, panels, strict=True):
        distances = np.asarray(p.distances, dtype=float)
        hist.hist(distances, bins=min(20, max(5, distances.size)), color="tab:blue", alpha=0.7)
        hist.axvline(distances.mean(), color="tab:blue", label=f"matched: {distances.mean():.2f}")
        hist.axvline(p.chance, color="grey", ls="--", label=f"Haar-random skills: {p.chance:.2f}")
        hist.set(
            xlabel="geodesic distance of a matched pair", ylabel="skills", title=f"{p.label}: action distance"
        )
        hist.legend(fontsize=8)
        means, errors = [], []
        for returns in (p.uncoupled, p.coupled):
            values = np.asarray(returns, dtype=float)
            means.append(values.mean())
            errors.append(values.std(ddof=1) / math.sqrt(values.size) if values.size > 1 else 0.0)
        bars.bar(["uncoupled", "coupled"], means, yerr=errors, color=["tab:green", "tab:orange"], capsize=4)
        bars.set(ylabel="episode return", title=f"{p.label}: return (± standard error)")
        bars.grid(alpha=0.3, axis="y")
    return _save(fig, out)


def summarize_transfer(patterns: str | Sequence[str]) -> str:
    """Table 1 over seeds: the ``table.csv`` files of ``recipes/transfer.py`` runs matching ``patterns``, grouped
    by task pair; per pair, the mean ± std over its runs of the task distance and of the reward decrease (the
    population std, as :func:`summarize_sweep`).

    Returns:
        the Markdown table.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> root = Path(tempfile.mkdtemp())
        >>> for seed, dist, dec, pct in ((1, 4.0, -6.0, -20.0), (2, 6.0, -2.0, -10.0)):
        ...     (root / f"seed{seed}").mkdir()
        ...     _ = (root / f"seed{seed}" / "table.csv").write_text(
        ...         "current_task,reference_task,action_distance_mean,dimension,reward_decrease,reward_decrease_pct\\n"
        ...         f"walker-walk,walker-run,{dist},24,{dec},{pct}\\n")
        >>> print(summarize_transfer(str(root / "seed*")))
        | Pair | runs | Action distance | dimension | Reward decrease |
        |---|---|---|---|---|
        | walker-walk vs walker-run | 2 | 5.00 ± 1.00 | 24 | -4.0 ± 2.0 (-15.0% ± 5.0) |
    """
    columns = ["current_task", "reference_task", "action_distance_mean", "dimension", "reward_decrease",
               "reward_decrease_pct"]  # fmt: skip
    groups: dict[tuple[str, str], list[dict[str, str]]] = defaultdict(list)
    patterns = [patterns] if isinstance(patterns, str) else list(patterns)
    paths = sorted({p for pattern in patterns for p in glob.glob(str(Path(pattern) / "table.csv"))})
    for path in paths:
        for row in _read_csv(Path(path), columns):
            groups[row["current_task"], row["reference_task"]].append(row)
    if not groups:
        raise ValueError(
            f"patterns must match folders holding a table.csv of recipes/transfer.py, got {patterns!r}."
        )
    lines = ["| Pair | runs | Action distance | dimension | Reward decrease |", "|---|---|---|---|---|"]
    for (current, reference), rows in groups.items():
        distance = _mean_std([float(r["action_distance_mean"]) for r in rows])
        decrease = _mean_std([float(r["reward_decrease"]) for r in rows])
        pct = _mean_std([float(r["reward_decrease_pct"]) for r in rows])
        dimension = "/".join(sorted({r["dimension"] for r in rows}))
        lines.append(
            f"| {current} vs {reference} | {len(rows)} | {distance[0]:.2f} ± {distance[1]:.2f} | {dimension} | "
            f"{decrease[0]:.1f} ± {decrease[1]:.1f} ({pct[0]:.1f}% ± {pct[1]:.1f}) |"
        )
    return "\n".join(lines)
