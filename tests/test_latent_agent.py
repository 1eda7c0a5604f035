"""Skill rotations on TD-MPC2's own latent: the SimNorm sphere, the rotation consistency, the agent end to end."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from tests.test_sileo_agent import _sileo_run, _tiny_agent
from tests.test_train_recipe import _compose, _rows
from torchrl_sileo import ImaginedSkillEnv, RotationWorldModel, SimplexSphere, match_skill_sets
from torchrl_sileo.agents.rotation_step import RotationConsistencyStep
from torchrl_sileo.agents.sileo import LATENT_FORGETTING
from torchrl_sileo.agents.skill_heads import SkillReward, SkillValue
from torchrl_sileo.agents.trainer import OnlineTrainer
from torchrl_sileo.config import validate
from torchrl_sileo.geometry import random_rotation
from torchrl_sileo.latent import GeneratorRotations, LatentRotationLoss


def _simnorm(*shape: int, groups: int = 2, size: int = 8, generator=None) -> torch.Tensor:
    return torch.randn(*shape, groups, size, generator=generator).mul(2).softmax(-1).flatten(-2)


def test_simplex_sphere_is_exact_and_a_permutation_is_a_rotation_of_the_simplices():
    sphere = SimplexSphere(16, simnorm_dim=8)
    z = _simnorm(64, generator=torch.Generator().manual_seed(0))
    u = sphere.embed(z)
    torch.testing.assert_close(u.norm(dim=-1), torch.ones(64))
    torch.testing.assert_close(sphere.unembed(u), z)
    # an even permutation inside a group (a 3-cycle: a rotation, det +1) maps simplices to simplices
    perm = torch.tensor([1, 2, 0, *range(3, 16)])
    rotation = torch.eye(16)[perm]
    assert torch.det(rotation) == pytest.approx(1.0)
    model = RotationWorldModel(16, 1, embedding=sphere)
    model.set_rotation(0, rotation)
    torch.testing.assert_close(model.predict(z, torch.zeros(64, dtype=torch.long)), z[:, perm])
    # any rotation lands back on the simplices
    moved = sphere.unembed(u @ random_rotation(16, generator=torch.Generator().manual_seed(1)).T)
    torch.testing.assert_close(moved.unflatten(-1, (2, 8)).sum(-1), torch.ones(64, 2))
    assert bool((moved >= 0).all())


def test_simplex_sphere_rejects_sizes_simnorm_cannot_split():
    with pytest.raises(ValueError, match=r"latent_dim \(12\) must be a multiple of simnorm_dim \(8\)"):
        SimplexSphere(12, simnorm_dim=8)
    with pytest.raises(ValueError, match="latent_dim"):
        SimplexSphere(1, simnorm_dim=1)


def test_the_consistency_through_an_encoder_recovers_planted_rotations_of_simnorm_latents():
    # the "observations" are SimNorm latents and the encoder is the identity; the planted rotations turn each
    # group within itself by small angles, and the latents stay near the simplices' centres, so the rotated points
    # stay in the positive orthant: every skill is exactly a rotation of the sphere (checked below)
    g = torch.Generator().manual_seed(0)
    sphere = SimplexSphere(16, simnorm_dim=8)
    truth = RotationWorldModel(16, 2, embedding=sphere)
    for k in range(2):
        blocks = torch.block_diag(*(0.05 * _skew(8, g) for _ in range(2)))
        truth.set_rotation(k, torch.linalg.matrix_exp(blocks))
    learner = RotationWorldModel(16, 2, embedding=sphere, primitives=GeneratorRotations(2, 16))
    loss = LatentRotationLoss(learner, encoder=torch.nn.Identity())
    optimizer = torch.optim.Adam(learner.primitives.parameters(), lr=0.01)

    def slices(n: int):
        x = [torch.randn(n, 2, 8, generator=g).mul(0.1).softmax(-1).flatten(-2)]
        skill = torch.randint(0, 2, (n, 3), generator=g)
        for t in range(3):
            rotated = torch.einsum("bij,bj->bi", truth.rotations[skill[:, t]], sphere.embed(x[-1]))
            assert bool((rotated > 0).all())  # exactly representable: no sign folded by the read-out
            x.append(sphere.unembed(rotated))
        x = torch.stack(x, 1)
        return TensorDict(
            {"observation": x[:, :-1], "skill": skill, ("next", "observation"): x[:, 1:]}, [n, 3]
        )

    for _ in range(300):
        out = loss(slices(64))
        optimizer.zero_grad()
        (out["loss_consistency"] + out["loss_prediction"]).backward()
        optimizer.step()
    assert out["loss_reconstruction"] == 0  # nothing to reconstruct through an encoder
    held_out = slices(256)
    x, skill, target = (
        held_out["observation"][:, 0],
        held_out["skill"][:, 0],
        held_out["next", "observation"][:, 0],
    )
    with torch.no_grad():
        error = (learner.predict(x, skill) - target).pow(2).sum(-1).mean()
    assert error < 1e-2 * (x - target).pow(2).sum(-1).mean()


def _skew(n: int, generator) -> torch.Tensor:
    a = torch.randn(n, n, generator=generator)
    return a - a.T


def test_a_mask_stops_a_slice_at_its_first_invalid_step():
    g = torch.Generator().manual_seed(1)
    sphere = SimplexSphere(8, simnorm_dim=4)
    model = RotationWorldModel(8, 2, embedding=sphere, primitives=GeneratorRotations(2, 8))
    with torch.no_grad():
        model.primitives.generators.copy_(0.2 * torch.randn(2, 8, 8, generator=g))
    loss = LatentRotationLoss(model, encoder=torch.nn.Identity(), rho=0.5)
    x = _simnorm(4, 3, groups=2, size=4, generator=g)
    x_next = _simnorm(4, 3, groups=2, size=4, generator=g)
    skill = torch.tensor([[0, 1, 0], [1, 1, 1], [0, -1, 0], [1, 0, 1]])
    mask = torch.tensor([[True, True, True], [True, False, True], [True, False, True], [False, True, True]])
    td = TensorDict({"observation": x, "skill": skill, ("next", "observation"): x_next, "mask": mask}, [4, 3])
    # by hand: slice 0 rolls 3 steps, slices 1 and 2 one step, slice 3 none
    rolling = {0: [0, 1, 2], 1: [0], 2: [0], 3: []}
    with torch.no_grad():
        per_step = [[] for _ in range(3)]
        for b, steps in rolling.items():
            z = sphere.embed(x[b, 0])
            for t in steps:
                z = model.rotations[skill[b, t]] @ z
                per_step[t].append((z - sphere.embed(x_next[b, t])).pow(2).sum())
        expected = sum(0.5**t * torch.stack(e).mean() for t, e in enumerate(per_step)) / 3
        torch.testing.assert_close(loss(td)["loss_consistency"], expected)
    with pytest.raises(ValueError, match="'mask' must be a bool mask"):
        loss(td.set("mask", mask.long()))


def test_heads_read_latents_as_they_are_and_score_what_they_score_on_observations():
    agent = _tiny_agent(dynamics_space="latent", latent_dim=16)
    world_model, q = agent.tdmpc2.loss.world_model, agent.tdmpc2.loss.q_ensemble
    lib = agent.library
    a = lib.add_primitive(torch.tensor([0.5, -0.5]), step=0)
    x = torch.randn(6, 5)
    z = SkillReward(world_model, lib, q).encode(x)
    skill = torch.full((6,), a)
    on_obs = SkillReward(world_model, lib, q)(TensorDict({"observation": x, "skill": skill}, [6]))
    on_latent = agent.skill_reward(TensorDict({"latent": z, "skill": skill}, [6]))
    torch.testing.assert_close(on_latent["next", "reward"], on_obs["next", "reward"])
    value = SkillValue(world_model, agent.tdmpc2.loss.policy_prior, q).eval()
    agent.skill_value.eval()
    torch.manual_seed(0)
    v_obs = value(TensorDict({"observation": x}, [6]))["state_value"]
    torch.manual_seed(0)
    v_latent = agent.skill_value(TensorDict({"latent": z}, [6]))["state_value"]
    torch.testing.assert_close(v_latent, v_obs)


def _latent_agent_with_skills(**kwargs):
    agent = _tiny_agent(dynamics_space="latent", latent_dim=16, holdout_every=0, **kwargs)
    g = torch.Generator().manual_seed(0)
    for action in (torch.tensor([0.5, -0.5]), torch.tensor([-0.5, 0.5])):
        k = agent.library.add_primitive(action, step=0)
        if agent.rotation_step is None:
            agent.dynamics.set_rotation(k, random_rotation(16, generator=g))
        else:
            agent.dynamics.primitives.mark_learned([k])
    agent.policy.skills_enabled.fill_(True)
    return agent


def test_one_skill_plan_encodes_the_observation_once_and_never_an_imagined_latent():
    agent = _latent_agent_with_skills(latent_learner="wahba")
    encoder = agent.tdmpc2.loss.world_model.encoder.module
    calls = []
    handle = encoder.register_forward_hook(lambda module, args, out: calls.append(args[0].shape))
    td = TensorDict(
        {"observation": torch.randn(3, 5), "is_init": torch.ones(3, 1, dtype=torch.bool),
         "_tdmpc2_prev_mean": torch.zeros(3, 3, 2), "_sileo_prev_logits": torch.zeros(3, 3, 16),
         "_sileo_current_skill": torch.full((3, 1), -1), "_sileo_skill_position": torch.zeros(3, 1, dtype=torch.long)},
        batch_size=[3],
    )  # fmt: skip
    try:
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            agent.policy(td)
    finally:
        handle.remove()
    assert calls == [torch.Size([3, 5])]  # the policy's one encoding of the three observations
    assert int(agent.policy.plans) == 1 and bool((td["skill"] >= 0).all()) and bool(td["skill_start"].all())


@pytest.mark.parametrize("shape_encoder", [True, False])
def test_the_rotation_step_trains_the_generators_and_the_encoder_when_asked(shape_encoder):
    agent = _latent_agent_with_skills(latent_learner="generators", shape_encoder=shape_encoder)
    encoder = agent.tdmpc2.loss.world_model.encoder.module
    before = [p.detach().clone() for p in encoder.parameters()]
    coefficients = agent.dynamics.primitives.coefficients.detach().clone()
    g = torch.Generator().manual_seed(2)
    batch = TensorDict(
        {"observation": torch.randn(8, 3, 5, generator=g), ("next", "observation"): torch.randn(8, 3, 5, generator=g),
         "action": agent.library.primitive_action[torch.randint(0, 2, (8, 3), generator=g)],
         "episode": torch.zeros(8, 3, dtype=torch.long)}, [8, 3],
    )  # fmt: skip
    loss = agent.rotation_step(batch, agent.held_out(batch))
    assert torch.isfinite(loss) and loss > 0
    assert not torch.equal(agent.dynamics.primitives.coefficients, coefficients)
    moved = any(not torch.equal(p, q) for p, q in zip(encoder.parameters(), before, strict=True))
    assert moved == shape_encoder


def test_the_label_tolerance_keeps_only_executed_primitives_and_skips_an_empty_batch():
    # with label_tolerance, the step equals the untolerant step with the inexact actions held out: same loss, same
    # parameters after it; a batch of continuous actions only makes no step at all (Adam's state untouched)
    g = torch.Generator().manual_seed(4)
    agent = _latent_agent_with_skills(latent_learner="generators")
    assert agent.rotation_step.label_tolerance == 1e-5  # the agent's default
    encoder = agent.tdmpc2.loss.world_model.encoder.module
    base = copy.deepcopy((agent.dynamics, agent.library, encoder))

    def step_of(tolerance):
        dynamics, library, enc = copy.deepcopy(base)
        return RotationConsistencyStep(dynamics, library, enc, label_tolerance=tolerance), dynamics

    action = agent.library.primitive_action[torch.randint(0, 2, (8, 3), generator=g)].clone()
    off = torch.rand(8, 3, generator=g) < 0.5
    off[0, 0] = False  # at least one slice starts with an executed primitive
    action[off] += 0.1 * torch.randn(int(off.sum()), 2, generator=g).sign()  # near a primitive, not it
    batch = TensorDict(
        {"observation": torch.randn(8, 3, 5, generator=g), ("next", "observation"): torch.randn(8, 3, 5, generator=g),
         "action": action}, [8, 3],
    )  # fmt: skip
    none_held = torch.zeros(8, 3, dtype=torch.bool)
    tolerant, tolerant_dynamics = step_of(1e-5)
    masked, masked_dynamics = step_of(None)
    torch.testing.assert_close(tolerant(batch, none_held), masked(batch, off))
    for p, q in zip(
        tolerant_dynamics.primitives.parameters(), masked_dynamics.primitives.parameters(), strict=True
    ):
        torch.testing.assert_close(p, q)
    # every action continuous: zero loss, nothing moves, Adam's state as it was
    idle, idle_dynamics = step_of(1e-5)
    before = [p.detach().clone() for p in idle_dynamics.primitives.parameters()]
    state = copy.deepcopy(idle.state_dict())
    batch.set("action", batch.get("action") + 0.05)  # off every primitive (they are +-0.5, the offsets +-0.1)
    assert float(idle(batch, none_held)) == 0.0
    assert all(torch.equal(p, q) for p, q in zip(idle_dynamics.primitives.parameters(), before, strict=True))
    after = idle.state_dict()
    assert after["state"].keys() == state["state"].keys()
    for key, moments in state["state"].items():
        for name, value in moments.items():
            torch.testing.assert_close(after["state"][key][name], value)
    with pytest.raises(ValueError, match="label_tolerance"):
        RotationConsistencyStep(agent.dynamics, agent.library, encoder, label_tolerance=-1.0)


def test_the_imagined_env_over_latents_passes_torchrl_spec_checks():
    agent = _latent_agent_with_skills(latent_learner="wahba")
    env = ImaginedSkillEnv(agent.dynamics, agent.skill_reward, batch_size=[2])
    check_env_specs(env)
    rollout = env.rollout(3)
    latent = rollout["next", "latent"]
    torch.testing.assert_close(latent.unflatten(-1, (2, 8)).sum(-1), torch.ones(2, 3, 2))
    assert bool(agent.dynamics.usable_mask[rollout["skill"]].all())


# the learned sphere small enough for a test: its fits at each pruning take a fraction of a second
SMALL_SPHERE = ("agent.skills.sphere_dim=8", "agent.skills.sphere_hidden=16", "agent.skills.sphere_steps=10")


@pytest.mark.parametrize("learner", ["generators", "learned_sphere", "wahba"])
def test_a_latent_agent_trains_prunes_and_plans(learner, tmp_path):
    cfg = _sileo_run(tmp_path, "sileo", "walker-walk", "agent.dynamics_space=latent",
                     f"agent.skills.latent_learner={learner}", "agent.skills.min_transitions=2",
                     "logger=csv", "logger.log_every=4",
                     *(SMALL_SPHERE if learner == "learned_sphere" else ()))  # fmt: skip
    trainer = OnlineTrainer(cfg)
    trainer.train()
    agent = trainer.agent
    assert agent.dynamics_space == "latent" and agent.dynamics.observation_dim == cfg.model.latent_dim
    assert bool(agent.policy.skills_enabled) and int(agent.policy.plans) > 0
    agent.dynamics.verify()
    if learner == "learned_sphere":
        # trained at the pruning (usable because learned, not because solved), predicting latents on SimNorm's
        # simplices that differ from the ones they start at
        usable = agent.dynamics.primitive_usable.nonzero().flatten()
        assert usable.numel() and bool(agent.dynamics.primitives.planted[usable].all())
        assert agent.dynamics.sphere_dim == 8 and not bool(agent.dynamics.primitives.transitions.any())
        z = agent.observation_encoder(trainer.buffer[:16].get("observation"))
        moved = agent.dynamics.predict(z, usable[:1].expand(16))
        groups = moved.unflatten(-1, (-1, cfg.model.simnorm_dim))
        torch.testing.assert_close(groups.sum(-1), torch.ones(groups.shape[:-1]))
        assert bool((moved >= 0).all()) and float((moved - z).abs().max()) > 1e-4
    logged = list((tmp_path / "logs").glob("*/scalars/train/loss_rotation.csv"))
    assert bool(logged) == (learner == "generators")
    if logged:  # the rotation consistency was logged, finite, after the first pruning
        rows = [line.split(",") for line in logged[0].read_text().splitlines()]
        assert rows and all(int(step) >= 32 and float(value) >= 0 for step, value in rows)
    assert _rows(tmp_path / "eval.csv")


def test_bad_latent_settings_fail_at_start():
    fast = ["budget=tiny", "agent.skills.pretrain_steps=40"]
    bad = {  # overrides: the start of the error, which names the key
        ("agent=sileo", "agent.dynamics_space=cube"): r"^agent.dynamics_space must be one of \('observation', 'latent'\)",
        ("agent=tdmpc2", "agent.dynamics_space=latent"): r"^agent.dynamics_space must be 'observation' for a TD-MPC2",
        ("agent=sileo", "agent.dynamics_space=latent", "agent.skills.latent_learner=x"):
            r"^agent.skills.latent_learner must be one of",
        ("agent=sileo_two_projections", "agent.dynamics_space=latent"):
            r"^agent.skills.prune_sphere_map must be null with agent.dynamics_space",
        ("agent=sileo", "agent.dynamics_space=latent", "model.latent_dim=20"):
            r"^model.latent_dim must be a multiple of model.simnorm_dim",
        ("agent=sileo", "agent.dynamics_space=latent", "agent.skills.rotation_label_tolerance=-1"):
            r"^agent.skills.rotation_label_tolerance must be null or a finite number >= 0",
        ("agent=sileo", "agent.skills.terminal=end"): r"^agent.skills.terminal must be one of \('state', 'skill'\)",
        ("agent=sileo", "agent.dynamics_space=latent", "agent.skills.latent_learner=learned_sphere",
         "agent.skills.sphere_dim=1"): r"^agent.skills.sphere_dim must be an integer >= 2, got 1",
        ("agent=sileo", "agent.skills.sphere_steps=0"): r"^agent.skills.sphere_steps must be an integer >= 1, got 0",
        ("agent=sileo", "agent.skills.sphere_hidden=-3"): r"^agent.skills.sphere_hidden must be an integer >= 1, got -3",
    }  # fmt: skip
    for overrides, message in bad.items():
        with pytest.raises(ValueError, match=message):
            validate(_compose(*overrides, *fast))  # what OnlineTrainer runs first, before any env or file


def test_the_reward_through_identity_rotations_is_the_reward_of_no_change():
    # identity rotations of TD-MPC2's latent predict no change: their reward errors k steps ahead equal the
    # no-change ones exactly, and TD-MPC2's MLP is scored on the same held-out windows
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    agent = _latent_agent_with_skills(latent_learner="wahba")
    agent.holdout_every = 2
    for k in (0, 1):
        agent.dynamics.set_rotation(k, torch.eye(16))
    g = torch.Generator().manual_seed(3)
    last = [m for m in agent.tdmpc2.loss.world_model.reward_head.modules() if isinstance(m, torch.nn.Linear)][
        -1
    ]
    with torch.no_grad():  # TD-MPC2 zero-initialises the reward head's last layer: make it tell latents apart
        last.weight.normal_(0, 1, generator=g)
    n = 40  # 4 episodes of 10 steps; episodes 1 and 3 are held out
    primitive = torch.randint(0, 2, (n,), generator=g)
    data = TensorDict(
        {"observation": torch.randn(n, 5, generator=g), "action": agent.library.primitive_action[primitive],
         "primitive": primitive, "continuous": torch.zeros(n, dtype=torch.bool), "episode": torch.arange(n) // 10,
         ("next", "observation"): torch.randn(n, 5, generator=g), ("next", "reward"): torch.rand(n, 1, generator=g),
         ("next", "done"): (torch.arange(n) % 10 == 9)[:, None]}, [n],
    )  # fmt: skip
    buffer = ReplayBuffer(storage=LazyTensorStorage(n))
    buffer.extend(data)
    metrics = agent.metrics(buffer)
    for k in (1, 2, 3):
        rotation, still, mlp = (
            metrics[f"skills/reward_error_{k}_step{s}"] for s in ("", "_no_change", "_mlp")
        )
        assert rotation == pytest.approx(still, rel=1e-5) and mlp >= 0 and mlp != rotation
        # the observed state k steps on, by hand: every window of the held-out episodes 1 and 3 that stays in one
        t = torch.tensor([e * 10 + j for e in (1, 3) for j in range(10 - k)])
        with torch.no_grad():
            latent = agent.observation_value.encode(data.get("observation")[t + k])
            reward = agent.skill_reward.reward(latent, data.get("action")[t + k])
        expected = (reward - data.get(("next", "reward"))[t + k]).abs().mean()
        assert metrics[f"skills/reward_error_{k}_step_observed"] == pytest.approx(float(expected), rel=1e-5)
        assert metrics[f"skills/reward_error_{k}_step_observed"] != pytest.approx(still, rel=1e-3)


class _Permute(torch.nn.Module):
    def __init__(self, perm: torch.Tensor) -> None:
        super().__init__()
        self.perm = perm

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        return latent[..., self.perm]


def test_transfer_between_latent_agents_recovers_a_reflection_of_the_latent():
    # the reference agent's encoder writes the current one's latent with two coordinates of a SimNorm group
    # swapped: on the SimNorm sphere that is a reflection P, and the reference's skills are P R P^T
    current = _latent_agent_with_skills(latent_learner="wahba")
    reference = copy.deepcopy(current)
    perm = torch.tensor([1, 0, *range(2, 16)])
    mirror = torch.eye(16)[perm]
    encoder = reference.tdmpc2.loss.world_model.encoder
    encoder.module = torch.nn.Sequential(encoder.module, _Permute(perm))
    ids = current.library.primitive_ids()
    reference.dynamics.rotations[ids] = mirror @ current.dynamics.rotations[ids] @ mirror.T
    observations = torch.randn(256, 5, generator=torch.Generator().manual_seed(0))
    transfer = match_skill_sets(current, reference, observations, basis="orthogonal")
    torch.testing.assert_close(transfer.basis.rotation, mirror.T, atol=1e-5, rtol=0)
    assert transfer.pairs.tolist() == [[int(k), int(k)] for k in ids]
    assert float(transfer.mean) < 1e-3
    # the two encoders are never taken for the same map: without observations there is no basis change
    with pytest.raises(ValueError, match="observations are needed"):
        match_skill_sets(current, reference)


def test_the_rotation_statistics_decay_on_the_latent_by_default_and_not_on_observations():
    latent = _tiny_agent(dynamics_space="latent", latent_dim=16).dynamics.primitives
    observation = _tiny_agent().dynamics.primitives
    assert LATENT_FORGETTING == 0.99
    assert latent.forgetting == pytest.approx(LATENT_FORGETTING) and observation.forgetting == 1.0
    explicit = _tiny_agent(dynamics_space="latent", latent_dim=16, forgetting=1.0).dynamics.primitives
    assert explicit.forgetting == 1.0
