"""The factoring recipe's figure and tables."""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

from matplotlib.figure import Figure

from torchrl_sileo.factoring import beam_evaluations
from torchrl_sileo.plotting._common import _save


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


def synthetic_tables(cfg, records: list[dict]) -> str:
    """The synthetic world's Markdown tables (``recipes/factoring.py``): recovery rate of the planted sequence,
    and distance reached / identity distance. ``cfg`` is the recipe's synthetic settings."""
    widths = cfg.beam_widths
    groups = defaultdict(list)
    for r in records:
        groups[r["kind"], r["length"]].append(r)

    def mean(rows, key):
        return sum(float(r[key]) for r in rows) / len(rows)

    evaluations = ", ".join(f"{w}: {beam_evaluations(cfg.num_skills, cfg.max_length, w)}" for w in widths)
    hill = mean(records, "hill_scored")
    lines = [
        f"Synthetic world: K = {cfg.num_skills} skills in SO({cfg.dim}) at distance {cfg.skill_angle} from the "
        f"identity; targets fitted from {cfg.points} matched points (goal noise {cfg.observation_noise}); "
        f"noisy targets {cfg.noise_angle} off the planted product; searches up to {cfg.max_length} skills. "
        f"Sequences scored per target: beam {evaluations}; hill climb {hill:.0f} on average; random sequences "
        f"{beam_evaluations(cfg.num_skills, cfg.max_length, max(widths))}.",
        "",
        "Planted sequence recovered (fraction of targets):",
        "",
        "| targets | length | n | " + " | ".join(f"beam {w}" for w in widths) + " | hill climb |",
        "|---" * (4 + len(widths)) + "|",
    ]
    for (kind, length), rows in sorted(groups.items()):
        if kind == "random":
            continue
        rates = [mean(rows, f"beam{w}_recovered") for w in widths] + [mean(rows, "hill_recovered")]
        lines.append(f"| {kind} | {length} | {len(rows)} | " + " | ".join(f"{x:.2f}" for x in rates) + " |")
    lines += [
        "",
        "Geodesic distance to the fitted target (mean; in parentheses, as a fraction of the identity's):",
        "",
        "| targets | length | identity | fit error | planted seq. | "
        + " | ".join(f"beam {w}" for w in widths)
        + " | hill climb | random seq. |",
        "|---" * (7 + len(widths)) + "|",
    ]
    for (kind, length), rows in sorted(groups.items()):
        ident = mean(rows, "identity")
        cells = [f"{ident:.3f}", f"{mean(rows, 'fit_error'):.3f}"]
        keys = (["truth_distance"] if kind != "random" else []) + [f"beam{w}" for w in widths]
        keys += ["hill", "random_sequences"]
        values = {key: mean(rows, key) for key in keys}
        cells.append(f"{values['truth_distance']:.3f}" if kind != "random" else "-")
        cells += [f"{values[k]:.3f} ({values[k] / ident:.2f})" for k in keys if k != "truth_distance"]
        lines.append(f"| {kind} | {length} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def walker_tables(cfg, result: dict) -> str:
    """The walker part's Markdown tables (``recipes/factoring.py``): its targets and the planted check. ``cfg``
    is the recipe's walker settings."""

    def mean(rows, key):
        values = [r[key] for r in rows if not math.isnan(float(r[key]))]
        return sum(float(v) for v in values) / len(values) if values else math.nan

    identity = result["skill_identity"]
    lines = [
        f"Walker-walk SILEO agent after {result['steps']} agent steps: {result['usable']} usable skills "
        f"({result['primitives']} primitives), geodesic distance from the identity {min(identity):.2f} to "
        f"{max(identity):.2f}. Targets fitted from {cfg.window} matched buffer pairs L agent steps apart; beam "
        f"width {cfg.beam_width}, up to {cfg.max_length} skills.",
        "",
        "Geodesic distance to the fitted target (identity, best single skill, factored sequence), the primitive "
        "steps of the factored sequence, and the mean L-step prediction error of the goal observations "
        "(normalised observation space, in-sample): no change, the fitted target rotation, the factored "
        "sequence, the best single skill, the sequence found by scoring Wahba's cost on the matched points "
        "instead, and the skills the agent executed (where it executed skills: number of windows).",
        "",
        "| L | targets | unique | identity | best single | factored | steps | error: no change | fitted target |"
        " factored | best single | factored on points | executed skills |",
        "|---" * 13 + "|",
    ]
    for length in cfg.lengths:
        rows = [r for r in result["targets"] if r["length"] == length]
        if not rows:
            lines.append(f"| {length} | 0 |" + " - |" * 11)
            continue
        executed = sum(not math.isnan(r["error_executed"]) for r in rows)
        cells = [f"{mean(rows, 'unique'):.2f}"] + [
            f"{mean(rows, k):.3f}" for k in ("identity", "single", "factored")
        ]
        cells.append(f"{mean(rows, 'steps'):.1f}")
        cells += [
            f"{mean(rows, k):.3f}"
            for k in ("error_no_change", "error_target", "error_factored", "error_single", "error_points")
        ]
        cells.append(f"{mean(rows, 'error_executed'):.3f} ({executed})" if executed else "-")
        lines.append(f"| {length} | {len(rows)} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Planted check on walker's primitives (fraction recovered; mean distance reached):",
        "",
        "| length | n | given target | fitted target | fit error | distance (given) | distance (fitted) |",
        "|---" * 7 + "|",
    ]
    for length in range(1, cfg.max_length + 1):
        rows = [r for r in result["planted"] if r["length"] == length]
        lines.append(
            f"| {length} | {len(rows)} | {mean(rows, 'given'):.2f} | {mean(rows, 'fitted'):.2f} | "
            f"{mean(rows, 'fit_error'):.2e} | {mean(rows, 'given_distance'):.2e} | "
            f"{mean(rows, 'fitted_distance'):.2e} |"
        )
    return "\n".join(lines)
