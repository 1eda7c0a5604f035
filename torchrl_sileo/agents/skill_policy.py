"""The SILEO agent's collector policy: skills planned with rotations, executed one primitive step at a time."""

from __future__ import annotations

import dataclasses
import time

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Unbounded
from torchrl.envs.transforms import Compose, TensorDictPrimer

from torchrl_sileo._keys import AcceptsKeys
from torchrl_sileo.planners import DiscreteMPPIPlanner
from torchrl_sileo.skills.library import SkillLibrary

__all__ = ["SkillPolicy"]


class SkillPolicy(AcceptsKeys, TensorDictModuleBase):
    """Acts with TD-MPC2's continuous planner until skills exist, then with skills (SILEO, section 4).

    Once ``skills_enabled`` is set, every environment whose current skill has finished (or that was just
    reset) asks the :class:`~torchrl_sileo.DiscreteMPPIPlanner` for a new skill; the skill's primitive actions
    are then emitted one per environment step (:meth:`SkillLibrary.primitive_at`), so the env, the collector
    and the replay buffer keep TD-MPC2's primitive transitions and a composite of duration ``L`` spans ``L``
    steps. The environments flagged in ``continuous_envs`` (the paper's "boosted" agent) keep planning with
    TD-MPC2's continuous planner; their actions are recast to the nearest primitive skill for the rotation
    updates. While no skill is usable (no rotation is unique yet) every environment acts that way.

    Each step writes the ``skill`` being executed (``-1`` before skills exist), the ``primitive`` executed at
    this step (``-1`` likewise), ``start`` (whether the skill started at this step) and ``continuous`` (whether
    TD-MPC2's continuous planner chose the action, its ``primitive`` then being the nearest one), and carries the
    execution state (current skill, position in it) through private ``("next", ...)`` keys;
    :meth:`make_tensordict_primer` gives the primer of all of them. Keys are renamed with :meth:`set_keys`.

    Args:
        continuous_planner: TD-MPC2's planner (a :class:`~torchrl.modules.TdMpc2Planner`).
        skill_planner: the :class:`~torchrl_sileo.DiscreteMPPIPlanner` over the library's skills.
        library: the :class:`~torchrl_sileo.skills.SkillLibrary` whose skills are executed.

    Keyword Args:
        continuous_envs: boolean ``(num_envs,)`` mask of the environments that keep the continuous planner.
        encoder: optional TensorDict module run (without gradient) on the environments about to plan a skill,
            before the skill planner: TD-MPC2's encoder when the skills' dynamics acts on its latent (it writes
            the latent the planner reads). Defaults to ``None``.
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        action: NestedKey = "action"
        skill: NestedKey = "skill"
        primitive: NestedKey = "primitive"
        start: NestedKey = "skill_start"
        continuous: NestedKey = "continuous"
        is_init: NestedKey = "is_init"
        current: NestedKey = "_sileo_current_skill"
        position: NestedKey = "_sileo_skill_position"

    skills_enabled: torch.Tensor
    continuous_envs: torch.Tensor
    planning_time: torch.Tensor
    plans: torch.Tensor

    def __init__(
        self,
        continuous_planner: TensorDictModuleBase,
        skill_planner: DiscreteMPPIPlanner,
        library: SkillLibrary,
        *,
        continuous_envs: torch.Tensor | None = None,
        encoder: TensorDictModuleBase | None = None,
    ) -> None:
        super().__init__()
        self.continuous_planner = continuous_planner
        self.encoder = encoder
        self.skill_planner = skill_planner
        self.library = library
        envs = torch.zeros(1, dtype=torch.bool) if continuous_envs is None else continuous_envs.to(torch.bool)
        self.register_buffer("continuous_envs", envs)
        self.register_buffer("skills_enabled", torch.zeros((), dtype=torch.bool))
        self.register_buffer(
            "planning_time", torch.zeros((), dtype=torch.float64)
        )  # seconds spent planning skills
        self.register_buffer("plans", torch.zeros((), dtype=torch.long))
        self._init_keys()

    def _keys_changed(self) -> None:
        keys = self.tensor_keys
        self.in_keys = [*self.continuous_planner.in_keys, keys.current, keys.position]
        self.out_keys = [keys.action, keys.skill, keys.primitive, keys.start, keys.continuous]

    def own_state_dict(self) -> dict[str, torch.Tensor]:
        """The policy's own state (no planner networks: the agent stores those once)."""
        return {name: buffer.clone() for name, buffer in self.named_buffers(recurse=False)}

    def load_own_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`own_state_dict`."""
        for name, buffer in self.named_buffers(recurse=False):
            buffer.copy_(state[name])

    def make_tensordict_primer(self) -> Compose:
        """Primers of both planners' warm starts, of the execution state and of the skill outputs (``-1``)."""
        keys = self.tensor_keys
        state = {key: Unbounded(shape=(1,), dtype=torch.long) for key in (keys.current, keys.position)}
        outputs = {key: Unbounded(shape=(), dtype=torch.long) for key in (keys.skill, keys.primitive)}
        return Compose(
            self.continuous_planner.make_tensordict_primer(),
            self.skill_planner.make_tensordict_primer(),
            TensorDictPrimer({**state, **outputs}, default_value=-1, expand_specs=True),
            TensorDictPrimer(
                {keys.start: Unbounded(shape=(), dtype=torch.bool)}, default_value=0, expand_specs=True
            ),
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        squeeze = tensordict.batch_dims == 0
        td = (tensordict.unsqueeze(0) if squeeze else tensordict).reshape(-1)
        if bool(self.skills_enabled):
            self._act_with_skills(td)
        else:
            self._act_continuously(td)
        out = td.reshape(tensordict.batch_size if not squeeze else (1,))
        out = out.squeeze(0) if squeeze else out
        if out is not tensordict:
            tensordict.update(out)
        return tensordict

    def _act_continuously(self, td: TensorDictBase) -> None:
        keys, num = self.tensor_keys, td.shape[0]
        self.continuous_planner(td)
        minus_one = torch.full((num,), -1, dtype=torch.long, device=td.device)
        td.set(keys.skill, minus_one)
        td.set(keys.primitive, minus_one.clone())
        td.set(keys.start, torch.zeros(num, dtype=torch.bool, device=td.device))
        td.set(keys.continuous, torch.ones(num, dtype=torch.bool, device=td.device))
        td.set(("next", keys.current), minus_one[:, None].clone())
        td.set(("next", keys.position), torch.zeros_like(minus_one[:, None]))
        for key in (self.continuous_planner.prev_mean_key, self.skill_planner.tensor_keys.prev_logits):
            if ("next", key) not in td.keys(True):
                td.set(("next", key), td.get(key))

    def _act_with_skills(self, td: TensorDictBase) -> None:
        keys, lib, num, device = self.tensor_keys, self.library, td.shape[0], td.device
        logits_key, mean_key = (
            self.skill_planner.tensor_keys.prev_logits,
            self.continuous_planner.prev_mean_key,
        )
        continuous = self.continuous_envs.to(device)
        if continuous.numel() != num:
            continuous = torch.zeros(num, dtype=torch.bool, device=device)
        if not bool(self.skill_planner.dynamics.usable_mask.any()):
            # no skill has a unique rotation yet: keep acting with the continuous planner until one has
            continuous = torch.ones(num, dtype=torch.bool, device=device)
        current = td.get(keys.current).reshape(num).clone()
        position = td.get(keys.position).reshape(num).clone()
        is_init = td.get(keys.is_init).reshape(num).to(torch.bool)
        running = (current >= 0) & lib.active[current.clamp_min(0)] & ~is_init
        running &= lib.primitive_at(current.clamp_min(0), position)[0] >= 0
        need = ~running & ~continuous
        next_logits, next_mean = td.get(logits_key).clone(), td.get(mean_key).clone()
        if bool(need.any()):
            tic = time.perf_counter()
            sub = td[need]
            if self.encoder is not None:
                with torch.no_grad():
                    self.encoder(sub)
            self.skill_planner(sub)
            current[need] = sub.get(self.skill_planner.tensor_keys.skill).reshape(-1)
            position[need] = 0
            next_logits[need] = sub.get(("next", logits_key))
            self.planning_time += time.perf_counter() - tic
            self.plans += 1
        primitive, action = lib.primitive_at(current.clamp_min(0), position)
        primitive, action = primitive.clamp_min(0), action.to(device)
        if bool(continuous.any()):
            sub = td[continuous]
            self.continuous_planner(sub)
            action[continuous] = sub.get(keys.action)
            primitive[continuous] = lib.nearest_primitive(sub.get(keys.action))
            current[continuous] = primitive[continuous]
            position[continuous] = 0
            next_mean[continuous] = sub.get(("next", mean_key))
        td.set(keys.action, action)
        td.set(keys.skill, current)
        td.set(keys.primitive, primitive)
        td.set(keys.start, need | continuous)
        td.set(keys.continuous, continuous)
        td.set(("next", keys.current), current[:, None])
        td.set(("next", keys.position), (position + 1)[:, None])
        td.set(("next", logits_key), next_logits)
        td.set(("next", mean_key), next_mean)
