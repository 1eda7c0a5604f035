"""What a planner checks before it searches: its arguments, its keys and the inputs of each call.

The constructor's settings (:func:`_check_settings`) and its dynamics (:func:`_as_dynamics`), its keys
(:class:`_PlannerKeys`, checked after each ``set_keys`` by :func:`_check_keys`), the tensordict of a call (:func:`_read_inputs`, flattened into
:class:`_Inputs` with one host synchronisation), and the borrowed modules for the time of a search
(:func:`_imagining`: eval mode, their own input checks off). :class:`TakesLatent` is what a reward or value
module offers to be handed encoded observations.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, NamedTuple, Protocol, runtime_checkable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_sileo._keys import next_key
from torchrl_sileo._validation import check_finite_tensor, check_integer, check_probability, check_real
from torchrl_sileo.imagination import SkillDynamics, SkillModule

if TYPE_CHECKING:
    from torchrl_sileo.planners.mppi import DiscreteMPPIPlanner

__all__ = ["TakesLatent"]


@runtime_checkable
class TakesLatent(Protocol):
    """A reward or value module that can be handed its observation already encoded.

    ``latent_encoder`` is the encoder module (the planner hands latents over only when the reward and value
    modules share one), ``encode(observation)`` applies it, and ``tensor_keys.latent`` is where the module reads
    the encoding of its ``observation`` when the input holds it (it encodes the observation itself otherwise).
    :class:`~torchrl_sileo.SkillReward` and :class:`~torchrl_sileo.SkillValue` are such modules.
    """

    latent_encoder: torch.nn.Module
    tensor_keys: object

    def encode(self, observation: torch.Tensor) -> torch.Tensor: ...


@dataclasses.dataclass
class _PlannerKeys:
    """Tensordict keys of the planner (``set_keys``); ``observation``/``skill`` default to the dynamics'."""

    observation: NestedKey | None = None
    skill: NestedKey | None = None
    reward: NestedKey = ("next", "reward")
    value: NestedKey = "state_value"
    action_value: NestedKey = "state_action_value"
    done: NestedKey = ("next", "done")
    mask: NestedKey | None = "skill_mask"
    prior: NestedKey | None = "skill_prior"
    is_init: NestedKey = "is_init"
    prev_logits: NestedKey = "_sileo_prev_logits"


class _Inputs(NamedTuple):
    """What a plan starts from, flattened over the batch of environments."""

    observation: torch.Tensor  # (B, d)
    usable: torch.Tensor  # (B, K) bool
    prior: torch.Tensor | None  # (B, P, H) long
    logits: torch.Tensor  # (B, H, K) warm start


class _Settings(NamedTuple):
    """The search settings of a planner, checked."""

    horizon: int
    discount: float
    num_samples: int
    num_elites: int
    iterations: int
    temperature: float
    uniform_weight: float
    deduplicate: bool
    convergence_tol: float | None


def _check_settings(
    horizon: int,
    discount: float,
    num_samples: int,
    num_elites: int,
    iterations: int,
    temperature: float,
    uniform_weight: float,
    deduplicate: bool,
    convergence_tol: float | None,
) -> _Settings:
    """The planner's keyword arguments, checked in this order (the first bad one raises ``ValueError``)."""
    return _Settings(
        horizon=check_integer("horizon", horizon),
        discount=check_probability("discount", discount),
        num_samples=check_integer("num_samples", num_samples),
        num_elites=check_integer("num_elites", num_elites, maximum=num_samples),
        iterations=check_integer("iterations", iterations),
        temperature=check_real("temperature", temperature, minimum=0.0),
        uniform_weight=check_probability("uniform_weight", uniform_weight),
        deduplicate=bool(deduplicate),
        convergence_tol=None
        if convergence_tol is None
        else check_real("convergence_tol", convergence_tol, minimum=0.0),
    )


def _as_dynamics(dynamics: SkillDynamics | TensorDictModuleBase, num_skills: int | None) -> SkillDynamics:
    """``dynamics`` as a :class:`~torchrl_sileo.imagination.SkillDynamics` (a plain module wrapped)."""
    if isinstance(dynamics, SkillDynamics):
        if num_skills is not None and num_skills != dynamics.num_skills:
            raise ValueError(
                f"num_skills must be the dynamics' ({dynamics.num_skills}) or None, got {num_skills}."
            )
        return dynamics
    if not isinstance(dynamics, TensorDictModuleBase):
        raise ValueError(f"dynamics must be a TensorDict module, got {type(dynamics).__name__}.")
    if num_skills is None:
        raise ValueError("num_skills must be given when the dynamics is a plain TensorDict module, got None.")
    return SkillModule(dynamics, num_skills)


def _check_keys(planner: DiscreteMPPIPlanner) -> tuple[list[NestedKey], list[NestedKey]]:
    """Resolve the planner's default keys (the dynamics' observation and skill), check them against its
    modules, and return its ``in_keys`` and ``out_keys``."""
    keys, own = planner.tensor_keys, planner.dynamics.tensor_keys
    keys.observation = own.observation if keys.observation is None else keys.observation
    keys.skill = own.skill if keys.skill is None else keys.skill
    leaf = keys.prev_logits[-1] if isinstance(keys.prev_logits, tuple) else keys.prev_logits
    if not isinstance(leaf, str) or not leaf.startswith("_"):
        raise ValueError(f"prev_logits must be a private key (starting with '_'), got {keys.prev_logits!r}.")
    value = "action_value" if planner.terminal == "skill" else "value"
    for name, label, module in (
        ("reward", "reward", planner.reward_module),
        (value, "value", planner.value_module),
    ):
        written = None if module is None else getattr(module, "out_keys", None)
        if written is not None and getattr(keys, name) not in list(written):
            raise ValueError(f"the {name} key {getattr(keys, name)!r} is not written by the {label} module "
                             f"(its out keys: {list(written)}); rename it with set_keys({name}=...).")  # fmt: skip
    optional = [key for key in (keys.mask, keys.prior) if key is not None]
    in_keys = [keys.observation, keys.is_init, keys.prev_logits, *optional]
    return in_keys, [keys.skill, next_key(keys.prev_logits)]


def _read_inputs(planner: DiscreteMPPIPlanner, tensordict: TensorDictBase) -> _Inputs:
    """Validate the planner's inputs with one host synchronisation and flatten them over the batch."""
    keys, num_skills, horizon = planner.tensor_keys, planner.num_skills, planner.horizon
    observation = tensordict.get(keys.observation)
    if not torch.is_floating_point(observation) or observation.ndim == 0:
        raise ValueError(
            f"{keys.observation!r} must be a floating tensor of shape (*batch, d), got {observation.dtype} of "
            f"shape {tuple(observation.shape)}."
        )
    expected = planner.dynamics.observation_dim
    if expected is not None and observation.shape[-1] != expected:
        raise ValueError(
            f"{keys.observation!r} must end with the dynamics' observation_dim={expected}, got {tuple(observation.shape)}."
        )
    observation = observation.reshape(-1, observation.shape[-1])
    flat, device = observation.shape[0], observation.device
    usable = planner.dynamics.usable_mask.to(device).expand(flat, num_skills)
    env_mask = None if keys.mask is None else tensordict.get(keys.mask, None)
    if env_mask is not None:
        if env_mask.shape[-1] != num_skills:
            raise ValueError(
                f"{keys.mask!r} must end with num_skills={num_skills}, got {tuple(env_mask.shape)}."
            )
        usable = usable & env_mask.reshape(flat, num_skills).to(torch.bool)
    prior = None if keys.prior is None else tensordict.get(keys.prior, None)
    if prior is not None:
        if prior.shape[-1] != horizon or prior.dtype.is_floating_point or prior.dtype == torch.bool:
            raise ValueError(
                f"{keys.prior!r} must be an integer tensor of shape (*batch, P, horizon={horizon}), got "
                f"{prior.dtype} of shape {tuple(prior.shape)}."
            )
        prior = prior.reshape(flat, -1, horizon).to(device=device, dtype=torch.long)
    logits = observation.new_zeros(flat, horizon, num_skills)
    previous = tensordict.get(keys.prev_logits, None)
    if previous is not None:
        previous = previous.reshape(flat, horizon, num_skills).to(observation.dtype)
        is_init = tensordict.get(keys.is_init, None)
        keep = torch.ones(flat, 1, 1, dtype=torch.bool, device=device)
        if is_init is not None:
            keep = ~is_init.reshape(flat, 1, 1).to(torch.bool)
        logits[:, :-1] = torch.where(keep, previous[:, 1:], 0.0)
    checks = [torch.isfinite(observation).all(), usable.any(-1).all(), torch.isfinite(logits).all()]
    if prior is not None:
        checks.append(((prior >= 0) & (prior < num_skills)).all())
    if not bool(torch.stack(checks).all()):
        check_finite_tensor(repr(keys.observation), observation)
        if not bool(checks[1]):
            raise ValueError(
                "every environment needs at least one usable skill, got environments "
                f"{(~usable.any(-1)).nonzero().flatten().tolist()} with none."
            )
        if not bool(checks[2]):
            raise ValueError(f"{keys.prev_logits!r} (the warm start) must be finite, got nan or inf values.")
        raise ValueError(
            f"{keys.prior!r} must hold skill indices in [0, {num_skills}), got values in "
            f"[{int(prior.min())}, {int(prior.max())}]."
        )
    return _Inputs(observation, usable, prior, logits)


@contextmanager
def _imagining(*borrowed: torch.nn.Module | None) -> Iterator[None]:
    """Eval mode for the borrowed modules, and their own input checks off (the inputs were checked once)."""
    roots = [m for m in borrowed if m is not None]
    modules = [m for root in roots for m in root.modules()]
    training = [(m, m.training) for m in modules]
    checks = [(m, m.validate_inputs) for m in modules if hasattr(m, "validate_inputs")]
    try:
        for module in roots:
            module.eval()
        for module, _ in checks:
            module.validate_inputs = False
        yield
    finally:
        for module, was_training in training:
            module.train(was_training)
        for module, value in checks:
            module.validate_inputs = value
