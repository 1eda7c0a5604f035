"""recipes/factoring.py: the synthetic world's known answers, the walker part on a planted buffer, its settings."""

from __future__ import annotations

import csv
import importlib.util
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict

from torchrl_sileo import RotationWorldModel, SkillLibrary
from torchrl_sileo.factoring import beam_evaluations, factor_rotation
from torchrl_sileo.geometry import geodesic_distance
from torchrl_sileo.plotting.factoring import walker_tables

ROOT = Path(__file__).resolve().parents[1]
SPEC = importlib.util.spec_from_file_location("factoring_recipe", ROOT / "recipes" / "factoring.py")
recipe = importlib.util.module_from_spec(SPEC)
sys.modules[SPEC.name] = recipe
SPEC.loader.exec_module(recipe)


def test_synthetic_world_recovers_planted_sequences(tmp_path):
    # K = 4 skills, up to 3: a beam of 16 = 4 ** 2 is exhaustive; noiseless goal observations
    subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "factoring.py"), "walker.enabled=false", "synthetic.dim=6",
         "synthetic.num_skills=4", "synthetic.max_length=3", "synthetic.targets_per_length=3",
         "synthetic.random_targets=3", "synthetic.points=12", "synthetic.observation_noise=0",
         "synthetic.noise_angle=0.1", "synthetic.beam_widths=[1,16]", "synthetic.hill_restarts=2",
         f"hydra.run.dir={tmp_path}"],
        capture_output=True, text=True, timeout=120, check=True,
    )  # fmt: skip
    with (tmp_path / "synthetic.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["kind"] for r in rows].count("planted") == 9 and [r["kind"] for r in rows].count("random") == 3
    for r in rows:
        assert r["unique"] == "True"
        assert float(r["fit_error"]) < 1e-8  # noiseless: the fitted target is the planted product
        # the exhaustive beam is optimal over all sequences: no baseline beats it
        best = float(r["beam16"])
        for baseline in ("beam1", "hill", "random_sequences"):
            assert best <= float(r[baseline]) + 1e-9
        if r["kind"] == "planted":
            assert r["beam16_recovered"] == "True" and best < 1e-8
            assert float(r["truth_distance"]) < 1e-8
        elif r["kind"] == "noisy":  # the product is 0.1 from the target: nothing closer than that in general
            assert float(r["truth_distance"]) == pytest.approx(0.1, abs=1e-8)
            assert best <= 0.1 + 1e-9
        else:
            assert best > 1.0 and r["beam16_recovered"] == "False"
    assert (tmp_path / "factoring.png").stat().st_size > 0
    assert "| planted | 3 | 3 |" in (tmp_path / "factoring.md").read_text()


def test_beam_evaluations_count_what_the_beam_scores():
    g = torch.Generator().manual_seed(0)
    skills = recipe.skill_rotations(6, 0.8, 5, g)
    torch.testing.assert_close(geodesic_distance(skills, torch.eye(6, dtype=torch.float64)),
                               torch.full((5,), 0.8, dtype=torch.float64))  # fmt: skip
    assert beam_evaluations(5, 3, 25) == 5 + 25 + 125
    assert beam_evaluations(5, 3, 4) == 5 + 20 + 20
    for width in (4, 25):
        result = factor_rotation(skills[0], skills, max_length=3, beam_width=width)
        assert result.scored == beam_evaluations(5, 3, width)


def test_walker_part_on_a_planted_buffer_fits_and_factors_the_executed_skills():
    # a world model with 3 planted skills and a buffer it generated itself: episode e executes skill e at every
    # step, so the pairs of a window L steps apart are moved by R_e^L, exactly
    g = torch.Generator().manual_seed(1)
    library = SkillLibrary(1, max_skills=4)
    model = RotationWorldModel(4, library=library, normalization="fixed", dtype=torch.float64)
    model.fit_normalization(torch.randn(64, 4, generator=g, dtype=torch.float64) * 3 + 1)
    skills = recipe.skill_rotations(5, 0.4, 3, g)
    for k in range(3):
        model.set_rotation(library.add_primitive(torch.zeros(1), step=0), skills[k])
    episodes = []
    for e in range(3):
        obs = [torch.randn(4, generator=g, dtype=torch.float64) * 3 + 1]
        for _ in range(24):
            obs.append(model.predict(obs[-1][None], torch.tensor([e]))[0])
        obs = torch.stack(obs)
        episodes.append(TensorDict(
            {"observation": obs[:-1], ("next", "observation"): obs[1:], "episode": torch.full((24,), e),
             "primitive": torch.full((24,), e)}, [24]))  # fmt: skip
    agent = SimpleNamespace(dynamics=model, library=library)
    trainer = SimpleNamespace(agent=agent, buffer=torch.cat(episodes), step=72)
    cfg = recipe.WalkerConfig(lengths=[1, 2], window=8, max_length=2, beam_width=9, planted_per_length=3)
    result = recipe.run_walker(cfg, trainer, g)
    # per L: 3 episodes x (24 - L + 1) starts, in windows of 8 consecutive starts
    assert [r["length"] for r in result["targets"]] == [1] * 9 + [2] * 6
    for r in result["targets"]:
        assert r["unique"] and r["factored"] < 1e-8 and r["identity"] > 0.3
        for key in ("error_target", "error_factored", "error_points", "error_executed"):
            assert r[key] < 1e-8, key
        assert r["error_no_change"] > 0.1 and r["steps"] == r["length"]
    assert result["usable"] == result["primitives"] == 3
    assert all(row["given"] and row["fitted"] for row in result["planted"])
    assert "| 2 | 6 | 1.00 |" in walker_tables(cfg, result)


@pytest.mark.parametrize(
    ("section", "key", "value", "match"),
    [
        ("synthetic", "dim", 2, r"synthetic.dim must be >= 3, got 2"),
        ("synthetic", "beam_widths", [], r"synthetic.beam_widths must be all >= 1, got \[\]"),
        ("walker", "window", 1, r"walker.window must be >= 2, got 1"),
    ],
)
def test_bad_settings_fail_before_running(section, key, value, match):
    cfg = recipe.FactoringConfig()
    setattr(getattr(cfg, section), key, value)
    with pytest.raises(ValueError, match=match):
        recipe.validate(cfg)
