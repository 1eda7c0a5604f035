"""TD-MPC2's reward head and Q ensemble as the reward and terminal value of skills (SILEO, section 4).

The :class:`~torchrl_sileo.DiscreteMPPIPlanner` imagines skills with the rotation dynamics in observation
space; these modules encode the imagined observations with TD-MPC2's encoder and score them with its heads.
"""

from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import TdMpc2QEnsemble
from torchrl.modules.models.tdmpc2 import symlog_two_hot_decode

from torchrl_sileo._keys import AcceptsKeys
from torchrl_sileo._validation import check_probability
from torchrl_sileo.skills.library import SkillLibrary

__all__ = ["SkillReward", "SkillValue"]


def _encode(world_model: TensorDictModuleBase, observation: torch.Tensor) -> torch.Tensor:
    td = TensorDict({world_model.encoder.in_keys[0]: observation}, batch_size=observation.shape[:-1])
    return world_model.encoder(td).get(world_model.encoder.out_keys[0])


class SkillReward(AcceptsKeys, TensorDictModuleBase):
    """Reward of a skill from TD-MPC2's reward head, scored at every primitive step (SILEO, section 3.2).

    For a skill of duration ``L`` executing primitives ``a_1 .. a_L`` from observation ``x_0``:
    ``r = sum_{j<L} gamma^j R(enc(x_j), a_{j+1})``, where ``x_1 .. x_{L-1}`` are the observations the dynamics
    predicts after each primitive step (its ``trajectory``: the rotations make each of them one mat-vec away,
    ``R_a1 x_0``, ``R_a2 R_a1 x_0``, ...). A primitive gets exactly TD-MPC2's ``R(enc(x), a)``, and a composite
    the discounted sum of its own steps, so that skills of different lengths are scored consistently (the paper's
    "consistent reward estimation across different depths of prediction"). Without a trajectory in the input
    (a primitive-only library) only ``x_0`` is encoded.

    Args:
        world_model: TD-MPC2's world model (``encoder`` and ``reward_head``).
        library: the :class:`~torchrl_sileo.skills.SkillLibrary` giving each skill's primitive actions.
        q_ensemble: gives the two-hot support (``num_bins``, ``vmin``, ``vmax``).

    Keyword Args:
        discount: the per-primitive-step discount.

    Keys (``set_keys``): ``observation``, ``skill``, ``trajectory`` (read; the dynamics' trajectory key, default
    ``("next", "skill_trajectory")``) and ``reward`` (written).
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        observation: NestedKey = "observation"
        skill: NestedKey = "skill"
        trajectory: NestedKey = ("next", "skill_trajectory")
        reward: NestedKey = ("next", "reward")

    def __init__(
        self,
        world_model: TensorDictModuleBase,
        library: SkillLibrary,
        q_ensemble: TdMpc2QEnsemble,
        *,
        discount: float = 0.99,
    ) -> None:
        super().__init__()
        self.discount = check_probability("discount", discount, allow_zero=False)
        self.world_model = world_model
        self.library = library
        self.support = (q_ensemble.vmin, q_ensemble.vmax, q_ensemble.num_bins)
        self._init_keys()

    def _keys_changed(self) -> None:
        keys = self.tensor_keys
        self.in_keys = [keys.observation, keys.skill, keys.trajectory]
        self.out_keys = [keys.reward]

    def _reward(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        head = self.world_model.reward_head
        td = TensorDict({head.in_keys[0]: latent, head.in_keys[1]: action}, batch_size=latent.shape[:-1])
        return symlog_two_hot_decode(head(td).get(head.out_keys[0]), *self.support)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        skill = tensordict.get(keys.skill).long()
        observation = tensordict.get(keys.observation)
        trajectory = tensordict.get(keys.trajectory, None)
        steps = 1 if trajectory is None else trajectory.shape[-2]
        # x_0, then the observations after each primitive step but the last: (steps, ..., d)
        states = [observation] + (
            [] if trajectory is None else list(trajectory[..., : steps - 1, :].unbind(-2))
        )
        actions = torch.stack([self.library.primitive_at(skill, j)[1] for j in range(steps)])
        inside = torch.stack([self.library.primitive_at(skill, j)[0] >= 0 for j in range(steps)])
        rewards = self._reward(_encode(self.world_model, torch.stack(states)), actions.to(observation))
        discount = self.discount ** torch.arange(steps, dtype=observation.dtype, device=observation.device)
        weight = inside.to(observation.dtype) * discount.reshape(steps, *([1] * skill.ndim))
        tensordict.set(keys.reward, (weight.unsqueeze(-1) * rewards).sum(0))
        return tensordict


class SkillValue(AcceptsKeys, TensorDictModuleBase):
    """Terminal value of an imagined observation: TD-MPC2's ``Q(z, pi(z))``, averaged over two random heads.

    Args:
        world_model: TD-MPC2's world model (its ``encoder``).
        policy_prior: TD-MPC2's policy prior (its mean action is used).
        q_ensemble: TD-MPC2's Q ensemble.

    Keys (``set_keys``): ``observation`` (read) and ``value`` (written, default ``"state_value"``).
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        observation: NestedKey = "observation"
        value: NestedKey = "state_value"

    def __init__(
        self,
        world_model: TensorDictModuleBase,
        policy_prior: TensorDictModuleBase,
        q_ensemble: TdMpc2QEnsemble,
    ) -> None:
        super().__init__()
        self.world_model = world_model
        self.policy_prior = policy_prior
        self.q_ensemble = q_ensemble
        self._init_keys()

    def _keys_changed(self) -> None:
        self.in_keys = [self.tensor_keys.observation]
        self.out_keys = [self.tensor_keys.value]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        z = _encode(self.world_model, tensordict.get(self.tensor_keys.observation))
        pi_td = TensorDict({self.policy_prior.in_keys[0]: z}, batch_size=z.shape[:-1])
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            action = self.policy_prior(pi_td).get("action")
        q_td = TensorDict(
            {self.q_ensemble.in_keys[0]: z, self.q_ensemble.in_keys[1]: action}, batch_size=z.shape[:-1]
        )
        self.q_ensemble.reduce(q_td, reduction="avg", source="online")
        tensordict.set(self.tensor_keys.value, q_td.get(self.q_ensemble.q_value_key))
        return tensordict
