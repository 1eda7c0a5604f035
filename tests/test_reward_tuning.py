"""Skill rotations tuned on the reward through a reward head: a planted rotation recovered from a perturbed one,
the windows, what is left untouched, bad input, and the agent's setting."""

from __future__ import annotations

import pytest
import torch

from tests.test_sileo_agent import _tiny_agent
from tests.test_train_recipe import _compose
from torchrl_sileo import RotationWorldModel, SimplexSphere, SubspaceRotations
from torchrl_sileo.agents import RewardTuning
from torchrl_sileo.agents.registry import AGENTS
from torchrl_sileo.agents.reward_tuning import window_starts
from torchrl_sileo.config import validate
from torchrl_sileo.geometry import random_rotation

N, R, EPISODES, LENGTH = 16, 4, 24, 8


def _world(seed: int = 0):
    """A model whose slot 0 turns a known subspace by a perturbation of the planted ``Q``, the planted world's
    episodes (``z' = unembed(R embed(z))``) and a linear reward head on the sphere."""
    g = torch.Generator().manual_seed(seed)
    sphere = SimplexSphere(N, 8)
    model = RotationWorldModel(
        N, 2, embedding=sphere, primitives=SubspaceRotations(2, N, R, min_transitions=0)
    )
    basis = torch.linalg.qr(torch.randn(N, R, generator=g))[0]
    model.primitives.basis.copy_(basis)
    truth = random_rotation(R, generator=g)
    skew = 0.3 * torch.randn(R, R, generator=g)
    start = truth @ torch.linalg.matrix_exp(skew - skew.T)
    model.set_rotation(0, model.primitives.lift(truth))
    z = [sphere.unembed(torch.randn(EPISODES, N, generator=g))]
    with torch.no_grad():
        for _ in range(LENGTH):
            z.append(model.predict(z[-1], torch.zeros(EPISODES, dtype=torch.long)))
    z = torch.stack(z, 1)  # (episodes, LENGTH + 1, N)
    model.set_rotation(0, model.primitives.lift(start))
    head = torch.nn.Linear(N, 1, bias=False)
    torch.nn.init.normal_(head.weight, generator=g)

    def reward(latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return head(sphere.embed(latent))

    boundary = torch.zeros(EPISODES, LENGTH, dtype=torch.bool)
    boundary[:, -1] = True
    latent, next_latent = z[:, :-1].reshape(-1, N), z[:, 1:].reshape(-1, N)
    with torch.no_grad():
        target = reward(latent, None).squeeze(-1)
    data = dict(latent=latent, action=torch.zeros(latent.shape[0], 1), target=target,
                skill=torch.zeros(latent.shape[0], dtype=torch.long),
                valid=torch.ones(latent.shape[0], dtype=torch.bool), boundary=boundary.reshape(-1),
                next_latent=next_latent)  # fmt: skip
    return model, truth, start, head, reward, data


def _tune(model, reward, data, tuning: RewardTuning) -> int:
    return tuning(
        model, reward, data["latent"], data["action"], data["target"], data["skill"], data["valid"],
        data["boundary"], next_latent=data["next_latent"], generator=torch.Generator().manual_seed(1),
    )  # fmt: skip


@pytest.mark.timeout(120)
def test_tuning_recovers_a_planted_rotation_from_a_perturbed_one_and_leaves_the_head_alone():
    model, truth, start, head, reward, data = _world()
    windows = _tune(model, reward, data, RewardTuning(300, lr=1e-2, consistency_coef=1.0, anchor_coef=0.0))
    assert windows == EPISODES * (LENGTH - 3)  # windows of 4 steps in each episode of 8
    tuned = model.primitives.subspace_rotations[0]
    assert float((tuned - truth).norm()) < 0.05 * float((start - truth).norm())
    torch.testing.assert_close(
        tuned, start @ model.primitives.correction[0]
    )  # written as the slot's correction
    torch.testing.assert_close(model.primitives.subspace_rotations[1], torch.eye(R))  # slot 1: no window
    assert head.weight.grad is None  # the gradient of the rotations alone


@pytest.mark.timeout(120)
def test_the_anchor_holds_the_rotations_where_they_are():
    model, _, start, _, reward, data = _world()
    _tune(model, reward, data, RewardTuning(100, lr=1e-2, anchor_coef=1e6))
    torch.testing.assert_close(model.primitives.subspace_rotations[0], start, atol=1e-3, rtol=0)


def test_windows_stay_in_an_episode_and_in_valid_steps():
    valid = torch.ones(12, dtype=torch.bool)
    valid[4] = False
    boundary = torch.zeros(12, dtype=torch.bool)
    boundary[7] = True  # the last step of an episode may end a window (5-7), not be inside one (6-8, 7-9)
    assert window_starts(valid, boundary, 3).tolist() == [0, 1, 5, 8, 9]
    assert window_starts(valid, boundary, 13).numel() == 0
    model, _, start, _, reward, data = _world()
    data["valid"] = torch.zeros_like(data["valid"])
    assert _tune(model, reward, data, RewardTuning(5)) == 0  # no window: nothing changes
    torch.testing.assert_close(model.primitives.subspace_rotations[0], start)


def test_bad_input_names_the_problem():
    model, _, _, _, reward, data = _world()
    with pytest.raises(ValueError, match=r"steps must be"):
        RewardTuning(0)
    with pytest.raises(ValueError, match=r"every input must hold the same"):
        _tune(model, reward, {**data, "target": data["target"][:-1]}, RewardTuning(5))
    whole = RotationWorldModel(N, 2, embedding=SimplexSphere(N, 8))
    with pytest.raises(ValueError, match=r"RewardTuning needs primitives that share a subspace"):
        _tune(whole, reward, data, RewardTuning(5))


def test_the_agents_setting_needs_rotations_in_a_subspace_of_the_latent():
    tuning = _tiny_agent(dynamics_space="latent", latent_dim=32, reward_tune_steps=5).reward_tuning
    assert (tuning.steps, tuning.consistency_coef) == (5, 0.1)
    tuning = _tiny_agent(
        dynamics_space="latent", latent_dim=32, reward_tune_steps=5, reward_tune_consistency=1.0
    ).reward_tuning
    assert tuning.consistency_coef == 1.0
    assert _tiny_agent(dynamics_space="latent", latent_dim=32).reward_tuning is None
    for kwargs in ({}, {"dynamics_space": "latent", "latent_dim": 32, "subspace_dim": None},
                   {"dynamics_space": "latent", "latent_dim": 32, "latent_learner": "generators"}):  # fmt: skip
        with pytest.raises(ValueError, match=r"reward_tune_steps needs rotations that share a subspace"):
            _tiny_agent(reward_tune_steps=5, **kwargs)
    base = [
        "agent=sileo",
        "budget=tiny",
        "agent.skills.pretrain_steps=40",
        "agent.skills.reward_tune_steps=5",
    ]
    with pytest.raises(
        ValueError, match=r"^agent.skills.reward_tune_steps must be 0 unless the rotations share"
    ):
        validate(_compose(*base))
    with pytest.raises(ValueError, match=r"^agent.skills.reward_tune_steps must be an integer >= 0"):
        validate(_compose(*base[:-1], "agent.skills.reward_tune_steps=-1"))
    for value in ("-0.5", "nan"):
        with pytest.raises(
            ValueError, match=r"^agent.skills.reward_tune_consistency must be a finite number >= 0"
        ):
            validate(_compose(*base, f"agent.skills.reward_tune_consistency={value}"))
    validate(_compose(*base, "agent.dynamics_space=latent", "agent.skills.subspace_dim=4"))
    cfg = _compose(*base, "agent.dynamics_space=latent", "agent.skills.subspace_dim=4",
                   "agent.skills.reward_tune_consistency=1.0")  # fmt: skip
    assert (
        AGENTS["sileo"](cfg, 5, 2, 0.99).reward_tuning.consistency_coef == 1.0
    )  # the config reaches the agent
