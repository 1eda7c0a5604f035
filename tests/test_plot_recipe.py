"""recipes/plot.py and torchrl_sileo/plotting/: the drawn data and the sweep table against known answers."""

from __future__ import annotations

import csv
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_sileo.plotting import (
    curve,
    plot_learning_curves,
    plot_pruning_curves,
    plot_skill_graph,
    read_reference,
    summarize_sweep,
    summarize_transfer,
)
from torchrl_sileo.skills.library import SkillLibrary

PNG = b"\x89PNG\r\n\x1a\n"
ROOT = Path(__file__).resolve().parents[1]


def _plot_cli():
    spec = importlib.util.spec_from_file_location("plot_recipe", ROOT / "recipes" / "plot.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.main


def _write(path: Path, header: str, rows: list[tuple]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(header + "\n" + "".join(",".join(map(str, r)) + "\n" for r in rows))


def _band(ax, index: int) -> tuple[np.ndarray, np.ndarray]:
    """The (x, y) outline of the index-th min-max spread drawn by fill_between."""
    vertices = ax.collections[index].get_paths()[0].vertices
    return vertices[:, 0], vertices[:, 1]


def test_curve_mean_and_spread_over_common_steps():
    steps, mean, low, high = curve({"a": {0: 1.0, 10: 3.0, 20: 5.0}, "b": {0: 3.0, 10: 5.0}})
    np.testing.assert_array_equal(steps, [0, 10])
    np.testing.assert_allclose(mean, [2.0, 4.0])
    np.testing.assert_allclose(low, [1.0, 3.0])
    np.testing.assert_allclose(high, [3.0, 5.0])


@pytest.mark.parametrize("task", ["walker-walk", "dog-run", "dog-walk", "humanoid-run", "humanoid-walk"])
def test_published_curves_are_packaged(task):
    seeds = read_reference(task)
    assert len(seeds) == 3
    steps, mean, _, _ = curve(seeds)
    assert steps[0] == 0 and steps[1] == 100_000  # env steps, one point per 100k
    if task == "walker-walk":
        assert mean[1] == pytest.approx(961.9, abs=0.1)  # the README's quick figure


def _eval_runs(tmp_path: Path) -> str:
    # env steps = 2 x agent steps (action repeat 2)
    for seed, last in ((1, 300.0), (2, 500.0)):
        _write(tmp_path / f"seed{seed}" / "eval.csv", "step,reward,seed,agent_step",
               [(0, 30.0, seed, 0), (10000, last, seed, 5000)])  # fmt: skip
    return str(tmp_path / "seed*")


@pytest.mark.parametrize(("x", "ours_x", "published_x"), [("env_steps", [0, 200_000], [0, 100_000, 200_000]),
                                                          ("updates", [0, 100_000], [0, 50_000, 100_000])])  # fmt: skip
def test_learning_curves_draw_the_mean_over_seeds_and_the_published_points(x, ours_x, published_x, tmp_path):
    for seed, last in ((1, 300.0), (2, 500.0)):
        _write(tmp_path / f"seed{seed}" / "eval.csv", "step,reward,seed,agent_step",
               [(0, 30.0, seed, 0), (200_000, last, seed, 100_000)])  # fmt: skip
    out = tmp_path / "curves.png"
    fig = plot_learning_curves("walker-walk", {"ours": str(tmp_path / "seed*")}, out, random=45.0, x=x)
    assert out.read_bytes()[:8] == PNG
    ax = fig.axes[0]
    ours, published = ax.lines[:2]
    (random,) = [line for line in ax.lines if line.get_label().startswith("random")]
    np.testing.assert_array_equal(ours.get_xdata(), ours_x)
    np.testing.assert_allclose(ours.get_ydata(), [30.0, 400.0])  # mean of 300 and 500
    xs, ys = _band(ax, 0)
    assert set(np.round(ys, 6)) == {30.0, 300.0, 500.0}  # the min-max spread
    # the published points inside the range run, as markers only, at their mean over seeds
    np.testing.assert_array_equal(published.get_xdata(), published_x)
    assert published.get_linestyle() == "None" and published.get_marker() == "s"
    assert published.get_ydata()[1] == pytest.approx(961.9, abs=0.1)
    assert random.get_ydata()[0] == 45.0  # random actions
    assert ax.get_xlim()[1] == pytest.approx(1.05 * ours_x[-1])  # zoomed to the range that was run
    labels = ax.get_legend_handles_labels()[1]
    assert labels[0] == "ours (2 seeds)"
    assert "updates" in ax.get_xlabel() if x == "updates" else "environment steps" in ax.get_xlabel()
    # step ticks in thousands: 100k, not 100000
    assert ax.xaxis.get_major_formatter()(ours_x[-1], 0) == f"{ours_x[-1] // 1000}k"


def test_learning_curves_count_distinct_seeds_and_keep_short_runs_readable(tmp_path):
    for folder in ("a", "b"):  # two folders of the same seed
        _write(
            tmp_path / folder / "eval.csv",
            "step,reward,seed,agent_step",
            [(1000, 20.0, 1, 500), (2000, 40.0, 1, 1000)],
        )
    fig = plot_learning_curves("walker-walk", {"ours": str(tmp_path / "*")}, tmp_path / "c.png")
    ax = fig.axes[0]
    assert ax.get_legend_handles_labels()[1][0] == "ours (2 runs, 1 seed)"
    assert ax.get_xlim()[1] == pytest.approx(2100.0)  # not stretched to the published 100k
    assert ax.lines[1].get_xdata().tolist() == [0]  # the only published point inside the range
    assert any("none after 0" in t.get_text() for t in ax.texts)


def test_learning_curves_bad_input(tmp_path):
    runs = {"ours": _eval_runs(tmp_path)}
    out = tmp_path / "c.png"
    with pytest.raises(ValueError, match="task must be one of"):
        plot_learning_curves("cheetah-fly", runs, out)
    with pytest.raises(ValueError, match=r"x must be one of \['env_steps', 'updates'\], got 'time'"):
        plot_learning_curves("walker-walk", runs, out, x="time")
    with pytest.raises(ValueError, match="no eval.csv in the folders matching"):
        plot_learning_curves("walker-walk", {"none": str(tmp_path / "nothing*")}, out)
    _write(tmp_path / "old" / "eval.csv", "step,reward,seed", [(0, 1.0, 1)])  # no agent_step column
    with pytest.raises(ValueError, match=r"eval.csv must have the columns \['agent_step', 'reward'\]"):
        plot_learning_curves("walker-walk", {"old": str(tmp_path / "old")}, out, x="updates")
    assert not out.exists()


def test_pruning_curves_sum_primitives_and_composites(tmp_path):
    header = "step,agent_step,skills/primitives,skills/composites"
    _write(tmp_path / "seed1" / "skills.csv", header, [(100, 50, 16, 0), (200, 100, 14, 30)])
    _write(tmp_path / "seed2" / "skills.csv", header, [(100, 50, 16, 0), (200, 100, 12, 10)])
    out = tmp_path / "pruning.png"
    fig = plot_pruning_curves({"sileo": str(tmp_path / "seed*")}, out)
    assert out.read_bytes()[:8] == PNG
    skills_ax, composites_ax = fig.axes
    np.testing.assert_array_equal(skills_ax.lines[0].get_xdata(), [50, 100])  # updates
    np.testing.assert_allclose(skills_ax.lines[0].get_ydata(), [16.0, 33.0])  # (44 + 22) / 2
    np.testing.assert_allclose(composites_ax.lines[0].get_ydata(), [0.0, 20.0])
    assert set(np.round(_band(composites_ax, 0)[1], 6)) == {0.0, 10.0, 30.0}
    env = plot_pruning_curves({"sileo": str(tmp_path / "seed*")}, out, x="env_steps")
    np.testing.assert_array_equal(env.axes[0].lines[0].get_xdata(), [100, 200])
    with pytest.raises(ValueError, match="no skills.csv"):
        plot_pruning_curves({"tdmpc2": str(tmp_path / "none*")}, out)


def test_skill_graph_from_its_json(tmp_path):
    lib = SkillLibrary(2, max_skills=8, max_length=4)
    a = lib.add_primitive(torch.tensor([1.0, 0.0]), step=0)
    b = lib.add_primitive(torch.tensor([0.0, 1.0]), step=0)
    ab = lib.add_composite(a, b, step=3)
    aba = lib.add_composite(ab, a, step=3)
    lib.record(torch.tensor([a, a, a, ab]))
    path = tmp_path / "graph_00000123.json"
    lib.to_json(path)
    out = tmp_path / "graph.png"
    fig = plot_skill_graph(path, out)
    assert out.read_bytes()[:8] == PNG
    ax = fig.axes[0]
    assert ax.get_title() == "skills at agent step 123 (4 skills)"
    assert len(ax.lines) == 4  # links: a -> ab, b -> ab (continuation), ab -> aba, a -> aba (continuation)
    assert [line.get_linestyle() for line in ax.lines].count("--") == 2
    points = ax.collections[0].get_offsets()
    rows = {int(t.get_text()): -int(round(y)) + 1 for t, (_, y) in zip(ax.texts, points, strict=True)}
    assert rows == {a: 1, b: 1, ab: 2, aba: 3}  # one row per length
    sizes = dict(zip([int(t.get_text()) for t in ax.texts], ax.collections[0].get_sizes(), strict=True))
    assert sizes[a] == pytest.approx(430.0) and sizes[ab] == pytest.approx(30 + 400 / 3)  # by occurrences
    direct = plot_skill_graph(lib).axes[0]  # the library itself draws the same way
    assert [line.get_xydata().tolist() for line in direct.lines] == [
        line.get_xydata().tolist() for line in ax.lines
    ]
    assert plot_skill_graph(path, out, title="mine").axes[0].get_title() == "mine"


def test_skill_graph_bad_input(tmp_path):
    with pytest.raises(ValueError, match="graph must be a skill-graph JSON file.*no such file"):
        plot_skill_graph(tmp_path / "missing.json", tmp_path / "g.png")
    (tmp_path / "bad.json").write_text("{nodes")
    with pytest.raises(ValueError, match="graph must be a skill-graph JSON file"):
        plot_skill_graph(tmp_path / "bad.json", tmp_path / "g.png")
    (tmp_path / "keys.json").write_text(json.dumps({"nodes": [{"id": 0}], "edges": []}))
    with pytest.raises(ValueError, match="graph nodes must have the keys"):
        plot_skill_graph(tmp_path / "keys.json", tmp_path / "g.png")
    node = {"id": 0, "kind": "primitive", "length": 1, "sequence": [0], "occurrences": 1.0}
    (tmp_path / "edge.json").write_text(json.dumps({"nodes": [node], "edges": [{"source": 0, "target": 5}]}))
    with pytest.raises(ValueError, match="graph edges must link two of its nodes' ids"):
        plot_skill_graph(tmp_path / "edge.json", tmp_path / "g.png")
    assert not (tmp_path / "g.png").exists()


def _sweep(tmp_path: Path) -> Path:
    """Two settings of agent.skills.deviation: 3 seeds with last rewards 10, 20, 60 and 2 with 5, 7; the first
    eval row of every run (999) is not the last one; one run died before its first evaluation."""
    sweep = tmp_path / "sweep"
    runs = {("1.0", 1): 10, ("1.0", 2): 20, ("1.0", 3): 60, ("3.0", 1): 5, ("3.0", 2): 7, ("3.0", 3): None}
    for (deviation, seed), reward in runs.items():
        run = sweep / f"deviation={deviation}" / f"seed{seed}"
        (run / ".hydra").mkdir(parents=True)
        (run / ".hydra" / "overrides.yaml").write_text(
            f"- seed={seed}\n- +sweep=pruning\n- agent.skills.deviation={deviation}\n- budget=tiny\n"
        )
        if reward is not None:
            _write(
                run / "eval.csv", "step,reward,seed,agent_step", [(0, 999, seed, 0), (96, reward, seed, 48)]
            )
            _write(run / "skills.csv", "step,agent_step,skills/primitives,skills/composites",
                   [(96, 48, 4 + seed, 10 * seed)])  # fmt: skip
    return sweep


def test_sweep_summary_mean_and_std_over_seeds_per_setting(tmp_path, caplog):
    sweep = _sweep(tmp_path)
    summary = summarize_sweep(sweep, skills=True)
    first, second = summary.rows
    assert (first["agent.skills.deviation"], first["seeds"], first["env_steps"]) == ("1.0", 3, "96")
    assert first["reward_mean"] == pytest.approx(30.0)
    assert first["reward_std"] == pytest.approx(math.sqrt((20**2 + 10**2 + 30**2) / 3))  # ddof 0
    assert (first["primitives_mean"], first["composites_mean"]) == pytest.approx((6.0, 20.0))
    assert first["composites_std"] == pytest.approx(math.sqrt(200 / 3))
    assert (second["seeds"], second["reward_mean"], second["reward_std"]) == (2, pytest.approx(6.0), 1.0)
    assert "has no eval.csv: left out" in caplog.text
    lines = summary.markdown.splitlines()
    assert lines[0].endswith("5 runs, 2 settings; shared overrides: budget=tiny, sweep=pruning")
    assert lines[2:] == [
        "| agent.skills.deviation | seeds | env steps | reward | primitives | composites |",
        "|---|---|---|---|---|---|",
        "| 1.0 | 3 | 96 | 30.0 ± 21.6 | 6.0 ± 0.8 | 20.0 ± 8.2 |",
        "| 3.0 | 2 | 96 | 6.0 ± 1.0 | 5.5 ± 0.5 | 15.0 ± 5.0 |",
    ]
    assert (sweep / "summary.md").read_text() == summary.markdown + "\n"
    with (sweep / "summary.csv").open() as f:
        written = list(csv.DictReader(f))
    assert [float(r["reward_mean"]) for r in written] == pytest.approx([30.0, 6.0])
    assert list(written[0])[:3] == ["agent.skills.deviation", "seeds", "env_steps"]
    with pytest.raises(ValueError, match="sweep_dir must hold hydra runs"):
        summarize_sweep(tmp_path / "sweep" / "deviation=3.0" / "seed3")
    with pytest.raises(ValueError, match="sweep_dir must be a folder"):
        summarize_sweep(tmp_path / "nowhere")


def test_cli_subcommands(tmp_path, capsys):
    main = _plot_cli()
    sweep = _sweep(tmp_path)
    main(["sweep", str(sweep), "--out", str(tmp_path / "table")])
    assert "| 3.0 | 2 | 96 | 6.0 ± 1.0 |" in capsys.readouterr().out
    assert (tmp_path / "table.csv").exists() and (tmp_path / "table.md").exists()
    runs = f"ours={sweep}/deviation=1.0/seed*"
    main(["curves", "--task", "walker-walk", "--x", "updates", runs, "--out", str(tmp_path / "c.png")])
    main(["pruning", runs, "--out", str(tmp_path / "p.png")])
    lib = SkillLibrary(2, max_skills=4)
    lib.add_primitive(torch.tensor([1.0, 0.0]), step=0)
    lib.to_json(tmp_path / "graph_00000001.json")
    main(["graph", str(tmp_path / "graph_00000001.json"), "--out", str(tmp_path / "g.png")])
    assert all((tmp_path / name).read_bytes()[:8] == PNG for name in ("c.png", "p.png", "g.png"))
    with pytest.raises(ValueError, match="runs must be LABEL=GLOB"):
        main(["curves", "--task", "walker-walk", str(sweep)])
    with pytest.raises(SystemExit):
        main(["curves", "--task", "walker-walk", "--x", "time", runs])


def test_transfer_summary_groups_pairs_over_seeds(tmp_path):
    header = "agent,current_task,reference_task,action_distance_mean,dimension,reward_decrease,reward_decrease_pct\n"
    rows = {"seed1": [("walker-run", 4.0, -6.0, -20.0), ("walker-walk", 5.0, 1.0, 2.0)],
            "seed2": [("walker-run", 6.0, -2.0, -10.0)], "control": [("walker-walk", 7.0, -3.0, -8.0)]}  # fmt: skip
    for folder, lines in rows.items():
        (tmp_path / folder).mkdir()
        body = "".join(f"walker,walker-walk,{ref},{d},24,{dec},{pct}\n" for ref, d, dec, pct in lines)
        (tmp_path / folder / "table.csv").write_text(header + body)
    table = summarize_transfer([str(tmp_path / "seed*"), str(tmp_path / "control")]).splitlines()
    assert table[0] == "| Pair | runs | Action distance | dimension | Reward decrease |"
    assert set(table[2:]) == {
        "| walker-walk vs walker-run | 2 | 5.00 ± 1.00 | 24 | -4.0 ± 2.0 (-15.0% ± 5.0) |",
        "| walker-walk vs walker-walk | 2 | 6.00 ± 1.00 | 24 | -1.0 ± 2.0 (-3.0% ± 5.0) |",
    }
    with pytest.raises(ValueError, match="patterns must match folders holding a table.csv"):
        summarize_transfer(str(tmp_path / "nothing*"))
