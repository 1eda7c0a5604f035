"""QuadraticRewardModel: ridge regression on [x', x' * x', 1], against planted weights and the normal equations."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_sileo import DiscreteMPPIPlanner, QuadraticRewardModel, RotationWorldModel


def _data(n: int, d: int, weight: torch.Tensor, generator: torch.Generator, noise: float = 0.0) -> TensorDict:
    x = torch.randn(n, d, generator=generator)
    r = torch.cat([x, x * x, torch.ones(n, 1)], -1) @ weight + noise * torch.randn(n, 1, generator=generator)
    return TensorDict({("next", "observation"): x, ("next", "reward"): r}, [n])


def test_fit_recovers_planted_weights_and_scores_held_out_data():
    g = torch.Generator().manual_seed(0)
    weight = torch.randn(9, 1, generator=g)
    data = _data(600, 4, weight, g, noise=0.01)
    model = QuadraticRewardModel(4, ridge=0.0).fit(data[:500])
    torch.testing.assert_close(model.weight.float(), weight, atol=5e-3, rtol=0)
    assert float(model.r_squared(data[500:])) > 0.99
    out = model(data[500:].exclude(("next", "reward")))
    torch.testing.assert_close(out["next", "reward"], data[500:]["next", "reward"], atol=0.05, rtol=0)


def test_ridge_solves_the_regularised_normal_equations():
    g = torch.Generator().manual_seed(1)
    data = _data(30, 2, torch.randn(5, 1, generator=g), g, noise=0.5)
    model = QuadraticRewardModel(2, ridge=0.1).fit(data)
    x = data["next", "observation"].double()
    f = torch.cat([x, x * x, torch.ones(30, 1, dtype=torch.float64)], -1)
    expected = torch.linalg.solve(f.T @ f + 0.1 * 30 * torch.eye(5, dtype=torch.float64),
                                  f.T @ data["next", "reward"].double())  # fmt: skip
    torch.testing.assert_close(model.weight, expected)


def test_bad_inputs_name_the_key_and_change_nothing():
    model = QuadraticRewardModel(2)
    before = model.weight.clone()
    good = _data(10, 2, torch.ones(5, 1), torch.Generator().manual_seed(2))
    cases = [
        (good.exclude(("next", "reward")), r"\('next', 'reward'\) is missing"),
        (good.exclude(("next", "observation")), r"\('next', 'observation'\) is missing"),
        (good.clone().set(("next", "observation"), torch.zeros(10, 3)), r"shape \(\.\.\., 2\)"),
        (good.clone().set(("next", "reward"), torch.zeros(10, 2)), "one reward per transition"),
        (good.clone().set(("next", "reward"), torch.full((10, 1), float("nan"))), "reward"),
    ]
    for data, match in cases:
        with pytest.raises(ValueError, match=match):
            model.fit(data)
    assert torch.equal(model.weight, before)
    with pytest.raises(ValueError, match="ridge"):
        QuadraticRewardModel(2, ridge=-1.0)


def test_it_is_a_planner_reward_module():
    # Two skills on a line (stay, move right); the reward model learned -(x - 2)^2: the planner moves right.
    model = RotationWorldModel(1, max_skills=2, normalization="none")
    model.set_rotation(0, torch.eye(2))
    x = torch.linspace(-3, 3, 50).unsqueeze(-1)
    reward = QuadraticRewardModel(1, ridge=0.0).fit(
        TensorDict({("next", "observation"): x, ("next", "reward"): -((x - 2) ** 2)}, [50])
    )
    angle = torch.tensor(0.3)
    model.set_rotation(1, torch.tensor([[angle.cos(), -angle.sin()], [angle.sin(), angle.cos()]]))
    start = torch.zeros(1, 1)
    right = model.predict(start, torch.ones(1, dtype=torch.long))
    assert float(right) != 0.0
    planner = DiscreteMPPIPlanner(model, reward, horizon=1, num_samples=8, num_elites=2, iterations=2)
    planner.eval()
    chosen = planner(TensorDict({"observation": start}, [1]))["skill"]
    # the better of the two skills under the learned reward (known answer: compare both predictions)
    best = int(reward.predict(right) > reward.predict(start))
    assert chosen.tolist() == [best]
