"""A sweep's table: mean ± std over seeds per setting of a hydra multirun."""

from __future__ import annotations

import csv
import logging
import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

from torchrl_sileo.plotting._common import _mean_std, _read_csv

log = logging.getLogger(__name__)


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
