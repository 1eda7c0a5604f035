"""TD-MPC2's heads as the reward, the action value and the terminal value of skills (SILEO, section 4).

The :class:`~torchrl_sileo.DiscreteMPPIPlanner` imagines skills with the rotation dynamics in observation
space; these modules encode the imagined observations with TD-MPC2's encoder and score them with its heads.
With ``encoded=True`` the imagined states are TD-MPC2 latents already (rotations on TD-MPC2's own latent, the
SILEO agent's ``dynamics_space="latent"``): the heads read them as they are, with no encoding per imagined step.
"""

from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import TdMpc2QEnsemble
from torchrl.modules.models.tdmpc2 import _TdMpc2PolicyPrior, symlog_two_hot_decode

from torchrl_sileo._keys import AcceptsKeys
from torchrl_sileo._validation import check_probability
from torchrl_sileo.skills.library import SkillLibrary

__all__ = ["SkillActionValue", "SkillReward", "SkillValue"]


def _encode(world_model: TensorDictModuleBase, observation: torch.Tensor) -> torch.Tensor:
    encoder = world_model.encoder
    module = getattr(encoder, "module", None)
    if module is not None and len(encoder.in_keys) == 1 and len(encoder.out_keys) == 1:
        return module(observation)  # the TensorDictModule's own network, without a TensorDict per call
    td = TensorDict({encoder.in_keys[0]: observation}, batch_size=observation.shape[:-1])
    return encoder(td).get(encoder.out_keys[0])


class _Encodes:
    """The :class:`~torchrl_sileo.planners.TakesLatent` side of the heads: TD-MPC2's encoder, shared."""

    world_model: TensorDictModuleBase
    encoded: bool

    @property
    def latent_encoder(self) -> torch.nn.Module:
        """TD-MPC2's encoder (the planner hands over latents when the reward and value share it)."""
        return self.world_model.encoder

    def encode(self, observation: torch.Tensor) -> torch.Tensor:
        """TD-MPC2's latent of ``observation`` ``(..., d)``; the input itself when it is one (``encoded``)."""
        return observation if self.encoded else _encode(self.world_model, observation)


@dataclasses.dataclass
class _SkillStepKeys:
    """The keys a skill's heads read: the observation, the skill, the dynamics' trajectory and the latent."""

    observation: NestedKey = "observation"
    skill: NestedKey = "skill"
    trajectory: NestedKey = ("next", "skill_trajectory")
    latent: NestedKey = "skill_latent"


class SkillReward(_Encodes, AcceptsKeys, TensorDictModuleBase):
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
        encoded: the observations (and the trajectory) are TD-MPC2 latents already, read as they are. Defaults
            to ``False``.

    Keys (``set_keys``): ``observation``, ``skill``, ``trajectory`` (read; the dynamics' trajectory key, default
    ``("next", "skill_trajectory")``), ``latent`` (read when present: the encoding of ``observation``, which is
    then not encoded again; default ``"skill_latent"``) and ``reward`` (written).
    """

    @dataclasses.dataclass
    class _AcceptedKeys(_SkillStepKeys):
        reward: NestedKey = ("next", "reward")

    def __init__(
        self,
        world_model: TensorDictModuleBase,
        library: SkillLibrary,
        q_ensemble: TdMpc2QEnsemble,
        *,
        discount: float = 0.99,
        encoded: bool = False,
    ) -> None:
        super().__init__()
        self.discount = check_probability("discount", discount, allow_zero=False)
        self.encoded = bool(encoded)
        self.world_model = world_model
        self.library = library
        self.q_ensemble = q_ensemble
        self.support = (q_ensemble.vmin, q_ensemble.vmax, q_ensemble.num_bins)
        self._init_keys()

    def _keys_changed(self) -> None:
        keys = self.tensor_keys
        self.in_keys = [keys.observation, keys.skill, keys.trajectory]
        self.out_keys = [keys.reward]

    def reward(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """TD-MPC2's reward head at latents ``(..., L)`` and actions ``(..., A)``: the decoded reward ``(..., 1)``."""
        head = self.world_model.reward_head
        td = TensorDict({head.in_keys[0]: latent, head.in_keys[1]: action}, batch_size=latent.shape[:-1])
        return symlog_two_hot_decode(head(td).get(head.out_keys[0]), *self.support)

    def _along(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The latents ``z_0 .. z_{S-1}`` ``(S, ..., D)`` a skill's primitive steps start from, their actions
        ``(S, ..., A)`` and whether each step is inside the skill ``(S, ...)``, ``S`` the longest skill's length."""
        keys = self.tensor_keys
        skill = tensordict.get(keys.skill).long()
        observation = tensordict.get(keys.observation)
        trajectory = tensordict.get(keys.trajectory, None)
        latent = tensordict.get(keys.latent, None)
        steps = 1 if trajectory is None else trajectory.shape[-2]
        # x_0, then the observations after each primitive step but the last: (steps, ..., d)
        states = [observation] + (
            [] if trajectory is None else list(trajectory[..., : steps - 1, :].unbind(-2))
        )
        if latent is None:
            latents = self.encode(torch.stack(states))
        elif steps == 1:
            latents = latent.unsqueeze(0)
        else:
            latents = torch.cat([latent.unsqueeze(0), self.encode(torch.stack(states[1:]))])
        primitives = [self.library.primitive_at(skill, j) for j in range(steps)]
        actions = torch.stack([action for _, action in primitives]).to(observation)
        inside = torch.stack([primitive >= 0 for primitive, _ in primitives])
        return latents, actions, inside

    def _weights(self, inside: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        """``discount ** j`` at the steps ``j`` that are ``inside`` ``(S, ...)`` the skill, zero elsewhere."""
        steps = inside.shape[0]
        discount = self.discount ** torch.arange(steps, dtype=dtype, device=inside.device)
        return inside.to(dtype) * discount.reshape(steps, *([1] * (inside.ndim - 1)))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        latents, actions, inside = self._along(tensordict)
        rewards = self.reward(latents, actions)
        weight = self._weights(inside, rewards.dtype)
        tensordict.set(self.tensor_keys.reward, (weight.unsqueeze(-1) * rewards).sum(0))
        return tensordict


class SkillActionValue(SkillReward):
    """Action value of a skill from an observation: its rewards, then TD-MPC2's ``Q`` at its last primitive step.

    For a skill of duration ``L`` executing primitives ``a_1 .. a_L`` from observation ``x_0``:
    ``Q(x_0, k) = sum_{j<L-1} gamma^j R(enc(x_j), a_{j+1}) + gamma^(L-1) Q(enc(x_{L-1}), a_L)``, the states
    ``x_1 .. x_{L-1}`` predicted by the dynamics as for :class:`SkillReward`, and ``Q`` the mean of two randomly
    drawn Q-functions of the ensemble (as :class:`SkillValue`). For a primitive it is exactly TD-MPC2's
    ``Q(enc(x_0), a_1)``: no imagined state at all. With it as the value module, a
    :class:`~torchrl_sileo.DiscreteMPPIPlanner` with ``terminal="skill"`` scores the last skill of a sequence by
    its action value from the state before it, instead of its reward plus the value of the state after it: one
    rotation fewer between the real observation and the value it reads (and none at horizon 1).

    Args:
        world_model: TD-MPC2's world model (``encoder`` and ``reward_head``).
        library: the :class:`~torchrl_sileo.skills.SkillLibrary` giving each skill's primitive actions.
        q_ensemble: TD-MPC2's Q ensemble (and the two-hot support of the reward head).

    Keyword Args:
        discount: the per-primitive-step discount.
        encoded: the observations (and the trajectory) are TD-MPC2 latents already, read as they are. Defaults
            to ``False``.

    Keys (``set_keys``): ``observation``, ``skill``, ``trajectory`` and ``latent`` (read, as
    :class:`SkillReward`'s) and ``value`` (written, default ``"state_action_value"``, torchrl's name of an action
    value).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_sileo.agents.tdmpc2 import make_tdmpc2_modules
        >>> from torchrl_sileo.skills import SkillLibrary
        >>> world_model, _, q = make_tdmpc2_modules(observation_dim=4, action_dim=2, latent_dim=16,
        ...     enc_dim=16, mlp_dim=16, num_q=2)
        >>> library = SkillLibrary(2, max_skills=4)
        >>> push = library.add_primitive(torch.tensor([1.0, 0.0]), step=0)
        >>> head = SkillActionValue(world_model, library, q).eval()
        >>> td = head(TensorDict({"observation": torch.zeros(3, 4), "skill": torch.full((3,), push)}, [3]))
        >>> td["state_action_value"].shape
        torch.Size([3, 1])
    """

    @dataclasses.dataclass
    class _AcceptedKeys(_SkillStepKeys):
        value: NestedKey = "state_action_value"

    def _keys_changed(self) -> None:
        keys = self.tensor_keys
        self.in_keys = [keys.observation, keys.skill, keys.trajectory]
        self.out_keys = [keys.value]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        latents, actions, inside = self._along(tensordict)
        steps = inside.shape[0]
        last = (inside.sum(0) - 1).clamp_min(0)  # the skill's last primitive step
        index = last.unsqueeze(0).unsqueeze(-1)
        z_last = latents.gather(0, index.expand(1, *latents.shape[1:])).squeeze(0)
        a_last = actions.gather(0, index.expand(1, *actions.shape[1:])).squeeze(0)
        q = _action_value(self.q_ensemble, z_last, a_last)
        value = (self.discount ** last.to(q.dtype)).unsqueeze(-1) * q
        if steps > 1:  # the rewards of the steps before the last (never the longest skill's last row)
            position = torch.arange(steps - 1, device=last.device).reshape(steps - 1, *([1] * last.ndim))
            before_last = inside[:-1] & (position < last)
            rewards = self.reward(latents[:-1], actions[:-1])
            value = value + (self._weights(before_last, rewards.dtype).unsqueeze(-1) * rewards).sum(0)
        tensordict.set(self.tensor_keys.value, value)
        return tensordict


def _action_value(q: TdMpc2QEnsemble, z: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """``Q(z, action)`` ``(..., 1)``: in eval mode the mean of two randomly drawn Q-functions (the same draw,
    ``torch.randperm(num_q)[:2]``, and value as torchrl's :meth:`~torchrl.modules.TdMpc2QEnsemble.reduce`, with
    only the two evaluated); in training mode, where dropout draws first, the ensemble's own ``reduce``."""
    if q.training:
        q_td = TensorDict({q.in_keys[0]: z, q.in_keys[1]: action}, batch_size=z.shape[:-1])
        return q.reduce(q_td, reduction="avg", source="online").get(q.q_value_key)
    pair = torch.randperm(q.num_q, device=z.device)[:2]
    params = q.q_params if q.num_q == 2 else q.q_params[pair]
    logits = torch.vmap(q._call, in_dims=(0, None, None), randomness="different")(
        params, q._q_template, torch.cat((z, action), dim=-1)
    )
    return symlog_two_hot_decode(logits, q.vmin, q.vmax, q.num_bins).sum(dim=0) / 2


class SkillValue(_Encodes, AcceptsKeys, TensorDictModuleBase):
    """Terminal value of an imagined observation: TD-MPC2's ``Q(z, pi(z))``, averaged over two random heads.

    ``pi(z)`` is the policy prior's mean action ``tanh(mu(z))``, so that the value of a state is a function of the
    state (and of the drawn pair of Q-functions), as the planner's reuse of imagined states requires; torchrl's
    prior module samples ``mu + sigma * eps`` whatever the exploration type, which ``sample_action=True`` restores
    (one normal draw per row: a planner that imagines each distinct sequence once then draws fewer numbers than a
    per-sample search).

    Args:
        world_model: TD-MPC2's world model (its ``encoder``).
        policy_prior: TD-MPC2's policy prior (its mean action is used).
        q_ensemble: TD-MPC2's Q ensemble.

    Keyword Args:
        sample_action: use the prior's sampled action instead of its mean. Defaults to ``False``.
        encoded: the observations are TD-MPC2 latents already, read as they are. Defaults to ``False``.

    In eval mode only the two drawn Q-functions are evaluated (the same draw, ``torch.randperm(num_q)[:2]``, as
    torchrl's :meth:`~torchrl.modules.TdMpc2QEnsemble.reduce`, and the same value); in training mode, where the
    Q-functions' dropout draws random numbers first, the ensemble's own ``reduce`` runs.

    Keys (``set_keys``): ``observation`` (read), ``latent`` (read when present: the encoding of ``observation``;
    default ``"skill_latent"``) and ``value`` (written, default ``"state_value"``).
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        observation: NestedKey = "observation"
        latent: NestedKey = "skill_latent"
        value: NestedKey = "state_value"

    def __init__(
        self,
        world_model: TensorDictModuleBase,
        policy_prior: TensorDictModuleBase,
        q_ensemble: TdMpc2QEnsemble,
        *,
        sample_action: bool = False,
        encoded: bool = False,
    ) -> None:
        super().__init__()
        self.encoded = bool(encoded)
        self.world_model = world_model
        self.policy_prior = policy_prior
        self.q_ensemble = q_ensemble
        self.sample_action = bool(sample_action)
        self._init_keys()

    def _action(self, z: torch.Tensor) -> torch.Tensor:
        prior = getattr(self.policy_prior, "module", None)
        if not self.sample_action and isinstance(prior, _TdMpc2PolicyPrior):
            return torch.tanh(prior.network(z).chunk(2, dim=-1)[0])  # the mean, without the prior's draw
        pi_td = TensorDict({self.policy_prior.in_keys[0]: z}, batch_size=z.shape[:-1])
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return self.policy_prior(pi_td).get("action")

    def _keys_changed(self) -> None:
        self.in_keys = [self.tensor_keys.observation]
        self.out_keys = [self.tensor_keys.value]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        z = tensordict.get(self.tensor_keys.latent, None)
        if z is None:
            z = self.encode(tensordict.get(self.tensor_keys.observation))
        tensordict.set(self.tensor_keys.value, _action_value(self.q_ensemble, z, self._action(z)))
        return tensordict
