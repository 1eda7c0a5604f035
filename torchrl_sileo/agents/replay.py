"""The train recipe's replay buffer: torchrl's ``ReplayBuffer`` sampling TD-MPC2's slices of stored episodes.

Examples:
    >>> from tensordict import TensorDict
    >>> buffer = make_replay_buffer(100, num_envs=1, horizon=3, batch_size=4)
    >>> _ = buffer.extend(TensorDict({"episode": torch.zeros(10, dtype=torch.long)}, [10]))
    >>> buffer.sample().shape  # batch_size slices of horizon consecutive transitions of one episode
    torch.Size([4, 3])
"""

from __future__ import annotations

import torch
from torchrl.data import LazyTensorStorage, ReplayBuffer, SliceSampler

__all__ = ["make_replay_buffer"]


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
