"""Imagining with a skill dynamics model: the one imagined step, open-loop rollouts and their error.

:class:`SkillDynamics` is what a planner or an imagined env needs of a model of skills: the number of skills,
their durations (primitive steps), which are usable, its keys, and a TensorDict call that writes the predicted
next observation. :class:`~torchrl_sileo.RotationWorldModel` is one; :class:`SkillModule` makes one of any
TensorDict module. :func:`imagine_step` is the imagined step that :class:`~torchrl_sileo.DiscreteMPPIPlanner`
and :class:`~torchrl_sileo.envs.ImaginedSkillEnv` share; :func:`rollout` and :func:`prediction_error` chain
skills open-loop along recorded trajectories (the metrics of the agent and of the factoring recipe).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple, Protocol, runtime_checkable

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_sileo._validation import check_integer

__all__ = ["ImaginedStep", "SkillDynamics", "SkillModule", "imagine_step", "prediction_error", "rollout"]


@runtime_checkable
class SkillDynamics(Protocol):
    """A model of skills: ``num_skills``, ``duration`` and ``usable_mask`` (``(num_skills,)`` tensors),
    ``observation_dim`` (or ``None``), ``tensor_keys`` (``observation``, ``skill``, ``next_observation``) and a
    TensorDict call writing ``tensor_keys.next_observation``; ``validate_inputs`` toggles its own checks."""

    num_skills: int
    observation_dim: int | None
    validate_inputs: bool
    tensor_keys: Any

    @property
    def duration(self) -> torch.Tensor: ...

    @property
    def usable_mask(self) -> torch.Tensor: ...

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase: ...


class SkillModule(TensorDictModuleBase):
    """Makes a plain TensorDict module a :class:`SkillDynamics`: every skill usable, of duration 1 by default.

    Args:
        module: reads the observation and the skill (its first two in keys, unless given) and writes the next
            observation (its first out key).
        num_skills: the number of skills.

    Keyword Args:
        duration: optional ``(num_skills,)`` primitive steps per skill.
        observation_key, skill_key, next_observation_key: override the keys read off ``module``.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> shift = TensorDictModule(lambda x, k: x + k.unsqueeze(-1), in_keys=["observation", "skill"],
        ...                          out_keys=[("next", "observation")])
        >>> dynamics = SkillModule(shift, 3)
        >>> isinstance(dynamics, SkillDynamics), dynamics.usable_mask.tolist()
        (True, [True, True, True])
    """

    @dataclasses.dataclass
    class _Keys:
        observation: NestedKey
        skill: NestedKey
        next_observation: NestedKey

    def __init__(
        self,
        module: TensorDictModuleBase,
        num_skills: int,
        *,
        duration: torch.Tensor | None = None,
        observation_key: NestedKey | None = None,
        skill_key: NestedKey | None = None,
        next_observation_key: NestedKey | None = None,
    ) -> None:
        super().__init__()
        self.module = module
        self.num_skills = check_integer("num_skills", num_skills)
        in_keys, out_keys = list(getattr(module, "in_keys", [])), list(getattr(module, "out_keys", []))
        if (observation_key is None or skill_key is None) and len(in_keys) < 2:
            raise ValueError(
                f"the module must read the observation and the skill (two in keys), got {in_keys}."
            )
        if next_observation_key is None and not out_keys:
            raise ValueError("the module must write the next observation (an out key), got none.")
        self.tensor_keys = self._Keys(
            observation_key or in_keys[0], skill_key or in_keys[1], next_observation_key or out_keys[0]
        )
        self.in_keys = [self.tensor_keys.observation, self.tensor_keys.skill]
        self.out_keys = out_keys or [self.tensor_keys.next_observation]
        if duration is not None and (duration.shape != (num_skills,) or bool((duration < 1).any())):
            raise ValueError(f"duration must be a ({num_skills},) tensor of values >= 1, got {duration}.")
        self.register_buffer(
            "_duration", torch.ones(num_skills, dtype=torch.long) if duration is None else duration
        )
        self.observation_dim = None
        self.validate_inputs = False

    @property
    def duration(self) -> torch.Tensor:
        return self._duration

    @property
    def usable_mask(self) -> torch.Tensor:
        return torch.ones(self.num_skills, dtype=torch.bool, device=self._duration.device)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.module(tensordict)


class ImaginedStep(NamedTuple):
    """One imagined step of a batch: the next state ``(M, d)``, the reward ``(M,)`` and the done flag or None."""

    next_state: torch.Tensor
    reward: torch.Tensor
    done: torch.Tensor | None


def imagine_step(
    dynamics: SkillDynamics,
    reward_module: TensorDictModuleBase,
    state: torch.Tensor,
    skill: torch.Tensor,
    *,
    reward_key: NestedKey = ("next", "reward"),
    done_key: NestedKey = ("next", "done"),
    done_module: TensorDictModuleBase | None = None,
    inputs: dict[NestedKey, torch.Tensor] | None = None,
) -> ImaginedStep:
    """Imagine skills ``(M,)`` from states ``(M, d)``: the dynamics predicts, then the reward module scores.

    The reward (and optional done) module reads the step's TensorDict: the observation, the skill, the optional
    extra ``inputs`` (entries of batch size ``M``, such as the encoded observation a
    :class:`~torchrl_sileo.planners.TakesLatent` reward reads) and what the dynamics wrote (the next observation,
    and its trajectory when it writes one). A done flag written by any of them under ``done_key`` is returned.
    """
    keys = dynamics.tensor_keys
    flat = state.shape[0]
    entries = {keys.observation: state, keys.skill: skill, **(inputs or {})}
    step = TensorDict(entries, batch_size=[flat], device=state.device)
    dynamics(step)
    reward_module(step)
    if done_module is not None:
        done_module(step)
    reward = step.get(reward_key).reshape(flat).to(state.dtype)
    done = step.get(done_key, None)
    return ImaginedStep(
        step.get(keys.next_observation), reward, None if done is None else done.reshape(flat).bool()
    )


def rollout(dynamics: SkillDynamics, start: torch.Tensor, skills: torch.Tensor) -> torch.Tensor:
    """Chain ``skills`` ``(..., T)`` open-loop from ``start`` ``(..., d)``: the states after each, ``(..., T, d)``.

    Examples:
        >>> import torch
        >>> from torchrl_sileo import RotationWorldModel
        >>> model = RotationWorldModel(3, max_skills=2, normalization="none")
        >>> model.set_rotation(0, torch.eye(4))
        >>> rollout(model, torch.ones(2, 3), torch.zeros(2, 4, dtype=torch.long)).shape
        torch.Size([2, 4, 3])
    """
    keys = dynamics.tensor_keys
    states, state = [], start
    for t in range(skills.shape[-1]):
        step = TensorDict({keys.observation: state, keys.skill: skills[..., t]}, batch_size=skills.shape[:-1])
        state = dynamics(step).get(keys.next_observation)
        states.append(state)
    return torch.stack(states, dim=-2)


def prediction_error(
    dynamics: SkillDynamics,
    trajectory: TensorDictBase,
    horizon: int = 1,
    *,
    baseline: bool = False,
    valid: torch.Tensor | None = None,
    done_key: NestedKey = ("next", "done"),
) -> torch.Tensor:
    """Mean L2 error of ``horizon``-step open-loop predictions along ``trajectory`` (time last).

    Every window of ``horizon`` consecutive transitions that stays inside one episode (no ``done_key`` flag
    before its last step) and whose every transition is ``valid`` (optional ``(..., T)`` bool) is predicted from
    its first observation with its skills, and compared with the observation after its last step. With
    ``baseline=True`` the error of predicting no change is returned instead, on the same windows. The skills of
    invalid transitions are never predicted with, but must still be indices the dynamics accepts.

    Args:
        dynamics: the model (its keys name the observation, the skill and the next observation).
        trajectory: TensorDict of batch shape ``(..., T)``.
        horizon: skills chained from each start.

    Returns:
        A scalar tensor (nan when no window fits).
    """
    horizon = check_integer("horizon", horizon)
    if trajectory.batch_dims == 0:
        raise ValueError("trajectory must have a time dimension (batch shape (..., T)), got batch shape ().")
    keys = dynamics.tensor_keys
    observation = trajectory.get(keys.observation)
    target = trajectory.get(keys.next_observation)
    skill = trajectory.get(keys.skill).reshape(observation.shape[:-1])
    starts = observation.shape[-2] - horizon + 1
    if starts <= 0:
        return observation.new_tensor(math.nan)
    done = trajectory.get(done_key, None)
    done = torch.zeros(observation.shape[:-1], dtype=torch.bool) if done is None else done
    done = done.reshape(observation.shape[:-1]).to(torch.bool)
    broken = torch.zeros_like(done[..., :starts])
    for step in range(horizon - 1):
        broken = broken | done[..., step : step + starts]
    if valid is not None:
        valid = valid.reshape(done.shape).to(torch.bool)
        for step in range(horizon):
            broken = broken | ~valid[..., step : step + starts]
    start = observation[..., :starts, :]
    if baseline:
        end = start
    else:
        windows = torch.stack([skill[..., step : step + starts] for step in range(horizon)], dim=-1)
        end = rollout(dynamics, start, windows)[..., -1, :]
    error = (end - target[..., horizon - 1 : horizon - 1 + starts, :]).norm(dim=-1)
    keep = ~broken
    return (error * keep).sum() / keep.sum()
