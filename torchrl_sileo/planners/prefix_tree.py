"""The deduplicating search of :class:`~torchrl_sileo.DiscreteMPPIPlanner`: every distinct prefix imagined once.

A sequence's score is a sum over its prefixes, and the samples of a plan repeat: there are only ``K`` first steps,
``K^2`` two-step prefixes, and once the categoricals concentrate many samples are the same sequence.
:class:`_PrefixTree` keeps, per length (:class:`_Level`), the prefixes seen during a plan with their imagined
state, return, survival and elapsed primitive steps, and imagines only the prefixes it has not seen. When the
reward and value modules take encoded observations from one shared encoder (:func:`_latent_head`), each imagined
state is also encoded once, when it is created.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from torchrl_sileo.planners.inputs import TakesLatent

if TYPE_CHECKING:
    from tensordict.nn import TensorDictModuleBase

    from torchrl_sileo.planners.mppi import DiscreteMPPIPlanner


def _latent_head(
    reward_module: TensorDictModuleBase | None, value_module: TensorDictModuleBase | None
) -> TakesLatent | None:
    """The reward module when it and the value module take encoded observations from one shared encoder."""
    heads = [m for m in (reward_module, value_module) if m is not None]
    if not heads or not all(isinstance(m, TakesLatent) for m in heads):
        return None
    if any(m.latent_encoder is not heads[0].latent_encoder for m in heads):
        return None
    return heads[0]


class _Level:
    """The prefixes of one length imagined during a plan: rows of state, latent, return, survival and elapsed
    primitive steps, found by key ``parent row * K + skill`` (``sorted_keys``, ``sorted_rows``)."""

    def __init__(
        self,
        state: torch.Tensor,
        latent: torch.Tensor | None,
        ret: torch.Tensor,
        alive: torch.Tensor,
        elapsed: torch.Tensor,
        keys: torch.Tensor,
    ) -> None:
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

    def append(
        self,
        state: torch.Tensor,
        latent: torch.Tensor | None,
        ret: torch.Tensor,
        alive: torch.Tensor,
        elapsed: torch.Tensor,
        keys: torch.Tensor,
    ) -> torch.Tensor:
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
        self.heads = _latent_head(planner.reward_module, planner.value_module)
        batch = observation.shape[0]
        self.num_skills = planner.num_skills
        self.durations = planner.dynamics.duration.to(observation.device, observation.dtype)
        zeros = observation.new_zeros(batch)
        latent = None if self.heads is None else self.heads.encode(observation)
        self.root = _Level(observation, latent, zeros, torch.ones_like(zeros), zeros.clone(),
                           torch.arange(batch, device=observation.device))  # fmt: skip
        self.levels: list[_Level] = []

    def _inputs(self, module: TakesLatent, latent: torch.Tensor | None) -> dict | None:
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
            last = level == planner.horizon - 1  # with terminal="skill" the last level is never imagined here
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
        """Discounted imagined returns ``(B, N)`` of ``sequences`` ``(B, N, H)``, as
        :meth:`~torchrl_sileo.DiscreteMPPIPlanner._score` computes them."""
        planner = self.planner
        batch, num, horizon = sequences.shape
        rows = torch.arange(batch, device=sequences.device).repeat_interleave(num)
        parent = self.root
        for level in range(planner._rewarded_steps(horizon)):
            rows = self._extend(level, parent, rows, sequences[:, :, level].reshape(-1))
            parent = self.levels[level]
        score = parent.ret[rows]
        if planner.terminal == "skill":  # the last skill's action value, drawn anew each iteration
            last = sequences[:, :, -1].reshape(-1)
            keys, inverse = torch.unique(rows * self.num_skills + last, return_inverse=True)
            parents, skill = keys // self.num_skills, keys % self.num_skills
            latent = None if parent.latent is None else parent.latent[parents]
            q = planner._action_value(
                parent.state[parents], skill, self._inputs(planner.value_module, latent)
            )[inverse]
            score = score + parent.alive[rows] * planner.discount ** parent.elapsed[rows] * q
        elif planner.value_module is not None:
            final, inverse = torch.unique(rows, return_inverse=True)
            latent = None if parent.latent is None else parent.latent[final]
            value = planner._value(parent.state[final], self._inputs(planner.value_module, latent))[inverse]
            score = score + parent.alive[rows] * planner.discount ** parent.elapsed[rows] * value
        return score.reshape(batch, num)
