"""StateRotationDynamics: TD-MPC2's dynamics as ``unembed(exp(A(z, a)) embed(z))``, ``A`` a skew generator of both."""

from __future__ import annotations

import math

import pytest
import torch
from scipy.linalg import expm
from tensordict import TensorDict

from tests.test_rotation_dynamics import SEARCH, _slice_batch
from tests.test_train_recipe import _compose
from torchrl_sileo.agents import StateRotationDynamics, TdMpc2Agent, make_tdmpc2_modules
from torchrl_sileo.agents.registry import make_agent
from torchrl_sileo.agents.trainer import OnlineTrainer
from torchrl_sileo.latent.simplex import SimplexSphere

L, A, K = 16, 3, 4


def _simnorm(n: int, seed: int = 1, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (2 * torch.randn(n, L // 8, 8, generator=g, dtype=dtype)).softmax(-1).flatten(-2)


def _actions(*shape: int, seed: int = 2, dtype=torch.float64) -> torch.Tensor:
    return torch.rand(*shape, A, generator=torch.Generator().manual_seed(seed), dtype=dtype) * 2 - 1


def _planted(scale: float, terms: int = 4, seed: int = 0) -> StateRotationDynamics:
    """Random generators of entries ``scale / sqrt(L)`` and a random weight MLP, in float64."""
    torch.manual_seed(seed)
    module = StateRotationDynamics(L, A, generators=K, terms=terms).double()
    with torch.no_grad():
        module.raw.normal_(0.0, scale / math.sqrt(L))
    return module


def test_the_step_rotation_is_the_matrix_exponential_of_the_weighted_generators():
    module = _planted(scale=0.3)
    z, a = _simnorm(5), _actions(5)
    with torch.no_grad():
        weights = module.weights(torch.cat((z, a), -1)).numpy()
        g = (module.raw - module.raw.mT).numpy()
        rotation = module.rotation(z, a)
    for i in range(5):  # scipy's expm of sum_i w_i G_i, sample by sample
        expected = expm(sum(weights[i, j] * g[j] for j in range(K)))
        torch.testing.assert_close(rotation[i], torch.from_numpy(expected), atol=1e-10, rtol=0)
    eye = torch.eye(L, dtype=torch.float64).expand(5, L, L)
    torch.testing.assert_close(rotation @ rotation.mT, eye, atol=1e-10, rtol=0)  # in SO(L)
    torch.testing.assert_close(
        torch.linalg.det(rotation), torch.ones(5, dtype=torch.float64), atol=1e-10, rtol=0
    )


@pytest.mark.parametrize("terms", [2, 4, 8])
def test_the_taylor_step_is_within_its_truncation_bound_of_the_exact_rotation(terms):
    module = _planted(scale=0.3, terms=terms)
    z, a = _simnorm(64), _actions(64)
    u = SimplexSphere(L).embed(z)
    with torch.no_grad():
        exact = (module.rotation(z, a) @ u.unsqueeze(-1)).squeeze(-1)
        taylor = module.rotate(u, z, a)
        norm = torch.linalg.matrix_norm(module.generator(z, a), ord=2)
    bound = norm.exp() * norm ** (terms + 1) / math.factorial(terms + 1)  # the series' remainder
    error = (taylor - exact).norm(dim=-1)
    # doubled for the renormalisation, which moves the point by at most the remainder again
    assert (error <= 2 * bound + 1e-12).all()
    assert float(error.max()) > 0 and float(norm.max()) > 0.2  # the generators are not negligible


def test_simnorm_latents_go_to_simnorm_latents():
    module = _planted(scale=2.0).float()  # large turns: points leave the positive orthant
    z = _simnorm(64, dtype=torch.float32)
    nxt = module(torch.cat((z, _actions(64, dtype=torch.float32)), -1))  # the MLP's call
    assert (nxt >= 0).all() and not torch.allclose(nxt, z, atol=1e-2)
    torch.testing.assert_close(nxt.unflatten(-1, (L // 8, 8)).sum(-1), torch.ones(64, L // 8))


def test_a_trajectory_rotation_is_the_exponential_of_the_summed_weights_when_they_ignore_the_latent():
    module = _planted(scale=0.5)
    with torch.no_grad():  # one generator, its weight the first action entry alone: a one-parameter group
        module.raw[1:].zero_()
        first, last = module.weights[0], module.weights[2]
        first.weight.zero_(), first.bias.zero_(), last.weight.zero_(), last.bias.zero_()
        first.weight[0, L] = 1.0  # hidden unit 0 = a_1, Mish(a_1) carried to generator 0 with weight 1
        last.weight[0, 0] = 1.0
    z, steps = _simnorm(3), _actions(3, 5)
    with torch.no_grad():
        total = torch.nn.functional.mish(steps[..., 0]).sum(-1)  # the summed weights of the 5 steps
        g = module.raw[0] - module.raw[0].T
        expected = torch.linalg.matrix_exp(total[:, None, None] * g)
        torch.testing.assert_close(module.trajectory_rotation(z, steps), expected, atol=1e-10, rtol=0)


def test_a_trajectory_rotation_is_the_product_of_the_steps_read_along_the_rollout():
    module = _planted(scale=0.5)
    z, steps = _simnorm(3), _actions(3, 4)
    with torch.no_grad():
        product, latent = torch.eye(L, dtype=torch.float64).expand(3, L, L), z
        for t in range(4):
            weights = module.weights(torch.cat((latent, steps[:, t]), -1)).numpy()
            g = (module.raw - module.raw.mT).numpy()
            step = torch.stack([torch.from_numpy(expm(sum(w[j] * g[j] for j in range(K)))) for w in weights])
            product = step @ product
            latent = module(latent, steps[:, t])
        torch.testing.assert_close(module.trajectory_rotation(z, steps), product, atol=1e-9, rtol=0)


def test_gradients_reach_every_parameter():
    module = _planted(scale=0.3).float()
    target = _simnorm(8, seed=5, dtype=torch.float32)
    loss = (module(_simnorm(8, dtype=torch.float32), _actions(8, dtype=torch.float32)) - target).pow(2).sum()
    loss.backward()
    for name, parameter in module.named_parameters():
        assert parameter.grad is not None and parameter.grad.abs().sum() > 0, name
        assert torch.isfinite(parameter.grad).all(), name


def test_the_gradient_of_the_generators_matches_finite_differences():
    module = _planted(scale=0.3, terms=6)
    z, a, target = _simnorm(4), _actions(4), _simnorm(4, seed=7)

    def loss() -> torch.Tensor:
        return (module(z, a) - target).pow(2).sum()

    loss().backward()
    analytic = module.raw.grad[0, 1, 2].item()
    with torch.no_grad():
        module.raw[0, 1, 2] += 1e-6
        up = loss().item()
        module.raw[0, 1, 2] -= 2e-6
        down = loss().item()
    assert analytic == pytest.approx((up - down) / 2e-6, rel=1e-5, abs=1e-9)


def test_bad_arguments_name_the_argument():
    with pytest.raises(ValueError, match="multiple of simnorm_dim"):
        StateRotationDynamics(20, 2)
    with pytest.raises(ValueError, match="generators"):
        StateRotationDynamics(16, 2, generators=0)
    with pytest.raises(ValueError, match="terms"):
        StateRotationDynamics(16, 2, terms=0)
    with pytest.raises(ValueError, match="init_scale"):
        StateRotationDynamics(16, 2, init_scale=-1.0)
    with pytest.raises(TypeError, match="takes \\(latent, action\\)"):
        StateRotationDynamics(16, 2)(*torch.zeros(3, 1, 16))


@pytest.mark.parametrize("optimized", [True, False])
def test_a_tdmpc2_update_trains_the_state_rotation_and_the_planner_plans(optimized):
    torch.manual_seed(0)
    modules = make_tdmpc2_modules(observation_dim=5, action_dim=A, latent_dim=L, enc_dim=16, mlp_dim=16, num_q=2,
                                  dynamics="state_rotation")  # fmt: skip
    agent = TdMpc2Agent(*modules, horizon=3, optimized=optimized, **SEARCH)
    rotation = agent.loss.world_model.dynamics.module
    assert isinstance(rotation, StateRotationDynamics)
    before = {name: p.detach().clone() for name, p in rotation.named_parameters()}
    metrics = agent.update(_slice_batch())
    assert torch.isfinite(metrics["loss_consistency"]) and metrics["loss_consistency"] > 0
    for name, parameter in rotation.named_parameters():
        assert not torch.equal(parameter, before[name]), name
    td = TensorDict({"observation": torch.randn(3, 5), "is_init": torch.ones(3, 1, dtype=torch.bool),
                     "_tdmpc2_prev_mean": torch.zeros(3, 3, A)}, batch_size=[3])  # fmt: skip
    action = agent.planner(td)["action"]
    assert action.shape == (3, A) and torch.isfinite(action).all() and (action.abs() <= 1).all()


def test_the_config_sets_the_state_rotation_and_leaves_the_mlp_alone():
    """``agent.state_rotation.*`` reach the module built by the recipe's registry; the MLP takes no options."""
    cfg = _compose("budget=tiny", "agent.dynamics=state_rotation", "agent.state_rotation.generators=3",
                   "agent.state_rotation.hidden=5", "agent.state_rotation.terms=2")  # fmt: skip
    rotation = make_agent(cfg, 5, A, 0.99).loss.world_model.dynamics.module
    assert isinstance(rotation, StateRotationDynamics)
    assert (rotation.num_generators, rotation.weights[0].out_features, rotation.terms) == (3, 5, 2)
    assert rotation.generators().shape == (3, cfg.model.latent_dim, cfg.model.latent_dim)
    mlp = make_agent(_compose("budget=tiny", "agent.state_rotation.hidden=5"), 5, A, 0.99)
    assert not isinstance(mlp.loss.world_model.dynamics.module, StateRotationDynamics)
    with pytest.raises(ValueError, match=r"^dynamics_options must be empty with dynamics='mlp'"):
        make_tdmpc2_modules(observation_dim=5, action_dim=A, latent_dim=L, dynamics_options={"hidden": 4})


@pytest.mark.parametrize("key", ["generators", "hidden", "terms"])
def test_bad_state_rotation_settings_fail_at_start_naming_the_key(key, tmp_path):
    with pytest.raises(ValueError, match=rf"^agent.state_rotation.{key} must be a positive integer, got 0"):
        OnlineTrainer(_compose("budget=tiny", f"run_dir={tmp_path}", "agent.dynamics=state_rotation",
                               f"agent.state_rotation.{key}=0"))  # fmt: skip
