"""Environments: DMControl tasks as TD-MPC2 sees them, and the imagined env of a skill dynamics model.

:func:`make_dmc_env` gives a task with its state vector under ``"observation"``, the action repeat and a fixed
episode length; :func:`evaluate_returns` runs one deterministic episode in each env of a batch;
:class:`TaskRandomState` keeps a task's random state for checkpoints. :class:`ImaginedSkillEnv` is a torchrl
model-based env whose action is a skill index and whose step is :func:`~torchrl_sileo.imagination.imagine_step`,
the one the planner uses.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from functools import partial

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Categorical, Composite, Unbounded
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
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_sileo._validation import check_integer
from torchrl_sileo.config import DMC_TASKS
from torchrl_sileo.imagination import SkillDynamics, imagine_step

__all__ = [
    "ImaginedSkillEnv",
    "TaskRandomState",
    "evaluate_returns",
    "make_batched_env",
    "make_dmc_env",
    "make_training_envs",
    "task_dims",
]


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
    check_integer("num_envs", num_envs)
    cls = ParallelEnv if parallel else SerialEnv
    return cls(num_envs, partial(make_dmc_env, task, **kwargs))


def task_dims(task: str, **kwargs) -> tuple[int, int]:
    """The observation and action sizes of a task, read from a probe :func:`make_dmc_env` (``kwargs``).

    >>> task_dims("walker-walk")
    (24, 6)
    """
    probe = make_dmc_env(task, **kwargs)
    dims = probe.observation_spec["observation"].shape[-1], probe.action_spec.shape[-1]
    probe.close()
    return dims


def make_training_envs(
    task: str,
    num_envs: int,
    eval_episodes: int,
    *,
    seed: int,
    eval_seed: int,
    primer: Transform,
    eval_video: bool = False,
    **kwargs,
) -> tuple[EnvBase, EnvBase]:
    """The envs of an online training run, each seeded: the training envs (one env, or a ``ParallelEnv`` of
    ``num_envs`` worker processes) and the evaluation envs (a ``SerialEnv`` of ``eval_episodes``, with pixels
    when ``eval_video``); ``kwargs`` go to :func:`make_dmc_env`.

    ``primer`` (the policy's) goes inside each env and each worker, so the planners' warm-start keys are part of
    the workers' shared data; so does a :class:`TaskRandomState`, the keeper of the env's dm_control random
    state for checkpoints.
    """
    train_kwargs = {**kwargs, "primer": Compose(primer, TaskRandomState(replay_last_reset=True))}
    env = (
        make_dmc_env(task, **train_kwargs)
        if num_envs == 1
        else make_batched_env(task, num_envs, parallel=True, **train_kwargs)
    )
    env.set_seed(seed)
    eval_kwargs = {**kwargs, "primer": Compose(primer, TaskRandomState(replay_last_reset=False))}
    eval_env = make_batched_env(task, eval_episodes, parallel=False, from_pixels=eval_video, **eval_kwargs)
    eval_env.set_seed(eval_seed)
    return env, eval_env


def evaluate_returns(env: EnvBase, policy, episode_length: int) -> tuple[torch.Tensor, TensorDictBase]:
    """One episode in each env of the batched ``env`` with the deterministic ``policy``.

    Returns:
        The ``(num_envs,)`` episode returns and the rollout (batch ``(num_envs, episode_length)``).
    """
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(episode_length, policy, break_when_any_done=False, auto_reset=True)
    return rollout["next", "reward"].sum(dim=(1, 2)), rollout


class TaskRandomState(Transform):
    """Keeps the random state of a DMControl env's task (its episode initialisations) for checkpoints.

    The state is the env's ``state_dict`` (its ``_extra_state``), so that a :class:`~torchrl.envs.ParallelEnv`
    fetches it from, and restores it into, its worker processes. With ``replay_last_reset`` (training envs, whose
    collector resets an env in the step that ends its episode) the state kept is the one before the env's last
    reset: restored into a new env, the first reset there initialises the episode that the last reset began.
    Otherwise (evaluation envs, reset at the start of each evaluation) it is the current state.
    """

    def __init__(self, replay_last_reset: bool) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.replay_last_reset = replay_last_reset
        self._before_reset = None

    def _random(self) -> np.random.RandomState:
        return self.parent.base_env._env.task.random  # dm_control's task; a pixels wrapper forwards .task

    def _reset_env_preprocess(self, tensordict):
        self._before_reset = self._random().get_state()
        return super()._reset_env_preprocess(tensordict)

    def get_extra_state(self) -> tuple:
        """The random state to restore (see the class doc)."""
        if self.replay_last_reset and self._before_reset is not None:
            return self._before_reset
        return self._random().get_state()

    def set_extra_state(self, state: tuple) -> None:
        """Set the task's random state to ``state``."""
        self._random().set_state(state)
        self._before_reset = state


class ImaginedSkillEnv(ModelBasedEnvBase):
    """A torchrl environment that imagines transitions with a skill dynamics model; its action is a skill index.

    Each step is :func:`~torchrl_sileo.imagination.imagine_step`: ``dynamics`` (a
    :class:`~torchrl_sileo.imagination.SkillDynamics`, e.g. :class:`~torchrl_sileo.RotationWorldModel`) predicts
    the next observation, then ``reward_module`` (any TensorDict module writing ``("next", "reward")``; in the
    SILEO agent, TD-MPC2's reward head on the encoded observations) scores the step, and the optional
    ``done_module`` writes ``("next", "done")`` (never done otherwise). The action spec is a
    :class:`~torchrl.data.Categorical` over the skills, masked by the dynamics' ``usable_mask`` at every reset
    and step.

    :meth:`reset` takes the start observation from its ``tensordict`` argument; without one it draws a typical
    one from ``N(0, 1)`` noise through the dynamics' embedding (``embedding.draw``: ``loc + scale * noise`` for an
    observation sphere, a point of SimNorm's simplices for TD-MPC2's latent; the noise itself without one).

    Args:
        dynamics: the skill dynamics model.
        reward_module: TensorDict module writing ``("next", "reward")``.

    Keyword Args:
        done_module: optional TensorDict module writing ``("next", "done")``.
        observation_dim: defaults to ``dynamics.observation_dim``.
        batch_size: environment batch size. Defaults to ``()``.
        device: defaults to the device of the dynamics' buffers (cpu without any).

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_sileo import RotationWorldModel
        >>> from torchrl_sileo.geometry import random_rotation
        >>> model = RotationWorldModel(4, max_skills=3, normalization="none")
        >>> model.set_rotation(0, random_rotation(5, dtype=torch.float32))
        >>> model.set_rotation(2, random_rotation(5, dtype=torch.float32))
        >>> reward = TensorDictModule(
        ...     lambda x: -x.norm(dim=-1, keepdim=True), in_keys=[("next", "observation")], out_keys=[("next", "reward")]
        ... )
        >>> env = ImaginedSkillEnv(model, reward, batch_size=[2])
        >>> check_env_specs(env)
        >>> rollout = env.rollout(4)
        >>> rollout["skill"].shape, bool((rollout["skill"] != 1).all())
        (torch.Size([2, 4]), True)
    """

    def __init__(
        self,
        dynamics: SkillDynamics,
        reward_module: TensorDictModuleBase,
        *,
        done_module: TensorDictModuleBase | None = None,
        observation_dim: int | None = None,
        batch_size: Sequence[int] | torch.Size = (),
        device: torch.device | str | None = None,
    ) -> None:
        if not isinstance(dynamics, SkillDynamics):
            raise ValueError(
                "dynamics must be a SkillDynamics (num_skills, duration, usable_mask, tensor_keys): a "
                f"RotationWorldModel, or a TensorDict module wrapped in SkillModule; got {type(dynamics).__name__}."
            )
        observation_dim = observation_dim if observation_dim is not None else dynamics.observation_dim
        check_integer("observation_dim", observation_dim)
        if device is None:
            buffer = next(iter(dynamics.buffers()), None)
            device = buffer.device if buffer is not None else torch.device("cpu")
        super().__init__(
            dynamics, device=device, batch_size=torch.Size(batch_size), allow_done_after_reset=True
        )
        self.dynamics = dynamics
        self.reward_module = reward_module
        self.done_module = done_module
        self.observation_dim = observation_dim
        keys = dynamics.tensor_keys
        self.observation_key, self.skill_key = keys.observation, keys.skill
        self.observation_spec = Composite(
            {self.observation_key: Unbounded(shape=(*self.batch_size, observation_dim), device=self.device)},
            shape=self.batch_size,
            device=self.device,
        )
        self.full_action_spec = Composite(
            {
                self.skill_key: Categorical(
                    dynamics.num_skills, shape=self.batch_size, device=self.device, mask=self._skill_mask()
                )
            },
            shape=self.batch_size,
            device=self.device,
        )
        self.reward_spec = Unbounded(shape=(*self.batch_size, 1), device=self.device)

    def _skill_mask(self) -> torch.Tensor:
        usable = self.dynamics.usable_mask.to(self.device)
        return usable.expand(*self.batch_size, self.dynamics.num_skills).clone()

    def _refresh_mask(self) -> None:
        self.full_action_spec[self.skill_key].update_mask(self._skill_mask())

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._refresh_mask()
        observation = None if tensordict is None else tensordict.get(self.observation_key, None)
        if observation is None:
            noise = torch.randn(*self.batch_size, self.observation_dim, device=self.device)
            embedding = getattr(self.dynamics, "embedding", None)
            observation = noise if embedding is None else embedding.draw(noise)
        elif observation.shape[-1] != self.observation_dim:
            raise ValueError(
                f"{self.observation_key!r} must have shape (..., {self.observation_dim}), got {tuple(observation.shape)}."
            )
        out = TensorDict(
            {self.observation_key: observation.to(self.device)},
            batch_size=self.batch_size,
            device=self.device,
        )
        zero_done = self.full_done_spec.zero()
        for key in zero_done.keys(include_nested=True, leaves_only=True):
            out.set(key, zero_done.get(key))
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get(self.observation_key)
        batch = tensordict.batch_size
        flat = state.reshape(-1, self.observation_dim)
        step = imagine_step(
            self.dynamics, self.reward_module, flat, tensordict.get(self.skill_key).reshape(-1),
            done_module=self.done_module,
        )  # fmt: skip
        done = (
            torch.zeros(flat.shape[0], dtype=torch.bool, device=self.device)
            if step.done is None
            else step.done
        )
        out = TensorDict(
            {
                self.observation_key: step.next_state.reshape(state.shape),
                "reward": step.reward.reshape(*batch, 1).to(torch.float32),
                "done": done.reshape(*batch, 1),
                "terminated": done.reshape(*batch, 1).clone(),
            },
            batch_size=batch,
            device=self.device,
        )
        self._refresh_mask()
        return out
