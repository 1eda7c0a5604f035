"""Discrete MPPI planning over sequences of skills (SILEO paper, section 3.2 and section 4)."""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from numbers import Real
from typing import TYPE_CHECKING

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type

if TYPE_CHECKING:
    from torchrl.envs.transforms import TensorDictPrimer

__all__ = ["DiscreteMPPIPlanner"]


def _next_key(key: NestedKey) -> NestedKey:
    """Return the ``("next", ...)`` counterpart of a TensorDict key."""
    if isinstance(key, tuple):
        if key and key[0] == "next":
            return key
        return ("next", *key)
    return ("next", key)


class DiscreteMPPIPlanner(TensorDictModuleBase):
    """Choose a skill by model-predictive path-integral search over sequences of skill indices.

    The planner is the discrete counterpart of torchrl's :class:`~torchrl.modules.TdMpc2Planner`: instead of a
    Gaussian over continuous actions it keeps one categorical distribution (logits) over the skills per
    horizon step. Each iteration samples ``num_samples`` sequences of ``horizon`` skills (plus the optional
    prior sequences found under ``prior_key``), rolls them out with the world model, scores each by

    ``sum_h discount ** c_h * reward_h + discount ** c_H * value(x_H)``, with ``c_h`` the number of primitive
    steps before step ``h`` (a composite skill of duration ``L`` advances the discount by ``L``),

    keeps the ``num_elites`` best, weights them by ``softmax(temperature * score)`` as MPPI does and refits
    the logits to the weighted elite frequencies (mixed with ``uniform_weight`` of the uniform distribution
    over the usable skills, the discrete analogue of TD-MPC2's ``min_std``). Rewards after an imagined
    ``done`` are dropped and the terminal value of a finished sequence is zero, as in torchrl's
    :class:`~torchrl.modules.MPCPlannerBase`.

    The refitted logits are written under ``("next", prev_logits_key)``; the next call starts from them
    shifted by one step (the last step restarts uniform), except for the environments whose ``is_init`` is
    set, which restart uniform. Use :meth:`make_tensordict_primer` (with torchrl's ``InitTracker``) so that
    an environment carries this state. Skills that the world model reports unusable (``usable_mask``) and
    skills masked out by the input's ``mask_key`` entry are never sampled and never returned.

    The first skill of the plan is returned under ``skill_key``: while exploring
    (``ExplorationType.RANDOM``, or training mode outside of any exploration context) it is the first skill of
    an elite drawn with the MPPI weights, otherwise that of the best sequence found in all iterations. All
    environments of a batch are planned at once, and the planner adds no host synchronisation to its search loop
    (the world model may: :class:`~torchrl_sileo.RotationWorldModel`'s sphere maps check finiteness). The first
    imagined step depends only on the skill: with fewer skills than samples it is evaluated once per skill (for
    every slot, masked or not) and gathered in each iteration, so the world model, reward and done modules must
    be deterministic functions of their inputs (they are put in eval mode while planning).

    Reference: Hansen, Su, Wang, "TD-MPC2: Scalable, Robust World Models for Continuous Control" (2024), for
    the search; the SILEO paper, sections 3.2 and 4, for planning with skills whose dynamics are rotations.

    Args:
        world_model: TensorDict module reading ``observation_key`` and ``skill_key`` and writing
            ``("next", observation_key)``, and possibly a done flag under ``done_key``. When it exposes
            ``max_skills``, ``duration`` and ``usable_mask`` (as :class:`~torchrl_sileo.RotationWorldModel`
            does), the number of skills, their durations and their availability are read from it.
        reward_module: TensorDict module called after the world model on the same imagined step; it reads any
            of ``observation_key``, ``skill_key`` and ``("next", observation_key)`` and writes ``reward_key``
            (and possibly ``done_key``).
        value_module: optional TensorDict module reading ``observation_key`` (the final imagined observation)
            and writing ``value_key``: the terminal value. ``None`` means a zero terminal value.

    Keyword Args:
        num_skills: number of skill slots; inferred from ``world_model.max_skills`` when omitted.
        horizon: number of skills per planned sequence. Defaults to 3.
        discount: discount per primitive step. Defaults to 0.99.
        num_samples: sequences sampled per iteration. Defaults to 512.
        num_elites: sequences kept to refit the logits. Defaults to 64.
        iterations: refitting iterations. Defaults to 6.
        temperature: MPPI temperature of the elite weights. Defaults to 0.5.
        uniform_weight: weight of the uniform distribution over the usable skills mixed into each refitted
            distribution, in ``[0, 1]``. Defaults to 0.05.
        observation_key: defaults to ``world_model.observation_key`` or its first in key.
        skill_key: key of the skill index, read by the world model and written by the planner; defaults to
            ``world_model.skill_key`` or its second in key.
        reward_key: defaults to ``("next", "reward")``.
        value_key: defaults to ``"state_value"``.
        done_key: imagined done flag, used when an imagined step writes it. Defaults to ``("next", "done")``.
        mask_key: optional per-environment boolean mask of shape ``(*batch, num_skills)``. Defaults to
            ``"skill_mask"``; ignored when absent from the input.
        prior_key: optional prior sequences of shape ``(*batch, P, horizon)`` (long), evaluated in every
            iteration beside the samples; masked entries are replaced by sampled skills. Defaults to
            ``"skill_prior"``; ignored when absent from the input.
        is_init_key: per-environment reset flag. Defaults to ``"is_init"``.
        prev_logits_key: private key of the warm-start logits. Defaults to ``"_sileo_prev_logits"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> shifts = torch.tensor([[-1.0], [0.0], [1.0]])  # three skills on a line: left, stay, right
        >>> world_model = TensorDictModule(
        ...     lambda x, k: x + shifts[k], in_keys=["observation", "skill"], out_keys=[("next", "observation")]
        ... )
        >>> reward = TensorDictModule(
        ...     lambda x: -(x - 2.0).abs(), in_keys=[("next", "observation")], out_keys=[("next", "reward")]
        ... )
        >>> planner = DiscreteMPPIPlanner(world_model, reward, num_skills=3, num_samples=64, num_elites=8)
        >>> td = TensorDict({"observation": torch.zeros(4, 1)}, batch_size=[4])
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     td = planner(td)
        >>> td["skill"]
        tensor([2, 2, 2, 2])
        >>> td["next", "_sileo_prev_logits"].shape
        torch.Size([4, 3, 3])
    """

    def __init__(
        self,
        world_model: TensorDictModuleBase,
        reward_module: TensorDictModuleBase,
        value_module: TensorDictModuleBase | None = None,
        *,
        num_skills: int | None = None,
        horizon: int = 3,
        discount: float = 0.99,
        num_samples: int = 512,
        num_elites: int = 64,
        iterations: int = 6,
        temperature: float = 0.5,
        uniform_weight: float = 0.1,
        observation_key: NestedKey | None = None,
        skill_key: NestedKey | None = None,
        reward_key: NestedKey = ("next", "reward"),
        value_key: NestedKey = "state_value",
        done_key: NestedKey = ("next", "done"),
        mask_key: NestedKey | None = "skill_mask",
        prior_key: NestedKey | None = "skill_prior",
        is_init_key: NestedKey = "is_init",
        prev_logits_key: NestedKey = "_sileo_prev_logits",
    ) -> None:
        super().__init__()
        if num_skills is None:
            num_skills = getattr(world_model, "max_skills", None)
            if num_skills is None:
                raise ValueError(
                    "num_skills must be given when the world model has no max_skills attribute, got None."
                )
        integer_fields = {
            "num_skills": num_skills,
            "horizon": horizon,
            "num_samples": num_samples,
            "num_elites": num_elites,
            "iterations": iterations,
        }
        for name, value in integer_fields.items():
            if isinstance(value, bool) or not isinstance(value, int):
                raise TypeError(f"{name} must be an integer, got {value!r}.")
            if value <= 0:
                raise ValueError(f"{name} must be positive, got {value}.")
        if num_elites > num_samples:
            raise ValueError(
                f"num_elites must be in [1, num_samples], got {num_elites} for num_samples={num_samples}."
            )
        if not isinstance(discount, Real) or not math.isfinite(discount) or not 0 <= discount <= 1:
            raise ValueError(f"discount must be in [0, 1], got {discount!r}.")
        if not isinstance(temperature, Real) or not math.isfinite(temperature) or temperature < 0:
            raise ValueError(f"temperature must be finite and non-negative, got {temperature!r}.")
        if not isinstance(uniform_weight, Real) or not 0 <= uniform_weight <= 1:
            raise ValueError(f"uniform_weight must be in [0, 1], got {uniform_weight!r}.")
        prev_leaf = prev_logits_key[-1] if isinstance(prev_logits_key, tuple) else prev_logits_key
        if not isinstance(prev_leaf, str) or not prev_leaf.startswith("_"):
            raise ValueError(
                "prev_logits_key must be private (its final key component must start with '_'), "
                f"got {prev_logits_key!r}."
            )
        try:
            wm_in_keys = list(world_model.in_keys)
            reward_out_keys = list(reward_module.out_keys)
        except (AttributeError, TypeError) as err:
            raise TypeError(
                "DiscreteMPPIPlanner expects TensorDict-native world-model and reward modules."
            ) from err
        if observation_key is None:
            observation_key = getattr(world_model, "observation_key", None)
            if observation_key is None:
                observation_key = wm_in_keys[0]
        if skill_key is None:
            skill_key = getattr(world_model, "skill_key", None)
            if skill_key is None:
                if len(wm_in_keys) < 2:
                    raise ValueError(
                        f"skill_key must be given when the world model has fewer than two in keys, got {wm_in_keys}."
                    )
                skill_key = wm_in_keys[1]
        if reward_key not in reward_out_keys:
            raise ValueError(
                f"reward_key {reward_key!r} is not written by the reward module (out keys {reward_out_keys})."
            )
        if value_module is not None and value_key not in list(value_module.out_keys):
            raise ValueError(
                f"value_key {value_key!r} is not written by the value module (out keys {list(value_module.out_keys)})."
            )

        self.world_model = world_model
        self.reward_module = reward_module
        self.value_module = value_module
        self.num_skills = num_skills
        self.horizon = horizon
        self.discount = float(discount)
        self.num_samples = num_samples
        self.num_elites = num_elites
        self.iterations = iterations
        self.temperature = float(temperature)
        self.uniform_weight = float(uniform_weight)
        self.observation_key = observation_key
        self.next_observation_key = _next_key(observation_key)
        self.skill_key = skill_key
        self.reward_key = reward_key
        self.value_key = value_key
        self.done_key = done_key
        self.mask_key = mask_key
        self.prior_key = prior_key
        self.is_init_key = is_init_key
        self.prev_logits_key = prev_logits_key
        self.next_prev_logits_key = _next_key(prev_logits_key)
        optional = [key for key in (mask_key, prior_key) if key is not None]
        self.in_keys = [observation_key, is_init_key, prev_logits_key, *optional]
        self.out_keys = [skill_key, self.next_prev_logits_key]

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Return the primer that makes an environment carry the warm-start logits (zeros: uniform)."""
        from torchrl.data import Unbounded
        from torchrl.envs.transforms import TensorDictPrimer

        return TensorDictPrimer(
            {self.prev_logits_key: Unbounded(shape=(self.horizon, self.num_skills))}, expand_specs=True
        )

    @contextmanager
    def _imagination(self) -> Iterator[None]:
        """Put the borrowed modules in eval mode and skip the world model's per-call input checks.

        The planner checks the root observation once per call and samples only usable skills, so the world
        model's own checks (host synchronisations) are redundant inside the search loop.
        """
        modules = [m for m in (self.world_model, self.reward_module, self.value_module) if m is not None]
        training = [(m, m.training) for root in modules for m in root.modules()]
        checks = [
            (m, m.validate_inputs)
            for root in modules
            for m in root.modules()
            if hasattr(m, "validate_inputs")
        ]
        try:
            for module in modules:
                module.eval()
            for module, _ in checks:
                module.validate_inputs = False
            yield
        finally:
            for module, was_training in training:
                module.train(was_training)
            for module, value in checks:
                module.validate_inputs = value

    def _usable(self, tensordict: TensorDictBase, flat: int, device: torch.device) -> torch.Tensor:
        """Boolean ``(flat, num_skills)`` mask of the skills that may be sampled for each environment."""
        usable = getattr(self.world_model, "usable_mask", None)
        if usable is None:
            mask = torch.ones(flat, self.num_skills, dtype=torch.bool, device=device)
        else:
            mask = usable.to(device).expand(flat, self.num_skills)
        if self.mask_key is not None:
            env_mask = tensordict.get(self.mask_key, None)
            if env_mask is not None:
                if env_mask.shape[-1] != self.num_skills:
                    raise ValueError(
                        f"{self.mask_key!r} must end with num_skills={self.num_skills}, got shape "
                        f"{tuple(env_mask.shape)}."
                    )
                mask = mask & env_mask.reshape(flat, self.num_skills).to(torch.bool)
        return mask

    def _durations(self, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
        duration = getattr(self.world_model, "duration", None)
        if duration is None:
            return torch.ones(self.num_skills, device=device, dtype=dtype)
        return duration.to(device=device, dtype=dtype)

    def _imagine(
        self, state: torch.Tensor, skill: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """One imagined step of flat ``state`` (M, d) and ``skill`` (M,): next state, reward (M,), done (M,)."""
        flat = state.shape[0]
        step_td = TensorDict(
            {self.observation_key: state, self.skill_key: skill}, batch_size=[flat], device=state.device
        )
        self.world_model(step_td)
        self.reward_module(step_td)
        reward = step_td.get(self.reward_key).reshape(flat).to(state.dtype)
        done = step_td.get(self.done_key, None)
        if done is not None:
            done = done.reshape(flat).to(torch.bool)
        return step_td.get(self.next_observation_key), reward, done

    def _first_steps(
        self, observation: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The first imagined step of every skill from ``observation`` (B, d): (B, K, d), (B, K), (B, K)."""
        batch, dim = observation.shape
        state = observation.unsqueeze(1).expand(batch, self.num_skills, dim).reshape(-1, dim)
        skill = torch.arange(self.num_skills, device=observation.device).repeat(batch)
        next_state, reward, done = self._imagine(state, skill)
        shape = (batch, self.num_skills)
        return (
            next_state.reshape(*shape, -1),
            reward.reshape(shape),
            None if done is None else done.reshape(shape),
        )

    def _rollout_value(
        self,
        observation: torch.Tensor,
        sequences: torch.Tensor,
        durations: torch.Tensor,
        first: tuple[torch.Tensor, torch.Tensor, torch.Tensor | None] | None,
    ) -> torch.Tensor:
        """Score ``sequences`` (B, N, H) from ``observation`` (B, d): (B, N) discounted returns.

        ``first`` holds the first step of every skill (see :meth:`_first_steps`); step 0 then is a gather.
        """
        batch, num, horizon = sequences.shape
        flat = batch * num
        steps = durations[sequences].reshape(flat, horizon)
        elapsed = torch.zeros(flat, device=observation.device, dtype=observation.dtype)
        alive = torch.ones(flat, device=observation.device, dtype=observation.dtype)
        score = torch.zeros(flat, device=observation.device, dtype=observation.dtype)
        state = observation.unsqueeze(1).expand(batch, num, observation.shape[-1]).reshape(flat, -1)
        for step in range(horizon):
            skill = sequences[:, :, step]
            if step == 0 and first is not None:
                first_state, first_reward, first_done = first
                index = skill.unsqueeze(-1).expand(batch, num, first_state.shape[-1])
                next_state = first_state.gather(1, index).reshape(flat, -1)
                reward = first_reward.gather(1, skill).reshape(flat)
                done = None if first_done is None else first_done.gather(1, skill).reshape(flat)
            else:
                next_state, reward, done = self._imagine(state, skill.reshape(flat))
            score = score + alive * torch.pow(self.discount, elapsed) * reward
            if done is not None:
                alive = alive * (~done).to(alive.dtype)
            elapsed = elapsed + steps[:, step]
            state = next_state
        if self.value_module is not None:
            value_td = TensorDict({self.observation_key: state}, batch_size=[flat], device=state.device)
            self.value_module(value_td)
            value = value_td.get(self.value_key).reshape(flat).to(state.dtype)
            score = score + alive * torch.pow(self.discount, elapsed) * value
        return score.reshape(batch, num)

    def _plan(
        self,
        observation: torch.Tensor,
        logits: torch.Tensor,
        usable: torch.Tensor,
        prior: torch.Tensor | None,
        explore: bool,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Search loop: returns the first skill (B,) and the refitted logits (B, H, K)."""
        batch, horizon, num_skills = logits.shape
        durations = self._durations(observation.device, observation.dtype)
        step_mask = usable.unsqueeze(1).expand(batch, horizon, num_skills)
        uniform = step_mask.to(observation.dtype)
        uniform = uniform / uniform.sum(-1, keepdim=True)
        probs = torch.softmax(logits.masked_fill(~step_mask, -math.inf), dim=-1)
        low = torch.finfo(observation.dtype).min
        best_score = torch.full((batch,), -math.inf, device=observation.device, dtype=observation.dtype)
        best_first = torch.zeros(batch, dtype=torch.long, device=observation.device)
        row = torch.arange(batch, device=observation.device)
        # The first step depends on the skill only: evaluate it once per skill when that is cheaper.
        first_steps = self._first_steps(observation) if num_skills < self.num_samples else None
        for _ in range(self.iterations):
            sampled = torch.multinomial(
                probs.reshape(batch * horizon, num_skills), self.num_samples, replacement=True
            )
            sampled = sampled.reshape(batch, horizon, self.num_samples).transpose(1, 2)
            if prior is not None:
                num_prior = prior.shape[1]
                allowed = usable.gather(1, prior.reshape(batch, -1)).reshape(prior.shape)
                fill = sampled[:, torch.arange(num_prior, device=prior.device) % self.num_samples]
                prior_seq = torch.where(allowed, prior, fill)
                sequences = torch.cat([prior_seq, sampled], dim=1)
            else:
                sequences = sampled
            score = self._rollout_value(observation, sequences, durations, first_steps)
            score = torch.nan_to_num(score, nan=low, posinf=-low, neginf=low)
            elite_score, elite_index = score.topk(self.num_elites, dim=1)
            elites = sequences.gather(1, elite_index.unsqueeze(-1).expand(-1, -1, horizon))
            gap = elite_score - elite_score[:, :1]  # -inf where a non-finite score overflowed
            weights = torch.softmax(
                torch.where(torch.isfinite(gap), self.temperature * gap, -math.inf), dim=1
            )
            frequency = torch.zeros_like(probs).scatter_add_(
                2, elites.transpose(1, 2), weights.unsqueeze(1).expand(batch, horizon, -1)
            )
            probs = (1.0 - self.uniform_weight) * frequency + self.uniform_weight * uniform
            improved = elite_score[:, 0] > best_score
            best_score = torch.where(improved, elite_score[:, 0], best_score)
            best_first = torch.where(improved, elites[:, 0, 0], best_first)
        if explore:
            chosen = torch.multinomial(weights, 1).squeeze(1)
            skill = elites[row, chosen, 0]
        else:
            skill = best_first
        tiny = torch.finfo(probs.dtype).tiny
        return skill, probs.clamp_min(tiny).log()

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Plan for every environment of ``tensordict`` and write the skill and the warm-start logits.

        Args:
            tensordict: holds ``observation_key`` of shape ``(*batch, d)`` and optionally ``is_init_key``,
                ``prev_logits_key``, ``mask_key`` and ``prior_key``.

        Returns:
            ``tensordict`` with ``skill_key`` (long, ``batch``) and ``("next", prev_logits_key)``
            (``(*batch, horizon, num_skills)``).
        """
        observation = tensordict.get(self.observation_key)
        if not torch.is_floating_point(observation) or observation.ndim == 0:
            raise ValueError(
                f"{self.observation_key!r} must be a floating tensor of shape (*batch, d), got "
                f"{observation.dtype} of shape {tuple(observation.shape)}."
            )
        expected_dim = getattr(self.world_model, "observation_dim", None)
        if expected_dim is not None and observation.shape[-1] != expected_dim:
            raise ValueError(
                f"{self.observation_key!r} must end with the world model's observation_dim={expected_dim}, got "
                f"shape {tuple(observation.shape)}."
            )
        batch_shape = observation.shape[:-1]
        flat_observation = observation.reshape(-1, observation.shape[-1])
        flat = flat_observation.shape[0]
        device = observation.device
        usable = self._usable(tensordict, flat, device)
        prior = None
        if self.prior_key is not None:
            prior = tensordict.get(self.prior_key, None)
            if prior is not None:
                if (
                    prior.shape[-1] != self.horizon
                    or prior.dtype.is_floating_point
                    or prior.dtype == torch.bool
                ):
                    raise ValueError(
                        f"{self.prior_key!r} must be an integer tensor of shape (*batch, P, horizon={self.horizon}), "
                        f"got {prior.dtype} of shape {tuple(prior.shape)}."
                    )
                prior = prior.reshape(flat, -1, self.horizon).to(device=device, dtype=torch.long)
        # One host synchronisation for all input checks.
        checks = [torch.isfinite(flat_observation).all(), usable.any(-1).all()]
        if prior is not None:
            checks.append(((prior >= 0) & (prior < self.num_skills)).all())
        if not bool(torch.stack(checks).all()):
            if not bool(checks[0]):
                raise ValueError(f"{self.observation_key!r} must be finite, got non-finite values.")
            if not bool(checks[1]):
                raise ValueError(
                    "every environment needs at least one usable skill, got environments "
                    f"{(~usable.any(-1)).nonzero().flatten().tolist()} with none."
                )
            raise ValueError(
                f"{self.prior_key!r} must hold skill indices in [0, {self.num_skills}), got values in "
                f"[{int(prior.min())}, {int(prior.max())}]."
            )

        shape = (flat, self.horizon, self.num_skills)
        logits = torch.zeros(shape, device=device, dtype=observation.dtype)
        previous = tensordict.get(self.prev_logits_key, None)
        if previous is not None:
            previous = previous.reshape(shape).to(observation.dtype)
            is_init = tensordict.get(self.is_init_key, None)
            keep = torch.ones(flat, 1, 1, dtype=torch.bool, device=device)
            if is_init is not None:
                keep = ~is_init.reshape(flat, 1, 1).to(torch.bool)
            logits[:, :-1] = torch.where(keep, previous[:, 1:], 0.0)
        interaction = exploration_type()
        explore = self.training if interaction is None else interaction is ExplorationType.RANDOM
        with self._imagination():
            first, fitted = self._plan(flat_observation, logits, usable, prior, explore)
        tensordict.set(self.skill_key, first.reshape(batch_shape))
        tensordict.set(self.next_prev_logits_key, fitted.reshape(*batch_shape, self.horizon, self.num_skills))
        return tensordict
