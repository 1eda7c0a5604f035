"""ActionRotationDynamics: TD-MPC2's dynamics as a rotation of its latent by the action, ``Q^T B(W a + b) Q``."""

from __future__ import annotations

import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import TdMpc2Planner

from tests.test_train_recipe import FAST, _compose, _rows
from torchrl_sileo.agents import (
    ActionRotationDynamics,
    BatchedTdMpc2Planner,
    TdMpc2Agent,
    make_tdmpc2_modules,
    with_rotation_dynamics,
)
from torchrl_sileo.agents.trainer import OnlineTrainer
from torchrl_sileo.geometry import geodesic_distance, match_skills, task_distance
from torchrl_sileo.latent.simplex import SimplexSphere

L, A = 16, 3


def _planted(scale: float = 1.0, seed: int = 0, dtype=torch.float64) -> ActionRotationDynamics:
    """A module with a random basis and angle map, its angles multiplied by ``scale``."""
    g = torch.Generator().manual_seed(seed)
    module = ActionRotationDynamics(L, A).to(dtype)
    with torch.no_grad():
        module.skew.copy_(torch.randn(L, L, generator=g, dtype=dtype) * 0.3)
        module.angle_weight.copy_(torch.randn(L // 2, A, generator=g, dtype=dtype) * scale)
        module.angle_bias.copy_(torch.randn(L // 2, generator=g, dtype=dtype) * 0.2 * scale)
    return module


def _explicit(module: ActionRotationDynamics, action: torch.Tensor) -> torch.Tensor:
    """``Q^T B(W a + b) Q`` written out: the Cayley transform by an inverse, each 2x2 block set by hand."""
    skew = module.skew.detach() - module.skew.detach().T
    eye = torch.eye(L, dtype=skew.dtype)
    q = torch.linalg.inv(eye - skew) @ (eye + skew)
    theta = module.angle_weight.detach() @ action + module.angle_bias.detach()
    b = torch.zeros(L, L, dtype=skew.dtype)
    for j, t in enumerate(theta.tolist()):
        b[2 * j : 2 * j + 2, 2 * j : 2 * j + 2] = torch.tensor([[math.cos(t), -math.sin(t)],
                                                                [math.sin(t), math.cos(t)]], dtype=b.dtype)  # fmt: skip
    return q.T @ b @ q


def _simnorm(n: int, seed: int = 1, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (2 * torch.randn(n, L // 8, 8, generator=g, dtype=dtype)).softmax(-1).flatten(-2)


def _actions(*shape: int, seed: int = 2, dtype=torch.float64) -> torch.Tensor:
    return torch.rand(*shape, A, generator=torch.Generator().manual_seed(seed), dtype=dtype) * 2 - 1


def test_a_planted_basis_and_angle_map_give_the_explicit_rotations():
    module = _planted()
    actions = _actions(5)
    rotations = module.rotation(actions)
    for r, a in zip(rotations, actions, strict=True):
        torch.testing.assert_close(r, _explicit(module, a), atol=1e-12, rtol=0)
    eye = torch.eye(L, dtype=torch.float64).expand(5, L, L)
    torch.testing.assert_close(rotations @ rotations.mT, eye, atol=1e-12, rtol=0)  # in SO(L)
    torch.testing.assert_close(torch.linalg.det(rotations), torch.ones(5, dtype=torch.float64))
    # the forward is unembed(R(a) embed(z)), called as the MLP (concatenated) or as a TensorDictModule (two tensors)
    z, sphere = _simnorm(5), SimplexSphere(L)
    expected = sphere.unembed((rotations @ sphere.embed(z).unsqueeze(-1)).squeeze(-1))
    torch.testing.assert_close(module(torch.cat((z, actions), -1)), expected, atol=1e-12, rtol=0)
    torch.testing.assert_close(module(z, actions), expected, atol=1e-12, rtol=0)
    # at zero angles the dynamics is the identity: SimNorm latents are fixed points
    with torch.no_grad():
        module.angle_weight.zero_()
        module.angle_bias.zero_()
    torch.testing.assert_close(module(z, actions), z, atol=1e-12, rtol=0)


def test_simnorm_latents_go_to_simnorm_latents():
    module = _planted(scale=3.0, dtype=torch.float32)  # large turns: points leave the positive orthant
    z = _simnorm(64, dtype=torch.float32)
    nxt = module(z, _actions(64, dtype=torch.float32))
    groups = nxt.unflatten(-1, (L // 8, 8))
    assert (nxt >= 0).all() and not torch.allclose(nxt, z, atol=1e-2)
    torch.testing.assert_close(groups.sum(-1), torch.ones(64, L // 8))


def test_gradients_reach_every_parameter():
    module = _planted(dtype=torch.float32)
    target = _simnorm(8, seed=5, dtype=torch.float32)
    loss = (module(_simnorm(8, dtype=torch.float32), _actions(8, dtype=torch.float32)) - target).pow(2).sum()
    loss.backward()
    for name, parameter in module.named_parameters():
        assert parameter.grad is not None and parameter.grad.abs().sum() > 0, name
        assert torch.isfinite(parameter.grad).all(), name


def test_the_basis_is_cached_without_gradients_and_refreshed_by_updates():
    module = _planted(dtype=torch.float32)
    with torch.no_grad():
        first = module.basis()
        assert module.basis() is first  # one Cayley solve per parameter value, not per call
    optimizer = torch.optim.SGD(module.parameters(), lr=0.1)
    module(_simnorm(4, dtype=torch.float32), _actions(4, dtype=torch.float32)).pow(2).sum().backward()
    optimizer.step()
    with torch.no_grad():
        after_step = module.basis()
        assert not torch.allclose(after_step, first)
        torch.testing.assert_close(after_step, module._cayley())
        module.load_state_dict(_planted(seed=9, dtype=torch.float32).state_dict())
        torch.testing.assert_close(module.basis(), module._cayley())
        assert not torch.allclose(module.basis(), after_step)


def test_a_sequence_rotation_is_the_product_of_its_steps():
    module = _planted()
    steps = _actions(4, 6)  # 4 sequences of 6 actions
    product = torch.eye(L, dtype=torch.float64).expand(4, L, L)
    for t in range(6):
        product = module.rotation(steps[:, t]) @ product  # first step first: R(a_6) ... R(a_1)
    torch.testing.assert_close(module.sequence_rotation(steps), product, atol=1e-12, rtol=0)
    # one product applied to SimplexSphere points equals the steps chained on the sphere (before renormalising)
    points = SimplexSphere(L).embed(_simnorm(4))
    chained = points
    for t in range(6):
        chained = module.rotate(chained, steps[:, t])
    applied = (module.sequence_rotation(steps) @ points.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(applied, chained, atol=1e-12, rtol=0)
    # actions act as a representation of their additive group, up to R(0): R(a) R(a') = R(a + a') R(0)
    a, b = steps[:, 0], steps[:, 1]
    zero = torch.zeros(A, dtype=torch.float64)
    torch.testing.assert_close(
        module.rotation(a) @ module.rotation(b), module.rotation(a + b) @ module.rotation(zero)
    )


def test_geodesic_and_task_distances_between_two_modules_are_the_angle_differences():
    """Same basis, angles scaled by 1.1: ``A^T B = Q^T B(theta' - theta) Q``, whose eigenvalue phases are the
    differences of the planes' angles, each twice, so the geodesic distance is ``sqrt(2 sum_j (dtheta_j)^2)``."""
    base, scaled = _planted(scale=0.5), _planted(scale=0.55)
    actions = torch.eye(A, dtype=torch.float64) * torch.tensor([[1.0], [-1.0], [0.5]], dtype=torch.float64)
    rot_a, rot_b = base.rotation(actions), scaled.rotation(actions)
    torch.testing.assert_close(
        geodesic_distance(rot_a, base.rotation(actions)), torch.zeros(A, dtype=torch.float64)
    )
    dtheta = scaled.angles(actions) - base.angles(actions)
    wrapped = torch.atan2(dtheta.sin(), dtheta.cos())
    expected = (2 * wrapped.pow(2).sum(-1)).sqrt()
    assert (expected > 0.05).all()
    torch.testing.assert_close(geodesic_distance(rot_a, rot_b), expected, atol=1e-9, rtol=0)
    # the task distance matches each action's rotation to its counterpart: the mean and spread of the above
    assert match_skills(rot_a, rot_b).pairs[:, 1].tolist() == list(range(A))
    mean, std = task_distance(rot_a, rot_b)
    torch.testing.assert_close(mean, expected.mean(), atol=1e-9, rtol=0)
    torch.testing.assert_close(std, expected.std(), atol=1e-9, rtol=0)
    zero_mean, _ = task_distance(rot_a, base.rotation(actions))
    assert float(zero_mean) == 0.0


def test_bad_arguments_name_the_argument():
    with pytest.raises(ValueError, match="latent_dim must be even"):
        ActionRotationDynamics(15, 2, simnorm_dim=5)
    with pytest.raises(ValueError, match="multiple of simnorm_dim"):
        ActionRotationDynamics(20, 2)
    with pytest.raises(ValueError, match="angle_init"):
        ActionRotationDynamics(16, 2, angle_init=-1.0)
    with pytest.raises(TypeError, match="takes \\(latent, action\\)"):
        ActionRotationDynamics(16, 2)(*torch.zeros(3, 1, 16))
    with pytest.raises(
        ValueError, match="dynamics must be one of \\['mlp', 'rotation', 'state_rotation'\\], got 'spline'"
    ):
        make_tdmpc2_modules(observation_dim=5, action_dim=2, latent_dim=16, dynamics="spline")
    world_model = make_tdmpc2_modules(observation_dim=5, action_dim=2, latent_dim=16, mlp_dim=16, num_q=2)[0]
    with pytest.raises(TypeError, match="dynamics must be a SphereDynamics"):
        with_rotation_dynamics(world_model, world_model.dynamics.module)


OBS, H = 5, 3
SEARCH = {"num_samples": 32, "num_elites": 4, "num_pi_trajs": 4, "iterations": 2}


def _slice_batch(batch: int = 8) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            "observation": torch.randn(batch, H, OBS, generator=g),
            "action": torch.rand(batch, H, A, generator=g) * 2 - 1,
            "next": {
                "observation": torch.randn(batch, H, OBS, generator=g),
                "reward": torch.rand(batch, H, 1, generator=g),
                "terminated": torch.zeros(batch, H, 1, dtype=torch.bool),
            },
        },
        batch_size=[batch, H],
    )


@pytest.mark.parametrize("optimized", [True, False])
def test_a_tdmpc2_update_trains_the_rotation_and_the_planner_plans(optimized):
    torch.manual_seed(0)
    modules = make_tdmpc2_modules(observation_dim=OBS, action_dim=A, latent_dim=L, enc_dim=16, mlp_dim=16, num_q=2,
                                  dynamics="rotation")  # fmt: skip
    agent = TdMpc2Agent(*modules, horizon=H, optimized=optimized, **SEARCH)
    rotation = agent.loss.world_model.dynamics.module
    assert isinstance(rotation, ActionRotationDynamics)
    assert isinstance(agent.planner, BatchedTdMpc2Planner if optimized else TdMpc2Planner)
    before = {name: p.detach().clone() for name, p in rotation.named_parameters()}
    metrics = agent.update(_slice_batch())
    assert torch.isfinite(metrics["loss_consistency"]) and metrics["loss_consistency"] > 0
    for name, parameter in rotation.named_parameters():  # the consistency loss moved every parameter
        assert not torch.equal(parameter, before[name]), name
    td = TensorDict({"observation": torch.randn(3, OBS), "is_init": torch.ones(3, 1, dtype=torch.bool),
                     "_tdmpc2_prev_mean": torch.zeros(3, H, A)}, batch_size=[3])  # fmt: skip
    action = agent.planner(td)["action"]
    assert action.shape == (3, A) and torch.isfinite(action).all() and (action.abs() <= 1).all()


def test_bad_dynamics_settings_fail_at_start(tmp_path):
    fast = ["budget=tiny", f"run_dir={tmp_path}"]
    with pytest.raises(
        ValueError, match=r"^agent.dynamics must be one of 'mlp', 'rotation', 'state_rotation', got 'spline'"
    ):
        OnlineTrainer(_compose(*fast, "agent.dynamics=spline"))
    with pytest.raises(
        ValueError, match=r"^model.latent_dim must be a multiple of model.simnorm_dim \(8\), got 20"
    ):
        OnlineTrainer(_compose(*fast, "agent.dynamics=rotation", "model.latent_dim=20"))
    with pytest.raises(
        ValueError,
        match=r"^agent.dynamics must be 'mlp' or 'state_rotation' unless model.latent_dim \(15\) is even",
    ):
        OnlineTrainer(
            _compose(*fast, "agent.dynamics=rotation", "model.latent_dim=15", "model.simnorm_dim=5")
        )
    assert not (tmp_path / "checkpoint").exists()
    assert _compose().agent.dynamics == "mlp"  # the published agent by default


def test_the_recipe_trains_tdmpc2_with_rotation_dynamics_end_to_end(tmp_path):
    cfg = _compose(
        *FAST, "agent=tdmpc2", "agent.dynamics=rotation", "checkpoint_every=0", f"run_dir={tmp_path}"
    )
    trainer = OnlineTrainer(cfg)
    trainer.train()
    trainer.close()
    assert isinstance(trainer.agent.loss.world_model.dynamics.module, ActionRotationDynamics)
    assert trainer.updates > 0 and trainer.step == cfg.steps
    rows = _rows(tmp_path / "eval.csv")
    assert rows and all(math.isfinite(float(row["reward"])) for row in rows)
