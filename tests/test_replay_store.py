"""What enters the replay buffer when: whole episodes when they end (the default, as the official TD-MPC2), or
every step; and what the train recipe does while the buffer is still empty."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch
from tensordict import TensorDict

from tests.test_train_recipe import FAST, _compose
from torchrl_sileo.agents.replay import ReplayStore, make_replay_buffer
from torchrl_sileo.agents.trainer import OnlineTrainer

HORIZON = 3


def _steps(length: int, episodes: int, partial: int, num_envs: int = 1):
    """Collector batches (one agent step of each env) of ``episodes`` whole episodes of ``length`` steps, then
    ``partial`` steps of the next; ``t`` numbers the steps, envs apart by 1000."""
    for t in range(episodes * length + partial):
        batch = TensorDict({
            "t": torch.arange(num_envs) * 1000 + t,
            "collector": {"traj_ids": torch.arange(num_envs) * 100 + t // length},
            "next": {"done": torch.full((num_envs, 1), t % length == length - 1)},
        }, [num_envs])  # fmt: skip
        yield batch if num_envs == 1 else batch.unsqueeze(-1)  # (1,) or (num_envs, 1): time last


def _store(mode: str, length=10, episodes=3, partial=4, num_envs=1, offset=0) -> ReplayStore:
    buffer = make_replay_buffer(1000, num_envs=num_envs, horizon=HORIZON, batch_size=64)
    store = ReplayStore(buffer, mode, episode_offset=offset)
    for batch in _steps(length, episodes, partial, num_envs):
        store.add(batch)
    return store


@pytest.mark.parametrize("num_envs", [1, 2])
def test_the_buffer_holds_the_whole_episodes_and_the_running_one_is_held_back(num_envs):
    k, length, partial = 3, 10, 4
    episode, step = _store("episode", num_envs=num_envs), _store("step", num_envs=num_envs)
    assert len(episode.buffer) == k * length * num_envs
    assert len(step.buffer) == (k * length + partial) * num_envs
    held = episode.pending
    assert held.shape == ((partial,) if num_envs == 1 else (num_envs, partial)) and step.pending is None
    assert (held["t"] % 1000 == torch.arange(k * length, k * length + partial)).all()  # the running steps
    # the same transitions in the same places, the held ones left out
    whole, first = episode.buffer[:], step.buffer[:][..., : k * length]
    for key in ("t", "episode"):
        assert torch.equal(whole[key], first[key]), key


def test_sampling_never_draws_the_running_episode_when_episodes_are_stored_whole():
    torch.manual_seed(0)
    episode, step = _store("episode", episodes=4, partial=5), _store("step", episodes=4, partial=5)
    running = 4  # the episode id of the running episode
    drawn = torch.cat([episode.buffer.sample()["episode"] for _ in range(50)])
    assert drawn.shape[1:] == (HORIZON,) and not (drawn == running).any()
    assert set(drawn.unique().tolist()) == {0, 1, 2, 3}
    # stored every step, the running episode (5 of 45 transitions) is one of the 5 episodes drawn from
    share = float(torch.cat([step.buffer.sample()["episode"] for _ in range(50)]).eq(running).float().mean())
    assert 0.15 < share < 0.25


def test_episode_ids_continue_from_the_offset_and_restore_holds_a_checkpoint_s_pending_steps():
    store = _store("episode", episodes=2, partial=3, offset=7)
    assert store.buffer[:]["episode"].unique().tolist() == [7, 8] and store.next_episode == 10
    held = store.pending
    assert held["episode"].unique().tolist() == [9]
    restored = ReplayStore(make_replay_buffer(1000, num_envs=1, horizon=HORIZON, batch_size=8), "episode")
    restored.restore(store.next_episode, held)
    assert torch.equal(restored.pending["t"], held["t"]) and len(restored.buffer) == 0
    restored.flush()
    assert restored.pending is None and torch.equal(restored.buffer[:]["t"], held["t"])
    restored.flush()  # nothing held: nothing stored
    assert len(restored.buffer) == 3


def test_a_bad_mode_fails():
    with pytest.raises(ValueError, match="mode must be one of"):
        ReplayStore(make_replay_buffer(10, num_envs=1, horizon=HORIZON, batch_size=8), "steps")


@pytest.mark.parametrize(("store", "updates", "stored"), [("episode", 6 + 2, 10), ("step", 12, 12)])
def test_updates_wait_for_a_stored_episode(store, updates, stored, tmp_path):
    """seed_steps=6 with 10-step episodes: by whole episodes, the buffer is empty at step 6, so the burst of 6
    updates comes at step 10, when the first episode is stored (then one per step: 11, 12); by steps, at 6."""
    cfg = _compose(*FAST, "steps=12", "seed_steps=6", "task.episode_length=10", "checkpoint_every=0",
                   "eval_every=0", f"buffer_store={store}", f"run_dir={tmp_path}")  # fmt: skip
    trainer = OnlineTrainer(cfg)
    steps = []
    update = trainer.agent.update
    trainer.agent.update = lambda batch: (steps.append(trainer.step), update(batch))[1]
    trainer.train()
    trainer.close()
    assert (trainer.updates, len(trainer.buffer)) == (updates, stored)
    first = 10 if store == "episode" else 6
    assert steps[:6] == [first] * 6 and steps[6:] == list(range(first + 1, 13))


@pytest.mark.parametrize("num_envs", [1, 2])
def test_whole_episodes_store_what_every_step_stores(num_envs, tmp_path):
    """Until the updates start both modes collect the same steps (random actions; nothing else draws random
    numbers): once the episodes have ended, both buffers hold the same transitions in the same places."""
    stored = {}
    for store in ("episode", "step"):
        cfg = _compose(*FAST, "steps=20", "seed_steps=20", "task.episode_length=5", f"num_envs={num_envs}",
                       "checkpoint_every=0", "eval_every=0", "eval_at_start=false", f"buffer_store={store}",
                       f"run_dir={tmp_path / store}")  # fmt: skip
        trainer = OnlineTrainer(cfg)
        trainer.train()
        trainer.close()
        stored[store] = trainer.buffer[:]
        assert trainer.replay.pending is None  # 20 steps: whole episodes only
    assert stored["episode"].shape == stored["step"].shape == ((20,) if num_envs == 1 else (2, 10))
    for key in stored["step"].keys(True, True):
        assert torch.equal(stored["episode"][key], stored["step"][key]), key
