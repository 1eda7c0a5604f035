"""The SILEO agent: torchrl's TD-MPC2 plus skills whose dynamics are rotations (paper, sections 3.2 and 4).

A short composition of the package's modules, along one path: environment -> collector -> replay buffer ->
pruning -> skill library -> rotation dynamics -> skill planner -> environment.

1. **Pre-training.** TD-MPC2 (:class:`~torchrl_sileo.agents.tdmpc2.TdMpc2Agent`) acts and learns for
   ``pretrain_steps`` agent steps.
2. **Skills.** At the end of pre-training :func:`~torchrl_sileo.skills.prune_skills` clusters the policy's
   actions on the replay buffer into primitive skills in the :class:`~torchrl_sileo.skills.SkillLibrary`; the
   agent fits their rotations in the :class:`~torchrl_sileo.RotationWorldModel` (``dynamics``: observation space,
   normalised with the buffer's statistics) from the transitions labelled to them by the action executed
   (Algorithm 1's EXTRACT); the seed phase's uniformly random transitions are left out (``fit_seed_phase``).
3. **Downstream.** The agent acts through ``policy`` (:class:`~torchrl_sileo.agents.SkillPolicy`), which asks the
   :class:`~torchrl_sileo.DiscreteMPPIPlanner` (``skill_planner``) for skills, with the rotations as dynamics and
   TD-MPC2's reward head and Q ensemble on the encoded predicted observations as reward and terminal value
   (:mod:`~torchrl_sileo.agents.skill_heads`). TD-MPC2 keeps training on the real primitive transitions; the
   rotations are updated online from the executed transitions; pruning repeats every ``prune_every`` steps on the
   last ``prune_buffer_size`` transitions, up to the library's ``max_skills``. At each pruning the normalisation
   follows the data (``refit=True``): it is refitted to the pruning buffer and every primitive's statistics are
   rebuilt from the buffer's labelled transitions, so that ``B`` and the embedding agree. With
   ``sphere_scale="auto"`` (default) the sphere scale is chosen there too, from the same transitions
   (:func:`~torchrl_sileo.world_model.choose_sphere_scale`: 3 folds by episode, 1-step validation error; on
   held-out DMControl data it beats ``sqrt(d)``, ``benchmarks/sphere_scale.md``).
4. **Honest metrics.** Every ``holdout_every``-th episode is never observed by the rotations; :meth:`SileoAgent.metrics`
   reports their 1- and 5-step prediction error against "no change", with freshly solved rotations, on the
   skill-phase steps of the skill planner (not those of the boosted agent's continuous envs).

**Dynamics space.** With ``dynamics_space="observation"`` (default, the paper's main path) the rotations act
on the sphere-embedded observations as above. With ``"latent"`` they act on TD-MPC2's own encoder latent, made a
sphere by :class:`~torchrl_sileo.latent.SimplexSphere` (the square roots of its SimNorm simplices, whole-vector
rotations, the groups renormalised): the policy encodes the observation once per skill plan, and TD-MPC2's
reward head and Q ensemble read the rotated latents directly (no encoding per imagined step). Two learners:

* ``latent_learner="generators"``: rotations ``exp(G_k)`` over a basis of ``num_generators``
  generators shared by every skill (:class:`~torchrl_sileo.latent.GeneratorRotations`), trained after each
  TD-MPC2 update by a second optimiser step on the same ``[B, H]`` slices
  (:class:`~torchrl_sileo.agents.rotation_step.RotationConsistencyStep`): the rho^t-weighted multi-step
  rotation consistency of :class:`~torchrl_sileo.latent.LatentRotationLoss` (``rotation_coef``: on the sphere
  and on the read-out latent), each
  transition labelled by its nearest primitive (Algorithm 1's EXTRACT), the held-out episodes left out, and
  (``rotation_label_tolerance``, default 1e-5) only the transitions whose action is a primitive's kept. With
  ``shape_encoder`` the term also trains TD-MPC2's encoder, so that it learns a latent in which skills are
  rotations. A pruning warm-starts its new primitives from the closed-form fit on the encoded pruning buffer and
  keeps the learned ones.
* ``latent_learner="learned_sphere"``: rotations over a sphere learned from TD-MPC2's latent: a
  :class:`~torchrl_sileo.latent.LearnedSphereEmbedding` onto S^(``sphere_dim`` - 1), its encoder and decoder
  ``sphere_hidden`` wide with a linear path beside each, and one generator per skill
  (:class:`~torchrl_sileo.latent.GeneratorRotations`). Each pruning trains it for ``sphere_steps`` Adam steps of
  :class:`~torchrl_sileo.agents.LearnedSphereFit` on the re-encoded pruning buffer, held-out episodes left out;
  the model is kept from one pruning to the next and fixed in between. A primitive the skill planner has executed
  learns from its executions, one not executed yet from the transitions that Algorithm 1's EXTRACT labels to it;
  a new primitive with neither is retired. The predictions are decoded and put back onto SimNorm's simplices
  (:class:`~torchrl_sileo.latent.SimNormProjection`) for TD-MPC2's heads. Fitted offline to walker agents'
  buffers, this model predicts the reward 2-3 steps ahead on held-out episodes better than no change, which the
  closed form does not (``benchmarks/RESULTS.md``); a fit costs about a minute on one CPU thread.
* ``latent_learner="wahba"`` (default): the paper's closed form per skill on latent pairs; the statistics are
  rebuilt from the re-encoded pruning buffer at each pruning (the encoder moves in between) and updated online
  from the encoded executed transitions. The default because it learns at the agent's budgets where the
  generators do not (``benchmarks/RESULTS.md``: at the walker transfer budget its held-out latent error is 0.76
  of no change's at one step, the generators' 1.08). Every skill turns the same ``subspace_dim``-dimensional
  subspace of the latent sphere (default 16; :class:`~torchrl_sileo.world_model.SubspaceRotations`:
  ``I + U (Q_k - I) U^T``, ``U`` refitted at each pruning to the re-encoded buffer's points, the ``Q_k`` solved
  in closed form from the same statistics): ``r (r - 1) / 2`` parameters per skill instead of ``n (n - 1) / 2``,
  usable from ``2 (r - 1)`` transitions instead of ``2 (n - 1)``, and a prediction step of ``2 n r + r^2``
  multiply-adds instead of ``n^2``. On three walker seeds it predicts as well as whole-sphere rotations
  (``subspace_dim=None``) and one plan costs 0.6-0.9x theirs (``benchmarks/RESULTS.md``). With
  ``reward_tune_steps`` each pruning then turns them further on the reward read off the rotated latents by
  TD-MPC2's reward head (:class:`~torchrl_sileo.agents.RewardTuning`), as TD-MPC2's reward loss trains its MLP.

Variants: ``continuous_envs`` (the paper's boosted agent plans some envs with TD-MPC2's continuous planner, their
actions recast to the nearest skill for the rotation updates); ``composites=False`` (in ``pruning``: no composite
skills); ``prune_sphere_map`` different from ``sphere_map`` (the walker "two projections" ablation: a pruning's
new rotations are fitted from the pruning buffer under one sphere map, then updated online under the other).
"""

from __future__ import annotations

import dataclasses
import logging
import warnings
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_sileo._validation import check_integer, check_one_of, check_real
from torchrl_sileo.agents.reward_tuning import RewardTuning
from torchrl_sileo.agents.rotation_step import RotationConsistencyStep
from torchrl_sileo.agents.skill_heads import SkillActionValue, SkillReward, SkillValue
from torchrl_sileo.agents.skill_policy import SkillPolicy
from torchrl_sileo.agents.sphere_fit import LearnedSphereFit
from torchrl_sileo.agents.tdmpc2 import TdMpc2Agent
from torchrl_sileo.imagination import prediction_error
from torchrl_sileo.latent import GeneratorRotations, LearnedSphereEmbedding, SimNormProjection, SimplexSphere
from torchrl_sileo.planners import DiscreteMPPIPlanner, UniformSkillPlanner
from torchrl_sileo.skills.data import recent_transitions
from torchrl_sileo.skills.library import SkillLibrary
from torchrl_sileo.skills.pruning import PruningConfig, PruningSummary, prune_skills
from torchrl_sileo.world_model import (
    RotationWorldModel,
    SphereScaleChoice,
    SubspaceRotations,
    choose_sphere_scale,
)

__all__ = [
    "DYNAMICS_SPACES",
    "LATENT_FORGETTING",
    "LATENT_LEARNERS",
    "LATENT_TERMINAL",
    "SileoAgent",
    "default_terminal",
]

#: Where the skills' rotations act, the sphere-embedded observation (the paper's main path) or TD-MPC2's latent.
DYNAMICS_SPACES = ("observation", "latent")
#: How rotations on TD-MPC2's latent are learned, by gradient over shared generators or in closed form per skill.
LATENT_LEARNERS = ("generators", "learned_sphere", "wahba")
#: The rotation statistics' decay per transition on TD-MPC2's latent (``forgetting=None``): on three walker seeds
#: it keeps the 5-step latent error at the 1-step one's, where no decay lets it drift to 1.3-2.2x of it
#: (``benchmarks/RESULTS.md``).
LATENT_FORGETTING = 0.99
#: The skill planner's terminal on TD-MPC2's latent (``terminal=None``), the last skill's action value. On six
#: walker seeds the agents trained and planning with it beat uniform skills in 51 of 60 paired episodes, those
#: with the state value after the last skill in 26 of 60 (``benchmarks/RESULTS.md``).
LATENT_TERMINAL = "skill"


def default_terminal(dynamics_space: str) -> str:
    """The skill planner's terminal when none is given (``terminal=None``) in ``dynamics_space``.

    Examples:
        >>> default_terminal("latent"), default_terminal("observation")
        ('skill', 'state')
    """
    return LATENT_TERMINAL if dynamics_space == "latent" else "state"


log = logging.getLogger(__name__)


class SileoAgent:
    """TD-MPC2 pre-training, then planning over pruned skills whose dynamics are rotations.

    Attributes:
        tdmpc2: the TD-MPC2 agent (its latent world model, losses, optimisers and continuous planner).
        simnorm_dim: the size of TD-MPC2's SimNorm groups (what makes its latent a product of simplices).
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
        sphere_scale: the sphere map's scale: ``"auto"`` (default) chooses it from the pruning buffer at each
            pruning that refits the normalisation (the first, and every one with ``refit``); a positive number
            fixes it; ``None`` fixes it to ``sqrt(d)``.
        resolve_every: re-solve a skill's rotation after this many new transitions.
        forgetting: decay of the rotation accumulators per transition of a skill, in ``(0, 1]``; ``None``
            (default): 1 (no decay) in the observation space, :data:`LATENT_FORGETTING` on TD-MPC2's latent,
            where the encoder moves between prunings.
        identity_prior, min_transitions: the rotations' prior and usability rule (:class:`RotationWorldModel`).
        refit: refit the normalisation and every primitive's statistics at each pruning (see above).
        seed_steps: agent steps of the seed phase; ``fit_seed_phase=False`` (default) leaves them out of the
            first pruning.
        holdout_every: every this-many-th episode is held out of the rotations' updates (0: none).
        holdout_world_model: whether those episodes are held out of TD-MPC2's updates as well (its encoder,
            dynamics, reward head, Q ensemble and policy prior): :meth:`update` drops the slices drawn from them.
            Then the held-out metrics score TD-MPC2's MLP out of sample too, as they score the rotations; by
            default (``False``, the published agent) TD-MPC2 trains on every episode and its held-out errors are
            in-sample ones.
        continuous_envs: boolean mask of the envs that keep TD-MPC2's continuous planner (boosted agent).
        horizon, num_samples, num_elites, iterations, temperature, discount: the skill planner's settings.
        seed: seed of the clustering.
        dynamics_space: one of :data:`DYNAMICS_SPACES` (see "Dynamics space" above). Defaults to
            ``"observation"``; the sphere options (``sphere_map``, ``sphere_scale``, ``prune_sphere_map``) are
            those of the observation space and ignored with ``"latent"``.
        latent_dim, simnorm_dim: the size of TD-MPC2's latent and of its SimNorm groups (``"latent"`` only).
        latent_learner: one of :data:`LATENT_LEARNERS`. Defaults to ``"wahba"``.
        num_generators: size of the generators' shared basis (``latent_learner="generators"``). Defaults to 32.
        sphere_dim, sphere_hidden, sphere_steps: with ``latent_learner="learned_sphere"``, the size of the learned
            sphere's points, the width of its encoder and decoder, and the Adam steps of each pruning's fit.
            Defaults to 64, 512 and 200.
        subspace_dim: the size of the subspace every skill turns (``dynamics_space="latent"`` with
            ``latent_learner="wahba"`` only; ignored otherwise). Defaults to 16; ``None``, or at least
            ``latent_dim``: whole-sphere rotations. ``min_transitions`` then defaults to ``2 (subspace_dim - 1)``.
        rotation_coef, rotation_lr: weight and Adam learning rate of the rotation-consistency step (the
            encoder's learning rate is TD-MPC2's ``lr * enc_lr_scale``, read off its optimiser). Defaults to 1 and
            1e-3.
        shape_encoder: whether the rotation consistency also trains TD-MPC2's encoder. Defaults to ``True``.
        reward_tune_steps: with ``latent_learner="wahba"`` in a subspace, after each pruning's closed-form fit, this
            many Adam steps of :class:`~torchrl_sileo.agents.RewardTuning` on the pruning buffer's executed
            skill-phase windows (held-out episodes left out): each skill's rotation turned further so that TD-MPC2's
            reward head reads the reward off the rotated latents, as TD-MPC2's reward loss trains its MLP. Defaults
            to 0 (none).
        reward_tune_consistency: the weight of the sphere's consistency in that tuning
            (:class:`~torchrl_sileo.agents.RewardTuning`'s ``consistency_coef``): what holds the tuned rotations'
            latents near the observed ones. Defaults to 0.1.
        rotation_label_tolerance: the rotation-consistency step keeps only the transitions whose action is within
            this (largest absolute difference) of its nearest primitive's, the executed primitives; ``None``
            labels every transition of TD-MPC2's batch by its nearest primitive, the seed phase's and TD-MPC2's
            continuous actions included. The learned sphere's fit tells a primitive's executions by the same
            tolerance (``None``: every labelled transition). Defaults to 1e-5.
        terminal: what the skill planner's value module scores, one of
            :data:`~torchrl_sileo.planners.mppi.TERMINALS`: ``"state"``, ``skill_value`` after the last skill
            (TD-MPC2's form); ``"skill"``, ``skill_action_value`` (:class:`~torchrl_sileo.SkillActionValue`), the
            last skill's action value from the state before it. ``None`` (default): ``"state"`` in the observation
            space, :data:`LATENT_TERMINAL` on TD-MPC2's latent.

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
        sphere_scale: float | str | None = "auto",
        resolve_every: int | None = 64,
        forgetting: float | None = None,
        identity_prior: float = 2.0,
        min_transitions: int | None = None,
        refit: bool = True,
        seed_steps: int = 0,
        fit_seed_phase: bool = False,
        holdout_every: int = 10,
        holdout_world_model: bool = False,
        continuous_envs: torch.Tensor | None = None,
        horizon: int = 3,
        num_samples: int = 512,
        num_elites: int = 64,
        iterations: int = 6,
        temperature: float = 0.5,
        discount: float = 0.99,
        seed: int = 0,
        dynamics_space: str = "observation",
        latent_dim: int | None = None,
        simnorm_dim: int = 8,
        latent_learner: str = "wahba",
        num_generators: int = 32,
        subspace_dim: int | None = 16,
        rotation_coef: float = 1.0,
        rotation_lr: float = 1e-3,
        shape_encoder: bool = True,
        rotation_label_tolerance: float | None = 1e-5,
        terminal: str | None = None,
        reward_tune_steps: int = 0,
        reward_tune_consistency: float = 0.1,
        sphere_dim: int = 64,
        sphere_hidden: int = 512,
        sphere_steps: int = 200,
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
        self.refit = bool(refit)
        self.seed_steps = check_integer("seed_steps", seed_steps, minimum=0)
        self.fit_seed_phase = bool(fit_seed_phase)
        self.holdout_every = check_integer("holdout_every", holdout_every, minimum=0)
        self.holdout_world_model = bool(holdout_world_model)
        self.prune_sphere_map = prune_sphere_map if prune_sphere_map != sphere_map else None
        if sphere_scale not in ("auto", None):
            sphere_scale = check_real("sphere_scale", sphere_scale, minimum=0.0, open_minimum=True)
        self.sphere_scale = sphere_scale
        self.last_scale_choice: SphereScaleChoice | None = None
        latent_model, prior, q_ensemble = (
            tdmpc2.loss.world_model,
            tdmpc2.loss.policy_prior,
            tdmpc2.loss.q_ensemble,
        )
        self.dynamics_space = check_one_of("dynamics_space", dynamics_space, DYNAMICS_SPACES)
        self.latent_learner = check_one_of("latent_learner", latent_learner, LATENT_LEARNERS)
        latent = self.dynamics_space == "latent"
        if forgetting is None:
            forgetting = LATENT_FORGETTING if latent else 1.0
        if terminal is None:
            terminal = default_terminal(self.dynamics_space)
        self.library = SkillLibrary(action_dim, max_skills=max_skills, max_length=max_length)
        self.simnorm_dim = simnorm_dim
        if latent:
            if latent_dim is None:
                raise ValueError("dynamics_space='latent' needs latent_dim, the size of TD-MPC2's latent.")
            embedding = SimplexSphere(latent_dim, simnorm_dim)
            primitives = None
            if self.latent_learner == "learned_sphere":
                sphere_dim = check_integer("sphere_dim", sphere_dim, minimum=2)
                embedding = LearnedSphereEmbedding(
                    latent_dim, sphere_dim, hidden=check_integer("sphere_hidden", sphere_hidden),
                    linear_path=True, readout=SimNormProjection(latent_dim, simnorm_dim),
                )  # fmt: skip
                primitives = GeneratorRotations(
                    max_skills, sphere_dim, identity_prior=identity_prior, forgetting=forgetting,
                    min_transitions=1 if min_transitions is None else min_transitions,
                )  # fmt: skip
            if subspace_dim is not None:
                subspace_dim = check_integer("subspace_dim", subspace_dim, minimum=2)
            if self.latent_learner == "wahba" and subspace_dim is not None and subspace_dim < latent_dim:
                primitives = SubspaceRotations(
                    max_skills, latent_dim, subspace_dim, identity_prior=identity_prior, forgetting=forgetting,
                    resolve_every=resolve_every,
                    min_transitions=2 * subspace_dim - 2 if min_transitions is None else min_transitions,
                )  # fmt: skip
            elif self.latent_learner == "generators":
                primitives = GeneratorRotations(
                    max_skills, latent_dim, num_generators=check_integer("num_generators", num_generators),
                    identity_prior=identity_prior, forgetting=forgetting,
                    min_transitions=1 if min_transitions is None else min_transitions,
                )  # fmt: skip
            self.dynamics = RotationWorldModel(
                latent_dim, library=self.library, embedding=embedding, primitives=primitives,
                resolve_every=resolve_every, forgetting=forgetting, identity_prior=identity_prior,
                min_transitions=min_transitions,
            )  # fmt: skip
            # the planner's state is TD-MPC2's latent, which the policy writes under the encoder's key
            self.dynamics.set_keys(
                observation=latent_model.encoder.out_keys[0], next_observation=("next", "latent")
            )
        else:
            self.dynamics = RotationWorldModel(
                observation_dim, library=self.library, sphere_map=sphere_map, normalization="fixed",
                sphere_scale=None if sphere_scale == "auto" else sphere_scale, resolve_every=resolve_every,
                forgetting=forgetting, identity_prior=identity_prior, min_transitions=min_transitions,
            )  # fmt: skip
        # composites are scored step by step: the dynamics writes the observation after each primitive step
        self.dynamics.set_keys(trajectory=("next", "skill_trajectory"))
        self.skill_reward = SkillReward(
            latent_model, self.library, q_ensemble, discount=discount, encoded=latent
        )
        self.skill_value = SkillValue(latent_model, prior, q_ensemble, encoded=latent)
        self.skill_action_value = SkillActionValue(
            latent_model, self.library, q_ensemble, discount=discount, encoded=latent
        )
        # the pruning ranks composites by the value of the buffer's observations
        self.observation_value = SkillValue(latent_model, prior, q_ensemble) if latent else self.skill_value
        if latent:
            for head in (self.skill_reward, self.skill_value, self.skill_action_value):
                head.set_keys(observation=self.dynamics.tensor_keys.observation)
        self.rotation_step: RotationConsistencyStep | None = None
        if latent and self.latent_learner == "generators":
            encoder = latent_model.encoder.module
            self.rotation_step = RotationConsistencyStep(
                self.dynamics, self.library, encoder, rho=tdmpc2.loss.rho, coef=rotation_coef, lr=rotation_lr,
                encoder_lr=tdmpc2.stepper.optimizer_model.param_groups[0]["lr"] if shape_encoder else None,
                grad_clip_norm=tdmpc2.grad_clip_norm, label_tolerance=rotation_label_tolerance,
            )  # fmt: skip
        self.sphere_fit: LearnedSphereFit | None = None
        self.label_tolerance = rotation_label_tolerance
        if latent and self.latent_learner == "learned_sphere":
            self.sphere_fit = LearnedSphereFit(
                check_integer("sphere_steps", sphere_steps), rho=tdmpc2.loss.rho
            )
        self.reward_tuning: RewardTuning | None = None
        if check_integer("reward_tune_steps", reward_tune_steps, minimum=0):
            if not latent or self.dynamics.primitives.subspace is None:
                raise ValueError(
                    "reward_tune_steps needs rotations that share a subspace of TD-MPC2's latent "
                    "(dynamics_space='latent', latent_learner='wahba' and subspace_dim below latent_dim), got "
                    f"dynamics_space={self.dynamics_space!r}, latent_learner={self.latent_learner!r}, "
                    f"subspace_dim={subspace_dim!r}."
                )
            self.reward_tuning = RewardTuning(
                reward_tune_steps, consistency_coef=reward_tune_consistency, rho=tdmpc2.loss.rho
            )
        self.skill_planner = DiscreteMPPIPlanner(
            self.dynamics, self.skill_reward,
            self.skill_action_value if terminal == "skill" else self.skill_value, horizon=horizon,
            discount=discount, num_samples=num_samples, num_elites=num_elites, iterations=iterations,
            temperature=temperature, terminal=terminal,
        )  # fmt: skip
        self.policy = SkillPolicy(
            tdmpc2.planner, self.skill_planner, self.library, continuous_envs=continuous_envs,
            encoder=latent_model.encoder if latent else None,
        )  # fmt: skip
        self.last_prune = 0
        self.last_summary: PruningSummary | None = None

    @property
    def planner(self) -> SkillPolicy:
        """Deprecated alias of ``policy`` (the collector's policy), kept for one release."""
        warnings.warn(
            "SileoAgent.planner is deprecated: use SileoAgent.policy.", DeprecationWarning, stacklevel=2
        )
        return self.policy

    @property
    def rotations(self) -> RotationWorldModel:
        """Deprecated alias of ``dynamics``, kept for one release."""
        warnings.warn(
            "SileoAgent.rotations is deprecated: use SileoAgent.dynamics.", DeprecationWarning, stacklevel=2
        )
        return self.dynamics

    # ----------------------------------------------------------------------------------------- learning
    def update(self, batch: TensorDictBase) -> TensorDictBase:
        """One TD-MPC2 update on real primitive transitions; with rotations learned by gradient on TD-MPC2's
        latent (and skills), then one rotation-consistency step on the same slices (``loss_rotation``).

        With ``holdout_world_model`` the ``[B, H]`` slices of held-out episodes are dropped first (a slice lies in
        one episode); when every slice is, nothing updates and the result is empty."""
        if self.holdout_world_model:
            batch = batch[~self.held_out(batch).any(-1)]
            if not batch.shape[0]:
                return TensorDict()
        out = self.tdmpc2.update(batch)
        if self.rotation_step is not None and bool(self.policy.skills_enabled):
            out.set("loss_rotation", self.rotation_step(batch, self.held_out(batch)))
        return out

    @property
    def observation_encoder(self) -> Callable[[torch.Tensor], torch.Tensor] | None:
        """What maps env observations ``(..., d)`` to the states the skill rotations act on: TD-MPC2's encoder
        (without gradient, as it is now) in the latent space; ``None`` in the observation space, where the
        rotations act on the observations themselves. :func:`~torchrl_sileo.match_skill_sets` reads it."""
        if self.dynamics_space != "latent":
            return None
        return torch.no_grad()(self.observation_value.encode)

    def _encoded(self, transitions: TensorDictBase) -> TensorDictBase:
        """Transitions under the dynamics' keys: TD-MPC2's latents of the observations in the latent space
        (:attr:`observation_encoder`), the observations themselves otherwise."""
        x, x_next = transitions.get("observation"), transitions.get(("next", "observation"))
        encode = self.observation_encoder
        if encode is not None:
            x, x_next = encode(x), encode(x_next)
        return self.dynamics.transitions_batch(x, transitions.get("skill"), x_next)

    @property
    def learns_by_gradient(self) -> bool:
        """Whether the rotations are learned by gradient (``latent_learner`` ``"generators"`` or
        ``"learned_sphere"``): then no closed-form solve or online statistics move them."""
        return self.rotation_step is not None or self.sphere_fit is not None

    def held_out(self, data: TensorDictBase) -> torch.Tensor:
        """Which transitions of ``data`` the rotations never observe: those of every ``holdout_every``-th episode,
        by the ``"episode"`` id the trainer stores (or the collector's ``("collector", "traj_ids")``)."""
        episode = _episodes(data)
        if not self.holdout_every:
            return torch.zeros_like(episode, dtype=torch.bool)
        return episode % self.holdout_every == self.holdout_every - 1

    def after_collect(self, data: TensorDictBase, step: int, buffer) -> dict | None:
        """Called by the trainer after each collected batch (as stored, with its ``"episode"`` ids): online
        rotation updates and pruning. Returns the pruning's scalars when a pruning ran, else ``None``.

        The first pruning comes at ``pretrain_steps``, or later while ``buffer`` holds nothing past the seed
        phase to fit (a buffer that receives whole episodes: until an episode that ends after it)."""
        if not bool(self.policy.skills_enabled):
            fitted_from = 0 if self.fit_seed_phase else self.seed_steps
            if step < self.pretrain_steps or _written(buffer) <= fitted_from:
                return None
            return self.prune(buffer, step, first=True)
        flat = data.reshape(-1)
        primitive = flat.get("primitive")
        executed = primitive >= 0
        observe = executed & ~self.held_out(flat)
        if bool(observe.any()) and not self.learns_by_gradient:  # they train in update() or at the prunings
            sel = flat[observe]
            self.dynamics.observe(self._encoded(sel.select("observation", ("next", "observation")).set(
                "skill", sel.get("primitive"))))  # fmt: skip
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
        """Run Algorithm 1 on the last ``prune_buffer_size`` transitions of ``buffer`` and fit its decision.

        The ``first`` pruning leaves out the first ``seed_steps`` transitions written to ``buffer`` (the seed
        phase's random actions) unless ``fit_seed_phase``. Returns the pruning's scalars for a logger (``pruning/...``).
        """
        data = recent_transitions(buffer, self.prune_buffer_size)  # (T,) or (envs, T): time last
        if first and not self.fit_seed_phase:
            # leave out the seed phase's uniformly random actions, the buffer's first seed_steps transitions: a
            # column of data holds one agent step per env
            envs = data.batch_size[:-1].numel()
            seed_columns = max(0, (self.seed_steps - (_written(buffer) - data.numel())) // envs)
            data = data[..., seed_columns:]
        observations = data.get("observation").reshape(-1, data.get("observation").shape[-1])
        shift = float("nan")
        latent = self.dynamics_space == "latent"
        if not first and self.refit and not latent:
            # how far the data has moved from the normalisation it replaces: median |z| / sqrt(d)
            old = self.dynamics.embedding
            shift = (
                float(((observations - old.loc) / old.scale).norm(dim=-1).median())
                / observations.shape[-1] ** 0.5
            )
        if (first or self.refit) and not latent:
            self.dynamics.fit_normalization(observations)
        generator = torch.Generator().manual_seed(self.seed + step)
        with torch.no_grad():
            summary = prune_skills(
                self.library, data, policy=self._policy_actions if first else None, value=self.observation_value,
                config=self.pruning, step=step, protected=protected, generator=generator,
            )  # fmt: skip
            # the held-out episodes are never fitted; with refit, every live primitive with transitions in the
            # buffer is refitted under the new normalisation (or the moved encoder), else only the new primitives
            # are; rotations learned by gradient are kept, and only new primitives get the closed-form warm start
            # (the learned sphere's are reset, then trained with the rest after the pruning)
            fitted = ~self.held_out(data.reshape(-1))
            transitions, episode = summary.transitions[fitted], _episodes(data.reshape(-1))[fitted]
            labelled = transitions.get("skill").unique()
            new = torch.tensor(summary.primitives, dtype=torch.long)
            refitted = self.refit and self.rotation_step is None
            skills = labelled[torch.isin(labelled, self.library.live_primitives() if refitted else new)]
            if self.sphere_fit is not None:
                # a new primitive's slot may hold a retired one's rotation: it starts again from the identity
                self.dynamics.reset(new)
            elif skills.numel():
                chosen = torch.isin(transitions.get("skill"), skills)
                self._fit_rotations(transitions[chosen], skills, episode[chosen], choose=first or self.refit)
            # a medoid that no executed action is nearest to has nothing to be fitted from
            self._retire_executing(new[~torch.isin(new, labelled)])
        tuned = (
            {}
            if self.reward_tuning is None
            else {"pruning/reward_tuning_windows": float(self._tune(data, step))}
        )
        if self.sphere_fit is not None:
            tuned["pruning/sphere_fit_windows"] = float(self._fit_sphere(data, step))
            untrained = new[~self.dynamics.primitives.planted[new]]
            if untrained.numel():  # nor has a new primitive that no transition of the fit was labelled to
                warnings.warn(
                    f"new primitives {untrained.tolist()} have no transition out of the held-out episodes to train "
                    "their rotations on: they are retired.",
                    stacklevel=2,
                )
                self._retire_executing(untrained)
        self.policy.skills_enabled.fill_(True)
        self.last_prune = step
        self.last_summary = summary
        not_usable = [
            k for k in summary.primitives if self.library.active[k] and not self.dynamics.primitive_usable[k]
        ]
        if not_usable:
            counts = self.dynamics.primitives.transitions[not_usable]
            warnings.warn(
                f"skills {not_usable} ({counts.tolist()} transitions) have too few transitions for a usable "
                f"rotation ({self.dynamics.primitives.min_transitions} needed): they are not usable until they have more.",
                stacklevel=2,
            )
        log.info(
            "pruning at step %d: %d primitives and %d composites added, %d retired, %d active, entropy %.3f",
            step, len(summary.primitives), len(summary.composites), len(summary.retired), summary.num_active,
            summary.occurrence_entropy,
        )  # fmt: skip
        return {**summary.as_dict(), "pruning/not_usable": float(len(not_usable)),
                "pruning/normalization_shift": shift,
                "pruning/sphere_scale": float("nan") if latent else self.dynamics.embedding.sphere_scale,
                **tuned}  # fmt: skip

    def _retire_executing(self, primitives: torch.Tensor) -> None:
        """Retire every active skill that executes one of ``primitives`` (the primitives themselves included)."""
        if primitives.numel():
            executing = self.library.active & torch.isin(self.library.sequence, primitives).any(-1)
            self.library.retire(executing.nonzero().flatten())

    @torch.no_grad()
    def _encode_pairs(self, flat: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """TD-MPC2's latents of ``flat``'s observations and next observations under the current encoder."""
        encode = self.observation_encoder
        return encode(flat.get("observation")), encode(flat.get(("next", "observation")))

    def _tune(self, data: TensorDictBase, step: int) -> int:
        """:attr:`reward_tuning` on the pruning buffer ``data``'s executed skill-phase transitions of usable
        primitives, held-out episodes left out, encoded by the current encoder; returns the windows."""
        flat, boundary = _in_time_order(data)
        primitive = flat.get("primitive").long()
        skill = primitive.clamp_min(0)
        valid = (primitive >= 0) & ~flat.get("continuous").bool() & ~self.held_out(flat)
        latent, next_latent = self._encode_pairs(flat)
        return self.reward_tuning(
            self.dynamics, self.skill_reward.reward, latent, flat.get("action"),
            flat.get(("next", "reward")).reshape(-1), skill, valid & self.dynamics.primitive_usable[skill].cpu(),
            boundary, next_latent=next_latent, generator=torch.Generator().manual_seed(self.seed + step),
        )  # fmt: skip

    def _fit_sphere(self, data: TensorDictBase, step: int) -> int:
        """:attr:`sphere_fit` on the pruning buffer ``data``, held-out episodes left out, encoded by the current
        encoder. Each step is labelled by the library's nearest primitive (Algorithm 1's EXTRACT); a primitive that
        the skill planner executed in the buffer (an action within ``rotation_label_tolerance`` of it) is learned
        from those executions alone, one never executed yet (every primitive at the first pruning, a new one at
        the others) from the steps labelled to it. Returns the windows."""
        flat, boundary = _in_time_order(data)
        skill, executed = self.library.executed_primitive(flat.get("action"), self.label_tolerance)
        valid = ~self.held_out(flat)
        executed &= valid
        has_executions = torch.zeros(self.library.max_skills, dtype=torch.bool)
        has_executions[skill[executed]] = True
        valid = executed | (valid & ~has_executions[skill])  # without a tolerance: every valid transition
        latent, next_latent = self._encode_pairs(flat)
        return self.sphere_fit(
            self.dynamics, latent, next_latent, skill, valid, boundary,
            generator=torch.Generator().manual_seed(self.seed + step),
        )  # fmt: skip

    def _fit_rotations(
        self, transitions: TensorDictBase, skills: torch.Tensor, episode: torch.Tensor, *, choose: bool
    ) -> None:
        """Fit the rotations of ``skills`` from their labelled ``transitions`` (encoded on TD-MPC2's latent, or
        on the observation sphere); with ``sphere_scale="auto"`` and ``choose``, choose the sphere scale from them
        first (3 folds by episode, or contiguous folds in time
        order while the buffer holds fewer than 3 episodes; the scale is kept with fewer than 3 transitions)."""
        if self.dynamics_space == "latent":
            encoded = self._encoded(transitions)
            if self.dynamics.primitives.subspace is not None:
                self.dynamics.fit_subspace(encoded)
            self.dynamics.fit(encoded, skills)
            if self.rotation_step is not None:
                self.dynamics.primitives.mark_learned(skills)  # usable at once, then trained by gradient
            return
        folds = 3
        if choose and self.sphere_scale == "auto" and transitions.numel() >= folds:
            by_episode = int(episode.unique().numel()) >= folds
            self.last_scale_choice = choose_sphere_scale(
                self.dynamics, transitions, skills, episode=episode if by_episode else None, folds=folds,
                sphere_map=self.prune_sphere_map,
            )  # fmt: skip
            return
        self.dynamics.fit(transitions, skills, sphere_map=self.prune_sphere_map)

    def uniform_skill_policy(self) -> SkillPolicy:
        """The same agent choosing uniformly among its usable skills instead of planning: the baseline its
        skill planner must beat (shares the library, the dynamics and TD-MPC2's continuous planner)."""
        policy = SkillPolicy(
            self.tdmpc2.planner, UniformSkillPlanner(self.dynamics, horizon=self.skill_planner.horizon),
            self.library, continuous_envs=self.policy.continuous_envs, encoder=self.policy.encoder,
        )  # fmt: skip
        policy.load_own_state_dict(self.policy.own_state_dict())
        return policy

    # ---------------------------------------------------------------------------------------- reporting
    def metrics(self, buffer=None) -> dict[str, float]:
        """Skills, composites, occurrence entropy, seconds per skill plan and the rotations' held-out error.

        ``skills/model_error_{1,5}_step`` is the mean L2 error (observation units, or TD-MPC2's latent under the
        current encoder with ``dynamics_space="latent"``) of open-loop predictions on the
        held-out episodes' skill-phase steps among the buffer's last 20 000 transitions (windows that stay in one
        episode and in the skill planner's steps, with usable skills), with freshly solved rotations;
        ``..._vs_no_change`` divides it by predicting no change on the same windows. nan when no window fits.
        ``skills/reward_error_{1,2,3}_step`` (and ``_mlp``, ``_no_change``, ``_observed``) score the reward
        predicted through TD-MPC2's heads on the same episodes (:meth:`_reward_errors`).
        """
        lib, policy = self.library, self.policy
        out = {
            "skills/primitives": float(lib.is_primitive.sum()),
            "skills/composites": float(lib.is_composite.sum()),
            "skills/occurrence_entropy": float(lib.occurrence_entropy()),
            "skills/planner_time_s": float(policy.planning_time) / max(int(policy.plans), 1),
        }
        for k in (1, 5):
            out[f"skills/model_error_{k}_step"] = out[f"skills/model_error_{k}_step_vs_no_change"] = float(
                "nan"
            )
        for k in (1, 2, 3):  # the same columns at every evaluation: nan until a held-out window fits
            for name in ("", "_no_change", "_mlp", "_observed"):
                out[f"skills/reward_error_{k}_step{name}"] = float("nan")
        if buffer is None or not bool(policy.skills_enabled) or not self.holdout_every:
            return out
        if not self.learns_by_gradient:  # rotations learned by gradient are what they are
            self.dynamics.solve()
        data = recent_transitions(buffer, 20_000)
        primitive, usable = data.get("primitive"), self.dynamics.usable_mask
        valid = (primitive >= 0) & ~data.get("continuous") & self.held_out(data)
        valid &= usable[primitive.clamp_min(0)]
        if not bool(valid.any()):
            return out
        spare = usable.nonzero()[0, 0]  # a usable index for the steps no window predicts with
        trajectory = self._encoded(
            data.select("observation", ("next", "observation")).set(
                "skill", torch.where(valid, primitive, spare)
            )
        ).set(("next", "done"), data.get(("next", "done")))
        for k in (1, 5):
            error = float(prediction_error(self.dynamics, trajectory, k, valid=valid))
            base = float(prediction_error(self.dynamics, trajectory, k, valid=valid, baseline=True))
            out[f"skills/model_error_{k}_step"] = error
            out[f"skills/model_error_{k}_step_vs_no_change"] = error / base if base > 0 else float("nan")
        out.update(self._reward_errors(data, trajectory, valid))
        return out

    @torch.no_grad()
    def _reward_errors(self, data: TensorDictBase, trajectory: TensorDictBase, valid: torch.Tensor) -> dict:
        """Mean absolute error of the reward ``k = 1, 2, 3`` steps ahead through TD-MPC2's reward head, on the
        held-out windows of :meth:`metrics`: the latent ``k`` steps on is imagined from the window's first
        observation by the skills' rotations (``skills/reward_error_{k}_step``), by TD-MPC2's own dynamics MLP
        with the actions executed (``..._mlp``) or left unchanged (``..._no_change``), then scored with the action
        executed at that step against the reward observed (none without actions and rewards in ``data``).
        ``..._observed`` encodes the observation actually reached ``k`` steps on: what a perfect prediction of the
        state would score through the same heads (TD-MPC2 trains its reward head on its dynamics' latents, so its
        MLP can score below it)."""
        if data.get("action", None) is None or data.get(("next", "reward"), None) is None:
            return {}  # nothing to score: the errors stay nan
        world_model = self.tdmpc2.loss.world_model
        encode, reward = self.observation_value.encode, self.skill_reward.reward
        trajectory, valid = trajectory.reshape(-1, trajectory.shape[-1]), valid.reshape(-1, valid.shape[-1])
        data = data.reshape(-1, data.shape[-1])
        done = data.get(("next", "done")).reshape(valid.shape)
        keys, out = self.dynamics.tensor_keys, {}
        for k in (1, 2, 3):
            starts = valid.shape[-1] - k
            if starts <= 0:
                continue
            keep = torch.ones_like(valid[:, :starts])
            for j in range(k + 1):  # the k imagined steps and the scored one: executed, held out, one episode
                keep &= valid[:, j : j + starts]
            for j in range(k):
                keep &= ~done[:, j : j + starts]
            rows, cols = keep.nonzero(as_tuple=True)
            if not rows.numel():
                continue
            state = trajectory.get(keys.observation)[rows, cols]
            for j in range(k):
                state = self.dynamics.predict(state, trajectory.get(keys.skill)[rows, cols + j])
            latents = {
                "": state if self.dynamics_space == "latent" else encode(state),
                "_no_change": encode(data.get("observation")[rows, cols]),
                "_observed": encode(data.get("observation")[rows, cols + k]),
            }
            z = latents["_no_change"]
            for j in range(k):
                z = world_model.dynamics.module(z, data.get("action")[rows, cols + j])
            latents["_mlp"] = z
            action, target = data.get("action")[rows, cols + k], data.get(("next", "reward"))[rows, cols + k]
            for name, latent in latents.items():
                error = (reward(latent, action) - target.reshape(-1, 1)).abs().mean()
                out[f"skills/reward_error_{k}_step{name}"] = float(error)
        return out

    # ------------------------------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        """Everything learned, each network once: TD-MPC2, the library, the dynamics, the policy's own state and
        the rotation optimiser (rotations learned by gradient)."""
        state = {
            "tdmpc2": self.tdmpc2.state_dict(),
            "library": self.library.state_dict(),
            "dynamics": self.dynamics.state_dict(),
            "policy": self.policy.own_state_dict(),
            "last_prune": self.last_prune,
        }
        if self.rotation_step is not None:
            state["rotation_optimizer"] = self.rotation_step.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`."""
        self.tdmpc2.load_state_dict(state["tdmpc2"])
        self.library.load_state_dict(state["library"])
        self.dynamics.load_state_dict(state["dynamics"])
        self.policy.load_own_state_dict(state["policy"])
        self.last_prune = state["last_prune"]
        if self.rotation_step is not None:
            self.rotation_step.load_state_dict(state["rotation_optimizer"])


def _written(buffer) -> int:
    """The transitions ever written to a torchrl ``ReplayBuffer`` (each write of a 2-D storage is a row of envs)."""
    return buffer.write_count * buffer.storage.shape[1:].numel() if buffer.write_count else 0


def _in_time_order(data: TensorDictBase) -> tuple[TensorDictBase, torch.Tensor]:
    """A buffer ``data`` (time last) flat, each env's steps in time order one env after another, and after which of
    its transitions time jumps: an episode's end, or one env's steps giving way to the next's."""
    last = torch.zeros(data.shape, dtype=torch.bool)
    last[..., -1] = True
    flat = data.reshape(-1)
    return flat, flat.get(("next", "done")).reshape(-1).bool() | last.reshape(-1)


def _episodes(data: TensorDictBase) -> torch.Tensor:
    """The episode ids of ``data``: the ``"episode"`` the trainer stores, or the collector's
    ``("collector", "traj_ids")``."""
    episode = data.get("episode", None)
    episode = data.get(("collector", "traj_ids")) if episode is None else episode
    return episode.reshape(data.shape)
