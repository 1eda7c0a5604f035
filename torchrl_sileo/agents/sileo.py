"""The SILEO agent: torchrl's TD-MPC2 plus skills whose dynamics are rotations (paper, sections 3.2 and 4).

A short composition of the package's modules:

1. **Pre-training.** TD-MPC2 (:class:`~torchrl_sileo.agents.tdmpc2.TdMpc2Agent`) acts and learns for
   ``pretrain_steps`` agent steps.
2. **Skills.** At the end of pre-training :func:`~torchrl_sileo.skills.prune_skills` clusters the policy's
   actions on the replay buffer into ``num_primitives`` primitive skills and fits their rotations in a
   :class:`~torchrl_sileo.RotationWorldModel` (observation space, normalised with the buffer's statistics).
3. **Downstream.** The agent acts through a :class:`~torchrl_sileo.DiscreteMPPIPlanner` over the skill
   library, with the rotations as dynamics and TD-MPC2's reward head and Q ensemble on the encoded predicted
   observations as reward and terminal value (:mod:`~torchrl_sileo.agents.skill_heads`). TD-MPC2 keeps
   training on the real primitive transitions; the rotations are updated online from the executed
   transitions; pruning repeats every ``prune_every`` steps on the last ``prune_buffer_size`` transitions, up
   to the library's ``max_skills``.

Variants: ``continuous_envs`` (the paper's boosted agent plans half of its envs with TD-MPC2's continuous
planner, their actions recast to the nearest skill for the rotation updates); ``composites=False`` (no
composite skills, set in ``pruning``); ``prune_sphere_map`` different from ``sphere_map`` (the walker "two projections" ablation:
rotations are built from the pruning buffer under one sphere map and updated online under the other).
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_sileo.agents.skill_heads import SkillReward, SkillValue
from torchrl_sileo.agents.skill_policy import SkillPolicy
from torchrl_sileo.agents.tdmpc2 import TdMpc2Agent
from torchrl_sileo.planners import DiscreteMPPIPlanner
from torchrl_sileo.skills.library import SkillLibrary
from torchrl_sileo.skills.pruning import PruningConfig, PruningSummary, prune_skills
from torchrl_sileo.world_model import RotationWorldModel

__all__ = ["SileoAgent"]

log = logging.getLogger(__name__)


class SileoAgent:
    """TD-MPC2 pre-training, then planning over pruned skills whose dynamics are rotations.

    Args:
        tdmpc2: the TD-MPC2 agent (networks, losses, optimisers and continuous planner).
        observation_dim, action_dim: sizes of the env's observation and action.

    Keyword Args:
        pretrain_steps: agent steps of TD-MPC2 before the first pruning.
        prune_every: agent steps between prunings after the first (0: prune once).
        prune_buffer_size: transitions of the buffer considered by a pruning (the paper's third knob).
        pruning: the :class:`~torchrl_sileo.skills.PruningConfig` (primitives, criterion, accepted deviation).
        max_skills, max_length: the library's capacity and longest composite.
        sphere_map: the sphere map of the rotation dynamics; ``prune_sphere_map`` the one of the pruning
            buffer (the same by default).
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
        >>> agent.library.num_active, bool(agent.planner.skills_enabled)
        (0, False)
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
        for name, value in (("pretrain_steps", pretrain_steps), ("prune_buffer_size", prune_buffer_size)):
            if value <= 0:
                raise ValueError(f"{name} must be positive, got {value}.")
        if prune_every < 0:
            raise ValueError(f"prune_every must be >= 0, got {prune_every}.")
        self.pruning = pruning or PruningConfig()
        if self.pruning.num_primitives > max_skills:
            raise ValueError(
                f"pruning.num_primitives ({self.pruning.num_primitives}) must not exceed max_skills ({max_skills})."
            )
        self.tdmpc2 = tdmpc2
        self.pretrain_steps = pretrain_steps
        self.prune_every = prune_every
        self.prune_buffer_size = prune_buffer_size
        self.seed = seed
        wm, pi, qs = tdmpc2.loss.world_model, tdmpc2.loss.policy_prior, tdmpc2.loss.q_ensemble
        self.library = SkillLibrary(action_dim, max_skills=max_skills, max_length=max_length)
        model_kwargs = {"normalization": "fixed", "resolve_every": resolve_every, "forgetting": forgetting,
                        "max_composite_length": max_length}  # fmt: skip
        self.rotations = RotationWorldModel(
            observation_dim, max_skills, sphere_map=sphere_map, **model_kwargs
        )
        self.prune_rotations = (
            self.rotations
            if prune_sphere_map in (None, sphere_map)
            else RotationWorldModel(observation_dim, max_skills, sphere_map=prune_sphere_map, **model_kwargs)
        )
        self.skill_reward = SkillReward(wm, self.library, qs, discount=discount)
        self.skill_value = SkillValue(wm, pi, qs)
        self.skill_planner = DiscreteMPPIPlanner(
            self.rotations, self.skill_reward, self.skill_value, horizon=horizon, discount=discount,
            num_samples=num_samples, num_elites=num_elites, iterations=iterations, temperature=temperature,
        )  # fmt: skip
        self.planner = SkillPolicy(
            tdmpc2.planner, self.skill_planner, self.library, continuous_envs=continuous_envs
        )
        self.last_prune = 0
        self.last_summary: PruningSummary | None = None

    # ----------------------------------------------------------------------------------------- learning
    def update(self, batch: TensorDictBase) -> TensorDictBase:
        """One TD-MPC2 update on real primitive transitions."""
        return self.tdmpc2.update(batch)

    def after_collect(
        self, data: TensorDictBase, step: int, buffer, run_dir: Path | None = None
    ) -> dict | None:
        """Called by the trainer after each collected batch: online rotation updates and pruning.

        Returns the pruning summary's scalars when a pruning ran, else ``None``.
        """
        if not bool(self.planner.skills_enabled):
            if step < self.pretrain_steps:
                return None
            return self.prune(buffer, step, run_dir, first=True)
        flat = data.reshape(-1)
        primitive = flat.get("primitive")
        executed = primitive >= 0
        if bool(executed.any()):
            sel = flat[executed]
            self.rotations.observe(
                TensorDict(
                    {
                        "observation": sel.get("observation"),
                        "skill": sel.get("primitive"),
                        ("next", "observation"): sel.get(("next", "observation")),
                    },
                    batch_size=sel.batch_size,
                )  # fmt: skip
            )
            self.library.record(flat.get("skill")[flat.get("skill_start") & executed])
            self._sync_unique()
        if self.prune_every and step - self.last_prune >= self.prune_every:
            protected = flat.get("skill")[flat.get("skill") >= 0]
            return self.prune(buffer, step, run_dir, protected=protected)
        return None

    def _policy_actions(self, td: TensorDictBase) -> TensorDictBase:
        """TD-MPC2's policy prior (its mean) at the encoded observations: ``pi(omega)`` of Algorithm 1."""
        wm, pi = self.tdmpc2.loss.world_model, self.tdmpc2.loss.policy_prior
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            latent = wm.encoder(td.select("observation").clone()).get(wm.encoder.out_keys[0])
            action = pi(TensorDict({pi.in_keys[0]: latent}, batch_size=td.batch_size)).get("action")
        return td.set("action", action)

    def prune(
        self, buffer, step: int, run_dir: Path | None = None, *, first: bool = False, protected=None
    ) -> dict:
        """Run Algorithm 1 on the last ``prune_buffer_size`` transitions of ``buffer`` (see the module doc)."""
        data = _recent(buffer, self.prune_buffer_size)
        observations = data.get("observation").reshape(-1, data.get("observation").shape[-1])
        if first:
            for model in {id(m): m for m in (self.rotations, self.prune_rotations)}.values():
                model.fit_normalization(observations)
        config = self.pruning
        generator = torch.Generator().manual_seed(self.seed + step)
        with torch.no_grad():
            summary = prune_skills(
                self.library, data, world_model=self.prune_rotations,
                policy=self._policy_actions if first else None, value=self.skill_value, config=config,
                step=step, protected=protected, generator=generator,
            )  # fmt: skip
        self._sync_rotations(summary)
        self.planner.skills_enabled.fill_(True)
        self.last_prune = step
        self.last_summary = summary
        if run_dir is not None and self.library.num_active:
            graph_dir = Path(run_dir) / "skills"
            graph_dir.mkdir(parents=True, exist_ok=True)
            self.library.draw(graph_dir / f"graph_{step:08d}.png", title=f"skills at agent step {step}")
            self.library.to_json(graph_dir / f"graph_{step:08d}.json")
        log.info(
            "pruning at step %d: %d primitives and %d composites added, %d retired, %d active, entropy %.3f",
            step, len(summary.primitives), len(summary.composites), len(summary.retired), summary.num_active,
            summary.occurrence_entropy,
        )  # fmt: skip
        return summary.as_dict()

    def _sync_rotations(self, summary: PruningSummary) -> None:
        """Make the dynamics model's slots match the library after a pruning.

        The pruning fed and solved the new skills in ``prune_rotations``; with two projections their
        accumulators and the composites are copied into the dynamics model. Retired slots are cleared in both.
        """
        model, source = self.rotations, self.prune_rotations
        if summary.retired:
            for m in {id(m): m for m in (model, source)}.values():
                m.reset_skills(summary.retired)
        if source is not model:
            if summary.primitives:
                ids = torch.tensor(summary.primitives)
                model.accumulator.B[ids] = source.accumulator.B[ids]
                model.accumulator.count[ids] = source.accumulator.count[ids]
                model.solve(ids)
            for c in summary.composites:
                model.set_composite(c, self.library.sequence[c, : int(self.library.length[c])])
        self._sync_unique()

    def _sync_unique(self) -> None:
        """Copy the dynamics model's uniqueness flags to the library's active skills."""
        ids = self.library.active_ids()
        unique = self.rotations.unique[ids]
        self.library.mark_rotation_unique(ids[unique])
        self.library.mark_rotation_unique(ids[~unique], False)

    # ---------------------------------------------------------------------------------------- reporting
    def metrics(self, buffer=None) -> dict[str, float]:
        """Skills, composites, occurrence entropy, seconds per skill plan and the one-step model error.

        The model error is the mean squared error of the rotations' one-step predictions on the buffer's last
        2048 executed primitive steps (nan before skills exist), also as a ratio to predicting no change.
        """
        lib = self.library
        out = {
            "skills/primitives": float(lib.is_primitive.sum()),
            "skills/composites": float((lib.active & (lib.parent >= 0)).sum()),
            "skills/occurrence_entropy": float(lib.occurrence_entropy()),
            "skills/planner_time_s": self.planner.planning_time / max(self.planner.plans, 1),
        }
        out["skills/model_error"] = out["skills/model_error_vs_no_change"] = float("nan")
        if buffer is not None and bool(self.planner.skills_enabled):
            data = _recent(buffer, 2048).reshape(-1)
            data = data[data.get("primitive") >= 0]
            data = data[self.rotations.usable_mask[data.get("primitive")]]
            if data.numel():
                pred = self.rotations.predict(data.get("observation"), data.get("primitive"))
                err = (pred - data.get(("next", "observation"))).pow(2).mean()
                base = (data.get("observation") - data.get(("next", "observation"))).pow(2).mean()
                out["skills/model_error"] = float(err)
                out["skills/model_error_vs_no_change"] = float(err / base.clamp_min(1e-12))
        return out

    # ------------------------------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        """Everything learned: TD-MPC2, the library, the rotations and the policy's state."""
        return {
            "tdmpc2": self.tdmpc2.state_dict(),
            "library": self.library.state_dict(),
            "rotations": self.rotations.state_dict(),
            "prune_rotations": self.prune_rotations.state_dict(),
            "policy": self.planner.state_dict(),
            "last_prune": self.last_prune,
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`."""
        self.tdmpc2.load_state_dict(state["tdmpc2"])
        self.library.load_state_dict(state["library"])
        self.rotations.load_state_dict(state["rotations"])
        self.prune_rotations.load_state_dict(state["prune_rotations"])
        self.planner.load_state_dict(state["policy"])
        self.last_prune = state["last_prune"]


def _recent(buffer, size: int) -> TensorDictBase:
    """The last transitions of a torchrl ``LazyTensorStorage`` buffer in insertion order, time last.

    A 1-D storage gives ``(T,)`` with ``T = min(size, len)``; a 2-D ``(time, env)`` storage (several envs) gives
    ``(E, T)`` with ``T * E`` about ``size``.
    """
    storage = buffer.storage
    full = storage._storage
    per_row = full.shape[1 : storage.ndim].numel()
    rows, capacity = len(storage) // per_row, full.shape[0]
    count = min(-(-size // per_row), rows)
    if rows < capacity:
        index = torch.arange(rows - count, rows)
    else:
        index = (buffer._writer._cursor % capacity - count + torch.arange(count)) % capacity
    data = full[index]
    return data.transpose(0, 1) if storage.ndim == 2 else data
