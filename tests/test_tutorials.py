"""The sphinx-gallery tutorials of docs/tutorials, executed small (``SILEO_TUTORIAL_QUICK=1``), each with a check
of what it claims: they are executed here, not when the docs are built."""

from __future__ import annotations

import runpy
from pathlib import Path

import pytest
import torch

TUTORIALS = Path(__file__).resolve().parents[1] / "docs" / "tutorials"


def _run(name: str, monkeypatch) -> dict:
    pytest.importorskip("dm_control")
    monkeypatch.setenv("SILEO_TUTORIAL_QUICK", "1")
    monkeypatch.setenv("MUJOCO_GL", "egl")
    return runpy.run_path(str(TUTORIALS / name), run_name="__tutorial__")


def test_every_tutorial_is_tested():
    assert sorted(p.name for p in TUTORIALS.glob("plot_*.py")) == [
        "plot_01_fit_rotations.py", "plot_02_pruner_collector.py", "plot_03_planning.py",
    ]  # fmt: skip


@pytest.mark.timeout(180)
def test_fit_rotations_beats_no_change_on_held_out_walker_transitions(monkeypatch):
    out = _run("plot_01_fit_rotations.py", monkeypatch)
    assert out["ratios"]["raw"] < 1.0  # the fitted rotations predict held-out steps better than no change
    stored = out["buffer"][:]
    assert "primitives" not in stored.keys() and ("next", "primitives") in stored.keys(True)  # stored once
    data, library = out["data"], out["library"]
    assert data.shape[0] == int(stored["next", "skill_length"].sum())
    assert torch.equal(data["skill"], library.nearest_primitive(data["action"]))  # the executed primitives
    assert bool(out["standardised"].embedding.stat_count > 0)  # fit() fitted the unfitted standardisation


@pytest.mark.timeout(180)
def test_pruning_in_the_collector_adds_composites_and_the_mask_follows(monkeypatch):
    out = _run("plot_02_pruner_collector.py", monkeypatch)
    library = out["library"]
    assert len(out["summary"].transitions) > 0 and int(library.is_composite.sum()) > 0
    assert torch.equal(out["env"].full_action_spec["skill"].mask, library.active)
    for k in library.is_composite.nonzero().flatten().tolist():  # composites execute known primitives
        sequence = library.sequence[k][library.sequence[k] >= 0]
        assert len(sequence) >= 2 and bool((library.parent[sequence] < 0).all())


@pytest.mark.timeout(180)
def test_planning_returns_finite_returns_for_the_planner_and_the_baseline(monkeypatch):
    out = _run("plot_03_planning.py", monkeypatch)
    for name in ("planner", "uniform skills"):
        returns = out["returns"][name]
        assert returns.shape == (out["EVAL_EPISODES"],) and bool(torch.isfinite(returns).all())
    skills = out["rollout"]["skill"]  # the last rollout's (uniform): usable skills only
    assert bool(out["model"].usable_mask[skills].all())
    assert float(out["reward"].r_squared(out["data"])) > 0.5
