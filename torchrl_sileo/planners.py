"""Discrete MPPI planning over sequences of skills (SILEO paper, section 3.2 and section 4)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, NamedTuple, Protocol, runtime_checkable

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type

from torchrl_sileo._keys import AcceptsKeys, next_key
from torchrl_sileo._validation import check_finite_tensor, check_integer, check_probability, check_real
from torchrl_sileo.imagination import SkillDynamics, SkillModule, imagine_step

if TYPE_CHECKING:
    from torchrl.envs.transforms import TensorDictPrimer

__all__ = ["DiscreteMPPIPlanner", "TakesLatent", "UniformSkillPlanner"]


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


class _Inputs(NamedTuple):
    """What a plan starts from, flattened over the batch of environments."""

    observation: torch.Tensor  # (B, d)
    usable: torch.Tensor  # (B, K) bool
    prior: torch.Tensor | None  # (B, P, H) long
    logits: torch.Tensor  # (B, H, K) warm start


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
    (``("next", "reward")``, written by the reward module), ``value`` (``"state_value"``), ``done``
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
            terminal value. ``None``: zero.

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

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Tensordict keys of the planner (``set_keys``); ``observation``/``skill`` default to the dynamics'."""

        observation: NestedKey | None = None
        skill: NestedKey | None = None
        reward: NestedKey = ("next", "reward")
        value: NestedKey = "state_value"
        done: NestedKey = ("next", "done")
        mask: NestedKey | None = "skill_mask"
        prior: NestedKey | None = "skill_prior"
        is_init: NestedKey = "is_init"
        prev_logits: NestedKey = "_sileo_prev_logits"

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
        convergence_tol: float | None = None,
    ) -> None:
        super().__init__()
        if reward_module is None and type(self)._plan is DiscreteMPPIPlanner._plan:
            raise ValueError("reward_module must be a TensorDict module writing the reward, got None.")
        self.dynamics = _as_dynamics(dynamics, num_skills)
        self.reward_module = reward_module
        self.value_module = value_module
        self.num_skills = self.dynamics.num_skills
        self.horizon = check_integer("horizon", horizon)
        self.discount = check_probability("discount", discount)
        self.num_samples = check_integer("num_samples", num_samples)
        self.num_elites = check_integer("num_elites", num_elites, maximum=num_samples)
        self.iterations = check_integer("iterations", iterations)
        self.temperature = check_real("temperature", temperature, minimum=0.0)
        self.uniform_weight = check_probability("uniform_weight", uniform_weight)
        self.deduplicate = bool(deduplicate)
        if convergence_tol is not None:
            convergence_tol = check_real("convergence_tol", convergence_tol, minimum=0.0)
        self.convergence_tol = convergence_tol
        self._init_keys()

    def _keys_changed(self) -> None:
        keys, own = self.tensor_keys, self.dynamics.tensor_keys
        keys.observation = own.observation if keys.observation is None else keys.observation
        keys.skill = own.skill if keys.skill is None else keys.skill
        leaf = keys.prev_logits[-1] if isinstance(keys.prev_logits, tuple) else keys.prev_logits
        if not isinstance(leaf, str) or not leaf.startswith("_"):
            raise ValueError(
                f"prev_logits must be a private key (starting with '_'), got {keys.prev_logits!r}."
            )
        for name, module in (("reward", self.reward_module), ("value", self.value_module)):
            written = None if module is None else getattr(module, "out_keys", None)
            if written is not None and getattr(keys, name) not in list(written):
                raise ValueError(f"the {name} key {getattr(keys, name)!r} is not written by the {name} module "
                                 f"(its out keys: {list(written)}); rename it with set_keys({name}=...).")  # fmt: skip
        optional = [key for key in (keys.mask, keys.prior) if key is not None]
        self.in_keys = [keys.observation, keys.is_init, keys.prev_logits, *optional]
        self.out_keys = [keys.skill, next_key(keys.prev_logits)]

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The primer that makes an environment carry the warm-start logits (zeros: uniform)."""
        from torchrl.data import Unbounded
        from torchrl.envs.transforms import TensorDictPrimer

        shape = (self.horizon, self.num_skills)
        return TensorDictPrimer({self.tensor_keys.prev_logits: Unbounded(shape=shape)}, expand_specs=True)

    # --------------------------------------------------------------------------------------------- search
    def _imagine(self, state: torch.Tensor, skill: torch.Tensor, inputs: dict | None = None):
        return imagine_step(
            self.dynamics, self.reward_module, state, skill, reward_key=self.tensor_keys.reward,
            done_key=self.tensor_keys.done, inputs=inputs,
        )  # fmt: skip

    def _value(self, state: torch.Tensor, inputs: dict | None = None) -> torch.Tensor:
        td = TensorDict(
            {self.tensor_keys.observation: state, **(inputs or {})},
            batch_size=state.shape[:1],
            device=state.device,
        )
        return self.value_module(td).get(self.tensor_keys.value).reshape(state.shape[0]).to(state.dtype)

    def _latent_heads(self) -> TakesLatent | None:
        """The reward module when it and the value module take encoded observations from one shared encoder."""
        heads = [m for m in (self.reward_module, self.value_module) if m is not None]
        if not heads or not all(isinstance(m, TakesLatent) for m in heads):
            return None
        if any(m.latent_encoder is not heads[0].latent_encoder for m in heads):
            return None
        return heads[0]

    def _score(self, start: torch.Tensor, sequences: torch.Tensor, first) -> torch.Tensor:
        """Discounted imagined returns ``(B, N)`` of ``sequences`` ``(B, N, H)`` from ``start`` ``(B, d)``, each
        sample imagined on its own (``deduplicate=False``); ``first`` holds the first step of every skill, so
        step 0 is a gather."""
        batch, num, horizon = sequences.shape
        flat = batch * num
        durations = self.dynamics.duration.to(start.device, start.dtype)[sequences].reshape(flat, horizon)
        elapsed, alive, score = (start.new_zeros(flat), start.new_ones(flat), start.new_zeros(flat))
        state = start.unsqueeze(1).expand(batch, num, start.shape[-1]).reshape(flat, -1)
        for step in range(horizon):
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
        if self.value_module is not None:
            score = score + alive * self.discount**elapsed * self._value(state)
        return score.reshape(batch, num)

    def _plan(self, inputs: _Inputs, explore: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """The search: returns the first skill ``(B,)`` and the refitted logits ``(B, H, K)``."""
        observation, usable, prior, logits = inputs
        (batch, horizon, num_skills), device = logits.shape, observation.device
        step_mask = usable.unsqueeze(1).expand(batch, horizon, num_skills)
        uniform = step_mask.to(observation.dtype)
        uniform = uniform / uniform.sum(-1, keepdim=True)
        probs = torch.softmax(logits.masked_fill(~step_mask, -math.inf), dim=-1)
        best_score = observation.new_full((batch,), -math.inf)
        best_first = torch.zeros(batch, dtype=torch.long, device=device)
        low = torch.finfo(observation.dtype).min
        # 1. The prefixes imagined so far (deduplicate), or the first step of every skill, imagined once.
        tree, first = None, None
        if self.deduplicate:
            tree = _PrefixTree(self, observation)
        elif num_skills < self.num_samples:
            state = observation.unsqueeze(1).expand(batch, num_skills, -1).reshape(batch * num_skills, -1)
            step = self._imagine(state, torch.arange(num_skills, device=device).repeat(batch))
            first = step._replace(
                next_state=step.next_state.reshape(batch, num_skills, -1), reward=step.reward.reshape(batch, -1),
                done=None if step.done is None else step.done.reshape(batch, -1),
            )  # fmt: skip
        for _ in range(self.iterations):
            # 2. Sample sequences from the per-step categoricals; the prior's sequences go first.
            sampled = torch.multinomial(probs.reshape(batch * horizon, num_skills), self.num_samples, True)
            sequences = sampled.reshape(batch, horizon, self.num_samples).transpose(1, 2)
            if prior is not None:
                allowed = usable.gather(1, prior.reshape(batch, -1)).reshape(prior.shape)
                fill = sequences[:, torch.arange(prior.shape[1], device=device) % self.num_samples]
                sequences = torch.cat([torch.where(allowed, prior, fill), sequences], dim=1)
            # 3. Score them, keep the elites and weight them.
            raw = tree.score(sequences) if tree is not None else self._score(observation, sequences, first)
            score = torch.nan_to_num(raw, nan=low, posinf=-low, neginf=low)
            elite_score, elite_index = score.topk(self.num_elites, dim=1)
            elites = sequences.gather(1, elite_index.unsqueeze(-1).expand(-1, -1, horizon))
            gap = elite_score - elite_score[:, :1]  # -inf where a non-finite score overflowed
            weights = torch.softmax(
                torch.where(torch.isfinite(gap), self.temperature * gap, -math.inf), dim=1
            )
            # 4. Refit the categoricals to the weighted elite frequencies, mixed with the uniform.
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
        # 5. Act: an elite drawn with the weights while exploring, else the best sequence found.
        if explore:
            skill = elites[torch.arange(batch, device=device), torch.multinomial(weights, 1).squeeze(1), 0]
        else:
            skill = best_first
        return skill, probs.clamp_min(torch.finfo(probs.dtype).tiny).log()

    # --------------------------------------------------------------------------------------------- call
    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Plan for every environment of ``tensordict``; write the skill and the warm-start logits."""
        keys = self.tensor_keys
        batch_shape = tensordict.get(keys.observation).shape[:-1]
        inputs = _read_inputs(self, tensordict)
        interaction = exploration_type()
        explore = self.training if interaction is None else interaction is ExplorationType.RANDOM
        with self._imagination():
            skill, logits = self._plan(inputs, explore)
        tensordict.set(keys.skill, skill.reshape(batch_shape))
        tensordict.set(
            next_key(keys.prev_logits), logits.reshape(*batch_shape, self.horizon, self.num_skills)
        )
        return tensordict

    @contextmanager
    def _imagination(self) -> Iterator[None]:
        """Eval mode for the borrowed modules, and their own input checks off (the inputs were checked once)."""
        roots = [m for m in (self.dynamics, self.reward_module, self.value_module) if m is not None]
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


class _Level:
    """The prefixes of one length imagined during a plan: rows of state, latent, return, survival and elapsed
    primitive steps, found by key ``parent row * K + skill`` (``sorted_keys``, ``sorted_rows``)."""

    def __init__(self, state, latent, ret, alive, elapsed, keys) -> None:
        self.state, self.latent, self.ret, self.alive, self.elapsed = state, latent, ret, alive, elapsed
        order = torch.argsort(keys)
        self.sorted_keys, self.sorted_rows = keys[order], order

    def find(self, keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Which ``keys`` (sorted, distinct) have rows, and those rows (garbage where not found)."""
        size = self.sorted_keys.shape[0]
        position = torch.searchsorted(self.sorted_keys, keys).clamp_max_(max(size - 1, 0))
        if size == 0:
            return torch.zeros_like(keys, dtype=torch.bool), torch.zeros_like(keys)
        return self.sorted_keys[position] == keys, self.sorted_rows[position]

    def append(self, state, latent, ret, alive, elapsed, keys) -> torch.Tensor:
        """Add rows; returns their indices."""
        start = self.state.shape[0]
        self.state = torch.cat([self.state, state])
        self.latent = None if latent is None else torch.cat([self.latent, latent])
        self.ret, self.alive = torch.cat([self.ret, ret]), torch.cat([self.alive, alive])
        self.elapsed = torch.cat([self.elapsed, elapsed])
        rows = torch.arange(start, start + keys.shape[0], device=keys.device)
        merged_keys, merged_rows = torch.cat([self.sorted_keys, keys]), torch.cat([self.sorted_rows, rows])
        order = torch.argsort(merged_keys)
        self.sorted_keys, self.sorted_rows = merged_keys[order], merged_rows[order]
        return rows


class _PrefixTree:
    """Every distinct prefix of the sampled sequences of a plan, imagined once (``deduplicate=True``).

    Level ``h`` holds the prefixes of ``h + 1`` skills; the root (level -1) holds the start of each environment.
    A prefix's return is its parent's plus the parent's ``alive * discount ** elapsed`` times the step's reward,
    the same arithmetic, in the same order, as the per-sample search.
    """

    def __init__(self, planner: DiscreteMPPIPlanner, observation: torch.Tensor) -> None:
        self.planner = planner
        self.heads = planner._latent_heads()
        batch = observation.shape[0]
        self.num_skills = planner.num_skills
        self.durations = planner.dynamics.duration.to(observation.device, observation.dtype)
        zeros = observation.new_zeros(batch)
        latent = None if self.heads is None else self.heads.encode(observation)
        self.root = _Level(observation, latent, zeros, torch.ones_like(zeros), zeros.clone(),
                           torch.arange(batch, device=observation.device))  # fmt: skip
        self.levels: list[_Level] = []

    def _inputs(self, module, latent: torch.Tensor | None) -> dict | None:
        return None if latent is None else {module.tensor_keys.latent: latent}

    def _extend(
        self, level: int, parent: _Level, parent_rows: torch.Tensor, skills: torch.Tensor
    ) -> torch.Tensor:
        """Rows at ``level`` of the prefixes (parent row, skill), imagining the ones not seen yet."""
        planner, num_skills = self.planner, self.num_skills
        keys, inverse = torch.unique(parent_rows * num_skills + skills, return_inverse=True)
        if level == len(self.levels):
            found = torch.zeros_like(keys, dtype=torch.bool)
            rows = torch.zeros_like(keys)
        else:
            found, rows = self.levels[level].find(keys)
        new = keys[~found]
        if new.numel():
            parents, skill = new // num_skills, new % num_skills
            latent = None if parent.latent is None else parent.latent[parents]
            state, reward, done = planner._imagine(
                parent.state[parents], skill, self._inputs(planner.reward_module, latent)
            )
            alive = parent.alive[parents]
            ret = parent.ret[parents] + alive * planner.discount ** parent.elapsed[parents] * reward
            alive = alive if done is None else alive * (~done).to(alive.dtype)
            elapsed = parent.elapsed[parents] + self.durations[skill]
            last = level == planner.horizon - 1
            encode = self.heads is not None and (not last or planner.value_module is not None)
            latent = self.heads.encode(state) if encode else None
            if level == len(self.levels):
                self.levels.append(_Level(state, latent, ret, alive, elapsed, new))
                new_rows = torch.arange(new.shape[0], device=new.device)
            else:
                new_rows = self.levels[level].append(state, latent, ret, alive, elapsed, new)
            rows = rows.masked_scatter(~found, new_rows)
        return rows[inverse]

    def score(self, sequences: torch.Tensor) -> torch.Tensor:
        """Discounted imagined returns ``(B, N)`` of ``sequences`` ``(B, N, H)``, as :meth:`_score`."""
        planner = self.planner
        batch, num, horizon = sequences.shape
        rows = torch.arange(batch, device=sequences.device).repeat_interleave(num)
        parent = self.root
        for level in range(horizon):
            rows = self._extend(level, parent, rows, sequences[:, :, level].reshape(-1))
            parent = self.levels[level]
        score = parent.ret[rows]
        if planner.value_module is not None:
            final, inverse = torch.unique(rows, return_inverse=True)
            latent = None if parent.latent is None else parent.latent[final]
            value = planner._value(parent.state[final], self._inputs(planner.value_module, latent))[inverse]
            score = score + parent.alive[rows] * planner.discount ** parent.elapsed[rows] * value
        return score.reshape(batch, num)


def _as_dynamics(dynamics: SkillDynamics | TensorDictModuleBase, num_skills: int | None) -> SkillDynamics:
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


class UniformSkillPlanner(DiscreteMPPIPlanner):
    """Choose a skill uniformly at random among the usable (and unmasked) ones: the baseline a planner must beat.

    Same keys and warm-start state as :class:`DiscreteMPPIPlanner` (the logits it writes are uniform), so it
    replaces one wherever one is used; it imagines nothing.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_sileo import RotationWorldModel
        >>> model = RotationWorldModel(2, max_skills=3, normalization="none")
        >>> model.set_rotation(1, torch.eye(3))
        >>> UniformSkillPlanner(model)(TensorDict({"observation": torch.zeros(4, 2)}, [4]))["skill"]
        tensor([1, 1, 1, 1])
    """

    def __init__(self, dynamics: SkillDynamics | TensorDictModuleBase, *, num_skills: int | None = None,
                 horizon: int = 3) -> None:  # fmt: skip
        super().__init__(dynamics, None, num_skills=num_skills, horizon=horizon, num_samples=1, num_elites=1)

    def _plan(self, inputs: _Inputs, explore: bool) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.multinomial(inputs.usable.to(inputs.observation.dtype), 1).squeeze(1), torch.zeros_like(
            inputs.logits
        )
