"""Learning curves against the published TD-MPC2 points, and the skills of SILEO runs over training."""

from __future__ import annotations

import csv
import glob
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from torchrl_sileo._validation import check_integer
from torchrl_sileo.plotting._common import (
    STEP_TICKS,
    X_LABELS,
    _band,
    _save,
    _series,
    _x_column,
    curve,
    read_reference,
)


def _seeds(pattern: str) -> set[str]:
    """The distinct ``seed`` values of the eval.csv files of the folders matching ``pattern``."""
    seeds = set()
    for folder in glob.glob(pattern):
        path = Path(folder) / "eval.csv"
        if path.exists():
            with path.open() as f:
                seeds |= {row.get("seed", folder) for row in csv.DictReader(f)}
    return seeds


def _count(runs: int, seeds: int) -> str:
    """``"3 seeds"``, or ``"2 runs, 1 seed"`` when folders repeat a seed."""
    seeds_text = f"{seeds} seed{'s' if seeds != 1 else ''}"
    return seeds_text if runs == seeds else f"{runs} runs, {seeds_text}"


def plot_learning_curves(
    task: str,
    runs: dict[str, str],
    out: str | Path,
    max_step: int | None = None,
    random: float | None = None,
    *,
    x: str = "env_steps",
    action_repeat: int = 2,
) -> Figure:
    """Draw the labelled run sets, the published TD-MPC2 5M points of ``task`` and (optionally) the return of
    random actions into the PNG ``out``.

    Each run set is one line, the mean over its runs, with the min-max spread; its legend counts distinct
    seeds. The published results have one evaluation per 100k environment steps: they are drawn as markers
    with their seed spread (min-max error bars), never as a line between points that were not published. The
    x axis covers the range that was run; published points beyond it are left out (say so in a caption when
    none is left but the one at 0).

    With ``x="updates"`` the reward is drawn against updates, as the paper's figures 5 and 6: the runs' agent
    steps, and the published curve's environment steps divided by ``action_repeat``.

    Args:
        task: the DMControl task, a key of the packaged published curves.
        runs: ``{label: glob}`` of run folders (one per seed) holding ``eval.csv``.
        out: the PNG path.
        max_step: x limit, in the units of ``x`` (default: the longest run).
        random: the mean return of uniformly random actions, drawn as a horizontal line.

    Keyword Args:
        x: ``"env_steps"`` (default) or ``"updates"``.
        action_repeat: environment steps per agent step of the published runs (2 for DMControl).

    Returns:
        the figure; its first axes' lines are the runs' means in the order of ``runs``, then the published
        markers' line (markers only, with its error-bar caps), then the random-action level.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> run = Path(tempfile.mkdtemp()) / "seed1"
        >>> run.mkdir()
        >>> _ = (run / "eval.csv").write_text("step,reward,seed,agent_step\\n0,10,1,0\\n200000,500,1,100000\\n")
        >>> fig = plot_learning_curves("walker-walk", {"ours": str(run)}, run / "c.png", x="updates")
        >>> ours, published = fig.axes[0].lines[:2]
        >>> ours.get_xdata().tolist(), published.get_xdata().tolist(), published.get_linestyle()
        ([0, 100000], [0, 50000, 100000], 'None')
    """
    _x_column(x)
    check_integer("action_repeat", action_repeat)
    scale = action_repeat if x == "updates" else 1
    reference = read_reference(task)
    fig = Figure(figsize=(9, 4))
    ax = fig.add_subplot()
    ours_max = 0
    for label, pattern in runs.items():
        series = _series(pattern, "eval.csv", x, ["reward"])
        name = f"{label} ({_count(len(series), len(_seeds(pattern)))})"
        ours_max = max(ours_max, _band(ax, series, name, marker="o"))
    limit = max_step or max(ours_max, 1)
    published = {
        seed: {step // scale: r for step, r in rows.items() if step // scale <= limit}
        for seed, rows in reference.items()
    }
    steps, mean, low, high = curve(published)
    ax.errorbar(steps, mean, yerr=[mean - low, high - mean], fmt="s", color="k", capsize=3,
                label=f"TD-MPC2 5M, published ({len(published)} seeds, every {100_000 // scale:,})")  # fmt: skip
    if random is not None:
        ax.axhline(random, color="grey", ls=":", label=f"random actions ({random:.0f})")
    xlabel = X_LABELS[x] if x == "updates" else f"{X_LABELS[x]} (action repeat {action_repeat})"
    ax.set(xlabel=xlabel, ylabel="episode return", title=task, xlim=(-0.02 * limit, 1.05 * limit))
    ax.xaxis.set_major_formatter(STEP_TICKS)
    drawn = [float(np.max(line.get_ydata())) for line in ax.lines if len(line.get_ydata())]
    top = max([1.0, *drawn, float(high.max())])
    ax.set_ylim(0, 1.1 * top)
    if len(steps) <= 1:
        ax.text(0.98, 0.02, f"published points are every {100_000 // scale:,}: none after 0 in this range",
                transform=ax.transAxes, ha="right", va="bottom", fontsize=7)  # fmt: skip
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1), fontsize=8)  # beside the axes: it hides no point
    ax.grid(alpha=0.3)
    return _save(fig, out)


def plot_pruning_curves(runs: dict[str, str], out: str | Path, *, x: str = "updates") -> Figure:
    """Draw the skills (primitives + composites) and the composites of SILEO runs over training, from their
    ``skills.csv`` (one row per evaluation), into the PNG ``out``: the mean over seeds with the min-max spread.

    Args:
        runs: ``{label: glob}`` of run folders (one per seed) holding ``skills.csv``.
        out: the PNG path.

    Keyword Args:
        x: ``"updates"`` (default; the pruning frequency counts agent steps) or ``"env_steps"``.

    Returns:
        the figure, whose axes 0 are the skills and axes 1 the composites, one mean line per label in each.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> run = Path(tempfile.mkdtemp()) / "seed1"
        >>> run.mkdir()
        >>> _ = (run / "skills.csv").write_text(
        ...     "step,agent_step,skills/primitives,skills/composites\\n100,50,16,0\\n200,100,14,30\\n")
        >>> fig = plot_pruning_curves({"sileo": str(run)}, run / "p.png")
        >>> [ax.lines[0].get_ydata().tolist() for ax in fig.axes]
        [[16.0, 44.0], [0.0, 30.0]]
    """
    _x_column(x)
    fig = Figure(figsize=(10, 4))
    skills_ax, composites_ax = fig.subplots(1, 2)
    for label, pattern in runs.items():
        _band(
            skills_ax,
            _series(pattern, "skills.csv", x, ["skills/primitives", "skills/composites"]),
            label,
            marker=".",
        )
        _band(composites_ax, _series(pattern, "skills.csv", x, ["skills/composites"]), label, marker=".")
    for ax, what in ((skills_ax, "skills (primitives + composites)"), (composites_ax, "composite skills")):
        ax.set(xlabel=X_LABELS[x], ylabel=what, title=what)
        ax.xaxis.set_major_formatter(STEP_TICKS)
        ax.set_ylim(bottom=0)
        ax.legend(loc="upper left", fontsize=8)
        ax.grid(alpha=0.3)
    return _save(fig, out)
