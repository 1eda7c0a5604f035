"""TD-MPC2's planner, vectorised over the batch of environments."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import TdMpc2Planner
from torchrl.modules.models.tdmpc2 import symlog_two_hot_decode


class BatchedTdMpc2Planner(TdMpc2Planner):
    """Plan every environment of a batch at once with TD-MPC2's MPPI search.

    Same algorithm, arguments and keys as :class:`~torchrl.modules.TdMpc2Planner`, which plans a batch one
    element at a time. This subclass runs the search on a ``[batch, num_samples]`` block instead and removes
    work the per-element planner repeats:

    - one concatenation of ``(latent, action)`` feeds both the dynamics and the reward head;
    - the value bootstrap evaluates only the two Q-functions that TD-MPC2's ``avg`` rule samples (torchrl's
      ensemble evaluates all of them and then discards the rest);
    - the world model, policy prior and Q-functions are called on tensors, without a TensorDict per call.

    The random draws are taken in the same order and with the same number of elements as torchrl's planner,
    so for a single environment and the same seed both return the same action. One difference for batches:
    the two Q-functions drawn for the bootstrap are shared by the environments of a batch at each iteration
    (each environment still sees a uniformly drawn pair, as in TD-MPC2).

    Reference: Hansen, Su and Wang, *TD-MPC2: Scalable, Robust World Models for Continuous Control*, ICLR 2024.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_sileo.agents.tdmpc2 import make_tdmpc2_modules
        >>> world_model, policy, q_ensemble = make_tdmpc2_modules(
        ...     observation_dim=5, action_dim=2, latent_dim=16, enc_dim=16, mlp_dim=16, num_q=2)
        >>> planner = BatchedTdMpc2Planner(world_model, policy, q_ensemble, num_samples=32, num_elites=4,
        ...     num_pi_trajs=4, iterations=2)
        >>> td = TensorDict({"observation": torch.randn(3, 5), "is_init": torch.ones(3, 1, dtype=torch.bool),
        ...     "_tdmpc2_prev_mean": torch.zeros(3, 3, 2)}, batch_size=[3])
        >>> planner(td)["action"].shape
        torch.Size([3, 2])
    """

    def compile_rollout(self, **options) -> None:
        """Compile the imagined rollout (the dynamics and reward head over the horizon, about two thirds of a
        plan's arithmetic) with :func:`torch.compile` (``options`` are passed on; default ``dynamic=False``: one
        graph per batch shape). The policy prior's sample and the draw of two Q-functions stay eager, after it,
        so the random numbers are those of the eager search."""
        options.setdefault("dynamic", False)
        self._rollout = torch.compile(self._rollout_impl, **options)

    def _mlp_inputs(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.cat((latent, action), dim=-1)

    def _pi(self, latent: torch.Tensor) -> torch.Tensor:
        return self.policy_prior.module(latent)[0]

    def _dynamics(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.world_model.dynamics.module(self._mlp_inputs(latent, action))

    def _q_avg(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        q = self.q_ensemble
        pair = torch.randperm(q.num_q, device=latent.device)[:2]
        params = q.q_params.data if q.num_q == 2 else q.q_params.data[pair]
        logits = torch.vmap(q._call, in_dims=(0, None, None), randomness="different")(
            params, q._q_template, self._mlp_inputs(latent, action)
        )
        return symlog_two_hot_decode(logits, q.vmin, q.vmax, q.num_bins).mean(0)

    def _rollout_impl(self, latent: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The imagined rewards of ``actions``: their discounted sum and the final latent (no random draw)."""
        q = self.q_ensemble
        value, discount = 0.0, 1.0
        for t in range(self.horizon):
            inputs = self._mlp_inputs(latent, actions[:, t])
            reward = symlog_two_hot_decode(
                self.world_model.reward_head.module(inputs), q.vmin, q.vmax, q.num_bins
            )
            latent = self.world_model.dynamics.module(inputs)
            value = value + discount * reward
            discount = discount * self.discount
        return value, latent

    def _value(self, latent: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Discounted imagined return of ``actions`` ``[B, H, N, A]`` from ``latent`` ``[B, N, L]``."""
        value, latent = getattr(self, "_rollout", self._rollout_impl)(latent, actions)
        discount = 1.0
        for _ in range(self.horizon):
            discount = discount * self.discount
        return value + discount * self._q_avg(latent, self._pi(latent))

    def _plan(
        self, latent: torch.Tensor, previous_mean: torch.Tensor | None, is_init: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        batch, horizon, samples, elites, pi_trajs, adim = (
            latent.shape[0], self.horizon, self.num_samples, self.num_elites, self.num_pi_trajs, self.action_dim,
        )  # fmt: skip
        mean = latent.new_zeros(batch, horizon, adim)
        if previous_mean is not None:
            mean[:, :-1] = torch.where(is_init.view(batch, 1, 1), 0.0, previous_mean[:, 1:])
        std = torch.full_like(mean, self.max_std)
        actions = latent.new_empty(batch, horizon, samples, adim)
        if pi_trajs:
            pi_latent = latent.unsqueeze(1).expand(batch, pi_trajs, latent.shape[-1])
            for t in range(horizon - 1):
                actions[:, t, :pi_trajs] = self._pi(pi_latent)
                pi_latent = self._dynamics(pi_latent, actions[:, t, :pi_trajs])
            actions[:, -1, :pi_trajs] = self._pi(pi_latent)
        latent = latent.unsqueeze(1).expand(batch, samples, latent.shape[-1])
        rows = torch.arange(batch, device=latent.device)
        for _ in range(self.iterations):
            noise = torch.randn(
                batch, horizon, samples - pi_trajs, adim, device=latent.device, dtype=latent.dtype
            )
            actions[:, :, pi_trajs:] = (mean.unsqueeze(2) + std.unsqueeze(2) * noise).clamp(-1, 1)
            value = self._value(latent, actions).nan_to_num(0).squeeze(-1)
            elite_value, elite_index = torch.topk(value, elites, dim=1)
            elite_actions = actions[rows[:, None], :, elite_index].transpose(1, 2)  # [B, H, E, A]
            score = torch.exp(self.temperature * (elite_value - elite_value.max(1, keepdim=True).values))
            score = (score / score.sum(1, keepdim=True)).view(batch, 1, elites, 1)
            norm = score.sum(2) + 1e-9
            mean = (score * elite_actions).sum(2) / norm
            std = ((score * (elite_actions - mean.unsqueeze(2)).pow(2)).sum(2) / norm).sqrt()
            std = std.clamp(self.min_std, self.max_std)
        score = score.view(batch, elites)
        gumbels = -torch.empty_like(score).exponential_().log()
        chosen = (score.log() + gumbels).argmax(-1)
        action = elite_actions[rows, 0, chosen]
        interaction = exploration_type()
        explore = self.training if interaction is None else interaction is ExplorationType.RANDOM
        if explore:
            action = action + std[:, 0] * torch.randn(batch, adim, device=latent.device, dtype=latent.dtype)
        return action.clamp(-1, 1), mean

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Plan one action per batch element; write the action and the fitted mean for the next step."""
        observation = tensordict.get(self.observation_key)
        batch_shape = observation.shape[:-1]
        observation = observation.reshape(-1, observation.shape[-1])
        previous_mean = tensordict.get(self.prev_mean_key, None)
        if previous_mean is not None:
            previous_mean = previous_mean.reshape(-1, self.horizon, self.action_dim)
        is_init = tensordict.get(self.is_init_key, None)
        if is_init is None:
            is_init = torch.zeros(observation.shape[0], dtype=torch.bool, device=observation.device)
        is_init = is_init.reshape(-1).to(torch.bool)
        with self._inference_components():
            latent = self.world_model.encoder.module(observation)
            action, mean = self._plan(latent, previous_mean, is_init)
        tensordict.set(self.action_key, action.reshape(*batch_shape, self.action_dim))
        tensordict.set(self.next_prev_mean_key, mean.reshape(*batch_shape, self.horizon, self.action_dim))
        return tensordict
