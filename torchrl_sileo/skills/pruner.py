"""SkillPruner: a torchrl transform that makes an env act on SILEO skills (discrete, of varying length).

The agent picks a skill index; the transform executes the skill's primitive actions in the base env, one base
step each, and returns the macro-transition together with the primitive transitions it went through (SILEO,
section 3.2). The pruning itself (Algorithm 1) extends the skill library this transform reads.
"""

from __future__ import annotations

import logging
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Binary, Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_sileo.skills.library import SkillLibrary
from torchrl_sileo.skills.pruning import PruningConfig, PruningSummary, prune_skills

__all__ = ["SkillPruner"]

logger = logging.getLogger(__name__)


def _expand_like(mask: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
    return mask.reshape(mask.shape + (1,) * (value.ndim - mask.ndim))


def _merge(active: torch.Tensor, old: TensorDictBase, new: TensorDictBase) -> TensorDictBase:
    """``new`` where ``active`` (batch mask), ``old`` elsewhere, for the leaves of ``old`` that ``new`` has."""
    out = old.clone(False)
    for key in new.keys(True, True):
        value = new.get(key)
        if key in old.keys(True, True):
            prev = old.get(key)
            value = torch.where(_expand_like(active, prev), value, prev)
        out.set(key, value)
    return out


class _SkillCategorical(Categorical):
    """The skill spec: a :class:`~torchrl.data.Categorical` whose random draw over its mask takes fewer tensor
    operations, with the same values from the same random state.

    ``Categorical.rand`` draws from a mask with ``torch.multinomial(mask.float(), 1)``, which for one sample is
    the argmax of the weights divided by as many ``Exp(1)`` draws (torch's own algorithm, done here without
    the checks of the weights, that a mask cannot fail but for a row without any active skill: an error here
    too). The result is uniform over the active skills of each row.
    """

    def rand(self, shape: torch.Size | None = None) -> torch.Tensor:
        mask = self.mask
        if mask is None:
            return super().rand(shape)
        if shape:
            mask = mask.expand(*shape, *mask.shape)
        best, out = (mask / torch.empty(mask.shape, device=mask.device).exponential_()).max(-1)
        if not bool(best.all()):
            raise RuntimeError(
                "cannot draw a random skill: no skill is active (the spec's mask is all False)."
            )
        return out.to(self.dtype)


class SkillPruner(Transform):
    """Turns an env's continuous action into a choice among the skills of a :class:`SkillLibrary`.

    **Action.** The agent writes a skill index at ``skill_key`` (``"skill"``, the key
    :class:`~torchrl_sileo.RotationWorldModel` and :class:`~torchrl_sileo.DiscreteMPPIPlanner` read by default);
    the action spec there is a :class:`~torchrl.data.Categorical` of size ``library.max_skills`` whose mask is
    the set of active skills, and the mask is also written to the observation at ``mask_key`` (``"skill_mask"``,
    the planner's default mask key) at every reset and step. The base env's action at ``action_key`` leaves the
    action spec and is only written into the base env's input, never at the root of the rollout (so it is not
    moved into the state spec, which would make ``check_env_specs`` expect it at reset); with
    ``skill_key == action_key`` the skill index replaces the base action instead. The spec never changes shape
    when skills are added or retired, only its mask (refreshed at every reset; call :meth:`update_mask` after
    changing the library between resets). A :class:`~torchrl.envs.SerialEnv` or
    :class:`~torchrl.envs.ParallelEnv` of transformed envs rebuilds its specs from the workers' metadata without
    the mask: append torchrl's :class:`~torchrl.envs.transforms.ActionMask` to it so that random actions respect
    the active skills. An inactive skill index raises a ``ValueError`` at ``step``. Workers of a ``ParallelEnv``
    hold copies of the library: call ``library.share_memory()`` before creating it, and the library's in-place
    updates (adding, retiring, pruning) reach the workers.

    **Step.** One step executes the chosen skill's primitive actions in the parent env, one base step each, as
    :class:`~torchrl.envs.transforms.FrameSkipTransform` repeats an action, and stops early on done. In a batch,
    each env runs its own skill's length (shorter or finished envs are masked with torchrl's ``"_step"``
    partial steps; a custom batch-locked env must honour that entry, as for
    :class:`~torchrl.envs.transforms.MultiAction`). The returned observation and done state are those after the
    last executed primitive step; the reward is the **undiscounted sum** of the primitive rewards, as in
    ``FrameSkipTransform``. The number of executed primitive steps is written to ``length_key`` so that a
    planner can discount a skill by ``gamma ** skill_length``.

    **Primitive transitions.** ``primitives_key`` holds a ``(*batch, max_length)`` sub-tensordict of the
    executed primitives: their ids in the library (``"skill"``, ``-1`` past the skill's end), their actions,
    their rewards, a ``valid`` mask (the first ``skill_length`` entries) and, with ``record_observations=True``,
    the observations after each primitive step. Stored in a replay buffer they give the real primitive
    transitions the world model and TD-MPC2's losses train on
    (:func:`~torchrl_sileo.skills.primitive_transitions` unrolls them, each labelled with the primitive it
    executed). Like every observation, torchrl's ``step_mdp`` copies the record of a step to the root of the
    next one, where nothing reads it: pass :meth:`drop_root_record` as a collector's ``postproc`` (or apply it to
    a rollout) so that a replay buffer stores it once, under ``"next"``.

    Place this transform before transforms that act on the base action (e.g. action scaling): the primitive
    steps of a composite go through the transforms in front of it (its parent) but not through those after it.

    Args:
        library: the :class:`SkillLibrary` whose skills are executed (shared, not copied; part of the
            transform's ``state_dict``).

    Keyword Args:
        action_key: the base env's (continuous) action. Defaults to ``"action"``.
        skill_key: where the agent writes the skill index. Defaults to ``"skill"``.
        mask_key: the observation holding the active-skill mask. Defaults to ``"skill_mask"``.
        length_key: the observation holding the number of executed primitive steps. Defaults to
            ``"skill_length"``.
        primitives_key: the observation holding the primitive transitions. Defaults to ``"primitives"``.
        record_observations: also stack the observations after each primitive step. Defaults to ``True``.
        pruning: the :class:`~torchrl_sileo.skills.pruning.PruningConfig` used by :meth:`prune`.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv, check_env_specs
        >>> from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv
        >>> lib = SkillLibrary(7, max_skills=8, max_length=3)
        >>> a = lib.add_primitive(torch.full((7,), 0.5), step=0)
        >>> b = lib.add_primitive(torch.full((7,), -0.5), step=0)
        >>> ab = lib.add_composite(a, b, step=0)
        >>> env = TransformedEnv(ContinuousActionVecMockEnv(), SkillPruner(lib))
        >>> check_env_specs(env)
        >>> td = env.reset()
        >>> td["skill"] = torch.tensor(ab)
        >>> out = env.step(td)["next"]
        >>> out["skill_length"], out["primitives", "action"][:, 0], out["primitives", "skill"]
        (tensor([2]), tensor([ 0.5000, -0.5000,  0.0000]), tensor([ 0,  1, -1]))
    """

    def __init__(
        self,
        library: SkillLibrary,
        *,
        action_key: NestedKey = "action",
        skill_key: NestedKey = "skill",
        mask_key: NestedKey = "skill_mask",
        length_key: NestedKey = "skill_length",
        primitives_key: NestedKey = "primitives",
        record_observations: bool = True,
        pruning: PruningConfig | None = None,
    ):
        if not isinstance(library, SkillLibrary):
            raise ValueError(f"library must be a SkillLibrary, got {type(library).__name__}.")
        super().__init__(
            in_keys=[], out_keys=[mask_key, length_key], in_keys_inv=[action_key], out_keys_inv=[skill_key]
        )
        self.library = library
        self.action_key = action_key
        self.skill_key = skill_key
        self.mask_key = mask_key
        self.length_key = length_key
        self.primitives_key = primitives_key
        self.record_observations = record_observations
        self.pruning = PruningConfig() if pruning is None else pruning
        self._plan: tuple[torch.Tensor, torch.Tensor, torch.Tensor, int] | None = None
        self._observation_keys: list[NestedKey] = []
        self._reward_key: NestedKey = "reward"
        # the inverse pass's input keys that the base env does not read: the skill (unless the action replaces it)
        # and the record carried over from the previous step
        self._dropped = [primitives_key] if skill_key == action_key else [skill_key, primitives_key]
        self._cache: dict[Any, torch.Tensor] = {}  # constants of the step: positions, padding

    # ----------------------------------------------------------------- specs
    def transform_input_spec(self, input_spec: Composite) -> Composite:
        action_spec = input_spec["full_action_spec"]
        if self.action_key not in action_spec.keys(True, True):
            raise ValueError(
                f"action_key={self.action_key!r} is not in the env's action spec keys "
                f"{list(action_spec.keys(True, True))}."
            )
        base = action_spec[self.action_key]
        batch = input_spec.shape
        if base.shape[len(batch) :] != (self.library.action_dim,):
            raise ValueError(
                f"the env's action at {self.action_key!r} has shape {tuple(base.shape[len(batch) :])} per env but "
                f"the library's action_dim is {self.library.action_dim}."
            )
        mask = self.library.active.to(base.device).expand(*batch, self.library.max_skills).clone()
        skill_spec = _SkillCategorical(self.library.max_skills, shape=batch, device=base.device, mask=mask)
        if self.skill_key != self.action_key:
            del action_spec[self.action_key]
        action_spec[self.skill_key] = skill_spec
        input_spec["full_action_spec"] = action_spec
        return input_spec

    def transform_output_spec(self, output_spec: Composite) -> Composite:
        obs_spec = output_spec["full_observation_spec"]
        batch = output_spec.shape
        device = output_spec.device
        n, length = self.library.max_skills, self.library.max_length
        stack_shape = (*batch, length)
        reward_spec = output_spec["full_reward_spec"]
        reward_keys = list(reward_spec.keys(True, True))
        if len(reward_keys) != 1:
            raise ValueError(f"SkillPruner needs an env with a single reward key, got {reward_keys}.")
        self._reward_key = reward_keys[0]
        reward = reward_spec[self._reward_key]
        primitives = Composite(
            skill=Unbounded(shape=stack_shape, dtype=torch.long),
            action=Unbounded(
                shape=(*stack_shape, self.library.action_dim), dtype=self.library.primitive_action.dtype
            ),
            reward=Unbounded(shape=(*stack_shape, *reward.shape[len(batch) :]), dtype=reward.dtype),
            valid=Categorical(2, shape=stack_shape, dtype=torch.bool),
            shape=stack_shape,
            device=device,
            step_mdp_static=True,  # step_mdp carries the record over as one entry, without walking its leaves
        )
        if self.record_observations:
            self._observation_keys = [
                k for k in obs_spec.keys(True, True) if k not in (self.mask_key, self.length_key)
            ]
            for key in self._observation_keys:
                leaf = obs_spec[key]
                primitives[key] = (
                    leaf.unsqueeze(len(batch)).expand(*stack_shape, *leaf.shape[len(batch) :]).clone()
                )
        obs_spec[self.mask_key] = Binary(n=n, shape=(*batch, n), dtype=torch.bool, device=device)
        obs_spec[self.length_key] = Unbounded(shape=(*batch, 1), dtype=torch.long, device=device)
        obs_spec[self.primitives_key] = primitives
        output_spec["full_observation_spec"] = obs_spec
        return output_spec

    def update_mask(self) -> None:
        """Copies the library's active skills into the mask of the container's action spec."""
        container = self.container
        if container is None:
            return
        spec = container.full_action_spec[self.skill_key]
        spec.update_mask(self.library.active.to(spec.device).expand(spec.shape + (self.library.max_skills,)))

    # ------------------------------------------------------------ execution
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("SkillPruner executes skills in an env: append it to a TransformedEnv.")

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.parent is None:
            raise RuntimeError("SkillPruner executes skills in an env: append it to a TransformedEnv.")
        skill = tensordict.get(self.skill_key, None)
        if skill is None:
            raise ValueError(
                f"SkillPruner reads the skill index at skill_key={self.skill_key!r}, but the input has no such "
                f"key (its keys: {sorted(k for k in tensordict.keys() if k != 'next')}); write the skill there, "
                "or set skill_key to the key your policy writes."
            )
        if skill.is_floating_point() or skill.dtype == torch.bool:
            raise ValueError(
                f"the skill at {self.skill_key!r} must be an integer index, got dtype {skill.dtype}."
            )
        library = self.library
        skill = skill.long()
        # the check and the longest skill from host lists, not a few small tensor operations (on a GPU, three
        # small copies); the library names the bad ids
        ids, active, lengths = skill.reshape(-1).tolist(), library.active.tolist(), library.length.tolist()
        if not all(0 <= i < library.max_skills and active[i] for i in ids):
            library.check_ids(skill, repr(self.skill_key))
        steps = max((lengths[i] for i in ids), default=1)
        sequence = library.sequence[skill]
        # a primitive is its own first step
        action = library.primitive_action[skill if steps == 1 else sequence[..., 0]]
        # a plain attribute, past nn.Module.__setattr__ (this runs at every step)
        self.__dict__["_plan"] = (skill, sequence, action, steps)
        # torchrl's inverse pass hands over a shallow copy, and this one leaves out what the base env needs not:
        # the skill and the previous step's record (the other transforms' inverse passes would copy it again)
        return tensordict.exclude(*self._dropped).set(self.action_key, action)

    def _any_done(self, next_td: TensorDictBase, batch: torch.Size) -> torch.Tensor:
        done = None
        for key in self.parent.done_keys:
            value = next_td.get(key).reshape(*batch, -1).any(-1)
            done = value if done is None else done | value
        return done

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        plan = self._plan
        if plan is None:
            raise RuntimeError("SkillPruner._step called without the inverse pass that expands the skill.")
        self.__dict__["_plan"] = None
        skill, sequence, first_action, steps = plan
        batch = next_tensordict.batch_size
        reward_key = self._reward_key
        keys = self._observation_keys
        actions, rewards = [first_action], [next_tensordict.get(reward_key)]
        observations = [[next_tensordict.get(key) for key in keys]]
        current = next_tensordict
        if steps > 1:  # composites: the further primitive steps, each env its own length
            library, parent = self.library, self.parent
            lengths = library.length[skill]
            done = self._any_done(next_tensordict, batch)
            executed = torch.ones(batch, dtype=torch.long, device=lengths.device)
            total = rewards[0].clone()
            root = tensordict.exclude("next")
            for j in range(1, steps):
                active = (lengths > j) & ~done
                if not bool(active.any()):
                    break
                inputs = root.clone(False).update(current.exclude(reward_key))
                _, action = library.primitive_at(skill, j)
                actions.append(action * _expand_like(active, action))
                inputs.set(self.action_key, action)
                if batch:
                    inputs.set("_step", active)
                stepped = parent._step(inputs)
                current = _merge(active, current, stepped) if batch else current.update(stepped)
                reward = stepped.get(reward_key)
                reward = torch.where(_expand_like(active, reward), reward, torch.zeros_like(reward))
                total = total + reward
                rewards.append(reward)
                observations.append([current.get(key) for key in keys])
                executed = executed + active.long()
                done = done | (active & self._any_done(stepped, batch))
            current.set(reward_key, total)
            length = executed.unsqueeze(-1)
            valid = self._positions(length.device) < length
            ids = torch.where(valid, sequence, -1)  # -1 past the primitives executed
        else:  # primitive skills, one step each: the sequences are the ids executed
            length = torch.ones(*batch, 1, dtype=torch.long, device=sequence.device)
            valid = sequence >= 0
            ids = sequence
        current.set(self.length_key, length)
        current.set(self.primitives_key, self._record(ids, valid, actions, rewards, observations))
        return self._write_mask(current)

    def _record(
        self,
        ids: torch.Tensor,
        valid: torch.Tensor,
        actions: list[torch.Tensor],
        rewards: list[torch.Tensor],
        observations: list[list[torch.Tensor]],
    ) -> TensorDictBase:
        """The ``(*batch, max_length)`` record of the executed primitives (``ids``, ``-1`` past the ``valid``
        entries) from the actions, rewards and observations of each executed step, zero padded."""
        dim, pad = valid.ndim - 1, valid.shape[-1] - len(actions)

        def padded(values: list[torch.Tensor]) -> torch.Tensor:
            return torch.stack(values + [self._zeros(values[0])] * pad, dim)

        source = {"skill": ids, "action": padded(actions), "reward": padded(rewards), "valid": valid}
        for i, key in enumerate(self._observation_keys):
            source[key] = padded([step[i] for step in observations])
        return TensorDict(source, batch_size=valid.shape, device=valid.device)

    def _positions(self, device: torch.device) -> torch.Tensor:
        """``arange(max_length)`` on ``device``, made once."""
        positions = self._cache.get(device)
        if positions is None:
            positions = self._cache[device] = torch.arange(self.library.max_length, device=device)
        return positions

    def _zeros(self, like: torch.Tensor) -> torch.Tensor:
        """Zeros shaped as ``like`` (the padding of the record past the executed steps), made once per shape."""
        key = (like.shape, like.dtype, like.device)
        zeros = self._cache.get(key)
        if zeros is None:
            zeros = self._cache[key] = torch.zeros_like(like)
        return zeros

    def drop_root_record(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``tensordict`` without the root copy of the primitive record that ``step_mdp`` carried over from the
        previous step (the record stays under ``("next", primitives_key)``): a collector's ``postproc``.

        Examples:
            >>> import torch
            >>> from torchrl.envs import TransformedEnv
            >>> from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv
            >>> lib = SkillLibrary(7, max_skills=2)
            >>> _ = lib.add_primitive(torch.zeros(7), step=0)
            >>> pruner = SkillPruner(lib)
            >>> rollout = pruner.drop_root_record(TransformedEnv(ContinuousActionVecMockEnv(), pruner).rollout(3))
            >>> "primitives" in rollout.keys(), ("next", "primitives") in rollout.keys(True)
            (False, True)
        """
        return tensordict.exclude(self.primitives_key)

    def _write_mask(self, tensordict: TensorDictBase) -> TensorDictBase:
        active, device = self.library.active, tensordict.device
        # a copy; clone and expand cost a fraction of repeat and of a move to the same device
        mask = (active.expand(*tensordict.batch_size, -1) if tensordict.batch_size else active).clone()
        return tensordict.set(
            self.mask_key, mask if device is None or mask.device == device else mask.to(device)
        )

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self.__dict__["_plan"] = None
        self.update_mask()
        batch = tensordict_reset.batch_size
        tensordict_reset.set(
            self.length_key, torch.zeros(*batch, 1, dtype=torch.long, device=tensordict_reset.device)
        )
        spec = self.container.full_observation_spec[self.primitives_key]
        tensordict_reset.set(self.primitives_key, spec.zero().to(tensordict_reset.device))
        return self._write_mask(tensordict_reset)

    # --------------------------------------------------------------- pruning
    def prune(self, data: Any, **kwargs: Any) -> PruningSummary:
        """Runs :func:`~torchrl_sileo.skills.pruning.prune_skills` on this transform's library with its
        ``pruning`` config (keyword arguments are forwarded: ``world_model``, ``policy``, ``value``, ``step``,
        ``protected``, keys, ``generator``), then refreshes the action mask."""
        summary = prune_skills(self.library, data, config=kwargs.pop("config", self.pruning), **kwargs)
        self.update_mask()
        return summary

    # -------------------------------------------------------- reverse map
    def nearest_skill(self, action: torch.Tensor) -> torch.Tensor:
        """Maps continuous actions ``(..., action_dim)`` to their nearest active primitive skill ``(...)``."""
        return self.library.nearest_primitive(action)
