"""What the figures share: reading runs' CSV files and the published curves, drawing a band, saving."""

from __future__ import annotations

import csv
import glob
import logging
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter

REFERENCE = Path(__file__).resolve().parents[1] / "data" / "tdmpc2_results"
# x axes: the column of eval.csv / skills.csv. Updates are agent steps: TD-MPC2 (and so SILEO) makes one update
# per agent step once the seed phase's burst of as many updates is done.
X_COLUMNS = {"env_steps": "step", "updates": "agent_step"}
X_LABELS = {"env_steps": "environment steps", "updates": "updates (agent steps)"}
log = logging.getLogger(__name__)


def step_label(value: float, _position: object = None) -> str:
    """A tick label of a step axis in thousands (``20k``), so that five-digit steps do not run into each other.

    Examples:
        >>> [step_label(v) for v in (0, 500, 20_000, 2_500, -4_000)]
        ['0', '500', '20k', '2.5k', '-4k']
    """
    return f"{value / 1000:g}k" if abs(value) >= 1000 else f"{value:g}"


STEP_TICKS = FuncFormatter(step_label)


def _save(fig: Figure, out: str | Path) -> Figure:
    """Lay out ``fig``, write it to the PNG ``out`` and return it."""
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    log.info("wrote %s", out)
    return fig


def curve(rows_by_seed: dict[str, dict[int, float]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Steps present in every seed, and the mean, min and max value over seeds at those steps.

    Examples:
        >>> steps, mean, low, high = curve({"a": {0: 1.0, 10: 3.0}, "b": {0: 3.0, 10: 7.0, 20: 9.0}})
        >>> steps.tolist(), mean.tolist(), low.tolist(), high.tolist()
        ([0, 10], [2.0, 5.0], [1.0, 3.0], [3.0, 7.0])
    """
    steps = sorted(set.intersection(*(set(rows) for rows in rows_by_seed.values())))
    values = np.array([[rows[s] for s in steps] for rows in rows_by_seed.values()])
    return np.array(steps), values.mean(0), values.min(0), values.max(0)


def _x_column(x: str) -> str:
    if x not in X_COLUMNS:
        raise ValueError(f"x must be one of {sorted(X_COLUMNS)}, got {x!r}.")
    return X_COLUMNS[x]


def _read_csv(path: Path, columns: Sequence[str]) -> list[dict[str, str]]:
    with path.open() as f:
        reader = csv.DictReader(f)
        missing = [c for c in columns if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path} must have the columns {list(columns)}, missing {missing}.")
        return list(reader)


def _series(pattern: str, file: str, x: str, ys: Sequence[str]) -> dict[str, dict[int, float]]:
    """``{run folder: {x: sum of the ys columns}}`` for the folders matching ``pattern`` that hold ``file``."""
    column = _x_column(x)
    runs = {}
    for folder in sorted(glob.glob(pattern)):
        path = Path(folder) / file
        if path.exists():
            rows = _read_csv(path, [column, *ys])
            runs[folder] = {int(float(r[column])): sum(float(r[y]) for y in ys) for r in rows}
    if not runs:
        raise ValueError(f"no {file} in the folders matching {pattern!r}.")
    return runs


def read_runs(pattern: str, x: str = "env_steps") -> dict[str, dict[int, float]]:
    """``{run folder: {x: return}}`` for the folders matching ``pattern`` that hold an eval.csv.

    Args:
        pattern: a glob of run folders.
        x: ``"env_steps"`` (eval.csv's ``step``) or ``"updates"`` (its ``agent_step``).
    """
    return _series(pattern, "eval.csv", x, ["reward"])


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


def _band(ax: Axes, rows_by_seed: dict[str, dict[int, float]], label: str, **style) -> int:
    """Draw the mean over runs with the min-max spread; return the largest x drawn."""
    steps, mean, low, high = curve(rows_by_seed)
    (line,) = ax.plot(steps, mean, label=label, **style)
    ax.fill_between(steps, low, high, color=line.get_color(), alpha=0.2)
    return int(steps.max()) if len(steps) else 0


def _mean_std(values: list[float]) -> tuple[float, float]:
    return float(np.mean(values)), float(np.std(values))  # population std (ddof 0), as eval.csv's reward_std
