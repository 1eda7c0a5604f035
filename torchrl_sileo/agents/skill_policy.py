"""The SILEO agent's collector policy: skills planned with rotations, executed one primitive step at a time."""

from __future__ import annotations

import time

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Unbounded
from torchrl.envs.transforms import Compose, TensorDictPrimer

from torchrl_sileo.planners import DiscreteMPPIPlanner
from torchrl_sileo.skills.library import SkillLibrary

__all__ = ["SkillPolicy"]


class SkillPolicy(TensorDictModuleBase):
    """Acts with TD-MPC2's continuous planner until skills exist, then with skills (SILEO, section 4).

    Once :attr:`skills_enabled` is set, every environment whose current skill has finished (or that was just
    reset) asks the :class:`~torchrl_sileo.DiscreteMPPIPlanner` for a new skill; the skill's primitive actions
    are then emitted one per environment step, so the env, the collector and the replay buffer keep TD-MPC2's
    primitive transitions and a composite of duration ``L`` spans ``L`` steps. The environments flagged in
    ``continuous_envs`` (the paper's "boosted" agent) keep planning with TD-MPC2's continuous planner; their
    actions are recast to the nearest primitive skill for the rotation updates. While no skill is usable (no
    rotation is unique yet) every environment acts that way.

    Each step writes ``skill_key`` (the skill being executed, ``-1`` before skills exist),
    ``primitive_key`` (the primitive skill executed at this step, ``-1`` likewise) and ``start_key`` (whether
    the skill started at this step), and carries the execution state (current skill, position in it) through
    private ``("next", ...)`` keys; :meth:`make_tensordict_primer` gives the primer of all of them.

    Args:
        continuous_planner: TD-MPC2's planner (a :class:`~torchrl.modules.TdMpc2Planner`).
        skill_planner: the :class:`~torchrl_sileo.DiscreteMPPIPlanner` over the library's skills.
        library: the :class:`~torchrl_sileo.skills.SkillLibrary` whose skills are executed.

    Keyword Args:
        continuous_envs: boolean ``(num_envs,)`` mask of the environments that keep the continuous planner.
        action_key, skill_key, primitive_key, is_init_key: the keys read and written.
    """

    def __init__(
        self,
        continuous_planner: TensorDictModuleBase,
        skill_planner: DiscreteMPPIPlanner,
        library: SkillLibrary,
        *,
        continuous_envs: torch.Tensor | None = None,
        action_key: NestedKey = "action",
        skill_key: NestedKey = "skill",
        primitive_key: NestedKey = "primitive",
        start_key: NestedKey = "skill_start",
        is_init_key: NestedKey = "is_init",
    ) -> None:
        super().__init__()
        self.continuous_planner = continuous_planner
        self.skill_planner = skill_planner
        self.library = library
        self.register_buffer(
            "continuous_envs",
            torch.zeros(1, dtype=torch.bool) if continuous_envs is None else continuous_envs.to(torch.bool),
        )
        self.register_buffer("skills_enabled", torch.zeros((), dtype=torch.bool))
        self.action_key = action_key
        self.skill_key = skill_key
        self.primitive_key = primitive_key
        self.start_key = start_key
        self.is_init_key = is_init_key
        self.current_key = "_sileo_current_skill"
        self.position_key = "_sileo_skill_position"
        self.planning_time = 0.0
        self.plans = 0
        self.in_keys = [*continuous_planner.in_keys, self.current_key, self.position_key]
        self.out_keys = [action_key, skill_key, primitive_key, start_key]

    def make_tensordict_primer(self) -> Compose:
        """Primers of both planners' warm starts, of the execution state and of the skill outputs (``-1``)."""
        state = {
            key: Unbounded(shape=(1,), dtype=torch.long) for key in (self.current_key, self.position_key)
        }
        outputs = {key: Unbounded(shape=(), dtype=torch.long) for key in (self.skill_key, self.primitive_key)}
        started = {self.start_key: Unbounded(shape=(), dtype=torch.bool)}
        return Compose(
            self.continuous_planner.make_tensordict_primer(),
            self.skill_planner.make_tensordict_primer(),
            TensorDictPrimer({**state, **outputs}, default_value=-1, expand_specs=True),
            TensorDictPrimer(started, default_value=0, expand_specs=True),
        )

    def _pass_through(self, td: TensorDictBase, keys: list[NestedKey]) -> None:
        for key in keys:
            if ("next", key) not in td.keys(True):
                td.set(("next", key), td.get(key))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        squeeze = tensordict.batch_dims == 0
        td = tensordict.unsqueeze(0) if squeeze else tensordict
        td = td.reshape(-1)
        num = td.shape[0]
        planner_state = [self.continuous_planner.prev_mean_key, self.skill_planner.prev_logits_key]
        if not bool(self.skills_enabled):
            self.continuous_planner(td)
            minus_one = torch.full((num,), -1, dtype=torch.long, device=td.device)
            td.set(self.skill_key, minus_one)
            td.set(self.primitive_key, minus_one.clone())
            td.set(self.start_key, torch.zeros(num, dtype=torch.bool, device=td.device))
            td.set(("next", self.current_key), minus_one[:, None].clone())
            td.set(("next", self.position_key), torch.zeros_like(minus_one[:, None]))
            self._pass_through(td, planner_state)
        else:
            self._act_with_skills(td, num)
        out = td.reshape(tensordict.batch_size if not squeeze else (1,))
        out = out.squeeze(0) if squeeze else out
        if out is not tensordict:
            tensordict.update(out)
        return tensordict

    def _act_with_skills(self, td: TensorDictBase, num: int) -> None:
        lib = self.library
        device = td.device
        continuous = self.continuous_envs.to(device)
        continuous = (
            continuous if continuous.numel() == num else torch.zeros(num, dtype=torch.bool, device=device)
        )
        if not bool(self.skill_planner.world_model.usable_mask.any()):
            # no skill has a unique rotation yet: keep acting with the continuous planner until one has
            continuous = torch.ones(num, dtype=torch.bool, device=device)
        current = td.get(self.current_key).reshape(num).clone()
        position = td.get(self.position_key).reshape(num).clone()
        is_init = td.get(self.is_init_key).reshape(num).to(torch.bool)
        safe = current.clamp_min(0)
        running = (current >= 0) & lib.active[safe] & (position < lib.length[safe]) & ~is_init
        need = ~running & ~continuous
        next_logits = td.get(self.skill_planner.prev_logits_key).clone()
        next_mean = td.get(self.continuous_planner.prev_mean_key).clone()
        if bool(need.any()):
            tic = time.perf_counter()
            sub = td[need]
            self.skill_planner(sub)
            current[need] = sub.get(self.skill_key).reshape(-1)
            position[need] = 0
            next_logits[need] = sub.get(("next", self.skill_planner.prev_logits_key))
            self.planning_time += time.perf_counter() - tic
            self.plans += 1
        safe = current.clamp_min(0)
        primitive = lib.sequence[safe, position.clamp(0, lib.max_length - 1)].clamp_min(0)
        action = lib.primitive_action[primitive].to(device)
        if bool(continuous.any()):
            sub = td[continuous]
            self.continuous_planner(sub)
            action[continuous] = sub.get(self.action_key)
            primitive[continuous] = lib.nearest_primitive(sub.get(self.action_key))
            current[continuous] = primitive[continuous]
            position[continuous] = 0
            next_mean[continuous] = sub.get(("next", self.continuous_planner.prev_mean_key))
        td.set(self.action_key, action)
        td.set(self.skill_key, current)
        td.set(self.primitive_key, primitive)
        td.set(self.start_key, need | continuous)
        td.set(("next", self.current_key), current[:, None])
        td.set(("next", self.position_key), (position + 1)[:, None])
        td.set(("next", self.skill_planner.prev_logits_key), next_logits)
        td.set(("next", self.continuous_planner.prev_mean_key), next_mean)
