"""Agent builders keyed by ``agent.name``: each turns the typed config into a learner with explicit arguments.

A builder returns an object with ``planner`` (the collector's policy), ``update(batch)``, ``state_dict()`` and
``load_state_dict()``. Later agents (SILEO variants) register here and plug into the same train recipe.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import torch

from torchrl_sileo.agents.sileo import SileoAgent
from torchrl_sileo.agents.tdmpc2 import TdMpc2Agent, make_tdmpc2_modules
from torchrl_sileo.config import AgentConfig, TrainConfig, seed_steps

AGENTS: dict[str, Callable[..., Any]] = {}
_UNUSED: dict[str, tuple[str, ...]] = {}


def register_agent(
    name: str, unused: tuple[str, ...] = ()
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorator adding a builder ``(cfg, observation_dim, action_dim, discount) -> agent`` under ``name``;
    ``unused`` names the config settings (dotted, with everything under them) that the builder never reads."""

    def wrap(builder: Callable[..., Any]) -> Callable[..., Any]:
        AGENTS[name], _UNUSED[name] = builder, tuple(unused)
        return builder

    return wrap


def unused_settings(agent: AgentConfig) -> tuple[str, ...]:
    """The config settings that the agent configured by ``agent`` never reads: a resumed run may change them
    (:func:`~torchrl_sileo.agents.checkpoints.read_checkpoint`). They are those its builder registers, and
    ``agent.state_rotation`` unless ``agent.dynamics`` is ``state_rotation``.

    Examples:
        >>> unused_settings(AgentConfig(name="tdmpc2"))
        ('agent.dynamics_space', 'agent.skills', 'agent.state_rotation')
        >>> unused_settings(AgentConfig(name="sileo", dynamics="state_rotation"))
        ()
    """
    if agent.name not in AGENTS:
        raise ValueError(f"agent.name must be one of {sorted(AGENTS)}, got {agent.name!r}.")
    return _UNUSED[agent.name] + (("agent.state_rotation",) if _dynamics_options(agent) is None else ())


def _dynamics_options(agent: AgentConfig) -> dict[str, Any] | None:
    """The settings that ``agent.dynamics`` reads (``make_tdmpc2_modules(dynamics_options=...)``): those of
    ``agent.state_rotation`` for the state rotation, none for the MLP and the fixed planes."""
    return dataclasses.asdict(agent.state_rotation) if agent.dynamics == "state_rotation" else None


def make_agent(cfg: TrainConfig, observation_dim: int, action_dim: int, discount: float) -> Any:
    """Build the agent named by ``cfg.agent.name``."""
    if cfg.agent.name not in AGENTS:
        raise ValueError(f"agent.name must be one of {sorted(AGENTS)}, got {cfg.agent.name!r}.")
    return AGENTS[cfg.agent.name](cfg, observation_dim, action_dim, discount)


@register_agent("tdmpc2", unused=("agent.dynamics_space", "agent.skills"))
def build_tdmpc2(cfg: TrainConfig, observation_dim: int, action_dim: int, discount: float) -> TdMpc2Agent:
    """TD-MPC2 with the config's model and agent settings (``agent.dynamics``: its MLP or the rotation dynamics)."""
    m, a = cfg.model, cfg.agent
    modules = make_tdmpc2_modules(
        observation_dim=observation_dim, action_dim=action_dim, latent_dim=m.latent_dim, enc_dim=m.enc_dim,
        num_enc_layers=m.num_enc_layers, mlp_dim=m.mlp_dim, num_q=m.num_q, simnorm_dim=m.simnorm_dim,
        num_bins=m.num_bins, vmin=m.vmin, vmax=m.vmax, dropout=m.dropout, log_std_min=m.log_std_min,
        log_std_max=m.log_std_max, fast_mish=a.optimized, dynamics=a.dynamics, device=cfg.device,
        dynamics_options=_dynamics_options(a),
    )  # fmt: skip
    return TdMpc2Agent(
        *modules, horizon=a.horizon, discount=discount, num_samples=a.num_samples, num_elites=a.num_elites,
        num_pi_trajs=a.num_pi_trajs, iterations=a.iterations, min_std=a.min_std, max_std=a.max_std,
        temperature=a.temperature, rho=a.rho, consistency_coef=a.consistency_coef, reward_coef=a.reward_coef,
        value_coef=a.value_coef, entropy_coef=a.entropy_coef, lr=a.lr, enc_lr_scale=a.enc_lr_scale,
        grad_clip_norm=a.grad_clip_norm, tau=a.tau, optimized=a.optimized,
    )  # fmt: skip


@register_agent("sileo")
@register_agent("sileo_boosted")
def build_sileo(cfg: TrainConfig, observation_dim: int, action_dim: int, discount: float) -> SileoAgent:
    """SILEO on TD-MPC2: the ``tdmpc2`` agent plus the skills of ``cfg.agent.skills``.

    ``sileo_boosted`` is the same agent with ``skills.continuous_envs`` of its envs (the last ones) planning
    with TD-MPC2's continuous planner.
    """
    a, sk = cfg.agent, cfg.agent.skills
    pruning = dataclasses.replace(sk.pruning, discount=discount if sk.discount is None else sk.discount)
    continuous = torch.arange(cfg.num_envs) >= cfg.num_envs - sk.continuous_envs
    return SileoAgent(
        build_tdmpc2(cfg, observation_dim, action_dim, discount), observation_dim, action_dim,
        pretrain_steps=sk.pretrain_steps, prune_every=sk.prune_every, prune_buffer_size=sk.prune_buffer_size,
        pruning=pruning, max_skills=sk.max_skills, max_length=sk.max_length, sphere_map=sk.sphere_map,
        prune_sphere_map=sk.prune_sphere_map, sphere_scale=sk.sphere_scale, resolve_every=sk.resolve_every, forgetting=sk.forgetting,
        identity_prior=sk.identity_prior, min_transitions=sk.min_transitions, refit=sk.refit,
        seed_steps=seed_steps(cfg), fit_seed_phase=sk.fit_seed_phase, holdout_every=sk.holdout_every,
        holdout_world_model=sk.holdout_world_model,
        continuous_envs=continuous, horizon=a.horizon, num_samples=a.num_samples, num_elites=a.num_elites,
        iterations=a.iterations, temperature=a.temperature, discount=discount, seed=cfg.seed,
        dynamics_space=a.dynamics_space, latent_dim=cfg.model.latent_dim, simnorm_dim=cfg.model.simnorm_dim,
        latent_learner=sk.latent_learner, num_generators=sk.num_generators, subspace_dim=sk.subspace_dim,
        rotation_coef=sk.rotation_coef,
        rotation_lr=sk.rotation_lr, shape_encoder=sk.shape_encoder,
        rotation_label_tolerance=sk.rotation_label_tolerance, terminal=sk.terminal,
        reward_tune_steps=sk.reward_tune_steps, reward_tune_consistency=sk.reward_tune_consistency,
        sphere_dim=sk.sphere_dim, sphere_hidden=sk.sphere_hidden, sphere_steps=sk.sphere_steps,
    )  # fmt: skip
