"""Discrete MPPI planning over sequences of skills (SILEO paper, section 3.2 and section 4)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type

from torchrl_sileo._keys import AcceptsKeys, next_key
from torchrl_sileo._validation import check_one_of
from torchrl_sileo.imagination import ImaginedStep, SkillDynamics, imagine_step
from torchrl_sileo.planners.inputs import (
    _as_dynamics,
    _check_keys,
    _check_settings,
    _imagining,
    _Inputs,
    _PlannerKeys,
    _read_inputs,
)
from torchrl_sileo.planners.prefix_tree import _PrefixTree

if TYPE_CHECKING:
    from torchrl.envs.transforms import TensorDictPrimer

__all__ = ["TERMINALS", "DiscreteMPPIPlanner"]

#: What a planner's value module may score, the state after the last skill or the last skill from the state before.
TERMINALS = ("state", "skill")


class DiscreteMPPIPlanner(AcceptsKeys, TensorDictModuleBase):
    """Choose a skill by model-predictive path-integral search over sequences of skill indices.

    The discrete counterpart of torchrl's :class:`~torchrl.modules.TdMpc2Planner`: instead of a Gaussian over
    continuous actions it keeps one categorical distribution (logits) over the skills per horizon step. Each
    iteration samples ``num_samples`` sequences of ``horizon`` skills (plus the optional prior sequences under the
    ``prior`` key), imagines them with the dynamics (:func:`~torchrl_sileo.imagination.imagine_step`), scores each
    by ``sum_h discount ** c_h * reward_h + discount ** c_H * value(x_H)``, with ``c_h`` the primitive steps
    before step ``h`` (a composite of duration ``L`` advances the discount by ``L``), keeps the ``num_elites``
    best, weights them by ``softmax(temperature * score)`` as MPPI does and refits the logits to the weighted
    elite frequencies, mixed with ``uniform_weight`` of the uniform distribution over the usable skills (the
    discrete analogue of TD-MPC2's ``min_std``). Rewards after an imagined ``done`` are dropped and a finished
    sequence has no terminal value, as in torchrl's :class:`~torchrl.modules.MPCPlannerBase`.

    **Terminal.** With ``terminal="state"`` (default: TD-MPC2's form) the value module reads the state after the
    last skill, ``value(x_H)``. With ``terminal="skill"`` it is an action value of the last skill from the state
    before it (:class:`~torchrl_sileo.SkillActionValue`: its rewards, then TD-MPC2's ``Q`` at its last primitive
    step), which replaces that skill's reward and the value after it:
    ``sum_{h<H-1} discount ** c_h * reward_h + discount ** c_{H-1} * Q(x_{H-1}, k_H)``. The two agree for an
    exact model and exact heads; the second imagines one skill fewer before the value it reads, so it leans less
    on the dynamics (at horizon 1 the search is greedy in ``Q`` at the real observation).

    The refitted logits are written under ``("next", prev_logits)``; the next call starts from them shifted by one
    step (the last step restarts uniform), except in the environments whose ``is_init`` is set. Use
    :meth:`make_tensordict_primer` (with torchrl's ``InitTracker``) so that an environment carries this state.
    Skills the dynamics reports unusable and skills masked out by the input's ``mask`` entry are never sampled.

    The first skill of the plan is returned under ``skill``: while exploring (``ExplorationType.RANDOM``, or
    training mode outside any exploration context) that of an elite drawn with the MPPI weights, otherwise that
    of the best sequence found in all iterations. All environments of a batch are planned at once; the inputs
    are validated once per call. The dynamics, reward and value modules must be deterministic (they are put in
    eval mode while planning): the search evaluates a state once and reuses it.

    **Cost.** A sequence's score is a sum over its prefixes, and the samples repeat: there are only ``K`` first
    steps, ``K^2`` two-step prefixes, and once the categoricals concentrate many of the samples of an iteration
    are the same sequence. With ``deduplicate`` (default) the search keeps a tree of the prefixes seen during the
    plan (the imagined state, return, survival and elapsed steps after each) and imagines only the prefixes it has
    not seen, each once: one dynamics and reward call per level and iteration, on the new prefixes only, and one
    value call per iteration on the distinct full sequences (the value is drawn anew each iteration: TD-MPC2's
    two random Q-functions). When the reward and value modules take an encoded observation (``encode``,
    ``latent_encoder`` and a ``latent`` key, as :class:`~torchrl_sileo.SkillReward` and
    :class:`~torchrl_sileo.SkillValue` do, with the same encoder), each imagined state is also encoded once, when
    it is created, and handed to the reward of the next step and to the value. The distinct prefixes have
    data-dependent sizes, so on an accelerator the search synchronises once per level and iteration;
    ``deduplicate=False`` avoids that.

    Keys (``set_keys``): ``observation`` and ``skill`` (default: the dynamics' own), ``reward``
    (``("next", "reward")``, written by the reward module), ``value`` (``"state_value"``, written by the value
    module with ``terminal="state"``), ``action_value`` (``"state_action_value"``, with ``terminal="skill"``), ``done``
    (``("next", "done")``), ``mask`` (``"skill_mask"``, optional ``(*batch, num_skills)`` bool), ``prior``
    (``"skill_prior"``, optional ``(*batch, P, horizon)`` long), ``is_init`` and ``prev_logits``
    (``"_sileo_prev_logits"``, private).

    Reference: Hansen, Su, Wang, "TD-MPC2: Scalable, Robust World Models for Continuous Control" (2024), for
    the search; the SILEO paper, sections 3.2 and 4, for planning with skills whose dynamics are rotations.

    Args:
        dynamics: a :class:`~torchrl_sileo.imagination.SkillDynamics` (:class:`~torchrl_sileo.RotationWorldModel`),
            or a plain TensorDict module reading the observation and the skill and writing the next observation
            (then ``num_skills`` is required).
        reward_module: TensorDict module called after the dynamics on the same imagined step, writing the reward.
        value_module: optional TensorDict module reading the observation (the final imagined one) and writing the
            terminal value; with ``terminal="skill"``, reading the observation and the skill as the reward module
            does and writing the skill's action value (required then). ``None``: zero.

    Keyword Args:
        num_skills: number of skills, for a plain TensorDict module (a SkillDynamics gives its own).
        horizon: skills per planned sequence. Defaults to 3.
        discount: discount per primitive step. Defaults to 0.99.
        num_samples: sequences sampled per iteration. Defaults to 512.
        num_elites: sequences kept to refit the logits. Defaults to 64.
        iterations: refitting iterations. Defaults to 6.
        temperature: MPPI temperature of the elite weights. Defaults to 0.5.
        uniform_weight: weight of the uniform distribution mixed into each refitted distribution, in
            ``[0, 1]``. Defaults to 0.1.
        deduplicate: imagine every distinct prefix of the sampled sequences once per plan (see "Cost" above).
            ``False`` imagines each sample on its own (and the first step once per skill), with no host
            synchronisation. Both give the same scores. Defaults to ``True``.
        terminal: ``"state"`` (default) or ``"skill"``: what the value module scores (see "Terminal" above).
        convergence_tol: stop refitting early once no probability of the categoricals moved by more than this in
            an iteration (one host synchronisation per iteration; fewer random draws than the full search).
            ``None`` (default): always run ``iterations``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> shifts = torch.tensor([[-1.0], [0.0], [1.0]])  # three skills on a line: left, stay, right
        >>> dynamics = TensorDictModule(
        ...     lambda x, k: x + shifts[k], in_keys=["observation", "skill"], out_keys=[("next", "observation")]
        ... )
        >>> reward = TensorDictModule(
        ...     lambda x: -(x - 2.0).abs(), in_keys=[("next", "observation")], out_keys=[("next", "reward")]
        ... )
        >>> planner = DiscreteMPPIPlanner(dynamics, reward, num_skills=3, num_samples=64, num_elites=8)
        >>> td = TensorDict({"observation": torch.zeros(4, 1)}, batch_size=[4])
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     td = planner(td)
        >>> td["skill"]
        tensor([2, 2, 2, 2])
        >>> td["next", "_sileo_prev_logits"].shape
        torch.Size([4, 3, 3])
    """

    _AcceptedKeys = _PlannerKeys

    def __init__(
        self,
        dynamics: SkillDynamics | TensorDictModuleBase,
        reward_module: TensorDictModuleBase | None,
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
        deduplicate: bool = True,
        terminal: str = "state",
        convergence_tol: float | None = None,
    ) -> None:
        super().__init__()
        if reward_module is None and type(self)._plan is DiscreteMPPIPlanner._plan:
            raise ValueError("reward_module must be a TensorDict module writing the reward, got None.")
        self.terminal = check_one_of("terminal", terminal, TERMINALS)
        if self.terminal == "skill" and value_module is None:
            raise ValueError(
                "terminal='skill' needs a value_module writing the last skill's action value "
                "(SkillActionValue), got None."
            )
        self.dynamics = _as_dynamics(dynamics, num_skills)
        self.reward_module, self.value_module = reward_module, value_module
        self.num_skills = self.dynamics.num_skills
        (self.horizon, self.discount, self.num_samples, self.num_elites, self.iterations, self.temperature,
         self.uniform_weight, self.deduplicate, self.convergence_tol) = _check_settings(
            horizon, discount, num_samples, num_elites, iterations, temperature, uniform_weight, deduplicate,
            convergence_tol,
        )  # fmt: skip
        self._init_keys()

    def _keys_changed(self) -> None:
        self.in_keys, self.out_keys = _check_keys(self)

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The primer that makes an environment carry the warm-start logits (zeros: uniform)."""
        from torchrl.data import Unbounded
        from torchrl.envs.transforms import TensorDictPrimer

        shape = (self.horizon, self.num_skills)
        return TensorDictPrimer({self.tensor_keys.prev_logits: Unbounded(shape=shape)}, expand_specs=True)

    def _imagine(self, state: torch.Tensor, skill: torch.Tensor, inputs: dict | None = None) -> ImaginedStep:
        return imagine_step(
            self.dynamics, self.reward_module, state, skill, reward_key=self.tensor_keys.reward,
            done_key=self.tensor_keys.done, inputs=inputs,
        )  # fmt: skip

    def _rewarded_steps(self, horizon: int) -> int:
        """The steps of a sequence of ``horizon`` skills scored by their reward: all but the last with
        ``terminal="skill"``."""
        return horizon - 1 if self.terminal == "skill" else horizon

    def _action_value(
        self, state: torch.Tensor, skill: torch.Tensor, inputs: dict | None = None
    ) -> torch.Tensor:
        """The value module's action value ``(M,)`` of skills ``(M,)`` from states ``(M, d)`` (``terminal="skill"``):
        the dynamics predicts (the skill's trajectory), then the value module scores."""
        step = imagine_step(
            self.dynamics, self.value_module, state, skill, reward_key=self.tensor_keys.action_value,
            done_key=self.tensor_keys.done, inputs=inputs,
        )  # fmt: skip
        return step.reward

    def _value(self, state: torch.Tensor, inputs: dict | None = None) -> torch.Tensor:
        td = TensorDict(
            {self.tensor_keys.observation: state, **(inputs or {})},
            batch_size=state.shape[:1],
            device=state.device,
        )
        return self.value_module(td).get(self.tensor_keys.value).reshape(state.shape[0]).to(state.dtype)

    def _first_steps(self, start: torch.Tensor) -> ImaginedStep:
        """The first step of every skill from ``start`` ``(B, d)``, imagined once: ``(B, K, d)`` states and
        ``(B, K)`` rewards and done flags, which :meth:`_score` gathers."""
        batch, num_skills = start.shape[0], self.num_skills
        state = start.unsqueeze(1).expand(batch, num_skills, -1).reshape(batch * num_skills, -1)
        step = self._imagine(state, torch.arange(num_skills, device=start.device).repeat(batch))
        return step._replace(
            next_state=step.next_state.reshape(batch, num_skills, -1), reward=step.reward.reshape(batch, -1),
            done=None if step.done is None else step.done.reshape(batch, -1),
        )  # fmt: skip

    def _score(
        self, start: torch.Tensor, sequences: torch.Tensor, first: ImaginedStep | None
    ) -> torch.Tensor:
        """Discounted imagined returns ``(B, N)`` of ``sequences`` ``(B, N, H)`` from ``start`` ``(B, d)``, each
        sample imagined on its own (``deduplicate=False``); with ``first`` (:meth:`_first_steps`) step 0 is a
        gather."""
        batch, num, horizon = sequences.shape
        flat = batch * num
        durations = self.dynamics.duration.to(start.device, start.dtype)[sequences].reshape(flat, horizon)
        elapsed, alive, score = (start.new_zeros(flat), start.new_ones(flat), start.new_zeros(flat))
        state = start.unsqueeze(1).expand(batch, num, start.shape[-1]).reshape(flat, -1)
        for step in range(self._rewarded_steps(horizon)):
            skill = sequences[:, :, step]
            if step == 0 and first is not None:
                index = skill.unsqueeze(-1).expand(batch, num, start.shape[-1])
                state = first.next_state.gather(1, index).reshape(flat, -1)
                reward = first.reward.gather(1, skill).reshape(flat)
                done = None if first.done is None else first.done.gather(1, skill).reshape(flat)
            else:
                state, reward, done = self._imagine(state, skill.reshape(flat))
            score = score + alive * self.discount**elapsed * reward
            alive = alive if done is None else alive * (~done).to(alive.dtype)
            elapsed = elapsed + durations[:, step]
        if self.terminal == "skill":
            q = self._action_value(state, sequences[:, :, -1].reshape(flat))
            score = score + alive * self.discount**elapsed * q
        elif self.value_module is not None:
            score = score + alive * self.discount**elapsed * self._value(state)
        return score.reshape(batch, num)

    def _plan(self, inputs: _Inputs, explore: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """The search: returns the first skill ``(B,)`` and the refitted logits ``(B, H, K)``."""
        observation, usable, prior, logits = inputs
        (batch, horizon, num_skills), device = logits.shape, observation.device
        # 1. The warm-start categoricals over the usable skills, the uniform mixed into them, the best so far.
        step_mask = usable.unsqueeze(1).expand(batch, horizon, num_skills)
        uniform = step_mask.to(observation.dtype)
        uniform = uniform / uniform.sum(-1, keepdim=True)
        probs = torch.softmax(logits.masked_fill(~step_mask, -math.inf), dim=-1)
        best_score = observation.new_full((batch,), -math.inf)
        best_first = torch.zeros(batch, dtype=torch.long, device=device)
        low = torch.finfo(observation.dtype).min
        # 2. What the scores reuse: the prefixes imagined so far, or the first step of every skill.
        tree = _PrefixTree(self, observation) if self.deduplicate else None
        gathers = tree is None and num_skills < self.num_samples and self._rewarded_steps(horizon) > 0
        first = self._first_steps(observation) if gathers else None
        for _ in range(self.iterations):
            # 3. Sample sequences from the per-step categoricals; the prior's sequences go first.
            sampled = torch.multinomial(probs.reshape(batch * horizon, num_skills), self.num_samples, True)
            sequences = sampled.reshape(batch, horizon, self.num_samples).transpose(1, 2)
            if prior is not None:
                allowed = usable.gather(1, prior.reshape(batch, -1)).reshape(prior.shape)
                fill = sequences[:, torch.arange(prior.shape[1], device=device) % self.num_samples]
                sequences = torch.cat([torch.where(allowed, prior, fill), sequences], dim=1)
            # 4. Score them, keep the elites and weight them.
            raw = tree.score(sequences) if tree is not None else self._score(observation, sequences, first)
            score = torch.nan_to_num(raw, nan=low, posinf=-low, neginf=low)
            elite_score, elite_index = score.topk(self.num_elites, dim=1)
            elites = sequences.gather(1, elite_index.unsqueeze(-1).expand(-1, -1, horizon))
            gap = elite_score - elite_score[:, :1]  # -inf where a non-finite score overflowed
            weights = torch.softmax(
                torch.where(torch.isfinite(gap), self.temperature * gap, -math.inf), dim=1
            )
            # 5. Refit the categoricals to the weighted elite frequencies, mixed with the uniform.
            frequency = torch.zeros_like(probs).scatter_add_(
                2, elites.transpose(1, 2), weights.unsqueeze(1).expand(batch, horizon, -1)
            )
            previous = probs
            probs = (1.0 - self.uniform_weight) * frequency + self.uniform_weight * uniform
            improved = elite_score[:, 0] > best_score
            best_score = torch.where(improved, elite_score[:, 0], best_score)
            best_first = torch.where(improved, elites[:, 0, 0], best_first)
            if self.convergence_tol is not None and bool(
                (probs - previous).abs().max() <= self.convergence_tol
            ):
                break
        # 6. Act: an elite drawn with the weights while exploring, else the best sequence found.
        if explore:
            skill = elites[torch.arange(batch, device=device), torch.multinomial(weights, 1).squeeze(1), 0]
        else:
            skill = best_first
        return skill, probs.clamp_min(torch.finfo(probs.dtype).tiny).log()

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Plan for every environment of ``tensordict``; write the skill and the warm-start logits."""
        keys = self.tensor_keys
        batch_shape = tensordict.get(keys.observation).shape[:-1]
        inputs = _read_inputs(self, tensordict)
        interaction = exploration_type()
        explore = self.training if interaction is None else interaction is ExplorationType.RANDOM
        with _imagining(self.dynamics, self.reward_module, self.value_module):
            skill, logits = self._plan(inputs, explore)
        tensordict.set(keys.skill, skill.reshape(batch_shape))
        tensordict.set(
            next_key(keys.prev_logits), logits.reshape(*batch_shape, self.horizon, self.num_skills)
        )
        return tensordict
