"""Planted-data tests of skill pruning (Algorithm 1): clustering back to planted actions, composites of a
dominant action, termination, max_skills, retirement, return ranking and bad input."""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, ReplayBuffer

from torchrl_sileo import RotationWorldModel
from torchrl_sileo.skills.library import SkillLibrary
from torchrl_sileo.skills.pruning import PruningConfig, prune_skills

# 16 planted primitive actions on the unit circle (the paper's 16 primitives), 0.39 apart.
_ANGLES = torch.arange(16) * (2 * torch.pi / 16)
CENTRES = torch.stack([_ANGLES.cos(), _ANGLES.sin()], -1)
OBS = 3


def _buffer(
    tokens: torch.Tensor, seed: int = 0, noise: float = 0.02, batch: tuple[int, ...] = ()
) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    n = tokens.numel()
    obs = torch.randn(n + 1, OBS, generator=g)
    td = TensorDict(
        {
            "observation": obs[:-1],
            "action": CENTRES[tokens.flatten()] + noise * torch.randn(n, 2, generator=g),
            ("next", "observation"): obs[1:],
            ("next", "reward"): torch.zeros(n, 1),
            ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
        },
        batch_size=[n],
    )
    return td.reshape(*tokens.shape) if batch else td


def _prune_and_fit(lib: SkillLibrary, data, model: RotationWorldModel, **kwargs):
    """One pruning, its new primitives fitted in ``model``; the library and the model must then agree."""
    summary = prune_skills(lib, data, **kwargs)
    if summary.primitives:
        model.fit(summary.labelled(), summary.primitives)
    model.verify()
    return summary


def _nearest_ids(lib: SkillLibrary, tokens: list[int]) -> list[int]:
    return lib.nearest_primitive(CENTRES[tokens]).tolist()


def _dominant_tokens(n_other: int = 40, seed: int = 0) -> torch.Tensor:
    """Token 0 is ten times more frequent than each of tokens 2..15 and always followed by token 1."""
    g = torch.Generator().manual_seed(seed)
    chunks = [torch.tensor([0, 1])] * (10 * n_other) + [torch.tensor([t]) for t in range(2, 16)] * n_other
    order = torch.randperm(len(chunks), generator=g)
    return torch.cat([chunks[i] for i in order])


def test_clusters_back_to_planted_actions():
    tokens = torch.randint(4, (800,), generator=torch.Generator().manual_seed(1))
    lib = SkillLibrary(2, max_skills=32, max_length=4)
    summary = prune_skills(lib, _buffer(tokens), config=PruningConfig(num_primitives=4), generator=None)
    assert len(summary.primitives) == 4
    prim = lib.primitive_action[summary.primitives]
    assert torch.cdist(CENTRES[:4], prim).min(1).values.max() < 0.05
    # Uniform random tokens: nothing is overused, so no composite.
    assert summary.composites == [] and lib.num_active == 4
    # every transition is labelled with its primitive, the one nearest its action
    assert summary.transitions.shape == (800,)
    assert torch.equal(summary.transitions["skill"], lib.nearest_primitive(CENTRES[tokens]))


def test_dominant_action_yields_its_composite():
    tokens = _dominant_tokens()
    lib = SkillLibrary(2, max_skills=64, max_length=4)
    summary = prune_skills(lib, _buffer(tokens), generator=torch.Generator().manual_seed(0))
    a, b = _nearest_ids(lib, [0, 1])
    ab = lib.find([a, b])
    assert ab is not None and ab in summary.composites
    assert (int(lib.parent[ab]), int(lib.continuation[ab])) == (a, b)
    # The composite took over all of a's occurrences (a is always followed by b).
    assert float(lib.occurrences[a]) == 0
    assert lib.find([b, a]) is not None  # b is followed by a 10 times out of 24: also a frequent continuation
    for t in range(2, 16):  # no composite starts with a rare action
        (x,) = _nearest_ids(lib, [t])
        assert not bool((lib.active & (lib.parent == x)).any())
    assert summary.occurrence_entropy == pytest.approx(float(lib.occurrence_entropy()))


def test_composites_switch_off_for_the_ablation():
    tokens = _dominant_tokens()
    lib = SkillLibrary(2, max_skills=64, max_length=4)
    config = PruningConfig(composites=False)
    summary = prune_skills(lib, _buffer(tokens), config=config, generator=torch.Generator().manual_seed(0))
    a, b = _nearest_ids(lib, [0, 1])
    assert summary.composites == [] and lib.find([a, b]) is None
    assert not bool((lib.active & (lib.parent >= 0)).any())
    assert float(lib.occurrences[a]) > summary.threshold  # still overused: nothing split it


def test_composites_respect_trajectory_boundaries():
    # Each trajectory is a single pair (0, 1) followed by a done: 0 -> 1 holds inside, 1 -> 0 never does.
    tokens = torch.tensor([0, 1] * 300 + list(range(2, 16)) * 20)
    td = _buffer(tokens)
    td["next", "done"][1:600:2] = True
    lib = SkillLibrary(2, max_skills=64, max_length=4)
    prune_skills(lib, td, generator=torch.Generator().manual_seed(0))
    a, b = _nearest_ids(lib, [0, 1])
    assert lib.find([a, b]) is not None and lib.find([b, a]) is None


def test_terminates_and_never_exceeds_max_skills():
    tokens = _dominant_tokens(n_other=20)
    lib = SkillLibrary(2, max_skills=12, max_length=8)
    config = PruningConfig(deviation=0.0, min_continuation_fraction=0.0)
    with pytest.warns(UserWarning, match="max_skills=12"):
        prune_skills(lib, _buffer(tokens), config=config, generator=torch.Generator().manual_seed(0))
    assert lib.num_active == 12
    # Unbounded room and the most permissive criterion still terminate (each skill is split once per call).
    lib = SkillLibrary(2, max_skills=512, max_length=3)
    summary = prune_skills(lib, _buffer(tokens), config=config, generator=torch.Generator().manual_seed(0))
    assert lib.num_active < 512 and len(set(summary.composites)) == len(summary.composites)


def test_median_rule_and_replay_buffer_input():
    tokens = _dominant_tokens(n_other=30)
    rb = ReplayBuffer(storage=LazyTensorStorage(10_000))
    rb.extend(_buffer(tokens))
    lib = SkillLibrary(2, max_skills=64, max_length=4)
    config = PruningConfig(threshold="median_mad", deviation=3.0)
    prune_skills(lib, rb, config=config, generator=torch.Generator().manual_seed(0))
    a, b = _nearest_ids(lib, [0, 1])
    assert lib.find([a, b]) is not None


def test_repeated_pruning_retires_unused_but_not_protected():
    lib = SkillLibrary(2, max_skills=64, max_length=4)
    first = torch.randint(4, (600,), generator=torch.Generator().manual_seed(2))
    prune_skills(lib, _buffer(first), config=PruningConfig(num_primitives=4), step=0)
    old = _nearest_ids(lib, [0, 1, 2, 3])
    # Later experience uses only actions 0 and 1, plus new actions 4 and 5.
    later = torch.tensor([0, 1, 4, 5]).repeat(150)
    config = PruningConfig(num_primitives=4, min_distance=0.1, min_age=5)
    summary = prune_skills(
        lib, _buffer(later, seed=3), config=config, step=10, protected=torch.tensor([old[3]])
    )
    assert sorted(summary.retired) == [old[2]]
    assert bool(lib.active[old[3]])  # protected
    assert len(summary.primitives) == 2  # the medoids near 0 and 1 are too close to existing skills
    assert sorted(_nearest_ids(lib, [4, 5])) == sorted(summary.primitives)
    # Retirement runs first: the slot it freed holds one of the new skills, with its new action.
    assert old[2] in summary.primitives
    assert float(torch.cdist(lib.primitive_action[old[2]].view(1, 2), CENTRES[[4, 5]]).min()) < 0.05
    # Too young to retire: nothing goes.
    young = prune_skills(
        lib, _buffer(later, seed=4), config=PruningConfig(num_primitives=4, min_age=50), step=11
    )
    assert young.retired == []


def test_value_module_picks_the_most_rewarding_continuation():
    # 0 is followed equally often by 1 and by 2; the next observation after "0 then 2" is worth more.
    g = torch.Generator().manual_seed(5)
    chunks = (
        [torch.tensor([0, 1])] * 200
        + [torch.tensor([0, 2])] * 200
        + [torch.tensor([t]) for t in range(3, 16)] * 20
    )
    tokens = torch.cat([chunks[i] for i in torch.randperm(len(chunks), generator=g)])
    td = _buffer(tokens)
    after_02 = torch.zeros(tokens.numel(), dtype=torch.bool)
    after_02[1:] = (tokens[:-1] == 0) & (tokens[1:] == 2)
    td["next", "observation"][after_02] = 10.0
    value = TensorDictModule(lambda o: o[..., :1], in_keys=["observation"], out_keys=["state_value"])
    config = PruningConfig(max_continuations=1)
    lib = SkillLibrary(2, max_skills=64, max_length=4)
    prune_skills(lib, td, value=value, config=config, generator=torch.Generator().manual_seed(0))
    a, b, c = _nearest_ids(lib, [0, 1, 2])
    assert lib.find([a, c]) is not None and lib.find([a, b]) is None


def test_policy_actions_are_clustered():
    tokens = torch.randint(3, (300,), generator=torch.Generator().manual_seed(6))
    td = _buffer(tokens)
    td["action"] = torch.zeros(300, 2)  # ignored: the policy decides
    policy = TensorDictModule(
        lambda o: CENTRES[(o[..., 0] > 0).long() * 4], in_keys=["observation"], out_keys=["action"]
    )
    lib = SkillLibrary(2, max_skills=16, max_length=4)
    summary = prune_skills(lib, td, policy=policy, config=PruningConfig(num_primitives=2))
    assert sorted(_nearest_ids(lib, [0, 4])) == sorted(summary.primitives)
    assert torch.cdist(CENTRES[[0, 4]], lib.primitive_action[summary.primitives]).min(1).values.max() < 1e-6


def test_transitions_are_labelled_by_the_action_executed_not_the_policy_s():
    # the policy (clustered) proposes centre 0 or 4 from the observation's sign; the actions executed were
    # centres 0 and 4 the other way round: EXTRACT labels each transition with the executed action's primitive
    tokens = torch.randint(2, (300,), generator=torch.Generator().manual_seed(8)) * 4
    td = _buffer(tokens)
    policy = TensorDictModule(
        lambda o: CENTRES[(o[..., 0] > 0).long() * 4], in_keys=["observation"], out_keys=["action"]
    )
    lib = SkillLibrary(2, max_skills=16, max_length=4)
    summary = prune_skills(lib, td, policy=policy, config=PruningConfig(num_primitives=2))
    executed = lib.nearest_primitive(td["action"])
    proposed = lib.nearest_primitive(policy(td.select("observation").clone())["action"])
    assert torch.equal(summary.transitions["skill"], executed) and not torch.equal(executed, proposed)
    torch.testing.assert_close(
        summary.labelled([executed[0]])["observation"], td["observation"][executed == executed[0]]
    )


def test_few_transitions_leave_a_rotation_not_unique():
    tokens = torch.tensor([0] * 40 + [1] * 2)  # 2 transitions in S^3: B has rank 2 < n - 1 = 3
    lib = SkillLibrary(2, max_skills=16, max_length=4)
    model = RotationWorldModel(OBS, library=lib, normalization="none")
    summary = _prune_and_fit(
        lib, _buffer(tokens), model, config=PruningConfig(num_primitives=2, min_frequency=0.0)
    )
    common, rare = _nearest_ids(lib, [0, 1])
    assert sorted(summary.primitives) == sorted([common, rare])
    assert int((summary.transitions["skill"] == rare).sum()) == 2
    assert bool(model.primitive_usable[common]) and not bool(model.primitive_usable[rare])


def _state(lib):
    return {k: v.clone() for k, v in lib.state_dict().items()}


@pytest.mark.parametrize("case", ["empty", "empty_rb", "nan", "policy_size", "no_action", "no_time"])
def test_bad_input_leaves_library_unchanged(case):
    lib = SkillLibrary(2, max_skills=16, max_length=4)
    prune_skills(lib, _buffer(torch.randint(3, (200,), generator=torch.Generator().manual_seed(0))),
                 config=PruningConfig(num_primitives=3))  # fmt: skip
    before = _state(lib)
    td = _buffer(torch.randint(3, (50,), generator=torch.Generator().manual_seed(1)))
    kwargs = {}
    if case == "empty":
        td, match = td[:0], "no transitions"
    elif case == "empty_rb":
        td, match = ReplayBuffer(storage=LazyTensorStorage(10)), "empty"
    elif case == "nan":
        td["action"][3, 1] = float("nan")
        match = "finite"
    elif case == "policy_size":
        kwargs["policy"] = TensorDictModule(lambda o: o, in_keys=["observation"], out_keys=["action"])
        match = r"policy's actions must have shape \(50, 2\), got \(50, 3\)"
    elif case == "no_action":
        td, match = td.exclude("action"), "no actions"
    else:
        td, match = td[0], "time dimension"
    with pytest.raises(ValueError, match=match):
        prune_skills(lib, td, **kwargs)
    for k, v in lib.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_config_validation():
    for kwargs, match in [
        ({"num_primitives": 0}, "num_primitives"),
        ({"min_frequency": 1.5}, "min_frequency"),
        ({"threshold": "mode"}, "threshold"),
        ({"deviation": -1.0}, "deviation"),
        ({"discount": 0.0}, "discount"),
        ({"max_continuations": 0}, "max_continuations"),
    ]:
        with pytest.raises(ValueError, match=match):
            PruningConfig(**kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        PruningConfig()


class _Trainer:
    """The part of torchrl's Trainer a hook touches: registration, the replay buffer, the frame count."""

    def __init__(self, replay_buffer):
        self.replay_buffer = replay_buffer
        self.collected_frames = 0
        self.ops, self.modules = [], {}

    def register_op(self, dest, op):
        self.ops.append((dest, op))

    def register_module(self, name, module):
        self.modules[name] = module


def test_trainer_hook_prunes_every_n_frames():
    from torchrl.trainers import TrainerHookBase

    from torchrl_sileo.skills import SkillPruner, SkillPruningHook

    rb = ReplayBuffer(storage=LazyTensorStorage(5000))
    rb.extend(_buffer(_dominant_tokens(n_other=20)))
    pruner = SkillPruner(SkillLibrary(2, max_skills=64, max_length=4))
    hook = SkillPruningHook(pruner, every=1000, buffer_size=500)
    model = RotationWorldModel(OBS, library=pruner.library, normalization="none")
    hook.listeners.append(lambda s: model.fit(s.labelled(), s.primitives))
    assert isinstance(hook, TrainerHookBase)
    trainer = _Trainer(rb)
    hook.register(trainer)
    assert trainer.ops == [("post_steps", hook)] and trainer.modules == {"skill_pruning": hook}
    trainer.collected_frames = 999
    hook()
    assert hook.summaries == [] and pruner.library.num_active == 0
    trainer.collected_frames = 1500
    hook()
    (summary,) = hook.summaries
    assert summary.num_transitions == 500 and len(summary.primitives) > 0
    assert int(pruner.library.created_step[summary.primitives[0]]) == 1500
    model.verify()  # the listener fitted the new primitives
    assert bool(model.primitives.fitted[summary.primitives].all())
    hook()  # next pruning at 2000
    assert len(hook.summaries) == 1
    restored = SkillPruningHook(pruner, every=1000)
    restored.load_state_dict(hook.state_dict())
    assert restored.next_frame == 2000
    with pytest.raises(ValueError, match="every"):
        SkillPruningHook(pruner, every=0)
    with pytest.raises(ValueError, match="target"):
        SkillPruningHook(object(), every=5)


def test_transform_prune_updates_the_mask():
    from torchrl.envs import TransformedEnv

    from tests.test_pruner import WalkEnv
    from torchrl_sileo.skills.pruner import SkillPruner

    pruner = SkillPruner(
        SkillLibrary(2, max_skills=64, max_length=4), pruning=PruningConfig(num_primitives=4)
    )
    env = TransformedEnv(WalkEnv(), pruner)
    tokens = torch.randint(4, (400,), generator=torch.Generator().manual_seed(0))
    summary = pruner.prune(_buffer(tokens))
    assert len(summary.primitives) == 4
    assert env.full_action_spec["skill"].mask.nonzero().squeeze(-1).tolist() == sorted(summary.primitives)


def test_primitive_transitions_unroll_skill_rollouts():
    from torchrl.envs import SerialEnv, TransformedEnv

    from tests.test_pruner import WalkEnv
    from torchrl_sileo.skills.pruner import SkillPruner
    from torchrl_sileo.skills.pruning import primitive_transitions

    lib = SkillLibrary(2, max_skills=8, max_length=3)
    a = lib.add_primitive(torch.tensor([0.5, 0.0]), step=0)
    b = lib.add_primitive(torch.tensor([0.0, -0.5]), step=0)
    lib.add_composite(lib.add_composite(a, b, step=0), a, step=0)
    env = TransformedEnv(SerialEnv(2, lambda: WalkEnv(horizon=7)), SkillPruner(lib))
    torch.manual_seed(0)
    rollout = env.rollout(6, break_when_any_done=False)
    prim = primitive_transitions(rollout)
    assert prim.shape[0] == int(rollout["next", "skill_length"].sum())
    # Real transitions of the base env: the position moves by the primitive action, one base step each.
    torch.testing.assert_close(prim["next", "position"] - prim["position"], prim["action"])
    torch.testing.assert_close(prim["next", "count"] - prim["count"], torch.ones(prim.shape[0], 1))
    assert {tuple(row) for row in prim["action"].tolist()} == {(0.5, 0.0), (0.0, -0.5)}
    # Each is labelled with the primitive it executed: the one nearest its action, found without relabelling.
    assert torch.equal(prim["skill"], lib.nearest_primitive(prim["action"]))
    # Episodes end at the horizon of 7 base steps; the two envs are two trajectories.
    done_counts = prim["next", "count"][prim["next", "done"].squeeze(-1)].squeeze(-1)
    assert bool((done_counts == 7).all())
    assert prim["collector", "traj_ids"].unique().tolist() == [0, 1]
    # A skill-level buffer prunes directly (repeated pruning from the agent's own replay buffer).
    summary = prune_skills(lib, rollout, config=PruningConfig(num_primitives=2, min_distance=0.1))
    assert summary.num_transitions == prim.shape[0] and summary.primitives == []


def test_dmcontrol_walker_random_buffer_prunes_end_to_end():
    pytest.importorskip("dm_control")
    from torchrl.envs import CatTensors, DMControlEnv, TransformedEnv

    from torchrl_sileo import RotationWorldModel

    env = TransformedEnv(
        DMControlEnv("walker", "walk"), CatTensors(["orientations", "height", "velocity"], "observation")
    )
    env.set_seed(0)
    torch.manual_seed(0)
    rollout = env.rollout(1000, break_when_any_done=False)
    lib = SkillLibrary(6, max_skills=64, max_length=4)
    model = RotationWorldModel(24, library=lib)
    model.fit_normalization(rollout["observation"])
    summary = _prune_and_fit(lib, rollout, model, generator=torch.Generator().manual_seed(0))
    assert len(summary.primitives) == 16
    # Each primitive got a unique rotation in SO(25) from its transitions.
    prims = torch.tensor(summary.primitives)
    assert bool(model.primitives.unique[prims].all()) and bool(model.defined[prims].all())
    rot = model.rotations[prims].double()
    torch.testing.assert_close(
        rot @ rot.transpose(-1, -2), torch.eye(25, dtype=torch.float64).expand(16, 25, 25), atol=1e-4, rtol=0
    )
    assert bool((torch.stack([torch.linalg.det(r) for r in rot]) > 0).all())
    assert float((rot - torch.eye(25, dtype=torch.float64)).abs().amax()) > 1e-3  # learned, not the identity
    # Uniform random actions: 16 medoids spread over the cube, each with more than d + 1 = 25 transitions.
    counts = torch.bincount(lib.nearest_primitive(rollout["action"].float()), minlength=64)[
        summary.primitives
    ]
    assert bool((counts >= 25).all())
    # usable exactly where the fit has at least 2 d = 48 transitions
    assert torch.equal(model.primitive_usable[prims], counts >= 48) and bool((counts >= 48).any())
    assert float(lib.occurrence_entropy()) > 0.9 * torch.log(torch.tensor(float(lib.num_active)))


def test_existing_or_duplicate_medoids_are_not_new_skills():
    # Only 3 distinct actions (exact duplicates) but 16 clusters asked for.
    tokens = torch.randint(3, (300,), generator=torch.Generator().manual_seed(7))
    lib = SkillLibrary(2, max_skills=32, max_length=4)
    first = prune_skills(lib, _buffer(tokens, noise=0.0), config=PruningConfig(min_frequency=0.0))
    assert len(first.primitives) == 3
    again = prune_skills(lib, _buffer(tokens, seed=1, noise=0.0), config=PruningConfig(min_frequency=0.0))
    assert again.primitives == [] and lib.is_primitive.sum() == 3


def _rotation_world(tokens: torch.Tensor, seed: int = 0):
    """A buffer whose transitions follow one planted rotation per action centre (observations of size 3)."""
    from torchrl_sileo.geometry import random_rotation

    torch.manual_seed(seed)
    teacher = RotationWorldModel(3, max_skills=16, normalization="none")
    for k in range(16):
        teacher.set_rotation(k, random_rotation(4, dtype=torch.float32))
    data = _buffer(tokens, seed=seed)
    data["next", "observation"] = teacher.predict(data["observation"], tokens)
    return data, teacher


def test_world_model_learns_the_planted_rotations():
    tokens = _dominant_tokens(n_other=20)
    data, teacher = _rotation_world(tokens)
    lib = SkillLibrary(2, max_skills=64, max_length=4)
    student = RotationWorldModel(3, library=lib, normalization="none", identity_prior=0.0)
    summary = _prune_and_fit(lib, data, student, generator=torch.Generator().manual_seed(0))
    slots = _nearest_ids(lib, list(range(16)))
    for token, slot in enumerate(slots):
        torch.testing.assert_close(student.rotations[slot], teacher.rotations[token], atol=1e-3, rtol=0)
    assert bool(student.primitives.unique[slots].all()) and bool(student.usable_mask[slots].all())
    # The composite "0 then 1" predicts what its primitives predict one after the other.
    ab = lib.find(slots[:2])
    assert ab in summary.composites and int(student.duration[ab]) == 2 and bool(student.usable_mask[ab])
    x = torch.randn(10, 3)
    chained = teacher.predict(
        teacher.predict(x, torch.zeros(10, dtype=torch.long)), torch.ones(10, dtype=torch.long)
    )
    torch.testing.assert_close(student.predict(x, torch.full((10,), ab)), chained, atol=1e-3, rtol=1e-3)
    rotations = student.skill_rotations()
    for c in summary.composites:  # every composite's rotation is the product of its primitives'
        product = torch.eye(4)
        for k in lib.sequence[c, : int(lib.length[c])].tolist():
            product = student.rotations[k] @ product
        torch.testing.assert_close(rotations[c], product, atol=1e-5, rtol=0)


def test_reused_slot_starts_empty_in_the_world_model():
    tokens = torch.randint(4, (400,), generator=torch.Generator().manual_seed(3))
    data, teacher = _rotation_world(tokens)
    lib = SkillLibrary(2, max_skills=8, max_length=4)
    student = RotationWorldModel(3, library=lib, normalization="none", identity_prior=0.0)
    _prune_and_fit(lib, data, student, config=PruningConfig(num_primitives=4))
    (old,) = _nearest_ids(lib, [3])
    # Later experience no longer uses action 3 but a new action 6, whose skill takes the freed slot.
    later = torch.tensor([0, 1, 2, 6]).repeat(100)
    data2, _ = _rotation_world(later)
    summary = _prune_and_fit(lib, data2, student, config=PruningConfig(num_primitives=4, min_distance=0.1))
    assert summary.retired == [old] and summary.primitives == [old]
    torch.testing.assert_close(student.rotations[old], teacher.rotations[6], atol=1e-3, rtol=0)
    assert float(student.primitives.accumulator.count[old]) == float(
        (summary.transitions["skill"] == old).sum()
    )


def test_deprecated_world_model_argument_fits_the_new_primitives():
    data, teacher = _rotation_world(torch.randint(4, (400,), generator=torch.Generator().manual_seed(0)))
    lib = SkillLibrary(2, max_skills=8, max_length=4)
    model = RotationWorldModel(3, library=lib, normalization="none", identity_prior=0.0)
    with pytest.warns(DeprecationWarning, match="world_model.fit"):
        summary = prune_skills(lib, data, world_model=model, config=PruningConfig(num_primitives=4))
    slots = _nearest_ids(lib, [0, 1, 2, 3])
    assert sorted(slots) == sorted(summary.primitives)
    for token, slot in enumerate(slots):
        torch.testing.assert_close(model.rotations[slot], teacher.rotations[token], atol=1e-3, rtol=0)


def test_composite_over_a_retired_primitive_still_occurs():
    lib = SkillLibrary(2, max_skills=16, max_length=4)
    a = lib.add_primitive(CENTRES[0], step=0)
    b = lib.add_primitive(CENTRES[1], step=0)
    ab = lib.add_composite(a, b, step=0)
    model = RotationWorldModel(OBS, library=lib, normalization="none")
    data = _buffer(torch.tensor([0, 1] * 20))
    model.fit(
        model.transitions_batch(data["observation"], torch.tensor([a, b] * 20), data["next", "observation"])
    )
    lib.retire([a])  # a is no longer offered on its own, but ab still executes it
    tokens = torch.tensor([0, 1, 5] * 100)
    summary = _prune_and_fit(
        lib, _buffer(tokens), model, config=PruningConfig(num_primitives=3, min_distance=0.1), step=1
    )
    assert ab not in summary.retired and bool(lib.active[ab])
    assert float(lib.occurrences[ab]) == 100
    # the world model still predicts ab with a's rotation (not reset), and ab stays usable
    assert bool(model.primitives.fitted[a]) and bool(model.usable_mask[ab]) and not bool(model.usable_mask[a])
    torch.testing.assert_close(model.skill_rotations()[ab], model.rotations[b] @ model.rotations[a])


def test_few_transitions_never_retire_what_was_learned():
    lib = SkillLibrary(2, max_skills=16, max_length=4)
    prune_skills(lib, _buffer(torch.randint(3, (300,), generator=torch.Generator().manual_seed(0))),
                 config=PruningConfig(num_primitives=3))  # fmt: skip
    kept, *unused = _nearest_ids(lib, [0, 1, 2])
    # two transitions of primitive 0: far too little evidence that the other two are unused
    config = PruningConfig(num_primitives=1, min_distance=0.1)
    summary = prune_skills(lib, _buffer(torch.tensor([0, 0])), config=config)
    assert summary.retired == [] and lib.num_active == 3
    # enough evidence (min_expected_occurrences = 5 per active skill, 15 here): the unused ones are retired
    summary = prune_skills(lib, _buffer(torch.tensor([0] * 15)), config=config)
    assert sorted(summary.retired) == sorted(unused) and lib.active_ids().tolist() == [kept]
