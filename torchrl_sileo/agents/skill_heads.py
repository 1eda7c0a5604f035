"""TD-MPC2's reward head and Q ensemble as the reward and terminal value of skills (SILEO, section 4).

The :class:`~torchrl_sileo.DiscreteMPPIPlanner` imagines skills with the rotation world model in observation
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
    """Reward of a skill from TD-MPC2's reward head on encoded observations.

    For a skill ``k`` of duration ``L`` taken at observation ``x`` and ending (as the world model predicts) at
    ``x'``: ``r = R(z, a_1) + sum_{j=1}^{L-1} gamma^j R(z', a_L)`` with ``z = enc(x)``, ``z' = enc(x')``, ``a_1``
    and ``a_L`` the skill's first and last primitive actions. A primitive (``L = 1``) gets exactly TD-MPC2's
    ``R(z, a)``; the steps inside a composite, whose intermediate observations the rotation model skips, are
    scored at its end point.

    Args:
        world_model: TD-MPC2's world model (``encoder`` and ``reward_head``).
        library: the :class:`~torchrl_sileo.skills.SkillLibrary` giving each skill's primitive actions.
        q_ensemble: gives the two-hot support (``num_bins``, ``vmin``, ``vmax``).

    Keyword Args:
        discount: the per-primitive-step discount.

    Keys (``set_keys``): ``observation``, ``skill``, ``next_observation`` (read) and ``reward`` (written).
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        observation: NestedKey = "observation"
        skill: NestedKey = "skill"
        next_observation: NestedKey = ("next", "observation")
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
        self.in_keys = [keys.observation, keys.skill, keys.next_observation]
        self.out_keys = [keys.reward]

    def _reward(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        head = self.world_model.reward_head
        td = TensorDict({head.in_keys[0]: latent, head.in_keys[1]: action}, batch_size=latent.shape[:-1])
        return symlog_two_hot_decode(head(td).get(head.out_keys[0]), *self.support)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        skill = tensordict.get(keys.skill).long()
        lib = self.library
        sequence = lib.sequence[skill]
        length = lib.length[skill].clamp_min(1)
        first = lib.primitive_action[sequence[..., 0].clamp_min(0)]
        last = lib.primitive_action[sequence.gather(-1, (length - 1)[..., None]).squeeze(-1).clamp_min(0)]
        observation = tensordict.get(keys.observation)
        x = torch.stack([observation, tensordict.get(keys.next_observation)])
        z = _encode(self.world_model, x)
        rewards = self._reward(z, torch.stack([first, last]).to(z))
        # sum_{j=1}^{L-1} gamma^j = gamma (1 - gamma^(L-1)) / (1 - gamma), or L - 1 when gamma = 1
        g = self.discount
        tail = (length - 1).to(z) if g == 1 else g * (1 - g ** (length - 1).to(z)) / (1 - g)
        tensordict.set(keys.reward, rewards[0] + tail[..., None] * rewards[1])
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
