"""The SILEO agent: its modules against known answers, and the train recipe's sileo configs end to end."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules.models.tdmpc2 import symlog_two_hot_decode

from tests.test_train_recipe import _compose, _rows
from torchrl_sileo import DiscreteMPPIPlanner
from torchrl_sileo.agents.sileo import LATENT_TERMINAL, SileoAgent
from torchrl_sileo.agents.skill_heads import SkillReward
from torchrl_sileo.agents.tdmpc2 import TdMpc2Agent, make_tdmpc2_modules
from torchrl_sileo.agents.trainer import OnlineTrainer
from torchrl_sileo.config import DMC_TASKS, validate
from torchrl_sileo.geometry import random_rotation
from torchrl_sileo.planners.prefix_tree import _latent_head
from torchrl_sileo.skills import PruningConfig, SkillLibrary, recent_transitions

AGENTS = ["sileo", "sileo_boosted", "sileo_two_projections"]


def _tiny_agent(**kwargs) -> SileoAgent:
    modules = make_tdmpc2_modules(
        observation_dim=5, action_dim=2, latent_dim=16, enc_dim=16, mlp_dim=16, num_q=2
    )
    tdmpc2 = TdMpc2Agent(*modules, num_samples=16, num_elites=4, num_pi_trajs=2, iterations=1)
    return SileoAgent(tdmpc2, 5, 2, pretrain_steps=10, max_skills=16, num_samples=16, num_elites=4,
                      iterations=1, pruning=PruningConfig(num_primitives=2), **kwargs)  # fmt: skip


def test_skill_reward_scores_every_primitive_step_at_its_own_predicted_state():
    agent = _tiny_agent()
    lib = agent.library
    a = lib.add_primitive(torch.tensor([0.5, -0.5]), step=0)
    b = lib.add_primitive(torch.tensor([-1.0, 1.0]), step=0)
    abb = lib.add_composite(a, lib.add_composite(b, b, step=0), step=0)  # a, b, b: 3 steps
    wm, qs = agent.tdmpc2.loss.world_model, agent.tdmpc2.loss.q_ensemble
    torch.manual_seed(0)
    for p in wm.reward_head.parameters():  # TD-MPC2 zero-initialises the head: make it informative
        p.data.normal_()
    reward = SkillReward(wm, lib, qs, discount=0.9)
    x, trajectory = torch.randn(2, 5), torch.randn(2, 3, 5)  # the observations after each primitive step
    td = TensorDict(
        {"observation": x, "skill": torch.tensor([a, abb]), ("next", "skill_trajectory"): trajectory}, [2]
    )
    out = reward(td)["next", "reward"]

    def head(obs, action):
        z = wm.encoder(TensorDict({"observation": obs}, [obs.shape[0]]))["latent"]
        logits = wm.reward_head(TensorDict({"latent": z, "action": action}, [obs.shape[0]]))[
            "next", "reward_logits"
        ]
        return symlog_two_hot_decode(logits, qs.vmin, qs.vmax, qs.num_bins)

    act = lib.primitive_action
    expected_primitive = head(x[:1], act[[a]])  # a primitive: TD-MPC2's R(enc(x), a)
    expected_composite = (
        head(x[1:], act[[a]])
        + 0.9 * head(trajectory[1:, 0], act[[b]])
        + 0.81 * head(trajectory[1:, 1], act[[b]])
    )  # each step at its own state; the state after the last step is the value's
    torch.testing.assert_close(out[0], expected_primitive[0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out[1], expected_composite[0], rtol=1e-5, atol=1e-5)
    # without a trajectory (primitives only), only the observation is encoded
    alone = reward(TensorDict({"observation": x[:1], "skill": torch.tensor([a])}, [1]))["next", "reward"]
    torch.testing.assert_close(alone[0], expected_primitive[0], rtol=1e-5, atol=1e-5)


def test_planner_scores_composites_as_their_primitives_one_after_the_other():
    # the planner through the agent's own modules: a composite a-then-b planned for one step scores what a, then
    # b, planned for two steps score (same states, same rewards, same value at the end)
    agent = _tiny_agent()
    lib, dynamics = agent.library, agent.dynamics
    a = lib.add_primitive(torch.tensor([0.5, -0.5]), step=0)
    b = lib.add_primitive(torch.tensor([-1.0, 1.0]), step=0)
    ab = lib.add_composite(a, b, step=0)
    dynamics.fit_normalization(torch.randn(50, 5))
    g = torch.Generator().manual_seed(3)
    for k in (a, b):
        dynamics.set_rotation(k, random_rotation(6, generator=g))
    for p in agent.tdmpc2.loss.world_model.reward_head.parameters():
        p.data.normal_(generator=g)
    start = torch.randn(1, 5, generator=g)
    planner = agent.skill_planner
    one = planner._score(start, torch.tensor([[[ab]]]), None)
    two = DiscreteMPPIPlanner(dynamics, agent.skill_reward, agent.skill_value, horizon=2,
                              discount=planner.discount)._score(start, torch.tensor([[[a, b]]]), None)  # fmt: skip
    torch.testing.assert_close(one, two, rtol=1e-5, atol=1e-5)


def test_policy_executes_a_composite_primitive_by_primitive_then_replans():
    agent = _tiny_agent()
    lib, policy = agent.library, agent.policy
    a = lib.add_primitive(torch.tensor([0.5, -0.5]), step=0)
    b = lib.add_primitive(torch.tensor([-1.0, 1.0]), step=0)
    ab = lib.add_composite(a, b, step=0)
    agent.dynamics.fit_normalization(torch.randn(50, 5))
    for k in (a, b):
        agent.dynamics.set_rotation(k, torch.eye(6))
    assert bool(agent.dynamics.usable_mask[ab])  # the composite follows from the library
    policy.skills_enabled.fill_(True)
    primer_td = TensorDict(
        {"observation": torch.randn(5), "is_init": torch.zeros(1, dtype=torch.bool),
         "_tdmpc2_prev_mean": torch.zeros(3, 2), "_sileo_prev_logits": torch.zeros(3, 16),
         "_sileo_current_skill": torch.tensor([ab]), "_sileo_skill_position": torch.tensor([0])},
        batch_size=[],
    )  # fmt: skip
    td = policy(primer_td.clone())
    assert td["skill"] == ab and td["primitive"] == a and not td["skill_start"]
    torch.testing.assert_close(td["action"], lib.primitive_action[a])
    assert td["next", "_sileo_skill_position"] == 1
    td2 = primer_td.clone().update({"_sileo_skill_position": torch.tensor([1])})
    td2 = policy(td2)
    assert td2["primitive"] == b and td2["skill"] == ab
    torch.testing.assert_close(td2["action"], lib.primitive_action[b])
    td3 = policy(primer_td.clone().update({"_sileo_skill_position": torch.tensor([2])}))  # ab finished
    assert td3["skill_start"] and td3["skill"] in (a, b, ab)
    assert td3["next", "_sileo_skill_position"] == 1


def test_bad_configs_fail_at_start(tmp_path):
    fast = ["budget=tiny", f"run_dir={tmp_path}"]
    with pytest.raises(ValueError, match=r"agent.skills.num_primitives must be <= agent.skills.max_skills"):
        OnlineTrainer(
            _compose("agent=sileo", *fast, "agent.skills.num_primitives=40", "agent.skills.max_skills=32")
        )
    with pytest.raises(ValueError, match=r"agent.skills.pretrain_steps must be < steps"):
        OnlineTrainer(_compose("agent=sileo", *fast, "agent.skills.pretrain_steps=500"))
    with pytest.raises(ValueError, match=r"agent.skills.sphere_map must be one of"):
        OnlineTrainer(
            _compose("agent=sileo", *fast, "agent.skills.pretrain_steps=40", "agent.skills.sphere_map=cube")
        )
    for value in ("0", "-2.5", "nan", "big", "true"):
        with pytest.raises(
            ValueError, match=r"^agent.skills.sphere_scale must be 'auto', null \(sqrt\(d\)\) or a"
        ):
            OnlineTrainer(_compose("agent=sileo", *fast, "agent.skills.pretrain_steps=40",
                                   f"agent.skills.sphere_scale={value}"))  # fmt: skip
    assert not (tmp_path / "checkpoint").exists()


@pytest.mark.parametrize(("value", "expected"), [("auto", "auto"), ("null", None), ("2.5", 2.5), ("3", 3)])
def test_sphere_scale_setting_reaches_the_agent(value, expected, tmp_path):
    from torchrl_sileo.agents.registry import AGENTS as REGISTRY

    cfg = _compose("agent=sileo", "budget=tiny", f"run_dir={tmp_path}", "agent.skills.pretrain_steps=40",
                   f"agent.skills.sphere_scale={value}")  # fmt: skip
    assert cfg.agent.skills.sphere_scale == expected
    validate(cfg)
    agent = REGISTRY["sileo"](cfg, 5, 2, 0.99)
    assert agent.sphere_scale == expected
    scale = agent.dynamics.embedding.sphere_scale
    assert scale == (math.sqrt(5) if expected in ("auto", None) else expected)


def test_a_pruning_chooses_the_sphere_scale_from_the_buffer_and_a_fixed_scale_stays():
    # a planted buffer: every transition rotates exactly on the sphere of scale 0.5 * sqrt(d) after standardisation
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    from torchrl_sileo import SphereEmbedding

    g = torch.Generator().manual_seed(0)
    n, d = 240, 5
    x = torch.randn(n, d, generator=g) * 2
    truth = SphereEmbedding(d, sphere_scale=0.5 * math.sqrt(d), normalization="fixed")
    a = torch.randn(d + 1, d + 1, generator=g)
    rotation = torch.linalg.matrix_exp(0.1 * (a - a.T))
    action = torch.tensor([0.5, -0.5]).expand(n, 2)
    scales = {}
    for setting in ("auto", 1.7):
        agent = _tiny_agent(sphere_scale=setting, holdout_every=0, identity_prior=0.0)
        truth.fit(x)  # the agent fits its normalisation to the buffer's observations
        x_next = truth.unembed(truth.embed(x) @ rotation.T)
        data = TensorDict({"observation": x, "action": action, ("next", "observation"): x_next,
                           "episode": torch.arange(n) // 40, ("next", "done"): (torch.arange(n) % 40 == 39)[:, None],
                           ("next", "reward"): torch.zeros(n, 1)}, [n])  # fmt: skip
        buffer = ReplayBuffer(storage=LazyTensorStorage(n))
        buffer.extend(data)
        out = agent.prune(buffer, step=10, first=True)
        scales[setting] = out["pruning/sphere_scale"]
        if setting == "auto":
            assert agent.last_scale_choice is not None and agent.last_scale_choice.by_episode
    assert scales["auto"] == pytest.approx(0.5 * math.sqrt(d))
    assert scales[1.7] == 1.7


def _sileo_run(tmp_path: Path, agent: str, task: str = "walker-walk", *extra: str):
    return _compose(
        f"agent={agent}", f"task={task}", "budget=tiny", "progress=false", "steps=48", "seed_steps=16",
        "task.episode_length=12", "eval_every=48", "eval_at_start=false", "checkpoint_every=0",
        "agent.skills.pretrain_steps=32", "agent.skills.prune_every=8", "agent.skills.num_primitives=3",
        "agent.skills.max_skills=16", "agent.skills.max_length=3", f"run_dir={tmp_path}", *extra,
    )  # fmt: skip


# Every agent config on walker-walk, every task with the sileo agent, and the boosted agent on dog-run (its
# task in the paper): the full cross product would cost about 15 x 20 s of CI time.
RUNS = [(agent, "walker-walk") for agent in AGENTS] + [("sileo", task) for task in sorted(DMC_TASKS)
        if task != "walker-walk"] + [("sileo_boosted", "dog-run")]  # fmt: skip


@pytest.mark.parametrize(("agent", "task"), RUNS)
def test_sileo_configs_prune_and_plan(agent, task, tmp_path):
    # the boosted agent's 4 envs: their episodes end before the first pruning, which reads whole stored episodes
    extra = ["task.episode_length=4"] if agent == "sileo_boosted" else []
    trainer = OnlineTrainer(_sileo_run(tmp_path, agent, task, *extra))
    trainer.train()
    sk = trainer.agent
    assert bool(sk.policy.skills_enabled) and sk.library.num_active >= 1
    assert sk.last_prune >= 32
    (row,) = _rows(tmp_path / "skills.csv")
    assert float(row["skills/primitives"]) >= 1
    assert any((tmp_path / "skills").glob("graph_*.png"))
    stored = recent_transitions(trainer.buffer, 10_000)  # time last: (T,) or (envs, T)
    num_envs = trainer.cfg.num_envs
    primitive = stored["primitive"]
    assert primitive.shape[-1] == 48 // num_envs
    assert (primitive[..., -16 // num_envs :] >= 0).all()  # the last steps executed skills
    assert (primitive[..., : 16 // num_envs] == -1).all()  # the seed phase did not


def test_sileo_run_is_bit_for_bit_repeatable(tmp_path):
    runs = []
    for name in ("a", "b"):
        trainer = OnlineTrainer(_sileo_run(tmp_path / name, "sileo"))
        trainer.train()
        runs.append(trainer)
    a, b = runs
    assert _rows(tmp_path / "a" / "eval.csv")[0]["reward"] == _rows(tmp_path / "b" / "eval.csv")[0]["reward"]
    for key, value in a.agent.library.state_dict().items():
        assert torch.equal(value, b.agent.library.state_dict()[key]), key
    torch.testing.assert_close(a.agent.dynamics.rotations, b.agent.dynamics.rotations, rtol=0, atol=0)
    assert torch.equal(a.buffer[:]["action"], b.buffer[:]["action"])


def test_resume_through_a_pruning_continues(tmp_path):
    cfg = _sileo_run(tmp_path, "sileo", "walker-walk", "checkpoint_every=40")
    cfg.steps = 40
    first = OnlineTrainer(cfg)
    first.train()
    assert bool(first.agent.policy.skills_enabled)
    library = {k: v.clone() for k, v in first.agent.library.state_dict().items()}
    cfg.steps, cfg.resume = 48, True
    second = OnlineTrainer(cfg)
    assert second.step == 40 and bool(second.agent.policy.skills_enabled)
    for key, value in library.items():
        assert torch.equal(second.agent.library.state_dict()[key], value), key
    second.agent.dynamics.verify()  # the library and the rotations agree after the resume
    second.train()
    # the first run's capacity is kept (steps=48 alone would give 49); episodes are stored whole when they end
    assert second.step == 48 and second.capacity == first.capacity == 41
    assert len(second.buffer) + second.replay.pending.numel() == 48
    second.agent.dynamics.verify()


def test_held_out_episodes_are_never_observed_and_score_the_metrics():
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    agent = _tiny_agent()
    lib, dynamics = agent.library, agent.dynamics
    a = lib.add_primitive(torch.tensor([0.5, -0.5]), step=0)
    dynamics.fit_normalization(torch.randn(50, 5))
    truth = random_rotation(6, generator=torch.Generator().manual_seed(4))
    dynamics.set_rotation(a, truth)
    agent.policy.skills_enabled.fill_(True)

    def episode(e: int, steps: int = 12) -> TensorDict:
        obs = [torch.randn(5, generator=torch.Generator().manual_seed(e))]
        for _ in range(steps):
            obs.append(dynamics.predict(obs[-1][None], torch.tensor([a]))[0])
        obs = torch.stack(obs)
        done = torch.zeros(steps, 1, dtype=torch.bool)
        done[-1] = True
        return TensorDict({
            "observation": obs[:-1], ("next", "observation"): obs[1:], ("next", "done"): done,
            "primitive": torch.full((steps,), a), "skill": torch.full((steps,), a),
            "skill_start": torch.ones(steps, dtype=torch.bool), "continuous": torch.zeros(steps, dtype=torch.bool),
            "episode": torch.full((steps,), e)}, [steps])  # fmt: skip

    before = int(dynamics.primitives.transitions[a])
    agent.after_collect(episode(9)[:3], step=200, buffer=None)  # 9 % 10 == 9: held out
    assert int(dynamics.primitives.transitions[a]) == before
    agent.after_collect(episode(3)[:3], step=203, buffer=None)
    assert int(dynamics.primitives.transitions[a]) == before + 3
    buffer = ReplayBuffer(storage=LazyTensorStorage(100))
    buffer.extend(torch.cat([episode(3), episode(9)]))
    dynamics.set_rotation(a, truth)  # the planted truth (the 3 observed transitions moved nothing)
    metrics = agent.metrics(buffer)
    assert metrics["skills/model_error_1_step"] < 1e-4 and metrics["skills/model_error_5_step"] < 1e-4
    assert metrics["skills/model_error_1_step_vs_no_change"] < 1e-3
    # no held-out episode in the buffer: nothing to score honestly
    buffer = ReplayBuffer(storage=LazyTensorStorage(100))
    buffer.extend(episode(3))
    assert math.isnan(agent.metrics(buffer)["skills/model_error_1_step"])


def _slices(episodes: list[int], horizon: int = 3) -> TensorDict:
    """``[B, horizon]`` replay slices, one per episode id, with what TD-MPC2's update reads."""
    b, g = len(episodes), torch.Generator().manual_seed(0)
    return TensorDict({
        "observation": torch.randn(b, horizon, 5, generator=g), "action": torch.rand(b, horizon, 2, generator=g) * 2 - 1,
        "episode": torch.tensor(episodes)[:, None].expand(b, horizon),
        "next": {"observation": torch.randn(b, horizon, 5, generator=g), "reward": torch.rand(b, horizon, 1, generator=g),
                 "terminated": torch.zeros(b, horizon, 1, dtype=torch.bool)}}, [b, horizon])  # fmt: skip


def test_holdout_world_model_drops_the_held_out_slices_from_tdmpc2s_update():
    def agent(**kwargs) -> SileoAgent:
        torch.manual_seed(0)
        return _tiny_agent(**kwargs)

    batch = _slices([3, 9, 5, 19])  # episodes 9 and 19 are held out (holdout_every=10)
    held, plain = agent(holdout_world_model=True), agent()
    torch.testing.assert_close(held.tdmpc2.loss.state_dict(), plain.tdmpc2.loss.state_dict())
    before = {k: v.clone() for k, v in held.tdmpc2.loss.state_dict().items()}
    torch.manual_seed(1)  # the update draws the policy prior's samples
    held.update(batch)
    torch.manual_seed(1)
    plain.update(batch[torch.tensor([0, 2])])  # the known answer: the update on the other slices alone
    torch.testing.assert_close(held.tdmpc2.loss.state_dict(), plain.tdmpc2.loss.state_dict())
    assert any(not torch.equal(v, before[k]) for k, v in held.tdmpc2.loss.state_dict().items())
    # every slice held out: nothing updates
    before = {k: v.clone() for k, v in held.tdmpc2.loss.state_dict().items()}
    assert held.update(_slices([9, 19])).is_empty()
    torch.testing.assert_close(held.tdmpc2.loss.state_dict(), before)
    assert held.tdmpc2.stepper.update_count == 1
    # by default TD-MPC2 trains on the held-out episodes too
    other = agent()
    torch.manual_seed(1)
    other.update(batch)
    trained_on_all = other.tdmpc2.loss.state_dict()
    assert any(not torch.equal(v, trained_on_all[k]) for k, v in plain.tdmpc2.loss.state_dict().items())


@pytest.mark.parametrize("value", [True, False])
def test_holdout_world_model_setting_reaches_the_agent(value, tmp_path):
    from torchrl_sileo.agents.registry import AGENTS as REGISTRY

    cfg = _compose("agent=sileo", "budget=tiny", f"run_dir={tmp_path}", "agent.skills.pretrain_steps=40",
                   f"agent.skills.holdout_world_model={str(value).lower()}")  # fmt: skip
    validate(cfg)
    assert REGISTRY["sileo"](cfg, 5, 2, 0.99).holdout_world_model is value


@pytest.mark.parametrize("num_q", [2, 5])
def test_heads_take_latents_and_the_value_runs_only_the_drawn_pair(num_q):
    """Handing the heads the encoded observation, and evaluating only the two drawn Q-functions, changes no value;
    the planner through the agent's heads decides as the per-sample search with the same seed."""
    from torchrl_sileo.agents.skill_heads import SkillValue

    modules = make_tdmpc2_modules(
        observation_dim=5, action_dim=2, latent_dim=16, enc_dim=16, mlp_dim=16, num_q=num_q
    )
    tdmpc2 = TdMpc2Agent(*modules, num_samples=16, num_elites=4, num_pi_trajs=2, iterations=1)
    agent = SileoAgent(tdmpc2, 5, 2, pretrain_steps=10, max_skills=16, num_samples=64, num_elites=8,
                       iterations=3, pruning=PruningConfig(num_primitives=2))  # fmt: skip
    lib, dynamics = agent.library, agent.dynamics
    g = torch.Generator().manual_seed(5)
    skills = [lib.add_primitive(torch.rand(2, generator=g) * 2 - 1, step=0) for _ in range(4)]
    lib.add_composite(skills[0], skills[1], step=0)
    dynamics.fit_normalization(torch.randn(50, 5, generator=g))
    for k in skills:
        dynamics.set_rotation(k, random_rotation(6, generator=g))
    wm, prior, qs = modules
    for p in list(wm.reward_head.parameters()) + list(qs.parameters()):
        p.data.normal_(generator=g)
    x = torch.randn(8, 5, generator=g)
    value = SkillValue(wm, prior, qs).eval()
    torch.manual_seed(3)
    fast = value(TensorDict({"observation": x}, [8]))["state_value"]
    z = value.encode(x)
    mean = prior(TensorDict({"latent": z}, [8]))["mean"]  # the prior's mean action, as documented
    torch.manual_seed(3)
    reference = qs.reduce(TensorDict({"latent": z, "action": mean}, [8]), reduction="avg")["q_value"]
    torch.testing.assert_close(fast, reference, rtol=1e-5, atol=1e-5)
    torch.manual_seed(3)
    given = value(TensorDict({"observation": x, "skill_latent": z}, [8]))["state_value"]
    torch.testing.assert_close(given, fast)
    reward = agent.skill_reward
    step = TensorDict({"observation": x, "skill": torch.tensor([0, 1, 2, 3, 4, 4, 0, 1])}, [8])
    dynamics(step)
    encoded = reward(step.clone().set("skill_latent", z))["next", "reward"]
    torch.testing.assert_close(encoded, reward(step.clone())["next", "reward"], rtol=1e-5, atol=1e-5)
    # the planner hands latents to the heads, imagines distinct prefixes once, and decides the same
    agent.policy.skills_enabled.fill_(True)
    planner = agent.skill_planner
    assert _latent_head(planner.reward_module, planner.value_module) is reward
    out = {}
    for dedup in (False, True):
        planner.deduplicate = dedup
        torch.manual_seed(0)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            out[dedup] = planner(TensorDict({"observation": x[:3]}, [3]))
    assert torch.equal(out[False]["skill"], out[True]["skill"])
    torch.testing.assert_close(out[False]["next", "_sileo_prev_logits"], out[True]["next", "_sileo_prev_logits"],
                               rtol=1e-4, atol=1e-4)  # fmt: skip


@pytest.mark.parametrize("num_q", [2, 5])
def test_skill_action_value_is_the_rewards_then_q_at_the_last_primitive_step(num_q):
    """A primitive's action value is TD-MPC2's Q(enc(x), a) with the pair torchrl's ``reduce`` draws; a composite's
    is its rewards at its predicted states, then Q at the state before its last step."""
    from torchrl_sileo import SkillActionValue

    modules = make_tdmpc2_modules(
        observation_dim=5, action_dim=2, latent_dim=16, enc_dim=16, mlp_dim=16, num_q=num_q
    )
    wm, _, qs = modules
    lib = SkillLibrary(2, max_skills=8)
    a = lib.add_primitive(torch.tensor([0.5, -0.5]), step=0)
    b = lib.add_primitive(torch.tensor([-1.0, 1.0]), step=0)
    abb = lib.add_composite(a, lib.add_composite(b, b, step=0), step=0)  # a, b, b: 3 steps
    g = torch.Generator().manual_seed(2)
    for p in list(wm.reward_head.parameters()) + list(qs.parameters()):
        p.data.normal_(generator=g)
    head = SkillActionValue(wm, lib, qs, discount=0.9).eval()
    reward = SkillReward(wm, lib, qs, discount=0.9)
    x, trajectory = torch.randn(2, 5, generator=g), torch.randn(2, 3, 5, generator=g)
    td = TensorDict(
        {"observation": x, "skill": torch.tensor([a, abb]), ("next", "skill_trajectory"): trajectory}, [2]
    )
    torch.manual_seed(4)
    out = head(td.clone())["state_action_value"]
    act = lib.primitive_action

    def q(obs, action):
        z = reward.encode(obs)
        torch.manual_seed(4)
        return qs.reduce(TensorDict({"latent": z, "action": action}, [obs.shape[0]]), reduction="avg")[
            "q_value"
        ]

    def r(obs, action):
        return reward(TensorDict({"observation": obs, "skill": torch.tensor([action])}, [1]))[
            "next", "reward"
        ]

    torch.testing.assert_close(out[0], q(x[:1], act[[a]])[0], rtol=1e-5, atol=1e-5)
    expected = r(x[1:], a) + 0.9 * r(trajectory[1:, 0], b) + 0.81 * q(trajectory[1:, 1], act[[b]])
    torch.testing.assert_close(out[1], expected[0], rtol=1e-5, atol=1e-5)
    # handed the encoded observation, it reads it instead of encoding again
    torch.manual_seed(4)
    given = head(td.clone().set("skill_latent", reward.encode(x)))["state_action_value"]
    torch.testing.assert_close(given, out, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("space", ["observation", "latent"])
def test_agent_terminal_skill_plans_with_the_action_value(space):
    latent = {"dynamics_space": "latent", "latent_dim": 16} if space == "latent" else {}
    agent = _tiny_agent(terminal="skill", **latent)
    planner = agent.skill_planner
    assert planner.terminal == "skill" and planner.value_module is agent.skill_action_value
    assert _latent_head(planner.reward_module, planner.value_module) is agent.skill_reward
    state = _tiny_agent(terminal="state", **latent)
    assert state.skill_planner.terminal == "state" and state.skill_planner.value_module is state.skill_value
    # left to its default, the terminal is the space's: TD-MPC2's state value in the observation space, the
    # action value on the latent
    default = _tiny_agent(**latent).skill_planner
    assert default.terminal == ("skill" if space == "latent" else "state") and LATENT_TERMINAL == "skill"
    with pytest.raises(ValueError, match=r"^terminal must be one of \['state', 'skill'\], got 'q'"):
        _tiny_agent(terminal="q", **latent)
