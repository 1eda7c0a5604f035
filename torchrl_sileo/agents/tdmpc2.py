"""The TD-MPC2 agent assembled from torchrl 0.15's components, with explicit arguments."""

from __future__ import annotations

from collections.abc import Mapping
from types import SimpleNamespace
from typing import Any

import torch
from hydra.utils import instantiate
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.modules import TdMpc2Planner, TdMpc2QEnsemble
from torchrl.objectives import TdMpc2Loss
from torchrl.trainers.algorithms.tdmpc2 import TdMpc2OptimizationStepper

from torchrl_sileo._validation import check_integer, check_one_of, check_real
from torchrl_sileo.agents.fast_mish import use_fast_mish
from torchrl_sileo.agents.rotation_dynamics import ActionRotationDynamics, with_rotation_dynamics
from torchrl_sileo.agents.state_rotation_dynamics import StateRotationDynamics
from torchrl_sileo.agents.tdmpc2_loss import SampledPairTdMpc2Loss
from torchrl_sileo.agents.tdmpc2_planner import BatchedTdMpc2Planner

#: the rotation dynamics of :func:`make_tdmpc2_modules` by name: the latent rotated by the action, or rotated by a
#: generator of the latent and the action
SPHERE_DYNAMICS = {"rotation": ActionRotationDynamics, "state_rotation": StateRotationDynamics}
#: the dynamics of :func:`make_tdmpc2_modules`: TD-MPC2's MLP or one of :data:`SPHERE_DYNAMICS`
DYNAMICS = ("mlp", *SPHERE_DYNAMICS)


def tdmpc2_discount(episode_length: int, denom: float = 5, low: float = 0.95, high: float = 0.995) -> float:
    """TD-MPC2's discount heuristic: ``clip((L/denom - 1) / (L/denom), low, high)`` for episode length ``L``.

    >>> tdmpc2_discount(500)
    0.99
    """
    frac = check_integer("episode_length", episode_length) / denom
    return min(max((frac - 1) / frac, low), high)


def make_tdmpc2_modules(
    *,
    observation_dim: int,
    action_dim: int,
    latent_dim: int = 512,
    enc_dim: int = 256,
    num_enc_layers: int = 2,
    mlp_dim: int = 512,
    num_q: int = 5,
    simnorm_dim: int = 8,
    num_bins: int = 101,
    vmin: float = -10.0,
    vmax: float = 10.0,
    dropout: float = 0.01,
    log_std_min: float = -10.0,
    log_std_max: float = 2.0,
    fast_mish: bool = True,
    dynamics: str = "mlp",
    dynamics_options: Mapping[str, Any] | None = None,
    device: torch.device | str | None = None,
) -> tuple[TensorDictModuleBase, TensorDictModuleBase, TdMpc2QEnsemble]:
    """Build TD-MPC2's world model, policy prior and Q ensemble with torchrl's factories.

    ``num_enc_layers`` follows the official config: the encoder has ``max(num_enc_layers - 1, 1)`` hidden
    layers of width ``enc_dim``. ``fast_mish`` swaps torchrl's ``nn.Mish`` activations for :class:`FastMish`
    (same function, one exponential). ``dynamics`` is ``"mlp"`` (TD-MPC2's, the published agent),
    ``"rotation"`` (:class:`~torchrl_sileo.agents.ActionRotationDynamics` on the same keys: the latent rotated
    by the action; ``latent_dim`` must then be even) or ``"state_rotation"``
    (:class:`~torchrl_sileo.agents.StateRotationDynamics`: rotated by a generator of the latent and the action).
    ``dynamics_options`` are keyword arguments of the rotation dynamics' class (as ``{"hidden": 256}`` for the
    state rotation); the MLP takes none.

    >>> wm, pi, qs = make_tdmpc2_modules(observation_dim=24, action_dim=6, latent_dim=128, mlp_dim=384, num_q=2)
    >>> qs.num_q, wm.encoder.out_keys
    (2, ['latent'])
    >>> wm = make_tdmpc2_modules(observation_dim=24, action_dim=6, latent_dim=128, dynamics="rotation")[0]
    >>> type(wm.dynamics.module).__name__, wm.dynamics.out_keys
    ('ActionRotationDynamics', [('next', 'latent')])
    >>> wm = make_tdmpc2_modules(observation_dim=24, action_dim=6, latent_dim=128, dynamics="state_rotation",
    ...                          dynamics_options={"generators": 16, "hidden": 256})[0]
    >>> wm.dynamics.module.num_generators, wm.dynamics.module.weights[0].out_features
    (16, 256)
    """
    # Imported here: torchrl's config package registers hydra ConfigStore nodes as a side effect of import.
    from torchrl.trainers.algorithms.configs import (
        TdMpc2PolicyPriorConfig,
        TdMpc2QEnsembleConfig,
        TdMpc2WorldModelConfig,
    )

    for name, value in (("observation_dim", observation_dim), ("action_dim", action_dim),
                        ("num_enc_layers", num_enc_layers), ("num_q", num_q)):  # fmt: skip
        check_integer(name, value)
    check_one_of("dynamics", dynamics, DYNAMICS)
    if dynamics_options and dynamics not in SPHERE_DYNAMICS:
        raise ValueError(
            f"dynamics_options must be empty with dynamics={dynamics!r} (TD-MPC2's MLP takes the model's sizes), "
            f"got {dict(dynamics_options)!r}."
        )
    world_model = instantiate(
        TdMpc2WorldModelConfig(
            observation_dim=observation_dim,
            action_dim=action_dim,
            latent_dim=latent_dim,
            encoder_dim=enc_dim,
            encoder_depth=max(num_enc_layers - 1, 1),
            mlp_dim=mlp_dim,
            simnorm_dim=simnorm_dim,
            num_bins=num_bins,
            device=device,
        )  # fmt: skip
    )
    policy = instantiate(
        TdMpc2PolicyPriorConfig(
            latent_dim=latent_dim,
            action_dim=action_dim,
            mlp_dim=mlp_dim,
            log_std_min=log_std_min,
            log_std_max=log_std_max,
            device=device,
        )  # fmt: skip
    )
    q_ensemble = instantiate(
        TdMpc2QEnsembleConfig(
            latent_dim=latent_dim,
            action_dim=action_dim,
            mlp_dim=mlp_dim,
            num_q=num_q,
            num_bins=num_bins,
            vmin=vmin,
            vmax=vmax,
            dropout=dropout,
            device=device,
        )  # fmt: skip
    )
    if dynamics in SPHERE_DYNAMICS:
        rotation = SPHERE_DYNAMICS[dynamics](
            latent_dim, action_dim, simnorm_dim=simnorm_dim, device=device, **dict(dynamics_options or {})
        )
        world_model = with_rotation_dynamics(world_model, rotation)
    if fast_mish:
        for module in (world_model, policy, q_ensemble._q_template, q_ensemble._target_q_template):
            use_fast_mish(module)
    return world_model, policy, q_ensemble


class TdMpc2Agent:
    """TD-MPC2 = torchrl's world model, Q ensemble, planner, loss and two-phase optimisation stepper.

    Args:
        world_model, policy_prior, q_ensemble: the modules of :func:`make_tdmpc2_modules`.

    Keyword Args:
        horizon, discount, num_samples, num_elites, num_pi_trajs, iterations, min_std, max_std, temperature:
            planner settings (:class:`~torchrl.modules.TdMpc2Planner`).
        rho, consistency_coef, reward_coef, value_coef, entropy_coef: loss settings
            (:class:`~torchrl.objectives.TdMpc2Loss`).
        lr: Adam learning rate; the encoder uses ``lr * enc_lr_scale`` and the policy Adam ``eps=1e-5``, as
            in the official agent.
        grad_clip_norm: gradient-norm clip of each optimiser step.
        tau: Polyak factor of the target Q-functions.
        optimized: use :class:`BatchedTdMpc2Planner` and :class:`SampledPairTdMpc2Loss` (same algorithm, less
            work); ``False`` uses torchrl's :class:`~torchrl.modules.TdMpc2Planner` and
            :class:`~torchrl.objectives.TdMpc2Loss` as they are.
        compile: compile the planner's imagined rollout (the dynamics, reward, policy prior and Q-functions of
            :meth:`BatchedTdMpc2Planner._value`, nearly all of a plan) with :func:`torch.compile`; the first plans
            pay the compilation (``benchmarks/speed.md`` reports it beside the speed-up). Needs ``optimized``.
            Defaults to ``False``.

    Examples:
        >>> wm, pi, qs = make_tdmpc2_modules(observation_dim=5, action_dim=2, latent_dim=16, enc_dim=16,
        ...     mlp_dim=16, num_q=2)
        >>> agent = TdMpc2Agent(wm, pi, qs, num_samples=32, num_elites=4, num_pi_trajs=4)
        >>> type(agent.planner).__name__, agent.planner.horizon == agent.loss.horizon
        ('BatchedTdMpc2Planner', True)
    """

    def __init__(
        self,
        world_model: TensorDictModuleBase,
        policy_prior: TensorDictModuleBase,
        q_ensemble: TdMpc2QEnsemble,
        *,
        horizon: int = 3,
        discount: float = 0.99,
        num_samples: int = 512,
        num_elites: int = 64,
        num_pi_trajs: int = 24,
        iterations: int = 6,
        min_std: float = 0.05,
        max_std: float = 2.0,
        temperature: float = 0.5,
        rho: float = 0.5,
        consistency_coef: float = 20.0,
        reward_coef: float = 0.1,
        value_coef: float = 0.1,
        entropy_coef: float = 1e-4,
        lr: float = 3e-4,
        enc_lr_scale: float = 0.3,
        grad_clip_norm: float = 20.0,
        tau: float = 0.01,
        optimized: bool = True,
        compile: bool = False,
    ) -> None:
        check_real("lr", lr, minimum=0.0, open_minimum=True)
        check_real("grad_clip_norm", grad_clip_norm, minimum=0.0, open_minimum=True)
        if compile and not optimized:
            raise ValueError(
                "compile=True needs optimized=True (it compiles BatchedTdMpc2Planner's rollout)."
            )
        planner_cls = BatchedTdMpc2Planner if optimized else TdMpc2Planner
        loss_cls = SampledPairTdMpc2Loss if optimized else TdMpc2Loss
        self.planner = planner_cls(
            world_model, policy_prior, q_ensemble, horizon=horizon, discount=discount, num_samples=num_samples,
            num_elites=num_elites, num_pi_trajs=num_pi_trajs, iterations=iterations, min_std=min_std,
            max_std=max_std, temperature=temperature,
        )  # fmt: skip
        if compile:
            self.planner.compile_rollout()
        self.loss = loss_cls(
            world_model, policy_prior, q_ensemble, horizon=horizon, discount=discount, rho=rho,
            consistency_coef=consistency_coef, reward_coef=reward_coef, value_coef=value_coef,
            entropy_coef=entropy_coef, scale_tau=tau,
        )  # fmt: skip
        encoder = list(world_model.encoder.parameters())
        encoder_ids = {id(p) for p in encoder}
        rest = [p for p in world_model.parameters() if id(p) not in encoder_ids] + list(
            q_ensemble.parameters()
        )
        optimizer_model = torch.optim.Adam(
            [{"params": encoder, "lr": lr * enc_lr_scale}, {"params": rest}], lr=lr
        )
        optimizer_actor = torch.optim.Adam(policy_prior.parameters(), lr=lr, eps=1e-5)
        self.stepper = TdMpc2OptimizationStepper(self.loss, optimizer_model, optimizer_actor, target_tau=tau)
        # The stepper reads its gradient clip from the trainer it is registered with.
        self.grad_clip_norm = float(grad_clip_norm)
        self._host = SimpleNamespace(
            loss_module=self.loss, clip_grad_norm=True, clip_norm=self.grad_clip_norm
        )

    @property
    def policy(self) -> TdMpc2Planner:
        """The collector's policy, which is the planner (every agent exposes ``policy``)."""
        return self.planner

    def update(self, batch: TensorDictBase) -> TensorDictBase:
        """One TD-MPC2 update on a ``[batch, horizon]`` slice; returns the detached losses."""
        return self.stepper.step(self._host, batch)

    def state_dict(self) -> dict:
        """Networks, target Qs, value scale and both optimisers."""
        return {"loss": self.loss.state_dict(), "stepper": self.stepper.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`."""
        self.loss.load_state_dict(state["loss"])
        self.stepper.load_state_dict(state["stepper"])
