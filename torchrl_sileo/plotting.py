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
    "plot_demo",
    "plot_factoring",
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
    """Draw the mean over runs with the min-max spread; return the largest x drawn."""
    steps, mean, low, high = curve(rows_by_seed)
    (line,) = ax.plot(steps, mean, label=label, **style)
    ax.fill_between(steps, low, high, color=line.get_color(), alpha=0.2)
    return int(steps.max()) if len(steps) else 0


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
    if not isinstance(action_repeat, int) or action_repeat < 1:
        raise ValueError(f"action_repeat must be a positive integer, got {action_repeat!r}.")
    scale = action_repeat if x == "updates" else 1
    reference = read_reference(task)
    fig = Figure(figsize=(6, 4))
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
    drawn = [float(np.max(line.get_ydata())) for line in ax.lines if len(line.get_ydata())]
    top = max([1.0, *drawn, float(high.max())])
    ax.set_ylim(0, 1.1 * top)
    if len(steps) <= 1:
        ax.text(0.5, 0.97, f"published points are every {100_000 // scale:,}: none after 0 in this range",
                transform=ax.transAxes, ha="center", va="top", fontsize=7)  # fmt: skip
    ax.legend(loc="upper left", fontsize=8)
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


def plot_skill_graph(
    graph: SkillLibrary | dict | str | Path, out: str | Path | None = None, *, title: str | None = None
) -> Figure:
    """Draw a skill graph: primitives on top, composites under their root primitive (the first primitive they
    execute) one row per extra step, nodes sized by occurrences, parent links solid, continuation links dashed.

    Args:
        graph: a :class:`~torchrl_sileo.skills.SkillLibrary`, its :meth:`~SkillLibrary.skill_graph` dict, or
            the JSON file the trainer saves at each pruning (``skills/graph_<agent step>.json``).
        out: the PNG path; ``None`` only returns the figure.

    Keyword Args:
        title: default: the agent step (from a JSON file's name) and the number of skills.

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
        >>> len(plot_skill_graph(lib).axes[0].lines)  # b's parent and continuation links
        2
    """
    step = None
    if isinstance(graph, SkillLibrary):
        data = graph.skill_graph()
    elif isinstance(graph, dict):
        data = graph
    else:
        path = Path(graph)
        if not path.is_file():
            raise ValueError(f"graph must be a skill-graph JSON file, got {str(path)!r} (no such file).")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"graph must be a skill-graph JSON file, got {str(path)!r} ({err}).") from None
        if not isinstance(data, dict):
            raise ValueError(f"graph must hold a JSON object, got {type(data).__name__} in {str(path)!r}.")
        match = re.fullmatch(r"graph_(\d+)", path.stem)
        step = int(match.group(1)) if match else None
    nodes, edges = data.get("nodes"), data.get("edges")
    if not isinstance(nodes, list) or not isinstance(edges, list):
        raise ValueError(f"graph must hold lists 'nodes' and 'edges', got keys {sorted(data)}.")
    if not nodes:
        raise ValueError("the library has no active skill to draw.")
    keys = {"id", "kind", "length", "sequence", "occurrences"}
    for node in nodes:
        if not isinstance(node, dict) or not keys <= set(node):
            raise ValueError(f"graph nodes must have the keys {sorted(keys)}, got {node!r}.")
    ids = {node["id"] for node in nodes}
    for edge in edges:
        if not isinstance(edge, dict) or edge.get("source") not in ids or edge.get("target") not in ids:
            raise ValueError(f"graph edges must link two of its nodes' ids, got {edge!r}.")
    if title is None:
        count = f"{len(nodes)} skills"
        title = f"skills at agent step {step} ({count})" if step is not None else f"skill graph: {count}"
    fig = _draw_skill_graph(nodes, edges, title)
    return fig if out is None else _save(fig, out)


def _draw_skill_graph(nodes: list[dict], edges: list[dict], title: str) -> Figure:
    roots = sorted({node["sequence"][0] for node in nodes})
    column = {r: j for j, r in enumerate(roots)}
    per_cell: dict[tuple[int, int], list[int]] = {}
    for node in nodes:
        per_cell.setdefault((node["sequence"][0], node["length"]), []).append(node["id"])
    pos = {}
    for (root, length), members in per_cell.items():
        for j, i in enumerate(members):
            offset = (j - (len(members) - 1) / 2) / max(len(members), 1) * 0.8
            pos[i] = (column[root] + offset, -(length - 1))
    occ = np.array([node["occurrences"] for node in nodes], dtype=float)
    sizes = 30 + 400 * occ / max(occ.max(), 1e-12)
    longest = max(n["length"] for n in nodes)
    fig = Figure(figsize=(max(6, 0.8 * len(roots)), 4 + 0.6 * longest))
    ax = fig.add_subplot()
    for edge in edges:
        (x0, y0), (x1, y1) = pos[edge["source"]], pos[edge["target"]]
        style = "-" if edge["kind"] == "parent" else "--"
        ax.plot([x0, x1], [y0, y1], style, color="0.6", lw=0.8, zorder=1)
    xs = [pos[n["id"]][0] for n in nodes]
    ys = [pos[n["id"]][1] for n in nodes]
    colours = ["tab:blue" if n["kind"] == "primitive" else "tab:orange" for n in nodes]
    ax.scatter(xs, ys, s=sizes.tolist(), c=colours, zorder=2, edgecolors="k", linewidths=0.5)
    for n, x, y in zip(nodes, xs, ys, strict=True):
        ax.annotate(str(n["id"]), (x, y), fontsize=6, ha="center", va="center", zorder=3)
    ax.set_xticks(range(len(roots)), [str(r) for r in roots], fontsize=7)
    ax.set_yticks([-(k - 1) for k in range(1, longest + 1)], [str(k) for k in range(1, longest + 1)])
    ax.set_xlabel("root primitive")
    ax.set_ylabel("length (primitive steps)")
    ax.set_title(title)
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


def plot_factoring(
    synthetic: list[dict],
    walker: dict | None,
    out: str | Path,
    *,
    beam_widths: Sequence[int],
    walker_lengths: Sequence[int] = (),
    walker_beam_width: int | None = None,
) -> Figure:
    """The figure of ``recipes/factoring.py``: synthetic recovery and distance against length (top), walker
    distances and prediction errors (bottom), from the recipe's per-target records.

    Args:
        synthetic: one dict per synthetic target (``kind``, ``length``, ``beam<w>``, ``beam<w>_recovered``,
            ``hill``, ``hill_recovered``, ``random_sequences``, ``identity``).
        walker: the walker result (``targets`` and ``planted`` records), or ``None`` for the synthetic part only.
        out: the PNG path.

    Keyword Args:
        beam_widths: the synthetic beam widths; walker_lengths and walker_beam_width: the walker settings.
    """
    fig = Figure(figsize=(12, 9))
    axes = fig.subplots(2, 2)
    lengths = sorted({int(r["length"]) for r in synthetic if r["kind"] != "random"})

    def curve(kind, key):
        return [
            sum(float(r[key]) for r in rs) / len(rs)
            for rs in (
                [r for r in synthetic if r["kind"] == kind and r["length"] == length] for length in lengths
            )
        ]

    ax = axes[0, 0]
    for width in beam_widths:
        ax.plot(lengths, curve("planted", f"beam{width}_recovered"), "o-", label=f"beam {width}")
    ax.plot(lengths, curve("planted", "hill_recovered"), "s--", color="k", label="hill climb")
    if walker is not None:
        walker_rate = [
            sum(r["fitted"] for r in rs) / len(rs)
            for rs in ([r for r in walker["planted"] if r["length"] == length] for length in lengths)
        ]
        ax.plot(
            lengths,
            walker_rate,
            "^:",
            color="tab:red",
            label=f"walker primitives, beam {walker_beam_width}",
        )
    ax.set(
        xlabel="planted sequence length",
        ylabel="planted sequence recovered",
        ylim=(-0.05, 1.05),
        title="Synthetic: recovery of planted sequences (fitted targets)",
        xticks=lengths,
    )
    ax.legend(fontsize=8)

    ax = axes[0, 1]
    widest = max(beam_widths)
    for kind, color in (("planted", "tab:blue"), ("noisy", "tab:orange")):
        ident = curve(kind, "identity")
        for key, style, name in (
            (f"beam{widest}", "o-", f"beam {widest}"),
            ("hill", "s--", "hill climb"),
            ("random_sequences", "x:", "random sequences"),
        ):
            ratio = [v / i for v, i in zip(curve(kind, key), ident, strict=True)]
            ax.plot(lengths, ratio, style, color=color, label=f"{kind}: {name}")
    randoms = [r for r in synthetic if r["kind"] == "random"]
    if randoms:
        ratio = sum(r[f"beam{widest}"] / r["identity"] for r in randoms) / len(randoms)
        ax.axhline(ratio, color="gray", ls="-.", label=f"random targets: beam {widest}")
    ax.set(
        xlabel="planted sequence length",
        ylabel="distance reached / identity's distance",
        title="Synthetic: how close the search gets",
        xticks=lengths,
        ylim=(0, None),
    )
    ax.legend(fontsize=7)

    if walker is not None:
        rows = walker["targets"]
        ls = [length for length in walker_lengths if any(r["length"] == length for r in rows)]

        def wmean(length, key):
            values = [r[key] for r in rows if r["length"] == length and not math.isnan(r[key])]
            return sum(values) / len(values) if values else math.nan

        for ax, keys, ylabel, title in (
            (
                axes[1, 0],
                [("identity", "identity"), ("single", "best single skill"), ("factored", "factored")],
                "geodesic distance to the fitted target",
                "Walker: distance reached",
            ),
            (
                axes[1, 1],
                [
                    ("error_no_change", "no change"),
                    ("error_target", "fitted target"),
                    ("error_factored", "factored sequence"),
                    ("error_single", "best single skill"),
                    ("error_points", "factored on points"),
                    ("error_executed", "executed skills (where skills ran)"),
                ],
                "L-step prediction error (normalised obs.)",
                "Walker: predicting the goal observations",
            ),
        ):
            bar = 0.8 / len(keys)
            for i, (key, name) in enumerate(keys):
                ax.bar(
                    [x + (i - (len(keys) - 1) / 2) * bar for x in ls],
                    [wmean(x, key) for x in ls],
                    bar,
                    label=name,
                )
            ax.set(xlabel="L (agent steps from start to goal)", ylabel=ylabel, title=title, xticks=ls)
            ax.set_ylim(0, ax.get_ylim()[1] * 1.3)  # room for the legend above the bars
            ax.legend(fontsize=8, ncol=3, loc="upper center")
    else:
        for ax in axes[1]:
            ax.set_axis_off()
    fig.suptitle("Factoring target rotations into skills (paper, section 3.4)")
    return _save(fig, out)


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
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7, loc="upper left")
    ax.grid(alpha=0.3)
    if caption:
        fig.suptitle(caption, fontsize=10)
    return _save(fig, out)
