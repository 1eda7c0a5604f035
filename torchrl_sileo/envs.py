"""DMControl environments as TD-MPC2 sees them: state vector, action repeat, fixed episode length."""

from __future__ import annotations

import copy
from functools import partial

from torchrl.envs import (
    CatTensors,
    Compose,
    DoubleToFloat,
    EnvBase,
    InitTracker,
    ParallelEnv,
    SerialEnv,
    StepCounter,
    Transform,
    TransformedEnv,
)
from torchrl.envs.libs.dm_control import DMControlEnv

from torchrl_sileo.config import DMC_TASKS


def make_dmc_env(
    task: str,
    *,
    action_repeat: int = 2,
    episode_length: int = 500,
    from_pixels: bool = False,
    device: str = "cpu",
    primer: Transform | None = None,
) -> EnvBase:
    """One DMControl task with its observations concatenated under ``"observation"``.

    Actions are repeated ``action_repeat`` times (rewards summed) and episodes are cut at ``episode_length`` agent
    steps; ``is_init`` marks the first step of each episode for the planner's warm start. A copy of ``primer``
    (a policy's ``make_tensordict_primer()``) is appended last: inside each worker of a batched env, so that the
    policy's warm-start keys are part of the workers' shared data.

    >>> env = make_dmc_env("walker-walk")
    >>> env.observation_spec["observation"].shape, env.action_spec.shape
    (torch.Size([24]), torch.Size([6]))
    """
    if task not in DMC_TASKS:
        raise ValueError(f"task must be one of {sorted(DMC_TASKS)}, got {task!r}.")
    domain, name = DMC_TASKS[task]
    env = DMControlEnv(
        domain, name, frame_skip=action_repeat, from_pixels=from_pixels, pixels_only=False, device=device
    )
    keys = [k for k in env.observation_spec.keys() if k != "pixels"]
    transforms = Compose(
        DoubleToFloat(),
        CatTensors(in_keys=keys, out_key="observation", del_keys=True),
        StepCounter(max_steps=episode_length),
        InitTracker(),
    )
    if primer is not None:
        transforms.append(copy.deepcopy(primer))
    return TransformedEnv(env, transforms)


def make_batched_env(task: str, num_envs: int, *, parallel: bool, **kwargs) -> EnvBase:
    """``num_envs`` copies of :func:`make_dmc_env`, in worker processes (``parallel``) or in this one."""
    if num_envs <= 0:
        raise ValueError(f"num_envs must be positive, got {num_envs}.")
    cls = ParallelEnv if parallel else SerialEnv
    return cls(num_envs, partial(make_dmc_env, task, **kwargs))
