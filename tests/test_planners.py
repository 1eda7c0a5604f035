"""DiscreteMPPIPlanner against brute-force optima on synthetic rotation worlds, and on a real DMControl walker."""

from __future__ import annotations

import itertools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import Categorical
from torchrl.envs import (
    CatTensors,
    Compose,
    DoubleToFloat,
    InitTracker,
    StepCounter,
    Transform,
    TransformedEnv,
)
from torchrl.envs.libs.dm_control import DMControlEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_sileo import DiscreteMPPIPlanner, RotationWorldModel, SkillLibrary
from torchrl_sileo.geometry import random_rotation
from torchrl_sileo.planners.prefix_tree import _PrefixTree


def _rotation_world(num_skills: int, n: int, generator: torch.Generator, angle: float = 0.7):
    """K rotations of S^(n-1) near the identity, a goal point, and the modules of the rotation world."""
    skew = torch.randn(num_skills, n, n, generator=generator, dtype=torch.float64)
    skew = (skew - skew.mT) / 2
    skew = skew / torch.linalg.matrix_norm(skew)[:, None, None]
    rotations = torch.linalg.matrix_exp(angle * skew)
    goal = torch.nn.functional.normalize(torch.randn(n, generator=generator, dtype=torch.float64), dim=0)

    def step(x, k):
        return (rotations[k] @ x.unsqueeze(-1)).squeeze(-1)

    world_model = TensorDictModule(step, in_keys=["observation", "skill"], out_keys=[("next", "observation")])
    reward = TensorDictModule(
        lambda x: -(x - goal).norm(dim=-1, keepdim=True),
        in_keys=[("next", "observation")],
        out_keys=[("next", "reward")],
    )
    value = TensorDictModule(
        lambda x: -2.0 * (x - goal).norm(dim=-1, keepdim=True),
        in_keys=["observation"],
        out_keys=["state_value"],
    )
    return rotations, goal, world_model, reward, value


def _brute_force_first(rotations, goal, start, horizon, discount, mask=None, durations=None):
    """First skill of the best of all K^H sequences, by enumeration (score as documented)."""
    num_skills = rotations.shape[0]
    durations = torch.ones(num_skills, dtype=torch.float64) if durations is None else durations.double()
    sequences = torch.cartesian_prod(*[torch.arange(num_skills)] * horizon).reshape(-1, horizon)
    if mask is not None:
        sequences = sequences[mask[sequences].all(-1)]
    x = start.double().expand(len(sequences), -1)
    elapsed = torch.zeros(len(sequences), dtype=torch.float64)
    score = torch.zeros(len(sequences), dtype=torch.float64)
    for step in range(horizon):
        x = (rotations[sequences[:, step]] @ x.unsqueeze(-1)).squeeze(-1)
        score += discount**elapsed * -(x - goal).norm(dim=-1)
        elapsed += durations[sequences[:, step]]
    score += discount**elapsed * -2.0 * (x - goal).norm(dim=-1)
    return int(sequences[score.argmax(), 0])


def _starts(count: int, n: int, generator: torch.Generator) -> torch.Tensor:
    return torch.nn.functional.normalize(
        torch.randn(count, n, generator=generator, dtype=torch.float64), dim=-1
    )


@pytest.mark.parametrize("num_skills,horizon,num_samples", [(5, 3, 64), (4, 2, 32)])
def test_finds_brute_force_optimum(num_skills, horizon, num_samples):
    torch.manual_seed(0)
    generator = torch.Generator().manual_seed(num_skills * 10 + horizon)
    hits, total = 0, 0
    for _ in range(25):
        rotations, goal, world_model, reward, value = _rotation_world(num_skills, 4, generator)
        planner = DiscreteMPPIPlanner(
            world_model,
            reward,
            value,
            num_skills=num_skills,
            horizon=horizon,
            discount=0.9,
            num_samples=num_samples,
            num_elites=8,
            iterations=6,
        )
        starts = _starts(8, 4, generator)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            chosen = planner(TensorDict({"observation": starts}, [8]))["skill"]
        for index in range(8):
            hits += int(chosen[index]) == _brute_force_first(rotations, goal, starts[index], horizon, 0.9)
            total += 1
    assert total == 200 and hits / total >= 0.95, f"{hits}/{total}"


def test_defaults_find_optimum_and_match_tdmpc2():
    planner_defaults = DiscreteMPPIPlanner(
        TensorDictModule(
            lambda x, k: x, in_keys=["observation", "skill"], out_keys=[("next", "observation")]
        ),
        TensorDictModule(
            lambda x: x.sum(-1, keepdim=True),
            in_keys=[("next", "observation")],
            out_keys=[("next", "reward")],
        ),
        num_skills=3,
    )
    assert (planner_defaults.horizon, planner_defaults.num_samples, planner_defaults.num_elites) == (
        3,
        512,
        64,
    )
    assert (planner_defaults.iterations, planner_defaults.temperature) == (6, 0.5)
    generator = torch.Generator().manual_seed(3)
    rotations, goal, world_model, reward, value = _rotation_world(8, 5, generator)
    planner = DiscreteMPPIPlanner(world_model, reward, value, num_skills=8)
    starts = _starts(16, 5, generator)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        chosen = planner(TensorDict({"observation": starts}, [16]))["skill"]
    expected = [_brute_force_first(rotations, goal, starts[i], 3, 0.99) for i in range(16)]
    assert sum(int(c) == e for c, e in zip(chosen.tolist(), expected, strict=True)) >= 15


def test_never_returns_masked_skill_and_optimal_among_unmasked():
    generator = torch.Generator().manual_seed(1)
    num_skills, horizon, batch = 6, 2, 24
    rotations, goal, world_model, reward, value = _rotation_world(num_skills, 4, generator)
    planner = DiscreteMPPIPlanner(
        world_model,
        reward,
        value,
        num_skills=num_skills,
        horizon=horizon,
        discount=0.9,
        num_samples=64,
        num_elites=8,
    )
    mask = torch.rand(batch, num_skills, generator=generator) < 0.5
    mask[torch.arange(batch), torch.randint(num_skills, (batch,), generator=generator)] = True
    starts = _starts(batch, 4, generator)
    hits = 0
    for mode in (ExplorationType.DETERMINISTIC, ExplorationType.RANDOM):
        for _ in range(3):
            with set_exploration_type(mode):
                chosen = planner(TensorDict({"observation": starts, "skill_mask": mask}, [batch]))["skill"]
            assert bool(mask[torch.arange(batch), chosen].all())
            if mode is ExplorationType.DETERMINISTIC:
                hits += sum(
                    int(chosen[i]) == _brute_force_first(rotations, goal, starts[i], horizon, 0.9, mask[i])
                    for i in range(batch)
                )
    assert hits / (3 * batch) >= 0.95


def test_world_model_usable_mask_is_respected_and_composites_discount_by_duration():
    torch.manual_seed(2)
    generator = torch.Generator().manual_seed(2)
    library = SkillLibrary(1, max_skills=6)
    model = RotationWorldModel(3, library=library, normalization="none", dtype=torch.float64)
    for _ in range(3):
        model.set_rotation(
            library.add_primitive(torch.zeros(1), step=0),
            random_rotation(4, generator=generator, dtype=torch.float64),
        )
    assert library.add_composite(0, library.add_composite(1, 1, step=0), step=0) == 4  # 0, 1, 1
    assert library.add_composite(2, 0, step=0) == 5  # 2, 0
    library.retire([3])  # the composite 1, 1 is retired (its slot stays: skill 4 executes its sequence)
    goal = torch.tensor([0.5, -0.2, 0.1], dtype=torch.float64)
    reward = TensorDictModule(
        lambda x: -(x - goal).norm(dim=-1, keepdim=True),
        in_keys=[("next", "observation")],
        out_keys=[("next", "reward")],
    )
    value = TensorDictModule(
        lambda x: -2.0 * (x - goal).norm(dim=-1, keepdim=True),
        in_keys=["observation"],
        out_keys=["state_value"],
    )
    planner = DiscreteMPPIPlanner(model, reward, value, horizon=2, discount=0.6, num_samples=64, num_elites=8)
    assert planner.num_skills == 6
    starts = torch.randn(16, 3, generator=generator, dtype=torch.float64)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        chosen = planner(TensorDict({"observation": starts}, [16]))["skill"]
    assert bool((chosen != 3).all())

    # brute force in observation space, with composite durations in the discount
    def first(start):
        best, best_score = None, -float("inf")
        for sequence in itertools.product([0, 1, 2, 4, 5], repeat=2):
            x, elapsed, score = start, 0, 0.0
            for k in sequence:
                x = model.predict(x, torch.tensor(k))
                score += 0.6**elapsed * -float((x - goal).norm())
                elapsed += int(model.duration[k])
            score += 0.6**elapsed * -2.0 * float((x - goal).norm())
            if score > best_score:
                best, best_score = sequence, score
        return best[0]

    assert sum(int(chosen[i]) == first(starts[i]) for i in range(16)) >= 15
    assert model.validate_inputs  # restored after planning


def _line_world():
    """Skills move a point on a line by -1, 0, +1; reward -|x - 2|."""
    shifts = torch.tensor([[-1.0], [0.0], [1.0]])
    world_model = TensorDictModule(
        lambda x, k: x + shifts[k], in_keys=["observation", "skill"], out_keys=[("next", "observation")]
    )
    reward = TensorDictModule(
        lambda x: -(x - 2.0).abs(), in_keys=[("next", "observation")], out_keys=[("next", "reward")]
    )
    return world_model, reward


def test_warm_start_shift_and_is_init_reset():
    world_model, reward = _line_world()
    planner = DiscreteMPPIPlanner(
        world_model,
        reward,
        num_skills=3,
        horizon=3,
        num_samples=32,
        num_elites=4,
        iterations=1,
        uniform_weight=0.0,
    )
    # previous plan: its step 1 puts all mass on skill 0 ("left"): the warm start samples only skill 0 first
    previous = torch.zeros(2, 3, 3)
    previous[:, 1] = torch.tensor([0.0, -1e4, -1e4])
    td = TensorDict(
        {
            "observation": torch.zeros(2, 1),
            "_sileo_prev_logits": previous,
            "is_init": torch.tensor([[False], [True]]),
        },
        [2],
    )
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = planner(td)
    assert td["skill"].tolist() == [0, 2]  # env 0 warm-started, env 1 reset to uniform and optimal
    fitted = td["next", "_sileo_prev_logits"]
    assert fitted.shape == (2, 3, 3)
    assert torch.allclose(fitted.exp().sum(-1), torch.ones(2, 3), atol=1e-5)
    primer = planner.make_tensordict_primer()
    assert primer.primers["_sileo_prev_logits"].shape == (3, 3)


def test_done_inside_imagination_stops_rewards_and_value():
    # skill 0: reward 1 and done; skill 1: reward 0.6, never done. Value +5 at the end if alive.
    world_model = TensorDictModule(
        lambda x, k: torch.cat([x[..., :1] + 1, (k == 0).unsqueeze(-1).to(x)], -1),
        in_keys=["observation", "skill"],
        out_keys=[("next", "observation")],
    )

    def reward_and_done(x, k):
        return torch.where(k == 0, 1.0, 0.6).unsqueeze(-1), (k == 0).unsqueeze(-1)

    reward = TensorDictModule(
        reward_and_done,
        in_keys=[("next", "observation"), "skill"],
        out_keys=[("next", "reward"), ("next", "done")],
    )
    value = TensorDictModule(
        lambda x: torch.full_like(x[..., :1], 5.0), in_keys=["observation"], out_keys=["state_value"]
    )
    planner = DiscreteMPPIPlanner(
        world_model, reward, value, num_skills=2, discount=1.0, num_samples=32, num_elites=4
    )
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        chosen = planner(TensorDict({"observation": torch.zeros(4, 2)}, [4]))["skill"]
    assert chosen.tolist() == [1, 1, 1, 1]  # 0.6 * 3 + 5 beats 1 (+ nothing after done)
    greedy = DiscreteMPPIPlanner(
        world_model, reward, value, num_skills=2, discount=0.0, num_samples=32, num_elites=4
    )
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        chosen = greedy(TensorDict({"observation": torch.zeros(4, 2)}, [4]))["skill"]
    assert chosen.tolist() == [0, 0, 0, 0]  # discount 0: only the first reward (1 > 0.6) counts


def test_prior_sequences_are_evaluated():
    generator = torch.Generator().manual_seed(4)
    num_skills, horizon = 40, 3
    rotations, goal, world_model, reward, value = _rotation_world(num_skills, 4, generator)
    starts = _starts(3, 4, generator)
    best = []
    for start in starts:  # brute force on 64000 sequences, vectorised
        sequences = torch.cartesian_prod(*[torch.arange(num_skills)] * horizon)
        x = start.expand(len(sequences), 4)
        score = torch.zeros(len(sequences), dtype=torch.float64)
        for h in range(horizon):
            x = (rotations[sequences[:, h]] @ x.unsqueeze(-1)).squeeze(-1)
            score += 0.9**h * -(x - goal).norm(dim=-1)
        score += 0.9**horizon * -2.0 * (x - goal).norm(dim=-1)
        best.append(sequences[score.argmax()])
    best = torch.stack(best)
    planner = DiscreteMPPIPlanner(
        world_model,
        reward,
        value,
        num_skills=num_skills,
        discount=0.9,
        num_samples=4,
        num_elites=2,
        iterations=2,
    )
    prior = torch.stack([best, torch.zeros_like(best)], dim=1)  # (3, 2, H)
    mask = torch.ones(3, num_skills, dtype=torch.bool)
    mask[2, best[2, 0]] = False  # the prior's first skill is masked for env 2
    td = TensorDict({"observation": starts, "skill_prior": prior, "skill_mask": mask}, [3])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        chosen = planner(td)["skill"]
    assert chosen[:2].tolist() == best[:2, 0].tolist()
    assert int(chosen[2]) != int(best[2, 0])


def test_batch_shapes_and_exploration():
    world_model, reward = _line_world()
    planner = DiscreteMPPIPlanner(world_model, reward, num_skills=3, num_samples=16, num_elites=4)
    td = TensorDict({"observation": torch.zeros(2, 3, 1)}, [2, 3])
    with set_exploration_type(ExplorationType.RANDOM):
        out = planner(td)
    assert out["skill"].shape == (2, 3) and out["skill"].dtype == torch.long
    assert out["next", "_sileo_prev_logits"].shape == (2, 3, 3, 3)
    single = planner(TensorDict({"observation": torch.zeros(1)}, []))
    assert single["skill"].shape == ()


def test_bad_arguments_and_inputs():
    world_model, reward = _line_world()
    with pytest.raises(ValueError, match="num_skills"):
        DiscreteMPPIPlanner(world_model, reward)
    with pytest.raises(ValueError, match="num_elites"):
        DiscreteMPPIPlanner(world_model, reward, num_skills=3, num_samples=8, num_elites=9)
    with pytest.raises(ValueError, match="discount"):
        DiscreteMPPIPlanner(world_model, reward, num_skills=3, discount=1.5)
    with pytest.raises(ValueError, match="temperature"):
        DiscreteMPPIPlanner(world_model, reward, num_skills=3, temperature=float("nan"))
    with pytest.raises(ValueError, match="horizon must be a positive integer"):
        DiscreteMPPIPlanner(world_model, reward, num_skills=3, horizon=2.0)
    planner = DiscreteMPPIPlanner(world_model, reward, num_skills=3, num_samples=8, num_elites=2)
    with pytest.raises(ValueError, match="prev_logits must be a private key"):
        planner.set_keys(prev_logits="logits")
    with pytest.raises(ValueError, match="reward key 'r' is not written by the reward module"):
        planner.set_keys(reward="r")
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        planner.set_keys(actions="a")
    planner.set_keys(reward=None, prev_logits=None)
    with pytest.raises(ValueError, match="finite"):
        planner(TensorDict({"observation": torch.tensor([[float("nan")]])}, [1]))
    with pytest.raises(ValueError, match="usable skill"):
        planner(
            TensorDict(
                {"observation": torch.zeros(2, 1), "skill_mask": torch.tensor([[1, 1, 1], [0, 0, 0]]).bool()},
                [2],
            )
        )
    with pytest.raises(ValueError, match="skill_prior"):
        planner(TensorDict({"observation": torch.zeros(1, 1), "skill_prior": torch.full((1, 1, 3), 7)}, [1]))


class _SkillToAction(Transform):
    """Minimal skill-to-action transform: the env's action becomes a skill index into a fixed action table."""

    def __init__(self, table: torch.Tensor, issued: list[torch.Tensor]) -> None:
        super().__init__(in_keys_inv=["action"], out_keys_inv=["skill"])
        self.register_buffer("table", table)
        self.issued = issued  # every action sent to the env, for the test to check

    def _inv_call(self, tensordict):
        action = self.table[tensordict.get("skill")].to(torch.float32)
        self.issued.append(action)
        return tensordict.set("action", action)

    def transform_input_spec(self, input_spec):
        action = input_spec["full_action_spec", "action"]
        input_spec["full_state_spec", "action"] = action.clone()
        del input_spec["full_action_spec", "action"]
        input_spec["full_action_spec", "skill"] = Categorical(len(self.table), shape=action.shape[:-1])
        return input_spec


def test_planner_drives_dmcontrol_walker_through_a_collector():
    torch.manual_seed(0)
    table = torch.tensor(
        [[0.0] * 6, [0.8, -0.8, 0.5, 0.8, -0.8, 0.5], [-0.8, 0.8, -0.5, -0.8, 0.8, -0.5], [0.5] * 6]
    )
    num_skills, horizon = len(table), 2
    model = RotationWorldModel(
        24, max_skills=num_skills, normalization="running", allow_non_unique=True, min_transitions=0
    )
    # upright reward: predicted torso height (coordinate 14 of orientations(14), height(1), velocity(9))
    reward = TensorDictModule(
        lambda x: x[..., 14:15], in_keys=[("next", "observation")], out_keys=[("next", "reward")]
    )
    planner = DiscreteMPPIPlanner(model, reward, horizon=horizon, num_samples=128, num_elites=8, iterations=3)

    issued = []

    def make_env():  # seeded: the physics' initial states (and so this check) are the same on every run
        base = DMControlEnv("walker", "walk")
        base.set_seed(0)
        return TransformedEnv(
            base,
            Compose(
                CatTensors(["orientations", "height", "velocity"], "observation"),
                DoubleToFloat(),
                InitTracker(),
                StepCounter(max_steps=25),
                _SkillToAction(table, issued),
                planner.make_tensordict_primer(),
            ),
        )

    env = make_env()
    warmup = env.rollout(200, break_when_any_done=False)  # random skills from the Categorical spec
    assert torch.equal(torch.stack(issued), table[warmup["skill"]])
    issued.clear()
    model.observe(warmup)
    model.solve()
    assert model.usable_mask.all()

    calls = []

    def record(module, args, td):  # the warm-start state each planner call reads and writes
        calls.append(
            (
                td["is_init"].clone(),
                td["_sileo_prev_logits"].clone(),
                td["next", "_sileo_prev_logits"].clone(),
            )
        )

    planner.register_forward_hook(record)
    collector = Collector(
        make_env,
        planner,
        frames_per_batch=25,
        total_frames=50,
        exploration_type=ExplorationType.DETERMINISTIC,
    )
    batches = list(collector)
    collector.shutdown()
    data = torch.cat(batches)
    assert data.shape == (50,)
    assert torch.equal(torch.stack(issued), table[data["skill"]])
    assert len(calls) >= 50 and bool(calls[-50][0]) and bool(calls[-25][0])  # episodes of 25 steps
    for (_, _, written), (is_init, read, _) in zip(calls[-50:-1], calls[-49:], strict=True):
        assert torch.equal(read, torch.zeros_like(read)) if bool(is_init) else torch.equal(read, written)
    assert written.shape == (horizon, num_skills) and not torch.equal(written, torch.zeros_like(written))
    # each chosen skill is the brute-force best of the K^H sequences under the world model at that observation
    sequences = torch.cartesian_prod(*[torch.arange(num_skills)] * horizon)
    x = data["observation"].unsqueeze(1).expand(-1, len(sequences), -1)
    score = torch.zeros(50, len(sequences))
    for step in range(horizon):
        x = model.predict(x, sequences[:, step].expand(50, -1))
        score += 0.99**step * x[..., 14]
    best = sequences[score.argmax(-1), 0]
    assert (best == data["skill"]).float().mean() >= 0.9


@pytest.mark.parametrize("temperature", [0.0, 0.5])
def test_non_finite_imagined_rewards_are_never_preferred(temperature):
    shifts = torch.tensor([[-1.0], [0.0], [1.0]])
    world_model = TensorDictModule(
        lambda x, k: x + shifts[k], in_keys=["observation", "skill"], out_keys=[("next", "observation")]
    )
    # reward x, except left of -0.5 where the reward model breaks down (nan; torch.topk would rank nan first)
    reward = TensorDictModule(
        lambda x: torch.where(x < -0.5, float("nan"), x),
        in_keys=[("next", "observation")],
        out_keys=[("next", "reward")],
    )
    planner = DiscreteMPPIPlanner(
        world_model, reward, num_skills=3, horizon=2, num_samples=32, num_elites=4, temperature=temperature
    )
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = planner(TensorDict({"observation": torch.zeros(3, 1)}, [3]))
    assert out["skill"].tolist() == [2, 2, 2]  # right, right; never left into nan
    assert bool(torch.isfinite(out["next", "_sileo_prev_logits"]).all())


class _Counting(TensorDictModule):
    """A TensorDictModule that counts the rows it is called on."""

    rows = 0

    def forward(self, tensordict, *args, **kwargs):
        self.rows += tensordict.shape[0]
        return super().forward(tensordict, *args, **kwargs)


@pytest.mark.parametrize("batch,prior", [(1, False), (3, True)])
def test_deduplicated_search_scores_and_decides_as_the_per_sample_search(batch, prior):
    """Same seed, same draws: the prefix tree returns the per-sample search's skill and logits, imagining each
    distinct prefix once (here far fewer rows than samples x horizon)."""
    generator = torch.Generator().manual_seed(7)
    rotations, goal, world_model, reward, value = _rotation_world(6, 5, generator)
    starts = _starts(batch, 5, generator)
    td = TensorDict({"observation": starts}, [batch])
    if prior:
        td["skill_prior"] = torch.randint(6, (batch, 2, 3), generator=generator)
    results = {}
    sequences = torch.randint(6, (batch, 40, 3), generator=generator)
    for dedup in (False, True):
        counting = _Counting(world_model.module, world_model.in_keys, world_model.out_keys)
        planner = DiscreteMPPIPlanner(counting, reward, value, num_skills=6, num_samples=128, num_elites=16,
                                      iterations=4, deduplicate=dedup)  # fmt: skip
        for mode in (ExplorationType.DETERMINISTIC, ExplorationType.RANDOM):
            torch.manual_seed(11)
            with set_exploration_type(mode):
                out = planner(td.clone())
            results[dedup, mode] = (out["skill"], out["next", "_sileo_prev_logits"], counting.rows)
        tree = _PrefixTree(planner, starts)
        results[dedup, "score"] = tree.score(sequences) if dedup else planner._score(starts, sequences, None)
    for mode in (ExplorationType.DETERMINISTIC, ExplorationType.RANDOM):
        assert torch.equal(results[False, mode][0], results[True, mode][0])
        torch.testing.assert_close(results[False, mode][1], results[True, mode][1])
    torch.testing.assert_close(results[False, "score"], results[True, "score"])
    per_sample = results[False, ExplorationType.DETERMINISTIC][2]
    deduplicated = results[True, ExplorationType.DETERMINISTIC][2]
    assert deduplicated < per_sample / 4, (deduplicated, per_sample)


def test_convergence_tolerance_stops_early_and_is_off_by_default():
    generator = torch.Generator().manual_seed(8)
    rotations, goal, world_model, reward, value = _rotation_world(4, 5, generator)
    starts = _starts(4, 5, generator)
    calls = {}
    for tol in (None, 1.0):
        counting = _Counting(value.module, value.in_keys, value.out_keys)
        planner = DiscreteMPPIPlanner(world_model, reward, counting, num_skills=4, num_samples=64, num_elites=8,
                                      iterations=5, convergence_tol=tol)  # fmt: skip
        torch.manual_seed(0)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            planner(TensorDict({"observation": starts}, [4]))
        calls[tol] = planner.value_module.rows
    assert DiscreteMPPIPlanner(world_model, reward, num_skills=4).convergence_tol is None
    assert calls[1.0] < calls[None]  # one iteration's values against five
    with pytest.raises(ValueError, match="convergence_tol"):
        DiscreteMPPIPlanner(world_model, reward, num_skills=4, convergence_tol=-1.0)


def _action_value(rotations, goal, discount, value_weight=2.0):
    """The rotation world's exact action value: the reward after the skill plus the discounted value there."""

    def q(x, k):
        after = (rotations[k] @ x.unsqueeze(-1)).squeeze(-1)
        distance = (after - goal).norm(dim=-1, keepdim=True)
        return -distance - discount * value_weight * distance

    return TensorDictModule(q, in_keys=["observation", "skill"], out_keys=["state_action_value"])


@pytest.mark.parametrize("horizon", [1, 3])
@pytest.mark.parametrize("deduplicate", [False, True])
def test_skill_terminal_scores_as_the_state_terminal_with_an_exact_action_value(horizon, deduplicate):
    """For an exact model, Q(x_{H-1}, k_H) = r(k_H) + discount V(x_H): both terminals score every sequence alike and
    decide alike."""
    generator = torch.Generator().manual_seed(3)
    rotations, goal, world_model, reward, value = _rotation_world(5, 4, generator)
    q = _action_value(rotations, goal, 0.9)
    starts = _starts(3, 4, generator)
    sequences = torch.randint(5, (3, 30, horizon), generator=generator)
    common = {"num_skills": 5, "horizon": horizon, "discount": 0.9, "num_samples": 64, "num_elites": 8,
              "deduplicate": deduplicate}  # fmt: skip
    state = DiscreteMPPIPlanner(world_model, reward, value, **common)
    skill = DiscreteMPPIPlanner(world_model, reward, q, terminal="skill", **common)
    scores = [
        _PrefixTree(p, starts).score(sequences) if deduplicate else p._score(starts, sequences, None)
        for p in (state, skill)
    ]
    torch.testing.assert_close(scores[1], scores[0])
    decided = []
    for planner in (state, skill):
        torch.manual_seed(5)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            decided.append(planner(TensorDict({"observation": starts}, [3]))["skill"])
    assert torch.equal(decided[0], decided[1])


def test_skill_terminal_finds_the_brute_force_optimum_of_its_score():
    """With an action value that is not the model's (a planted table of Q(x, k) by the nearest of 3 anchors), the
    search maximises ``r_1 + discount Q(x_1, k_2)`` (horizon 2) and, at horizon 1, is greedy in Q at the real
    observation whatever the dynamics predicts."""
    torch.manual_seed(0)
    generator = torch.Generator().manual_seed(9)
    rotations, goal, world_model, reward, _ = _rotation_world(4, 4, generator)
    anchors = _starts(3, 4, generator)
    table = torch.randn(3, 4, generator=generator, dtype=torch.float64)

    def q_of(x, k):
        return table[torch.cdist(x, anchors).argmin(-1), k].unsqueeze(-1)

    q = TensorDictModule(q_of, in_keys=["observation", "skill"], out_keys=["state_action_value"])
    hits = 0
    starts = _starts(40, 4, generator)
    for deduplicate in (False, True):
        planner = DiscreteMPPIPlanner(world_model, reward, q, num_skills=4, horizon=2, discount=0.9, num_samples=64,
                                      num_elites=8, terminal="skill", deduplicate=deduplicate)  # fmt: skip
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            chosen = planner(TensorDict({"observation": starts}, [40]))["skill"]
        pairs = torch.cartesian_prod(torch.arange(4), torch.arange(4))
        for index in range(40):
            x1 = (rotations[pairs[:, 0]] @ starts[index]).reshape(16, 4)
            score = -(x1 - goal).norm(dim=-1) + 0.9 * q_of(x1, pairs[:, 1]).squeeze(-1)
            hits += int(chosen[index]) == int(pairs[score.argmax(), 0])
    assert hits >= 76, f"{hits}/80"
    broken = TensorDictModule(
        lambda x, k: torch.full_like(x, float("nan")), in_keys=["observation", "skill"],
        out_keys=[("next", "observation")],
    )  # fmt: skip
    greedy = DiscreteMPPIPlanner(broken, reward, q, num_skills=4, horizon=1, num_samples=64, num_elites=4,
                                 terminal="skill")  # fmt: skip
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        chosen = greedy(TensorDict({"observation": starts}, [40]))["skill"]
    assert torch.equal(chosen, table[torch.cdist(starts, anchors).argmin(-1)].argmax(-1))


def test_skill_terminal_bad_arguments():
    generator = torch.Generator().manual_seed(1)
    rotations, goal, world_model, reward, value = _rotation_world(3, 4, generator)
    with pytest.raises(ValueError, match=r"^terminal must be one of \['state', 'skill'\], got 'end'"):
        DiscreteMPPIPlanner(world_model, reward, value, num_skills=3, terminal="end")
    with pytest.raises(ValueError, match=r"^terminal='skill' needs a value_module"):
        DiscreteMPPIPlanner(world_model, reward, None, num_skills=3, terminal="skill")
    # a state value under terminal="skill": the action-value key it must write is named
    with pytest.raises(
        ValueError, match=r"the action_value key 'state_action_value' is not written by the value"
    ):
        DiscreteMPPIPlanner(world_model, reward, value, num_skills=3, terminal="skill")
