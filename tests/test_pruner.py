"""Contract and behaviour tests of the SkillPruner transform (torchrl's transform contract, plus skill execution)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, LazyTensorStorage, ReplayBuffer, Unbounded
from torchrl.envs import (
    ActionMask,
    Compose,
    EnvBase,
    ParallelEnv,
    SerialEnv,
    StepCounter,
    TransformedEnv,
    check_env_specs,
)
from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv

from torchrl_sileo.skills.library import SkillLibrary
from torchrl_sileo.skills.pruner import SkillPruner

DIM = 7  # ContinuousActionVecMockEnv's action size


class WalkEnv(EnvBase):
    """Tiny deterministic env: the position adds the action, the reward is ``10 ** step * sum(action)`` so every
    step's contribution to a summed reward is recognisable, and the episode ends after ``horizon`` steps."""

    def __init__(self, dim: int = 2, horizon: int = 100, batch_size=()):
        super().__init__(batch_size=batch_size)
        self.dim, self.horizon = dim, horizon
        self.observation_spec = Composite(
            position=Unbounded((*batch_size, dim)), count=Unbounded((*batch_size, 1)), shape=batch_size
        )
        self.action_spec = Bounded(-1.0, 1.0, (*batch_size, dim))
        self.reward_spec = Unbounded((*batch_size, 1))
        self._pos = torch.zeros(*batch_size, dim)
        self._count = torch.zeros(*batch_size, 1)

    def _reset(self, tensordict=None):
        self._pos = torch.zeros(*self.batch_size, self.dim)
        self._count = torch.zeros(*self.batch_size, 1)
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(
            position=self._pos.clone(),
            count=self._count.clone(),
            done=done,
            terminated=done.clone(),
            batch_size=self.batch_size,
        )

    def _step(self, tensordict):
        action = tensordict["action"]
        reward = 10.0**self._count * action.sum(-1, keepdim=True)
        self._pos = self._pos + action
        self._count = self._count + 1
        done = self._count >= self.horizon
        return TensorDict(
            position=self._pos.clone(),
            count=self._count.clone(),
            reward=reward,
            done=done,
            terminated=done.clone(),
            batch_size=self.batch_size,
        )

    def _set_seed(self, seed):
        return seed


def _library(dim: int = DIM) -> SkillLibrary:
    lib = SkillLibrary(dim, max_skills=16, max_length=3)
    a = lib.add_primitive(torch.full((dim,), 0.5), step=0)
    b = lib.add_primitive(torch.full((dim,), -0.25), step=0)
    c = lib.add_primitive(torch.linspace(-1, 1, dim), step=0)
    ab = lib.add_composite(a, b, step=0)
    lib.add_composite(ab, c, step=0)
    return lib


def _mock_env() -> TransformedEnv:
    return TransformedEnv(ContinuousActionVecMockEnv(), SkillPruner(_library()))


# ---------------------------------------------------------------- contract
@pytest.mark.parametrize("skill_key", ["skill", "action"])
def test_single_trans_env_check(skill_key):
    env = TransformedEnv(ContinuousActionVecMockEnv(), SkillPruner(_library(), skill_key=skill_key))
    check_env_specs(env)
    assert env.full_action_spec[skill_key].space.n == 16
    # the skill replaces the base action only when it is written at the base action's key
    assert ("action" in env.full_action_spec.keys()) == (skill_key == "action")


def test_serial_trans_env_check():
    # A batched env rebuilds its specs from its workers' metadata and drops the mask: torchrl's ActionMask on
    # top reads the mask the transform writes, as for any masked env.
    assert SerialEnv(2, _mock_env).full_action_spec["skill"].mask is None
    check_env_specs(
        TransformedEnv(SerialEnv(2, _mock_env), ActionMask(action_key="skill", mask_key="skill_mask"))
    )


def test_parallel_trans_env_check():
    env = TransformedEnv(
        ParallelEnv(2, _mock_env, mp_start_method="fork"),
        ActionMask(action_key="skill", mask_key="skill_mask"),
    )
    try:
        check_env_specs(env)
    finally:
        env.close()


def test_trans_serial_env_check():
    check_env_specs(TransformedEnv(SerialEnv(2, ContinuousActionVecMockEnv), SkillPruner(_library())))


def test_trans_parallel_env_check():
    env = TransformedEnv(
        ParallelEnv(2, ContinuousActionVecMockEnv, mp_start_method="fork"), SkillPruner(_library())
    )
    try:
        check_env_specs(env)
    finally:
        env.close()


def test_transform_compose_keeps_base_action_out_of_specs():
    # The pitfall: with a separate skill key the base action must not be moved into the state spec (it would be
    # expected at reset) nor leak into the rollout's root.
    env = TransformedEnv(
        SerialEnv(2, ContinuousActionVecMockEnv),
        Compose(StepCounter(), SkillPruner(_library(), skill_key="skill")),
    )
    check_env_specs(env)
    assert "action" not in env.full_action_spec.keys() and "action" not in env.full_state_spec.keys()
    rollout = env.rollout(4)
    assert "action" not in rollout.keys() and rollout["skill"].dtype == torch.long
    # Skill executions go through the transforms before the pruner: StepCounter counts primitive steps.
    steps = rollout["next", "step_count"][:, -1].squeeze(-1)
    assert torch.equal(steps, rollout["next", "skill_length"][:, :].sum(1).squeeze(-1))


def test_transform_no_env():
    t = SkillPruner(_library())
    td = TensorDict(action=torch.tensor(0), batch_size=[])
    with pytest.raises(RuntimeError, match="TransformedEnv"):
        t(td)
    with pytest.raises(RuntimeError, match="TransformedEnv"):
        t.inv(td)


def test_transform_rb():
    env = TransformedEnv(WalkEnv(), SkillPruner(_library(2)))
    rollout = env.rollout(5, break_when_any_done=False)
    rb = ReplayBuffer(storage=LazyTensorStorage(10))
    rb.extend(rollout)
    sample = rb.sample(4)
    prim = sample["next", "primitives"]
    assert prim.batch_size == torch.Size([4, 3])
    # The stored primitive transitions are the real ones: each valid action is its skill's expansion.
    actions, lengths = env.transform.library.expand(sample["skill"])
    assert torch.equal(prim["action"], actions)
    assert torch.equal(prim["valid"].sum(-1, keepdim=True), sample["next", "skill_length"])
    assert torch.equal(lengths.unsqueeze(-1), sample["next", "skill_length"])
    # Appended to the buffer itself, the env-only transform refuses to act.
    rb2 = ReplayBuffer(storage=LazyTensorStorage(10))
    rb2.append_transform(SkillPruner(_library(2)))
    with pytest.raises(RuntimeError, match="TransformedEnv"):
        rb2.extend(rollout)


def test_state_dict_round_trip():
    t = SkillPruner(_library())
    t.library.record(torch.tensor([0, 3, 3]))
    fresh = SkillPruner(SkillLibrary(DIM, max_skills=16, max_length=3))
    fresh.load_state_dict(t.state_dict())
    assert fresh.library.skill_graph() == t.library.skill_graph()
    env = TransformedEnv(ContinuousActionVecMockEnv(), fresh)
    td = env.reset()
    td["skill"] = torch.tensor(4)
    assert int(env.step(td)["next", "skill_length"]) == 3


# --------------------------------------------------------------- behaviour
def test_composite_runs_its_primitives_and_sums_rewards():
    lib = _library(2)
    env = TransformedEnv(WalkEnv(), SkillPruner(lib))
    td = env.reset()
    td["skill"] = torch.tensor(4)  # (a then b) then c
    out = env.step(td)["next"]
    a, b, c = lib.primitive_action[:3]
    torch.testing.assert_close(out["position"], a + b + c)
    torch.testing.assert_close(out["reward"], (a.sum() + 10 * b.sum() + 100 * c.sum()).view(1))
    assert int(out["skill_length"]) == 3 and int(out["count"]) == 3
    prim = out["primitives"]
    torch.testing.assert_close(prim["position"], torch.stack([a, a + b, a + b + c]))
    torch.testing.assert_close(
        prim["reward"].squeeze(-1), torch.stack([a.sum(), 10 * b.sum(), 100 * c.sum()])
    )


def test_stops_early_on_done():
    lib = _library(2)
    env = TransformedEnv(WalkEnv(horizon=2), SkillPruner(lib))
    td = env.reset()
    td["skill"] = torch.tensor(4)
    out = env.step(td)["next"]
    a, b, _ = lib.primitive_action[:3]
    assert bool(out["done"]) and int(out["skill_length"]) == 2
    torch.testing.assert_close(out["position"], a + b)
    assert out["primitives", "valid"].tolist() == [True, True, False]
    assert torch.equal(out["primitives", "action"][2], torch.zeros(2))


def test_batched_skills_of_different_lengths():
    lib = _library(2)
    env = TransformedEnv(SerialEnv(3, lambda: WalkEnv(horizon=2)), SkillPruner(lib))
    td = env.reset()
    td["skill"] = torch.tensor([0, 3, 4])  # lengths 1, 2, 3 (the last one cut by done at 2)
    out = env.step(td)["next"]
    a, b, _ = lib.primitive_action[:3]
    assert out["skill_length"].squeeze(-1).tolist() == [1, 2, 2]
    assert out["count"].squeeze(-1).tolist() == [1, 2, 2]
    torch.testing.assert_close(out["position"], torch.stack([a, a + b, a + b]))
    torch.testing.assert_close(
        out["reward"].squeeze(-1),
        torch.stack([a.sum(), a.sum() + 10 * b.sum()] * 1 + [a.sum() + 10 * b.sum()]),
    )
    assert out["done"].squeeze(-1).tolist() == [False, True, True]


def test_action_mask_follows_the_library():
    lib = _library(2)
    env = TransformedEnv(WalkEnv(), SkillPruner(lib))
    mask = env.reset()["skill_mask"]
    assert mask.tolist() == [True] * 5 + [False] * 11
    lib.retire([4])
    td = env.reset()
    assert td["skill_mask"].tolist() == [True] * 4 + [False] * 12
    samples = torch.stack([env.full_action_spec["skill"].rand() for _ in range(200)])
    assert samples.unique().tolist() == [0, 1, 2, 3]
    td["skill"] = torch.tensor(4)
    with pytest.raises(ValueError, match="inactive"):
        env.step(td)
    new = lib.add_primitive(torch.tensor([0.1, 0.1]), step=1)
    assert new == 4  # the retired slot, no longer referenced, is reused
    env.transform.update_mask()
    samples = torch.stack([env.full_action_spec["skill"].rand() for _ in range(200)])
    assert samples.unique().tolist() == [0, 1, 2, 3, 4]


def test_bad_construction():
    with pytest.raises(ValueError, match="library"):
        SkillPruner("not a library")
    with pytest.raises(ValueError, match="action_dim is 3"):
        _ = TransformedEnv(WalkEnv(dim=2), SkillPruner(SkillLibrary(3))).action_spec


def test_nearest_skill():
    t = SkillPruner(_library(2))
    lib = t.library
    actions = torch.stack(
        [lib.primitive_action[2] + 0.01, lib.primitive_action[0] - 0.01, torch.tensor([-0.3, -0.2])]
    )
    assert t.nearest_skill(actions).tolist() == [2, 0, 1]
    assert t.nearest_skill(actions.view(3, 1, 2)).shape == (3, 1)
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        t.nearest_skill(torch.zeros(3))


def test_dmcontrol_walker_composite_matches_primitives():
    pytest.importorskip("dm_control")
    from torchrl.envs import DMControlEnv

    g = torch.Generator().manual_seed(0)
    lib = SkillLibrary(6, max_skills=8, max_length=4)
    ids = [lib.add_primitive(torch.rand(6, generator=g) * 2 - 1, step=0) for _ in range(3)]
    ab = lib.add_composite(ids[0], ids[1], step=0)
    abc = lib.add_composite(ab, ids[2], step=0)
    skills_env = TransformedEnv(DMControlEnv("walker", "walk"), SkillPruner(lib))
    skills_env.set_seed(3)
    td = skills_env.reset()
    td["skill"] = torch.tensor(abc)
    out = skills_env.step(td)["next"]

    plain = DMControlEnv("walker", "walk")
    plain.set_seed(3)
    ref = plain.reset()
    torch.testing.assert_close(ref["orientations"], td["orientations"])
    rewards = []
    for j, i in enumerate(ids):
        ref["action"] = lib.primitive_action[i].double()
        ref = plain.step(ref)
        for key in ("orientations", "height", "velocity"):
            torch.testing.assert_close(out["primitives", key][j], ref["next", key], rtol=0, atol=0)
        rewards.append(ref["next", "reward"])
        ref = ref["next"]
    for key in ("orientations", "height", "velocity"):
        torch.testing.assert_close(out[key], ref[key], rtol=0, atol=0)
    torch.testing.assert_close(out["reward"], sum(rewards))
    assert int(out["skill_length"]) == 3


def test_parallel_workers_see_library_changes_through_shared_memory():
    lib = _library()
    lib.share_memory()

    def make_env():
        return TransformedEnv(ContinuousActionVecMockEnv(), SkillPruner(lib))

    env = TransformedEnv(
        ParallelEnv(2, make_env, mp_start_method="fork"),
        ActionMask(action_key="skill", mask_key="skill_mask"),
    )
    try:
        env.reset()
        new = lib.add_primitive(torch.full((DIM,), 0.125), step=1)  # added after the workers started
        td = env.reset()
        assert bool(td["skill_mask"][:, new].all())
        td["skill"] = torch.tensor([new, new])
        out = env.step(td)["next"]
        torch.testing.assert_close(out["primitives", "action"][:, 0], torch.full((2, DIM), 0.125))
    finally:
        env.close()


def test_without_recorded_observations():
    env = TransformedEnv(WalkEnv(), SkillPruner(_library(2), record_observations=False))
    check_env_specs(env)
    td = env.reset()
    td["skill"] = torch.tensor(3)
    prim = env.step(td)["next", "primitives"]
    assert set(prim.keys()) == {"skill", "action", "reward", "valid"}
    assert prim["skill"].tolist() == [0, 1, -1]  # skill 3 is (a then b): the executed primitives' ids
    assert prim["valid"].tolist() == [True, True, False]


def test_record_holds_the_executed_primitive_ids():
    # Skills 0, 3 = (a, b) and 4 = ((a, b), c) in envs that end after 2 steps: the ids of what actually ran.
    lib = _library(2)
    env = TransformedEnv(SerialEnv(3, lambda: WalkEnv(horizon=2)), SkillPruner(lib))
    td = env.reset()
    td["skill"] = torch.tensor([0, 3, 4])
    prim = env.step(td)["next", "primitives"]
    assert prim["skill"].tolist() == [[0, -1, -1], [0, 1, -1], [0, 1, -1]]
    torch.testing.assert_close(prim["action"], lib.primitive_action[prim["skill"].clamp_min(0)]
                               * prim["valid"].unsqueeze(-1))  # fmt: skip


def test_missing_skill_key_is_named():
    env = TransformedEnv(WalkEnv(), SkillPruner(_library(2)))
    td = env.reset()
    td["action"] = torch.tensor(0)  # the old default key: not read any more
    with pytest.raises(ValueError, match=r"skill_key='skill'.*no such key"):
        env.step(td)


def test_drop_root_record_keeps_one_copy_in_the_buffer():
    from torchrl.collectors import Collector

    pruner = SkillPruner(_library(2))
    env = TransformedEnv(WalkEnv(), pruner)
    collector = Collector(env, None, frames_per_batch=4, total_frames=4, postproc=pruner.drop_root_record)
    rb = ReplayBuffer(storage=LazyTensorStorage(8))
    for batch in collector:
        rb.extend(batch)
    collector.shutdown()
    stored = rb[:]
    assert "primitives" not in stored.keys() and ("next", "primitives", "action") in stored.keys(True)
    actions, _ = pruner.library.expand(stored["skill"])
    assert torch.equal(stored["next", "primitives", "action"], actions)
