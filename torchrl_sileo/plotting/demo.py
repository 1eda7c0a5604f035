"""The figure of ``make demo``."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from torchrl_sileo.plotting._common import STEP_TICKS, _save


def plot_demo(
    errors: dict[str, list[float]],
    composite: dict[str, float],
    returns: dict[str, Sequence[float]],
    curve_rows: Sequence[dict[str, float]],
    out: str | Path,
    *,
    random_level: float | None = None,
    curve_label: str = "",
    caption: str = "",
) -> Figure:
    """The figure of ``make demo`` (``recipes/demo.py``): three panels, each readable alone.

    Args:
        errors: ``{model: [held-out error 1, 2, ... steps ahead]}``; must hold ``"no change"``.
        composite: mean 2-step errors of composite windows (``composite (product)``, ``primitives chained``,
            ``no change``).
        returns: ``{policy: per-episode returns}`` (the first ones on the same episodes).
        curve_rows: a learning curve, rows of ``eval.csv`` (``step`` in environment steps, ``reward``).
        out: the PNG path.

    Keyword Args:
        random_level: the return of random actions on the curve's episodes, drawn as a line.
        curve_label: what the curve is (its run and command).
        caption: the setting, in the figure's title.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> fig = plot_demo({"rotation": [0.9, 1.7], "no change": [1.0, 2.0]}, {"no change": 2.0},
        ...                 {"planner": [5.0, 7.0], "random skills": [4.0, 5.0]},
        ...                 [{"step": 2000, "reward": 30.0}, {"step": 4000, "reward": 60.0}],
        ...                 Path(tempfile.mkdtemp()) / "demo.png", random_level=40.0)
        >>> [ax.get_title().split(":")[0] for ax in fig.axes]
        ['1. Rotations predict', '2. Planning with them', '3. Learning']
    """
    if "no change" not in errors:
        raise ValueError(f"errors must hold the 'no change' baseline, got {sorted(errors)}.")
    fig = Figure(figsize=(15, 4.8))
    axes = fig.subplots(1, 3)
    ax = axes[0]
    base = np.asarray(errors["no change"])
    steps = np.arange(1, len(base) + 1)
    for name, values in errors.items():
        style = {"color": "grey", "ls": ":"} if name == "no change" else {"marker": "o"}
        ax.plot(steps, np.asarray(values) / base, label=name, **style)
    if composite.get("no change", math.nan) > 0 and not math.isnan(
        composite.get("composite (product)", math.nan)
    ):
        ax.plot([2], [composite["composite (product)"] / composite["no change"]], "k*", markersize=12,
                label="composite of two primitives (one product)")  # fmt: skip
    ax.set(xlabel="steps ahead (open loop)", ylabel="held-out error / error of no change", xticks=steps,
           title="1. Rotations predict: held-out error vs no change")  # fmt: skip
    ax.text(0.02, 0.02, "below the dotted line: better than assuming nothing moves", transform=ax.transAxes,
            fontsize=7, va="bottom")  # fmt: skip
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[1]
    names = list(returns)
    for i, name in enumerate(names):
        values = np.asarray(returns[name], dtype=float)
        ax.bar(i, values.mean(), color=f"C{i}", alpha=0.6)
        ax.plot(np.full(values.shape, i), values, "k.", markersize=6)
    ax.set_xticks(range(len(names)), [name.replace(" ", "\n", 1) for name in names], fontsize=8)
    ax.set(ylabel="episode return", title="2. Planning with them: episode returns")
    ax.text(0.02, 0.97, "bars: mean; dots: each episode", transform=ax.transAxes, fontsize=7, va="top")
    ax.grid(alpha=0.3, axis="y")
    ax = axes[2]
    if curve_rows:
        x = np.array([float(r["step"]) for r in curve_rows])
        ax.plot(x, [float(r["reward"]) for r in curve_rows], "o-", label=curve_label or "episode return")
        ax.set_xlim(0, 1.05 * x.max())
    if random_level is not None:
        ax.axhline(random_level, ls=":", color="grey", label=f"random actions ({random_level:.0f})")
    ax.set(xlabel="environment steps", ylabel="episode return", title="3. Learning: return over training")
    ax.xaxis.set_major_formatter(STEP_TICKS)
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7, loc="upper left")
    ax.grid(alpha=0.3)
    if caption:
        fig.suptitle(caption, fontsize=10)
    return _save(fig, out)
