"""The paper's figures and a sweep's table, from the CSV logs of runs.

A run folder (``recipes/train.py``'s run dir) holds ``eval.csv`` (``step`` = environment steps, ``reward``,
``seed``, ``agent_step``, ...), for SILEO agents ``skills.csv`` (skill counts at each evaluation) and
``skills/graph_<agent step>.json`` (the skill graph at each pruning), and, for hydra runs, ``.hydra/``. One
function per figure: :func:`plot_learning_curves` (runs against the published TD-MPC2 curve, packaged under
``data/tdmpc2_results``: the paper's figures 4-6), :func:`plot_pruning_curves` (skills and composites over
training), :func:`plot_skill_graph`, :func:`summarize_sweep` (mean ± std over seeds per setting of a sweep) and
:func:`plot_transfer` (matched skill distances and returns before and after a coupling, ``recipes/transfer.py``)
and :func:`summarize_transfer` (Table 1 over seeds).
"""

from __future__ import annotations

import csv
import glob
import json
import logging
import math
import re
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from torchrl_sileo.skills.library import SkillLibrary

__all__ = [
    "X_COLUMNS",
    "SweepSummary",
    "TransferPanel",
    "curve",
    "plot_learning_curves",
    "plot_pruning_curves",
    "plot_skill_graph",
    "plot_transfer",
    "read_reference",
    "read_runs",
    "summarize_sweep",
    "summarize_transfer",
]

REFERENCE = Path(__file__).resolve().parent / "data" / "tdmpc2_results"
# x axes: the column of eval.csv / skills.csv. Updates are agent steps: TD-MPC2 (and so SILEO) makes one update
# per agent step once the seed phase's burst of as many updates is done.
X_COLUMNS = {"env_steps": "step", "updates": "agent_step"}
X_LABELS = {"env_steps": "environment steps", "updates": "updates (agent steps)"}
log = logging.getLogger(__name__)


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
    """Draw the mean over seeds with the min-max spread; return the largest x drawn."""
    steps, mean, low, high = curve(rows_by_seed)
    (line,) = ax.plot(steps, mean, label=f"{label} ({len(rows_by_seed)} seeds)", **style)
    ax.fill_between(steps, low, high, color=line.get_color(), alpha=0.2)
    return int(steps.max()) if len(steps) else 0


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
    """Draw the labelled run sets, the published TD-MPC2 5M curve of ``task`` and (optionally) the return of
    random actions into the PNG ``out``: one line per label, the mean over its seeds, with the min-max spread.

    With ``x="updates"`` the reward is drawn against updates, as the paper's figures 5 and 6: the runs' agent
    steps, and the published curve's environment steps divided by ``action_repeat``.

    Args:
        task: the DMControl task, a key of the packaged published curves.
        runs: ``{label: glob}`` of run folders (one per seed) holding ``eval.csv``.
        out: the PNG path.
        max_step: x limit, in the units of ``x`` (default: twice the longest run, at least 100k env steps).
        random: the mean return of uniformly random actions, drawn as a horizontal line.

    Keyword Args:
        x: ``"env_steps"`` (default) or ``"updates"``.
        action_repeat: environment steps per agent step of the published runs (2 for DMControl).

    Returns:
        the figure; its first axes' lines are the runs' means in the order of ``runs``, then the published mean.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> run = Path(tempfile.mkdtemp()) / "seed1"
        >>> run.mkdir()
        >>> _ = (run / "eval.csv").write_text("step,reward,seed,agent_step\\n0,10,1,0\\n20000,500,1,10000\\n")
        >>> fig = plot_learning_curves("walker-walk", {"ours": str(run)}, run / "c.png", x="updates")
        >>> ours, published = fig.axes[0].lines
        >>> ours.get_xdata().tolist(), published.get_xdata()[:2].tolist()
        ([0, 10000], [0, 50000])
    """
    _x_column(x)
    if not isinstance(action_repeat, int) or action_repeat < 1:
        raise ValueError(f"action_repeat must be a positive integer, got {action_repeat!r}.")
    scale = action_repeat if x == "updates" else 1
    reference = read_reference(task)
    fig = Figure(figsize=(6, 4))
    ax = fig.add_subplot()
    ours_max = 0
    for label, pattern in runs.items():
        ours_max = max(ours_max, _band(ax, _series(pattern, "eval.csv", x, ["reward"]), label, marker="o"))
    limit = max_step or max(2 * ours_max, 100_000 // scale)
    published = {
        seed: {step // scale: r for step, r in rows.items() if step // scale <= limit}
        for seed, rows in reference.items()
    }
    _band(ax, published, "TD-MPC2 5M, published", color="k", ls="--", marker="s")
    if random is not None:
        ax.axhline(random, color="grey", ls=":", label=f"random actions ({random:.0f})")
    xlabel = X_LABELS[x] if x == "updates" else f"{X_LABELS[x]} (action repeat {action_repeat})"
    ax.set(xlabel=xlabel, ylabel="episode return", title=task, ylim=(0, 1000))
    ax.legend(loc="lower right", fontsize=8)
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
        the figure: axes 0 the skills, axes 1 the composites, one mean line per label in each.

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
        ax.set_ylim(bottom=0)
        ax.legend(loc="upper left", fontsize=8)
        ax.grid(alpha=0.3)
    return _save(fig, out)


def plot_skill_graph(graph: str | Path, out: str | Path, *, title: str | None = None) -> Figure:
    """Draw the skill graph saved at a pruning (``skills/graph_<agent step>.json``) into the PNG ``out``, as
    :meth:`~torchrl_sileo.skills.SkillLibrary.draw_graph` (the drawing the agent saves next to the JSON).

    Args:
        graph: the JSON file (:meth:`~torchrl_sileo.skills.SkillLibrary.to_json`).
        out: the PNG path.

    Keyword Args:
        title: default: the agent step (from the file name) and the number of skills.

    Examples:
        >>> import tempfile, torch
        >>> from pathlib import Path
        >>> lib = SkillLibrary(2, max_skills=8)
        >>> a = lib.add_primitive(torch.tensor([1.0, 0.0]), step=0)
        >>> b = lib.add_composite(a, a, step=5)
        >>> path = Path(tempfile.mkdtemp()) / "graph_00000005.json"
        >>> _ = lib.to_json(path)
        >>> plot_skill_graph(path, path.with_suffix(".png")).axes[0].get_title()
        'skills at agent step 5 (2 skills)'
    """
    path = Path(graph)
    if not path.is_file():
        raise ValueError(f"graph must be a skill-graph JSON file, got {str(path)!r} (no such file).")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"graph must be a skill-graph JSON file, got {str(path)!r} ({err}).") from None
    if not isinstance(data, dict):
        raise ValueError(f"graph must hold a JSON object, got {type(data).__name__} in {str(path)!r}.")
    if title is None:
        step = re.fullmatch(r"graph_(\d+)", path.stem)
        count = f"{len(data.get('nodes') or [])} skills"
        title = f"skills at agent step {int(step.group(1))} ({count})" if step else f"skill graph ({count})"
    fig = SkillLibrary.draw_graph(data, out, title=title)
    log.info("wrote %s", out)
    return fig


class SweepSummary(NamedTuple):
    """What :func:`summarize_sweep` found: one row per setting, and the table as Markdown."""

    rows: list[dict[str, str | int | float]]
    markdown: str


def _overrides(run: Path) -> dict[str, str]:
    """``{key: value}`` of a hydra run's ``.hydra/overrides.yaml`` (config groups by their group name)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from omegaconf import OmegaConf

    lines = OmegaConf.load(run / ".hydra" / "overrides.yaml")
    parsed = OverridesParser.create().parse_overrides([str(line) for line in lines])
    return {o.key_or_group: o.get_value_element_as_str() for o in parsed}


def _last_row(path: Path, columns: Sequence[str]) -> dict[str, str] | None:
    if not path.exists():
        return None
    rows = _read_csv(path, columns)
    return max(rows, key=lambda r: float(r[columns[0]])) if rows else None


def _sort_key(value: str) -> tuple[int, float | str]:
    try:
        return 0, float(value)
    except ValueError:
        return 1, value


def _mean_std(values: list[float]) -> tuple[float, float]:
    return float(np.mean(values)), float(np.std(values))  # population std (ddof 0), as eval.csv's reward_std


def summarize_sweep(
    sweep_dir: str | Path, out: str | Path | None = None, *, skills: bool = False
) -> SweepSummary:
    """Summarise a hydra multirun: the runs (folders with ``.hydra/overrides.yaml`` and ``eval.csv``) grouped
    by their overrides but the seed; per setting, the mean ± std over its seeds of the last evaluation's reward
    (and, with ``skills``, of the primitives and composites in ``skills.csv``'s last row). Written to
    ``<out>.csv`` and ``<out>.md`` (default ``out``: ``<sweep_dir>/summary``).

    The table has one column per key whose value differs between settings; the overrides shared by every run
    are listed above it. The std is the population one (``ddof=0``), as ``eval.csv``'s ``reward_std``.

    Args:
        sweep_dir: the sweep dir (``hydra.sweep.dir``), or any folder of hydra runs.
        out: the path of the two files, without suffix.

    Keyword Args:
        skills: also summarise ``skills.csv`` (SILEO runs; a run without one counts as NaN).

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> sweep = Path(tempfile.mkdtemp())
        >>> for dev, seed, reward in (("1.0", 1, 10), ("1.0", 2, 20), ("3.0", 1, 50)):
        ...     run = sweep / f"dev{dev}" / f"seed{seed}"
        ...     (run / ".hydra").mkdir(parents=True)
        ...     _ = (run / ".hydra" / "overrides.yaml").write_text(
        ...         f"- seed={seed}\\n- agent.skills.deviation={dev}\\n- budget=tiny\\n")
        ...     _ = (run / "eval.csv").write_text(f"step,reward,seed\\n0,1,{seed}\\n96,{reward},{seed}\\n")
        >>> print(summarize_sweep(sweep).markdown)  # doctest: +ELLIPSIS
        Sweep ...: 3 runs, 2 settings; shared overrides: budget=tiny
        <BLANKLINE>
        | agent.skills.deviation | seeds | env steps | reward |
        |---|---|---|---|
        | 1.0 | 2 | 96 | 15.0 ± 5.0 |
        | 3.0 | 1 | 96 | 50.0 ± 0.0 |
    """
    sweep_dir = Path(sweep_dir)
    if not sweep_dir.is_dir():
        raise ValueError(f"sweep_dir must be a folder, got {str(sweep_dir)!r}.")
    settings: dict[tuple[tuple[str, str], ...], list[Path]] = defaultdict(list)
    for overrides_file in sorted(sweep_dir.rglob(".hydra/overrides.yaml")):
        run = overrides_file.parent.parent
        if not (run / "eval.csv").exists():
            log.warning("%s has no eval.csv: left out", run)
            continue
        overrides = _overrides(run)
        overrides.pop("seed", None)
        settings[tuple(sorted(overrides.items()))].append(run)
    if not settings:
        raise ValueError(
            f"sweep_dir must hold hydra runs (.hydra/overrides.yaml and eval.csv), got {str(sweep_dir)!r}."
        )
    all_keys = sorted({k for setting in settings for k, _ in setting})
    values = {k: {dict(setting).get(k, "") for setting in settings} for k in all_keys}
    varying = [k for k in all_keys if len(values[k]) > 1]
    shared = [f"{k}={next(iter(values[k]))}" for k in all_keys if len(values[k]) == 1]
    rows = []
    for setting, runs in settings.items():
        named = dict(setting)
        last = [_last_row(run / "eval.csv", ["step", "reward"]) for run in runs]
        row: dict[str, str | int | float] = {k: named.get(k, "") for k in varying}
        row["seeds"] = len(runs)
        row["env_steps"] = "/".join(sorted({r["step"] for r in last}, key=float))
        row["reward_mean"], row["reward_std"] = _mean_std([float(r["reward"]) for r in last])
        if skills:
            columns = ["step", "skills/primitives", "skills/composites"]
            ends = [_last_row(run / "skills.csv", columns) for run in runs]
            for name in ("primitives", "composites"):
                counts = [float(e[f"skills/{name}"]) if e else math.nan for e in ends]
                row[f"{name}_mean"], row[f"{name}_std"] = _mean_std(counts)
        rows.append(row)
    rows.sort(key=lambda r: [_sort_key(str(r[k])) for k in varying])
    header = [*varying, "seeds", "env steps", "reward", *(["primitives", "composites"] if skills else [])]
    lines = [
        f"Sweep {sweep_dir}: {sum(len(r) for r in settings.values())} runs, {len(settings)} settings; shared "
        f"overrides: {', '.join(shared) or 'none'}",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    for row in rows:
        cells = [str(row[k]) for k in varying] + [str(row["seeds"]), str(row["env_steps"])]
        for name in ("reward", *(("primitives", "composites") if skills else ())):
            cells.append(f"{row[f'{name}_mean']:.1f} ± {row[f'{name}_std']:.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    markdown = "\n".join(lines)
    out = Path(out) if out is not None else sweep_dir / "summary"
    csv_path, md_path = out.parent / f"{out.name}.csv", out.parent / f"{out.name}.md"
    with csv_path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    md_path.write_text(markdown + "\n")
    log.info("wrote %s and %s", csv_path, md_path)
    return SweepSummary(rows, markdown)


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
        the figure: two axes per pair, the histogram first.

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
