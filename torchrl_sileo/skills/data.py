"""Transitions for pruning: the last N of a replay buffer in time order, and skill-level rollouts unrolled.

:func:`recent_transitions` is the one reader of "the last N transitions" of a torchrl ``ReplayBuffer`` (its
public API: ``len``, ``write_count``, ``storage.shape`` and indexing); :func:`as_transitions` accepts a
TensorDict or a buffer; :func:`primitive_transitions` unrolls what :class:`~torchrl_sileo.skills.SkillPruner`
records into the primitive transitions it executed.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from torchrl_sileo._validation import check_integer

__all__ = ["as_transitions", "primitive_transitions", "recent_transitions"]


def recent_transitions(buffer: Any, size: int | None = None) -> TensorDictBase:
    """The last ``size`` transitions of a torchrl ``ReplayBuffer`` (all by default), oldest first, time last.

    A 1-D storage gives ``(T,)``; a 2-D ``(time, env)`` storage (several envs extended together) gives
    ``(E, T)`` with ``T * E`` about ``size``. A full circular storage is read from its write cursor, so the
    order is the order of insertion.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> buffer = ReplayBuffer(storage=LazyTensorStorage(4))
        >>> for t in range(6):
        ...     _ = buffer.extend(TensorDict({"t": torch.tensor([t])}, [1]))
        >>> recent_transitions(buffer, 3)["t"]
        tensor([3, 4, 5])
    """
    if not (hasattr(buffer, "storage") and hasattr(buffer, "write_count")):
        raise ValueError(f"buffer must be a torchrl ReplayBuffer, got {type(buffer).__name__}.")
    if len(buffer) == 0:
        raise ValueError("the replay buffer holds no transitions: it is empty.")
    storage_shape = buffer.storage.shape
    ndim = len(storage_shape)
    if ndim > 2:
        raise ValueError(
            f"the buffer's storage must be 1-D (time) or 2-D (time, env), got shape {tuple(storage_shape)}."
        )
    per_row = storage_shape[1:].numel()
    rows, capacity = len(buffer) // per_row, storage_shape[0]
    count = rows if size is None else min(-(-check_integer("size", size) // per_row), rows)
    if rows < capacity:
        index = torch.arange(rows - count, rows)
    else:
        index = (buffer.write_count % capacity - count + torch.arange(count)) % capacity
    return buffer[index] if ndim == 1 else buffer[:][:, index]


def as_transitions(data: Any, size: int | None = None) -> TensorDictBase:
    """Transitions in time order (time last) from a TensorDict or a torchrl ``ReplayBuffer``; the last ``size``."""
    if isinstance(data, TensorDictBase):
        if data.batch_dims == 0:
            raise ValueError(f"data must have a time dimension, got batch_size {data.batch_size}.")
        if data.batch_size.numel() == 0:
            raise ValueError(f"data holds no transitions, got batch_size {data.batch_size}.")
        return data if size is None or data.shape[-1] <= size else data[..., -size:]
    if hasattr(data, "storage") and hasattr(data, "write_count"):
        return recent_transitions(data, size)
    raise ValueError(f"data must be a TensorDict or a torchrl ReplayBuffer, got {type(data).__name__}.")


def primitive_transitions(
    td: TensorDictBase,
    *,
    primitives_key: NestedKey = "primitives",
    observation_keys: list[NestedKey] | None = None,
    done_key: NestedKey = "done",
    skill_key: NestedKey = "skill",
) -> TensorDictBase:
    """Unrolls skill-level transitions (as written by ``SkillPruner``) into the primitive transitions they ran.

    ``td`` has batch dims ``(..., T)`` and ``("next", primitives_key)`` of batch ``(..., T, max_length)``
    recorded with ``record_observations=True``. The result has batch ``(M,)``, in time order, with the
    observations before (the skill's start for the first primitive, the previous primitive's outcome after
    that) and after each primitive, its action, the id of the executed primitive in the library at ``skill_key``
    (``"skill"``, what :meth:`~torchrl_sileo.RotationWorldModel.fit` reads: no relabelling by
    :meth:`~torchrl_sileo.SkillLibrary.nearest_primitive` is needed), its reward ``(M, 1)``,
    ``("next", done_key)`` on the last primitive of a skill that ended the episode, and
    ``("collector", "traj_ids")`` (the input's, or one id per leading row) so that trajectories stay apart.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv
        >>> from torchrl_sileo.skills import SkillLibrary, SkillPruner
        >>> lib = SkillLibrary(7, max_skills=4, max_length=2)
        >>> a = lib.add_primitive(torch.full((7,), 0.5), step=0)
        >>> ab = lib.add_composite(a, a, step=0)
        >>> rollout = TransformedEnv(ContinuousActionVecMockEnv(), SkillPruner(lib)).rollout(3)
        >>> prim = primitive_transitions(rollout)
        >>> prim.shape[0] == int(rollout["next", "skill_length"].sum()), bool((prim["skill"] == a).all())
        (True, True)
    """
    prim = td.get(("next", primitives_key))
    batch = td.batch_size
    dim = len(batch)
    valid = prim.get("valid")
    if observation_keys is None:
        observation_keys = [
            k for k in prim.keys(True, True) if k not in ("action", "reward", "valid", "skill")
        ]
    out = TensorDict(batch_size=prim.batch_size, device=prim.device)
    for key in observation_keys:
        after = prim.get(key)
        before = torch.cat([td.get(key).unsqueeze(dim), after.narrow(dim, 0, after.shape[dim] - 1)], dim)
        out.set(key, before)
        out.set(("next", key), after)
    out.set("action", prim.get("action"))
    executed = prim.get("skill", None)
    if executed is not None:  # records written before the ids were recorded have none
        out.set(skill_key, executed)
    reward = prim.get("reward")
    out.set(("next", "reward"), reward if reward.ndim > valid.ndim else reward.unsqueeze(-1))
    last = valid & ~torch.cat([valid.narrow(dim, 1, valid.shape[dim] - 1), valid.new_zeros(*batch, 1)], dim)
    done = td.get(("next", done_key)).reshape(*batch, 1) & last
    out.set(("next", done_key), done.unsqueeze(-1))
    traj = td.get(("collector", "traj_ids"), None)
    if traj is None:
        rows = batch[:-1].numel()
        traj = torch.arange(rows, device=valid.device).reshape(*batch[:-1], 1).expand(batch)
    out.set(("collector", "traj_ids"), traj.reshape(batch).unsqueeze(-1).expand(valid.shape))
    return out.reshape(-1)[valid.reshape(-1)]
