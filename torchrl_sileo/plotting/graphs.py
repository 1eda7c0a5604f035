"""The skill graph of a :class:`~torchrl_sileo.skills.SkillLibrary`, drawn."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from torchrl_sileo.plotting._common import _save
from torchrl_sileo.skills.library import SkillLibrary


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
