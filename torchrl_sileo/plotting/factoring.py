"""The factoring recipe's figure."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from matplotlib.figure import Figure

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
