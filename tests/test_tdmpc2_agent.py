"""The TD-MPC2 agent on torchrl's pieces: batched planner vs torchrl's planner, FastMish, discount, update."""

from __future__ import annotations

import warnings

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import TdMpc2Planner

from torchrl_sileo.agents import BatchedTdMpc2Planner, TdMpc2Agent, make_tdmpc2_modules, tdmpc2_discount
from torchrl_sileo.agents.fast_mish import FastMish

OBS, ACT, H = 7, 3, 3
SEARCH = {"num_samples": 48, "num_elites": 6, "num_pi_trajs": 5, "iterations": 3}


def _modules(num_q: int = 3, fast_mish: bool = True):
    torch.manual_seed(0)
    modules = make_tdmpc2_modules(observation_dim=OBS, action_dim=ACT, latent_dim=16, enc_dim=32, mlp_dim=32,
                                  num_q=num_q, fast_mish=fast_mish)  # fmt: skip
    with torch.no_grad():  # torchrl zero-initialises the reward and Q output layers: randomise everything
        for module in modules:
            for p in module.parameters():
                p.normal_(0, 0.3)
    return modules


def _batch(batch: int, seed: int = 1) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(batch, OBS, generator=g),
            "is_init": (torch.arange(batch) % 2 == 0).reshape(batch, 1),
            "_tdmpc2_prev_mean": torch.rand(batch, H, ACT, generator=g) * 2 - 1,
        },
        batch_size=[batch],
    )


@pytest.mark.parametrize("mode", [ExplorationType.RANDOM, ExplorationType.DETERMINISTIC])
def test_batched_planner_matches_torchrl_with_same_seed(mode):
    """One env: same random draws in the same order, so the same action and warm-start mean, step after step."""
    modules = _modules()
    ours, ref = BatchedTdMpc2Planner(*modules, **SEARCH), TdMpc2Planner(*modules, **SEARCH)
    td_ours, td_ref = _batch(1), _batch(1)
    with set_exploration_type(mode):
        for step in range(3):  # the fitted mean warm-starts the next call
            torch.manual_seed(step)
            ours(td_ours)
            torch.manual_seed(step)
            ref(td_ref)
            torch.testing.assert_close(td_ours["action"], td_ref["action"], atol=1e-5, rtol=0)
            torch.testing.assert_close(td_ours["next", "_tdmpc2_prev_mean"], td_ref["next", "_tdmpc2_prev_mean"],
                                       atol=1e-5, rtol=0)  # fmt: skip
            for td in (td_ours, td_ref):
                td["_tdmpc2_prev_mean"] = td["next", "_tdmpc2_prev_mean"]
                td["is_init"] = torch.zeros(1, 1, dtype=torch.bool)


def _shape_noise(*size, dtype=None, device=None, **_):
    """Deterministic stand-in for a normal draw: a function of the last two indices only, so a ``[B, ...]`` draw
    equals, for every ``b``, the draw of torchrl's planner for that element alone."""
    size = torch.Size(size[0] if len(size) == 1 and not isinstance(size[0], int) else size)
    rows = size[-2] if len(size) > 1 else 1
    i = torch.arange(rows, dtype=torch.float32).reshape(-1, 1)
    j = torch.arange(size[-1], dtype=torch.float32).reshape(1, -1)
    pattern = torch.sin(1.7 * i + 0.9 * j + 0.3) * 1.5
    return (
        pattern.reshape(size[-2:] if len(size) > 1 else size).expand(size).to(dtype or torch.float32).clone()
    )


def test_batched_planner_matches_torchrl_per_env_on_a_batch(monkeypatch):
    """A batch of 4 envs (two at episode start) planned at once equals torchrl planning each env on its own,
    with the random draws replaced by the same deterministic values in both planners."""
    modules = _modules(num_q=3)
    ours, ref = BatchedTdMpc2Planner(*modules, **SEARCH), TdMpc2Planner(*modules, **SEARCH)
    monkeypatch.setattr(torch, "randn", _shape_noise)
    monkeypatch.setattr(torch, "randn_like", lambda t, **kw: _shape_noise(t.shape, dtype=t.dtype))
    monkeypatch.setattr(torch, "randperm", lambda n, **kw: torch.arange(n))
    monkeypatch.setattr(torch.Tensor, "exponential_",
                        lambda self: self.copy_((1.0 + 0.5 * torch.sin(torch.arange(self.shape[-1]))).expand_as(self)))  # fmt: skip
    batch = _batch(4, seed=3)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        planned = ours(batch.clone())
        per_env = [ref(batch[i : i + 1].clone()) for i in range(4)]
    expected_action = torch.cat([td["action"] for td in per_env])
    expected_mean = torch.cat([td["next", "_tdmpc2_prev_mean"] for td in per_env])
    torch.testing.assert_close(planned["action"], expected_action, atol=1e-5, rtol=0)
    torch.testing.assert_close(planned["next", "_tdmpc2_prev_mean"], expected_mean, atol=1e-5, rtol=0)
    assert not torch.allclose(expected_action[0], expected_action[1])  # the envs really differ


def test_fast_mish_is_mish():
    x = torch.cat([torch.linspace(-60, 60, 2001), torch.randn(1000) * 3]).requires_grad_()
    y_fast = FastMish()(x)
    x_ref = x.detach().clone().requires_grad_()
    y_ref = F.mish(x_ref)
    torch.testing.assert_close(y_fast, y_ref, atol=2e-6, rtol=1e-5)
    y_fast.sum().backward()
    y_ref.sum().backward()
    torch.testing.assert_close(x.grad, x_ref.grad, atol=2e-6, rtol=1e-5)
    # Whole networks: the same weights give the same latents and Q values with either activation.
    fast, slow = _modules(fast_mish=True), _modules(fast_mish=False)
    td = TensorDict({"observation": torch.randn(5, OBS)}, [5])
    torch.testing.assert_close(fast[0].encode(td.clone())["latent"], slow[0].encode(td.clone())["latent"])


def test_discount_rule():
    assert tdmpc2_discount(500) == pytest.approx(0.99)  # DMControl with action repeat 2
    assert tdmpc2_discount(100) == pytest.approx(0.95)  # 20/19 -> 0.95, clipped at discount_min
    assert tdmpc2_discount(10_000) == pytest.approx(0.995)  # clipped at discount_max
    with pytest.raises(ValueError, match="episode_length"):
        tdmpc2_discount(0)


def test_update_learning_rates_and_target_polyak():
    agent = TdMpc2Agent(*_modules(num_q=2), horizon=H, lr=1e-3, tau=0.1, **SEARCH)
    groups = agent.stepper.optimizer_model.param_groups
    assert groups[0]["lr"] == pytest.approx(3e-4) and groups[1]["lr"] == pytest.approx(1e-3)  # encoder x0.3
    assert agent.stepper.optimizer_actor.param_groups[0]["eps"] == 1e-5
    g = torch.Generator().manual_seed(0)
    batch = TensorDict(
        {
            "observation": torch.randn(8, H, OBS, generator=g),
            "action": torch.rand(8, H, ACT, generator=g) * 2 - 1,
            "next": {
                "observation": torch.randn(8, H, OBS, generator=g),
                "reward": torch.rand(8, H, 1, generator=g),
                "terminated": torch.zeros(8, H, 1, dtype=torch.bool),
            },  # fmt: skip
        },
        batch_size=[8, H],
    )
    q = agent.loss.q_ensemble
    target_before = q.target_q_params.data.clone()
    metrics = agent.update(batch)
    expected = target_before.apply(lambda t, o: 0.9 * t + 0.1 * o, q.q_params.data)  # after the model step
    torch.testing.assert_close(q.target_q_params.data.to_dict(), expected.to_dict())
    assert torch.isfinite(metrics["loss_model"]) and agent.stepper.update_count == 1
    state = agent.state_dict()
    other = TdMpc2Agent(*_modules(num_q=2), horizon=H, lr=1e-3, tau=0.1, **SEARCH)
    other.load_state_dict(state)
    assert other.stepper.update_count == 1
    torch.testing.assert_close(other.loss.state_dict(), agent.loss.state_dict())


def test_sampled_pair_loss_equals_torchrl_loss_for_the_same_pair(monkeypatch):
    """Running only the two drawn Q-functions gives torchrl's objective and gradients (dropout off, fixed draw)."""
    from torchrl.objectives import TdMpc2Loss

    from torchrl_sileo.agents import SampledPairTdMpc2Loss

    monkeypatch.setattr(torch, "randperm", lambda n, **kw: torch.tensor([3, 1, 0, 2, 4])[:n])
    g = torch.Generator().manual_seed(0)
    batch = TensorDict(
        {
            "observation": torch.randn(6, H, OBS, generator=g),
            "action": torch.rand(6, H, ACT, generator=g) * 2 - 1,
            "next": {
                "observation": torch.randn(6, H, OBS, generator=g),
                "reward": torch.rand(6, H, 1, generator=g),
                "terminated": torch.zeros(6, H, 1, dtype=torch.bool),
            },  # fmt: skip
        },
        batch_size=[6, H],
    )
    results = []
    for cls in (TdMpc2Loss, SampledPairTdMpc2Loss):
        modules = _modules(num_q=5)
        modules[2]._q_template.apply(
            lambda m: setattr(m, "p", 0.0) if isinstance(m, torch.nn.Dropout) else None
        )
        loss = cls(*modules, horizon=H)
        model_loss, meta = loss.model_loss(batch)
        actor_loss, _ = loss.actor_loss_from_latents(meta["actor_latents"])
        (model_loss + actor_loss).backward()
        grads = {n: p.grad for n, p in loss.named_parameters() if p.grad is not None}
        results.append((model_loss.detach(), actor_loss.detach(), grads))
    (m0, a0, g0), (m1, a1, g1) = results
    torch.testing.assert_close((m1, a1), (m0, a0))
    assert g0.keys() == g1.keys() and len(g0) > 0
    torch.testing.assert_close(g1, g0)


def test_fast_mish_trains_with_atens_kernel_and_plans_under_vmap_without_fallback():
    x = torch.randn(8, requires_grad=True)
    assert type(FastMish()(x).grad_fn).__name__ == "MishBackward0"  # training: ATen's fused mish
    batch = torch.randn(3, 5)
    assert type(FastMish().train()(batch.requires_grad_(False)).grad_fn).__name__ == "NoneType"
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("error")  # no "performance drop" fallback of an op without a batching rule
        per_row = torch.vmap(FastMish().eval())(batch)
    torch.testing.assert_close(per_row, F.mish(batch), atol=2e-6, rtol=1e-5)
