"""The sphere scale chosen from data (``world_model/sphere_scale.py``) and the embedding's settable scale."""

from __future__ import annotations

import math

import pytest
import torch

from torchrl_sileo import RotationWorldModel, SphereEmbedding, choose_sphere_scale
from torchrl_sileo.geometry import geodesic_distance
from torchrl_sileo.world_model import default_sphere_scales

D = 6


def _small_rotation(n: int, angle: float, generator: torch.Generator) -> torch.Tensor:
    a = torch.randn(n, n, generator=generator, dtype=torch.float64)
    return torch.linalg.matrix_exp(angle * (a - a.T) / 2)


def planted_world(s0: float, episodes: int = 6, steps: int = 60, seed: int = 0):
    """Observations that rotate exactly on the sphere of scale ``s0`` after standardisation: two skills with
    known rotations, random-walk observations, episode ids."""
    g = torch.Generator().manual_seed(seed)
    rotations = torch.stack([_small_rotation(D + 1, 0.3, g) for _ in range(2)])
    x0 = torch.randn(episodes * steps, D, generator=g, dtype=torch.float64) * 3 + 1
    truth = SphereEmbedding(D, sphere_scale=s0, normalization="fixed", dtype=torch.float64)
    truth.fit(x0)
    skill = torch.randint(2, (episodes * steps,), generator=g)
    x_next = truth.unembed((rotations[skill] @ truth.embed(x0).unsqueeze(-1)).squeeze(-1))
    episode = torch.arange(episodes).repeat_interleave(steps)
    return x0, skill, x_next, episode, rotations


def _model() -> RotationWorldModel:
    return RotationWorldModel(D, 2, normalization="fixed", identity_prior=0.0, dtype=torch.float64)


@pytest.mark.parametrize("by_episode", [True, False])
def test_picks_the_planted_scale_and_recovers_the_rotations(by_episode):
    s0 = math.sqrt(D) / 2  # on the default grid
    x, skill, x_next, episode, rotations = planted_world(s0)
    model = _model()
    model.fit_normalization(x)  # the same standardisation as the planted world's
    choice = choose_sphere_scale(
        model, model.transitions_batch(x, skill, x_next), episode=episode if by_episode else None
    )
    assert choice.candidates == default_sphere_scales(D)
    assert choice.sphere_scale == pytest.approx(s0) and model.embedding.sphere_scale == choice.sphere_scale
    assert choice.by_episode is by_episode and choice.folds == 3
    best = choice.candidates.index(choice.sphere_scale)
    assert choice.scores[best] < 1e-8  # exact at s0
    assert all(score > 1e-4 for i, score in enumerate(choice.scores) if i != best)
    # refitted on all transitions: the planted rotations and exact predictions
    assert float(geodesic_distance(model.rotations, rotations).max()) < 1e-6
    assert torch.allclose(model.predict(x, skill), x_next, atol=1e-8)


def test_another_planted_scale_off_the_default_grid():
    x, skill, x_next, episode, rotations = planted_world(5.0, seed=3)
    model = _model()
    model.fit_normalization(x)
    choice = choose_sphere_scale(model, model.transitions_batch(x, skill, x_next), episode=episode,
                                 candidates=(0.5, 2.0, 5.0, 20.0), folds=2)  # fmt: skip
    assert choice.sphere_scale == 5.0 and choice.scores[2] == min(choice.scores)
    assert float(geodesic_distance(model.rotations, rotations).max()) < 1e-6


def test_the_choice_refits_only_the_given_skills():
    x, skill, x_next, episode, _ = planted_world(1.0)
    model = _model()
    model.fit_normalization(x)
    only_zero = skill == 0
    choose_sphere_scale(model, model.transitions_batch(x[only_zero], skill[only_zero], x_next[only_zero]),
                        [0], episode=episode[only_zero])  # fmt: skip
    assert model.primitive_usable.tolist() == [True, False]


def test_setting_the_scale_clears_the_cache_and_checkpoints_keep_it():
    x = torch.randn(50, D, generator=torch.Generator().manual_seed(0))
    embedding = SphereEmbedding(D, normalization="fixed")
    embedding.fit(x)
    before = embedding.embed(x)
    embedding.sphere_scale = 0.7
    fresh = SphereEmbedding(D, normalization="fixed", sphere_scale=0.7)
    fresh.fit(x)
    assert not torch.allclose(embedding.embed(x), before)
    assert torch.equal(embedding.embed(x), fresh.embed(x)) and torch.equal(
        embedding.unembed(before), fresh.unembed(before)
    )
    with pytest.raises(ValueError, match="sphere_scale must be a finite number > 0.0, got -1.0"):
        embedding.sphere_scale = -1.0
    assert embedding.sphere_scale == 0.7


def test_state_dict_round_trip_keeps_the_chosen_scale():
    x, skill, x_next, episode, _ = planted_world(math.sqrt(D) * 2, seed=1)
    model = _model()
    model.fit_normalization(x)
    choice = choose_sphere_scale(model, model.transitions_batch(x, skill, x_next), episode=episode)
    assert choice.sphere_scale == pytest.approx(math.sqrt(D) * 2)
    restored = _model()
    restored.load_state_dict(model.state_dict())
    assert restored.embedding.sphere_scale == model.embedding.sphere_scale
    assert restored.embedding.same_as(model.embedding)
    assert torch.equal(restored.predict(x, skill), model.predict(x, skill))


def test_an_old_checkpoint_without_the_scale_loads_with_the_constructor_scale():
    model = RotationWorldModel(D, 2, normalization="fixed", sphere_scale=3.0)
    state = model.state_dict()
    del state["embedding.stored_sphere_scale"]  # written before the scale was saved
    restored = RotationWorldModel(D, 2, normalization="fixed", sphere_scale=3.0)
    restored.load_state_dict(state)  # strict
    assert restored.embedding.sphere_scale == 3.0
    default = RotationWorldModel(D, 2, normalization="fixed")
    default.load_state_dict(state)
    assert default.embedding.sphere_scale == math.sqrt(D)


def test_a_tie_keeps_the_current_scale():
    # no skill is usable in any fold (too few transitions for the rule): every candidate scores as no change
    x, skill, x_next, episode, _ = planted_world(1.0)
    model = RotationWorldModel(D, 2, normalization="fixed", min_transitions=10_000, dtype=torch.float64)
    model.fit_normalization(x)
    choice = choose_sphere_scale(model, model.transitions_batch(x, skill, x_next), episode=episode)
    assert all(score == pytest.approx(1.0) for score in choice.scores)
    assert choice.sphere_scale == math.sqrt(D) == model.embedding.sphere_scale


def test_folds_predict_with_the_skills_the_refitted_model_will_use():
    # each skill has about 180 transitions, 120 per fit fold: a rule of 150 holds on all of them, never in a fold
    s0 = math.sqrt(D) / 2
    x, skill, x_next, episode, _ = planted_world(s0)
    model = RotationWorldModel(D, 2, normalization="fixed", identity_prior=0.0, min_transitions=150,
                               dtype=torch.float64)  # fmt: skip
    model.fit_normalization(x)
    assert int(torch.bincount(skill).min()) >= 150
    choice = choose_sphere_scale(model, model.transitions_batch(x, skill, x_next), episode=episode)
    assert choice.sphere_scale == pytest.approx(s0) and min(choice.scores) < 1e-8
    assert model.primitive_usable.all()


def test_a_model_without_a_sphere_embedding_is_refused():
    x, skill, x_next, _, _ = planted_world(1.0)
    model = _model()
    model.embedding = torch.nn.Identity()  # e.g. a learned embedding: it has no sphere scale to choose
    with pytest.raises(
        ValueError, match="model must embed observations with a SphereEmbedding .* got Identity"
    ):
        choose_sphere_scale(model, model.transitions_batch(x, skill, x_next))
