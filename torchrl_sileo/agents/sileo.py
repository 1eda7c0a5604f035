"""The SILEO agent: torchrl's TD-MPC2 plus skills whose dynamics are rotations (paper, sections 3.2 and 4).

A short composition of the package's modules, along one path: environment -> collector -> replay buffer ->
pruning -> skill library -> rotation dynamics -> skill planner -> environment.

1. **Pre-training.** TD-MPC2 (:class:`~torchrl_sileo.agents.tdmpc2.TdMpc2Agent`) acts and learns for
   ``pretrain_steps`` agent steps.
2. **Skills.** At the end of pre-training :func:`~torchrl_sileo.skills.prune_skills` clusters the policy's
   actions on the replay buffer into primitive skills in the :class:`~torchrl_sileo.skills.SkillLibrary`; the
   agent fits their rotations in the :class:`~torchrl_sileo.RotationWorldModel` (``dynamics``: observation space,
   normalised with the buffer's statistics) from the transitions the pruning labelled to them.
3. **Downstream.** The agent acts through ``policy`` (:class:`~torchrl_sileo.agents.SkillPolicy`), which asks the
   :class:`~torchrl_sileo.DiscreteMPPIPlanner` (``skill_planner``) for skills, with the rotations as dynamics and
   TD-MPC2's reward head and Q ensemble on the encoded predicted observations as reward and terminal value
   (:mod:`~torchrl_sileo.agents.skill_heads`). TD-MPC2 keeps training on the real primitive transitions; the
   rotations are updated online from the executed transitions; pruning repeats every ``prune_every`` steps on the
   last ``prune_buffer_size`` transitions, up to the library's ``max_skills``.

Variants: ``continuous_envs`` (the paper's boosted agent plans some envs with TD-MPC2's continuous planner, their
actions recast to the nearest skill for the rotation updates); ``composites=False`` (in ``pruning``: no composite
skills); ``prune_sphere_map`` different from ``sphere_map`` (the walker "two projections" ablation: a pruning's
new rotations are fitted from the pruning buffer under one sphere map, then updated online under the other).
"""

from __future__ import annotations

import dataclasses
import logging
import warnings

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_sileo._validation import check_integer
from torchrl_sileo.agents.skill_heads import SkillReward, SkillValue
from torchrl_sileo.agents.skill_policy import SkillPolicy
from torchrl_sileo.agents.tdmpc2 import TdMpc2Agent
from torchrl_sileo.planners import DiscreteMPPIPlanner
from torchrl_sileo.skills.data import recent_transitions
from torchrl_sileo.skills.library import SkillLibrary
from torchrl_sileo.skills.pruning import PruningConfig, PruningSummary, prune_skills
from torchrl_sileo.world_model import RotationWorldModel

__all__ = ["SileoAgent"]

log = logging.getLogger(__name__)


class SileoAgent:
    """TD-MPC2 pre-training, then planning over pruned skills whose dynamics are rotations.

    Attributes:
        tdmpc2: the TD-MPC2 agent (its latent world model, losses, optimisers and continuous planner).
        library: the skill graph (:class:`~torchrl_sileo.skills.SkillLibrary`).
        dynamics: the rotation dynamics of the skills (:class:`~torchrl_sileo.RotationWorldModel`).
        skill_planner: the :class:`~torchrl_sileo.DiscreteMPPIPlanner` over the skills.
        policy: the collector's policy (:class:`~torchrl_sileo.agents.SkillPolicy`).

    Args:
        tdmpc2: the TD-MPC2 agent.
        observation_dim, action_dim: sizes of the env's observation and action.

    Keyword Args:
        pretrain_steps: agent steps of TD-MPC2 before the first pruning.
        prune_every: agent steps between prunings after the first (0: prune once).
        prune_buffer_size: transitions of the buffer considered by a pruning (the paper's third knob).
        pruning: the :class:`~torchrl_sileo.skills.PruningConfig` (primitives, criterion, accepted deviation).
        max_skills, max_length: the library's capacity and longest composite.
        sphere_map: the sphere map of the rotation dynamics; ``prune_sphere_map`` the one a pruning's new
            rotations are fitted under (the same by default).
        resolve_every: re-solve a skill's rotation after this many new transitions.
        forgetting: decay of the rotation accumulators per transition.
        continuous_envs: boolean mask of the envs that keep TD-MPC2's continuous planner (boosted agent).
        horizon, num_samples, num_elites, iterations, temperature, discount: the skill planner's settings.
        seed: seed of the clustering.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.agents.tdmpc2 import TdMpc2Agent, make_tdmpc2_modules
        >>> modules = make_tdmpc2_modules(observation_dim=5, action_dim=2, latent_dim=16, enc_dim=16,
        ...     mlp_dim=16, num_q=2)
        >>> tdmpc2 = TdMpc2Agent(*modules, num_samples=16, num_elites=4, num_pi_trajs=2, iterations=1)
        >>> agent = SileoAgent(tdmpc2, 5, 2, pretrain_steps=100, max_skills=32,
        ...     pruning=PruningConfig(num_primitives=4))
        >>> agent.library.num_active, bool(agent.policy.skills_enabled), agent.dynamics.library is agent.library
        (0, False, True)
    """

    def __init__(
        self,
        tdmpc2: TdMpc2Agent,
        observation_dim: int,
        action_dim: int,
        *,
        pretrain_steps: int,
        prune_every: int = 0,
        prune_buffer_size: int = 50_000,
        pruning: PruningConfig | None = None,
        max_skills: int = 512,
        max_length: int = 8,
        sphere_map: str = "stereographic",
        prune_sphere_map: str | None = None,
        resolve_every: int | None = 64,
        forgetting: float = 1.0,
        continuous_envs: torch.Tensor | None = None,
        horizon: int = 3,
        num_samples: int = 512,
        num_elites: int = 64,
        iterations: int = 6,
        temperature: float = 0.5,
        discount: float = 0.99,
        seed: int = 0,
    ) -> None:
        self.pretrain_steps = check_integer("pretrain_steps", pretrain_steps)
        self.prune_every = check_integer("prune_every", prune_every, minimum=0)
        self.prune_buffer_size = check_integer("prune_buffer_size", prune_buffer_size)
        pruning = pruning or PruningConfig()
        if pruning.num_primitives > max_skills:
            raise ValueError(
                f"pruning.num_primitives ({pruning.num_primitives}) must not exceed max_skills ({max_skills})."
            )
        self.pruning = (
            pruning if pruning.discount is not None else dataclasses.replace(pruning, discount=discount)
        )
        self.tdmpc2 = tdmpc2
        self.seed = seed
        self.prune_sphere_map = prune_sphere_map if prune_sphere_map != sphere_map else None
        latent_model, prior, q_ensemble = (
            tdmpc2.loss.world_model,
            tdmpc2.loss.policy_prior,
            tdmpc2.loss.q_ensemble,
        )
        self.library = SkillLibrary(action_dim, max_skills=max_skills, max_length=max_length)
        self.dynamics = RotationWorldModel(
            observation_dim, library=self.library, sphere_map=sphere_map, normalization="fixed",
            resolve_every=resolve_every, forgetting=forgetting,
        )  # fmt: skip
        self.skill_reward = SkillReward(latent_model, self.library, q_ensemble, discount=discount)
        self.skill_value = SkillValue(latent_model, prior, q_ensemble)
        self.skill_planner = DiscreteMPPIPlanner(
            self.dynamics, self.skill_reward, self.skill_value, horizon=horizon, discount=discount,
            num_samples=num_samples, num_elites=num_elites, iterations=iterations, temperature=temperature,
        )  # fmt: skip
        self.policy = SkillPolicy(
            tdmpc2.planner, self.skill_planner, self.library, continuous_envs=continuous_envs
        )
        self.last_prune = 0
        self.last_summary: PruningSummary | None = None

    @property
    def planner(self) -> SkillPolicy:
        """Deprecated alias of :attr:`policy` (the collector's policy), kept for one release."""
        warnings.warn(
            "SileoAgent.planner is deprecated: use SileoAgent.policy.", DeprecationWarning, stacklevel=2
        )
        return self.policy

    @property
    def rotations(self) -> RotationWorldModel:
        """Deprecated alias of :attr:`dynamics`, kept for one release."""
        warnings.warn(
            "SileoAgent.rotations is deprecated: use SileoAgent.dynamics.", DeprecationWarning, stacklevel=2
        )
        return self.dynamics

    # ----------------------------------------------------------------------------------------- learning
    def update(self, batch: TensorDictBase) -> TensorDictBase:
        """One TD-MPC2 update on real primitive transitions."""
        return self.tdmpc2.update(batch)

    def after_collect(self, data: TensorDictBase, step: int, buffer) -> dict | None:
        """Called by the trainer after each collected batch: online rotation updates and pruning.

        Returns the pruning's scalars when a pruning ran, else ``None``.
        """
        if not bool(self.policy.skills_enabled):
            if step < self.pretrain_steps:
                return None
            return self.prune(buffer, step, first=True)
        flat = data.reshape(-1)
        primitive = flat.get("primitive")
        executed = primitive >= 0
        if bool(executed.any()):
            sel = flat[executed]
            self.dynamics.observe(
                self.dynamics.transitions_batch(
                    sel.get("observation"), sel.get("primitive"), sel.get(("next", "observation"))
                )
            )
            self.library.record(flat.get("skill")[flat.get("skill_start") & executed])
        if self.prune_every and step - self.last_prune >= self.prune_every:
            protected = flat.get("skill")[flat.get("skill") >= 0]
            return self.prune(buffer, step, protected=protected)
        return None

    def _policy_actions(self, td: TensorDictBase) -> TensorDictBase:
        """TD-MPC2's policy prior (its mean) at the encoded observations: ``pi(omega)`` of Algorithm 1."""
        latent_model, prior = self.tdmpc2.loss.world_model, self.tdmpc2.loss.policy_prior
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            latent = latent_model.encoder(td.select("observation").clone()).get(
                latent_model.encoder.out_keys[0]
            )
            action = prior(TensorDict({prior.in_keys[0]: latent}, batch_size=td.batch_size)).get("action")
        return td.set("action", action)

    def prune(self, buffer, step: int, *, first: bool = False, protected=None) -> dict:
        """Run Algorithm 1 on the last ``prune_buffer_size`` transitions of ``buffer`` and fit its new primitives.

        Returns the pruning's scalars for a logger (``pruning/...``).
        """
        data = recent_transitions(buffer, self.prune_buffer_size)
        if first:
            self.dynamics.fit_normalization(
                data.get("observation").reshape(-1, self.dynamics.observation_dim)
            )
        generator = torch.Generator().manual_seed(self.seed + step)
        with torch.no_grad():
            summary = prune_skills(
                self.library, data, policy=self._policy_actions if first else None, value=self.skill_value,
                config=self.pruning, step=step, protected=protected, generator=generator,
            )  # fmt: skip
            if summary.primitives:
                self.dynamics.fit(summary.transitions, summary.primitives, sphere_map=self.prune_sphere_map)
        self.policy.skills_enabled.fill_(True)
        self.last_prune = step
        self.last_summary = summary
        not_usable = [k for k in summary.primitives if not bool(self.dynamics.primitive_usable[k])]
        if not_usable:
            counts = torch.bincount(summary.transitions.get("skill"), minlength=self.library.max_skills)[
                not_usable
            ]
            warnings.warn(
                f"skills {not_usable} ({counts.tolist()} transitions) have too few or too degenerate transitions for "
                "a unique rotation: they are not usable until they have more.",
                stacklevel=2,
            )
        log.info(
            "pruning at step %d: %d primitives and %d composites added, %d retired, %d active, entropy %.3f",
            step, len(summary.primitives), len(summary.composites), len(summary.retired), summary.num_active,
            summary.occurrence_entropy,
        )  # fmt: skip
        return {**summary.as_dict(), "pruning/not_unique": float(len(not_usable))}

    # ---------------------------------------------------------------------------------------- reporting
    def metrics(self, buffer=None) -> dict[str, float]:
        """Skills, composites, occurrence entropy, seconds per skill plan and the one-step model error.

        The model error is the mean squared error of the rotations' one-step predictions on the buffer's last
        2048 executed primitive steps (nan before skills exist), also as a ratio to predicting no change.
        """
        lib, policy = self.library, self.policy
        out = {
            "skills/primitives": float(lib.is_primitive.sum()),
            "skills/composites": float(lib.is_composite.sum()),
            "skills/occurrence_entropy": float(lib.occurrence_entropy()),
            "skills/planner_time_s": float(policy.planning_time) / max(int(policy.plans), 1),
        }
        out["skills/model_error"] = out["skills/model_error_vs_no_change"] = float("nan")
        if buffer is not None and bool(policy.skills_enabled):
            data = recent_transitions(buffer, 2048).reshape(-1)
            data = data[data.get("primitive") >= 0]
            data = data[self.dynamics.usable_mask[data.get("primitive")]]
            if data.numel():
                pred = self.dynamics.predict(data.get("observation"), data.get("primitive"))
                err = (pred - data.get(("next", "observation"))).pow(2).mean()
                base = (data.get("observation") - data.get(("next", "observation"))).pow(2).mean()
                out["skills/model_error"] = float(err)
                out["skills/model_error_vs_no_change"] = float(err / base.clamp_min(1e-12))
        return out

    # ------------------------------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        """Everything learned, each network once: TD-MPC2, the library, the dynamics and the policy's own state."""
        return {
            "tdmpc2": self.tdmpc2.state_dict(),
            "library": self.library.state_dict(),
            "dynamics": self.dynamics.state_dict(),
            "policy": self.policy.own_state_dict(),
            "last_prune": self.last_prune,
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`."""
        self.tdmpc2.load_state_dict(state["tdmpc2"])
        self.library.load_state_dict(state["library"])
        self.dynamics.load_state_dict(state["dynamics"])
        self.policy.load_own_state_dict(state["policy"])
        self.last_prune = state["last_prune"]
