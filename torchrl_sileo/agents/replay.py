"""The train recipe's replay buffer, and what enters it when: every episode whole when it ends, or every step.

torchrl's ``SliceSampler`` (the official TD-MPC2's sampler too) draws a stored episode uniformly, then a slice in
it. The official trainer stores each episode when it ends (``buffer.add(torch.cat(self._tds))``), so every
episode drawn is complete and, DMControl episodes all having the same length, the slices are uniform over the
stored transitions. Storing every step at once makes the running episode one of the episodes drawn while it
holds only a few transitions: among ``N`` whole episodes it gets about ``1 / (N + 1)`` of the slices for a far
smaller share of the transitions (``benchmarks/bench_replay_sampling.py`` measures it).
:class:`ReplayStore` does either.

Examples:
    >>> from tensordict import TensorDict
    >>> def collected(t):  # one agent step of one env, as a torchrl Collector gives it: 4-step episodes
    ...     return TensorDict({"t": torch.tensor([t]), "collector": {"traj_ids": torch.tensor([t // 4])},
    ...                        "next": {"done": torch.tensor([[t % 4 == 3]])}}, [1])
    >>> store = ReplayStore(make_replay_buffer(100, num_envs=1, horizon=3, batch_size=4))
    >>> for t in range(10):  # two whole episodes, and the first 2 steps of a third
    ...     _ = store.add(collected(t))
    >>> len(store.buffer), store.pending["t"].tolist()
    (8, [8, 9])
    >>> bool((store.buffer.sample()["episode"] < 2).all())  # slices of the whole episodes only
    True
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, ReplayBuffer, SliceSampler

from torchrl_sileo.config import BUFFER_STORES

__all__ = ["ReplayStore", "make_replay_buffer"]


def make_replay_buffer(
    capacity: int, *, num_envs: int, horizon: int, batch_size: int, device: str | torch.device = "cpu"
) -> ReplayBuffer:
    """A buffer of ``capacity`` transitions whose ``sample()`` gives ``(batch_size, horizon)`` slices.

    The sampler is torchrl's ``SliceSampler`` over the ``"episode"`` ids (a slice never crosses an episode;
    episodes shorter than ``horizon`` are never sampled); with several envs the storage is 2-D (time, env), each
    collected batch of ``(num_envs, T)`` adding ``T`` rows.
    """
    return ReplayBuffer(
        storage=LazyTensorStorage(capacity, ndim=1 if num_envs == 1 else 2, device=device),
        sampler=SliceSampler(
            slice_len=horizon, traj_key="episode", strict_length=True, output_layout="batch_time"
        ),
        batch_size=batch_size * horizon,
    )


class ReplayStore:
    """Puts a collector's batches into a replay buffer: each episode whole when it ends, or every step at once.

    A batch (``(1,)`` for one env, ``(num_envs, 1)`` for several: time last) gets ``"episode"`` ids, the
    collector's trajectory ids plus ``episode_offset`` (so that they stay unique across the collectors of a
    resumed run), in place of its ``"collector"`` entries. With ``mode="episode"`` the batches are held back
    (:attr:`pending`) until an episode ends, then the buffer is extended with all of them (with several envs:
    when any env's episode ends; DMControl's fixed-length episodes end together). With ``mode="step"`` each
    batch is stored at once.

    Args:
        buffer: the replay buffer (:func:`make_replay_buffer`).
        mode: ``"episode"`` (the official TD-MPC2's) or ``"step"``. Defaults to ``"episode"``.
        episode_offset: the first episode id. Defaults to ``0``.
    """

    def __init__(self, buffer: ReplayBuffer, mode: str = "episode", episode_offset: int = 0) -> None:
        if mode not in BUFFER_STORES:
            raise ValueError(f"mode must be one of {BUFFER_STORES}, got {mode!r}.")
        self.buffer, self.mode = buffer, mode
        self.restore(episode_offset)

    def add(self, data: TensorDictBase) -> TensorDictBase:
        """Store (or hold back) one collected batch; returns it as stored, with its ``"episode"`` ids."""
        episode = self.episode_offset + data.get(("collector", "traj_ids"))
        data = data.exclude("collector", ("next", "collector"))
        data.set("episode", episode)
        self._max_episode = episode.max()  # a tensor: no device sync per step
        if self.mode == "step":
            self.buffer.extend(data)
        else:
            self._held.append(data)
            if bool(data.get(("next", "done")).any()):
                self.flush()
        return data

    def flush(self) -> None:
        """Extend the buffer with the transitions held back (if any), in time order."""
        if self._held:
            self.buffer.extend(torch.cat(self._held, dim=-1))
            self._held = []

    @property
    def pending(self) -> TensorDictBase | None:
        """The transitions held back, time last (those of the running episodes); ``None`` when there are none."""
        return torch.cat(self._held, dim=-1) if self._held else None

    @property
    def next_episode(self) -> int:
        """The episode id after every one added, the ``episode_offset`` of a later collector."""
        return int(self._max_episode) + 1

    def restore(self, episode_offset: int, pending: TensorDictBase | None = None) -> None:
        """Start the ids of the next batches at ``episode_offset``, holding ``pending`` back (a checkpoint's)."""
        self.episode_offset, self._max_episode = episode_offset, episode_offset - 1
        self._held: list[TensorDictBase] = [] if pending is None else [pending]
