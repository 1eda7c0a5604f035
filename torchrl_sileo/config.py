"""Typed configuration of the train recipe: one dataclass per config group, registered in hydra's ConfigStore.

The yaml files under ``configs/`` only select and override these dataclasses; the defaults live here, each with
the place in the official TD-MPC2 code it comes from (``tdmpc2/config.yaml``, ``tdmpc2/common/__init__.py``
``MODEL_SIZE``, ``tdmpc2/envs/``). A key that is not a field fails at composition, a bad value fails in
:func:`validate` before anything is built.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, OmegaConf

from torchrl_sileo.skills.pruning import PruningConfig

DMC_TASKS = {
    "walker-walk": ("walker", "walk"),
    "walker-run": ("walker", "run"),
    "dog-run": ("dog", "run"),
    "dog-walk": ("dog", "walk"),
    "humanoid-run": ("humanoid", "run"),
    "humanoid-walk": ("humanoid", "walk"),
}
BUFFER_STORES = ("episode", "step")  # TrainConfig.buffer_store: when a collected transition enters the buffer


@dataclass
class TaskConfig:
    """A DMControl task (state observations)."""

    name: str = MISSING  # "domain-task", a key of DMC_TASKS
    action_repeat: int = 2  # tdmpc2/envs/dmcontrol.py: each action is repeated for 2 physics steps
    episode_length: int = 500  # DMC's 1000-step time limit / action repeat 2 (env.max_episode_steps)


@dataclass
class ModelConfig:
    """Network sizes; the defaults are the official 5M model."""

    size: str = "5M"  # label only
    latent_dim: int = 512  # MODEL_SIZE[5]
    enc_dim: int = 256  # MODEL_SIZE[5]
    num_enc_layers: int = 2  # MODEL_SIZE[5]; the encoder has max(num_enc_layers - 1, 1) hidden layers
    mlp_dim: int = 512  # MODEL_SIZE[5]
    num_q: int = 5  # config.yaml num_q
    simnorm_dim: int = 8  # config.yaml simnorm_dim
    num_bins: int = 101  # config.yaml num_bins
    vmin: float = -10.0  # config.yaml vmin
    vmax: float = 10.0  # config.yaml vmax
    dropout: float = 0.01  # config.yaml dropout (first layer of each Q-function)
    log_std_min: float = -10.0  # config.yaml log_std_min
    log_std_max: float = 2.0  # config.yaml log_std_max


@dataclass
class SkillsConfig(PruningConfig):
    """SILEO's skills (paper, sections 3.2 and 4); read by the ``sileo*`` agents only.

    A :class:`~torchrl_sileo.skills.PruningConfig` (its fields are the pruning knobs, ``agent.skills.deviation``
    and so on) plus the agent's own skill settings; the defaults below are the paper's where it gives one.
    """

    min_distance: float = 0.1  # criterion: distance of a new medoid to the closest existing primitive
    pretrain_steps: int = (
        100_000  # TD-MPC2 pre-training before the first pruning (paper: a fraction of the run)
    )
    prune_every: int = 50_000  # the paper's pruning frequency, agent steps (0: prune once)
    prune_buffer_size: int = 50_000  # the paper's size of the buffer considered, transitions
    max_skills: int = 512  # library capacity (paper 4.2: at most 512 skills)
    max_length: int = 8  # longest composite, primitive steps
    sphere_map: str = "stereographic"  # sphere map of the rotation dynamics (paper A.1.1)
    prune_sphere_map: str | None = None  # walker "two projections" ablation: the pruning buffer's map
    # the sphere map's scale: auto (chosen from the pruning buffer at each pruning that refits the normalisation;
    # benchmarks/sphere_scale.md: better than sqrt(d) held out), a positive number, or null (sqrt(d)).
    # Typed Any: OmegaConf has no union of str and float.
    sphere_scale: Any = "auto"
    resolve_every: int = 64  # re-solve a skill's rotation after this many new transitions
    # decay of the rotation accumulators per transition (null: 1 in the observation space, 0.99 on the latent)
    forgetting: float | None = None
    identity_prior: float = 2.0  # B + prior * I: pseudo "no change" transitions per dimension (model quality)
    min_transitions: int | None = None  # transitions a fitted skill needs to be usable (None: 2 d)
    refit: bool = True  # refit the normalisation and every primitive's statistics at each pruning
    fit_seed_phase: bool = False  # True: the first pruning also fits the seed phase's random transitions
    holdout_every: int = (
        10  # every this-many-th episode is held out of the rotations (honest metrics; 0: none)
    )
    # true: those episodes are held out of TD-MPC2's updates too, so that its held-out errors are out of sample
    holdout_world_model: bool = False
    continuous_envs: int = 0  # boosted agent: envs that keep TD-MPC2's continuous planner (paper 4.2: 2 of 4)
    # rotations on TD-MPC2's latent (agent.dynamics_space=latent): by the closed form per skill (wahba), by
    # gradient over a shared basis of generators, or by gradient over a sphere learned from the latent, trained at
    # each pruning (learned_sphere; benchmarks/RESULTS.md)
    latent_learner: str = "wahba"  # wahba | generators | learned_sphere
    num_generators: int = 32  # size of the generators' basis shared by every skill (generators)
    # learned_sphere only: the size of the sphere's points, the width of its encoder and decoder, and the Adam
    # steps of each pruning's fit (about a minute at these sizes on one CPU thread)
    sphere_dim: int = 64
    sphere_hidden: int = 512
    sphere_steps: int = 200
    # wahba on the latent only (ignored otherwise): every skill turns the same subspace of this size (null, or
    # at least model.latent_dim: the whole sphere)
    subspace_dim: int | None = 16
    rotation_coef: float = 1.0  # weight of the rotation consistency (generators)
    rotation_lr: float = 1e-3  # Adam learning rate of the generators (the encoder's: lr * enc_lr_scale)
    shape_encoder: bool = True  # the rotation consistency also trains TD-MPC2's encoder
    # the rotation consistency keeps only transitions whose action is within this of a primitive's (null: every
    # transition, labelled by its nearest primitive; benchmarks/latent_agent/)
    rotation_label_tolerance: float | None = 1e-5
    # what the skill planner's value scores: state (V after the last skill, TD-MPC2's form) or skill (the last
    # skill's action value Q from the state before it: one imagined skill fewer; benchmarks/RESULTS.md); null:
    # state in the observation space, skill on the latent
    terminal: str | None = None
    # wahba in a subspace of the latent only: after each pruning, this many Adam steps turn each skill's rotation
    # further so that TD-MPC2's reward head reads the reward off its latents (0: none; benchmarks/RESULTS.md)
    reward_tune_steps: int = 0
    # the weight of the sphere's consistency in that tuning: what holds the tuned latents near the observed ones
    reward_tune_consistency: float = 0.1

    @property
    def pruning(self) -> PruningConfig:
        """The pruning knobs alone, as a :class:`~torchrl_sileo.skills.PruningConfig`."""
        return PruningConfig(**{f.name: getattr(self, f.name) for f in fields(PruningConfig)})


@dataclass
class StateRotationConfig:
    """:class:`~torchrl_sileo.agents.StateRotationDynamics`' settings, read with ``agent.dynamics=state_rotation``
    only (ours: no counterpart in the official code)."""

    generators: int = 8  # k, the learned skew-symmetric generators G_i (a plan's cost grows with k L^2)
    hidden: int = 64  # width of the MLP [z, a] -> hidden -> k of the generators' weights
    terms: int = 4  # Taylor terms of exp(A) u


@dataclass
class AgentConfig:
    """Planner, loss and optimiser settings of TD-MPC2 (all from tdmpc2/config.yaml)."""

    name: str = "tdmpc2"  # key of torchrl_sileo.agents.AGENTS
    horizon: int = 3  # horizon
    num_samples: int = 512  # num_samples
    num_elites: int = 64  # num_elites
    num_pi_trajs: int = 24  # num_pi_trajs
    iterations: int = 6  # iterations (+2 when the action dimension is >= 20, as tdmpc2.py)
    min_std: float = 0.05  # min_std
    max_std: float = 2.0  # max_std
    temperature: float = 0.5  # temperature
    batch_size: int = 256  # batch_size
    rho: float = 0.5  # rho
    consistency_coef: float = 20.0  # consistency_coef
    reward_coef: float = 0.1  # reward_coef
    value_coef: float = 0.1  # value_coef
    entropy_coef: float = 1e-4  # entropy_coef
    lr: float = 3e-4  # lr
    enc_lr_scale: float = 0.3  # enc_lr_scale
    grad_clip_norm: float = 20.0  # grad_clip_norm
    tau: float = 0.01  # tau
    discount: float | None = None  # None: tdmpc2.py _get_discount(episode_length) = 0.99 at 500 steps
    discount_denom: float = 5.0  # discount_denom
    discount_min: float = 0.95  # discount_min
    discount_max: float = 0.995  # discount_max
    buffer_size: int = 1_000_000  # buffer_size (transitions)
    # ours: the world model's dynamics: mlp (TD-MPC2's, the published agent), rotation (the latent rotated by the
    # action, torchrl_sileo.agents.ActionRotationDynamics; needs an even model.latent_dim) or state_rotation (rotated
    # by a generator of the latent and the action, torchrl_sileo.agents.StateRotationDynamics)
    dynamics: str = "mlp"
    # ours: the state rotation's generators, weight MLP and Taylor terms (read with agent.dynamics=state_rotation)
    state_rotation: StateRotationConfig = field(default_factory=StateRotationConfig)
    # ours, not in the official config: True plans the envs of a batch at once, runs only the two sampled
    # Q-functions of the value rules and uses a one-exp Mish (same algorithm); False is torchrl's TD-MPC2 as is.
    optimized: bool = True
    # ours, sileo agents only: where the skills' rotations act, the observation sphere (the paper's main path) or
    # TD-MPC2's own latent (its SimNorm groups made a sphere; the heads read the rotated latent directly)
    dynamics_space: str = "observation"  # observation | latent
    skills: SkillsConfig = field(default_factory=SkillsConfig)  # ours: SILEO's skills (sileo agents only)


@dataclass
class LoggerConfig:
    """Where metrics go besides ``eval.csv`` (always written)."""

    backend: str = "wandb"  # wandb | csv | none
    project: str | None = None  # wandb project; None keeps wandb offline (config.yaml wandb_project)
    entity: str | None = None  # wandb entity (config.yaml wandb_entity)
    group: str | None = None  # wandb group; None: in a hydra multirun, the sweep dir's name (one per sweep)
    log_every: int = 1000  # agent steps between training-metric logs


@dataclass
class TrainConfig:
    """Root config of ``recipes/train.py``."""

    task: TaskConfig = MISSING
    agent: AgentConfig = MISSING
    model: ModelConfig = MISSING
    logger: LoggerConfig = MISSING
    seed: int = 1  # seed
    steps: int = 10_000_000  # steps: agent steps (x action repeat = env steps)
    seed_steps: int | None = None  # None: max(1000, 5 * episode_length) as tdmpc2/envs/__init__.py
    num_envs: int = 1  # ours: training envs stepped together and planned as one batch
    # episode: an episode enters the replay buffer when it ends (online_trainer.py buffer.add(torch.cat(...)));
    # step (ours): every transition at once, the running episode then sampled as often as a whole stored one
    buffer_store: str = "episode"
    eval_every: int = 50_000  # eval_freq, agent steps
    eval_at_start: bool = True  # the official trainer also evaluates at step 0
    eval_episodes: int = 10  # eval_episodes (run as one batch of envs)
    eval_video: bool = (
        False  # save_video (official default true; off here): first eval episode, 64x64 (MUJOCO_GL)
    )
    checkpoint_every: int = 10_000  # ours: agent steps between checkpoints, at episode ends (0: at the end)
    resume: bool = False  # continue from <run_dir>/checkpoint (an error if there is none); false: a new run
    run_dir: str = "."  # outputs; hydra's run dir by default
    device: str = "cpu"  # torch device of the networks and of the replay buffer
    num_threads: int | None = None  # torch.set_num_threads (None: torch's default)
    progress: bool = True  # tqdm progress bar


def validate(cfg: TrainConfig) -> None:
    """Raise ``ValueError`` naming the first bad setting of a composed config."""

    def check(name: str, value: Any, ok: bool, want: str) -> None:
        if not ok:
            raise ValueError(f"{name} must be {want}, got {value!r}.")

    check("task.name", cfg.task.name, cfg.task.name in DMC_TASKS, f"one of {sorted(DMC_TASKS)}")
    for name in ("task.action_repeat", "task.episode_length", "agent.horizon", "agent.num_samples",
                 "agent.num_elites", "agent.iterations", "agent.batch_size", "agent.buffer_size",
                 "model.latent_dim", "model.mlp_dim", "model.enc_dim", "model.num_enc_layers", "model.num_q",
                 "model.simnorm_dim", "num_envs", "eval_episodes", "logger.log_every",
                 "agent.state_rotation.generators", "agent.state_rotation.hidden",
                 "agent.state_rotation.terms"):  # fmt: skip
        value = _get(cfg, name)
        check(name, value, isinstance(value, int) and value > 0, "a positive integer")
    check("num_threads", cfg.num_threads, cfg.num_threads is None or cfg.num_threads > 0,
          "null (torch's default) or a positive integer")  # fmt: skip
    check("model.num_bins", cfg.model.num_bins, cfg.model.num_bins >= 2, ">= 2")
    check("model.vmax", cfg.model.vmax, cfg.model.vmax > cfg.model.vmin, f"> model.vmin ({cfg.model.vmin})")
    _validate_device(cfg.device, check)
    for name in ("steps", "eval_every", "checkpoint_every"):
        value = _get(cfg, name)
        check(name, value, value >= 0, "non-negative")
    if cfg.seed_steps is not None:
        check("seed_steps", cfg.seed_steps, cfg.seed_steps >= cfg.agent.horizon + 1, "> agent.horizon")
    check("agent.num_elites", cfg.agent.num_elites, cfg.agent.num_elites <= cfg.agent.num_samples,
          f"<= agent.num_samples ({cfg.agent.num_samples})")  # fmt: skip
    check("agent.num_pi_trajs", cfg.agent.num_pi_trajs, 0 <= cfg.agent.num_pi_trajs <= cfg.agent.num_samples,
          f"in [0, agent.num_samples={cfg.agent.num_samples}]")  # fmt: skip
    from torchrl_sileo.agents.sileo import DYNAMICS_SPACES  # here: the agents package imports this module
    from torchrl_sileo.agents.tdmpc2 import DYNAMICS

    dynamics, latent, groups = cfg.agent.dynamics, cfg.model.latent_dim, cfg.model.simnorm_dim
    check("agent.dynamics", dynamics, dynamics in DYNAMICS, f"one of {', '.join(map(repr, DYNAMICS))}")
    check("model.latent_dim", latent, latent % groups == 0, f"a multiple of model.simnorm_dim ({groups})")
    check("agent.dynamics", dynamics, dynamics != "rotation" or latent % 2 == 0,
          f"'mlp' or 'state_rotation' unless model.latent_dim ({latent}) is even (the rotation turns "
          "latent_dim / 2 planes of SimNorm's sphere)")  # fmt: skip
    check("model.num_q", cfg.model.num_q, cfg.model.num_q >= 2, ">= 2")
    check("logger.backend", cfg.logger.backend, cfg.logger.backend in ("wandb", "csv", "none"),
          "one of 'wandb', 'csv', 'none'")  # fmt: skip
    check("buffer_store", cfg.buffer_store, cfg.buffer_store in BUFFER_STORES, f"one of {BUFFER_STORES}")
    group = cfg.logger.group
    check("logger.group", group, group is None or (isinstance(group, str) and 0 < len(group) <= 128),
          "null or a string of 1 to 128 characters (wandb's limit)")  # fmt: skip
    check("task.episode_length", cfg.task.episode_length, cfg.task.episode_length > cfg.agent.horizon,
          f"> agent.horizon ({cfg.agent.horizon})")  # fmt: skip

    check("agent.dynamics_space", cfg.agent.dynamics_space, cfg.agent.dynamics_space in DYNAMICS_SPACES,
          f"one of {DYNAMICS_SPACES}")  # fmt: skip
    sileo = cfg.agent.name.startswith("sileo")
    check("agent.dynamics_space", cfg.agent.dynamics_space, sileo or cfg.agent.dynamics_space == "observation",
          "'observation' for a TD-MPC2 agent (skill rotations belong to the sileo agents)")  # fmt: skip
    if sileo:
        _validate_skills(cfg, check)


def _validate_device(name: str, check) -> None:
    """The device must parse as a torch device, and a cuda or mps device must be present."""
    import torch

    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        device = None
    check("device", name, device is not None and device.type in ("cpu", "cuda", "mps"),
          "a torch device: 'cpu', 'cuda', 'cuda:<index>' or 'mps'")  # fmt: skip
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        check("device", name, (device.index or 0) < count,
              f"a CUDA device that torch finds (it finds {count})")  # fmt: skip
    elif device.type == "mps":
        check("device", name, torch.backends.mps.is_available(), "an available device (torch finds no mps)")


def _finite_number(value: Any) -> bool:
    """Whether a config value is a finite real number (an int or a float, not a bool)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _validate_skills(cfg: TrainConfig, check) -> None:
    sk = cfg.agent.skills
    for name in ("num_primitives", "max_skills", "pretrain_steps", "prune_buffer_size", "resolve_every"):
        value = getattr(sk, name)
        check(f"agent.skills.{name}", value, isinstance(value, int) and value > 0, "a positive integer")
    check("agent.skills.num_primitives", sk.num_primitives, sk.num_primitives <= sk.max_skills,
          f"<= agent.skills.max_skills ({sk.max_skills})")  # fmt: skip
    check("agent.skills.pretrain_steps", sk.pretrain_steps, sk.pretrain_steps < cfg.steps,
          f"< steps ({cfg.steps}), so that skills are used at all")  # fmt: skip
    check("agent.skills.pretrain_steps", sk.pretrain_steps, sk.pretrain_steps > seed_steps(cfg),
          f"> the seed steps ({seed_steps(cfg)}), so that the policy has trained and acted")  # fmt: skip
    check("agent.skills.identity_prior", sk.identity_prior, sk.identity_prior >= 0, ">= 0")
    check("agent.skills.holdout_every", sk.holdout_every, sk.holdout_every == 0 or sk.holdout_every >= 2,
          "0 (no held-out episodes) or >= 2")  # fmt: skip
    check("agent.skills.prune_every", sk.prune_every, sk.prune_every >= 0, "non-negative")
    check("agent.skills.max_length", sk.max_length, sk.max_length >= 2, ">= 2")
    maps = ("stereographic", "geodesic")
    check("agent.skills.sphere_map", sk.sphere_map, sk.sphere_map in maps, f"one of {maps}")
    check("agent.skills.prune_sphere_map", sk.prune_sphere_map, sk.prune_sphere_map in (None, *maps),
          f"null or one of {maps}")  # fmt: skip
    scale = sk.sphere_scale
    check("agent.skills.sphere_scale", scale,
          scale is None or scale == "auto" or (_finite_number(scale) and scale > 0),
          "'auto', null (sqrt(d)) or a positive finite number")  # fmt: skip
    check("agent.skills.continuous_envs", sk.continuous_envs, 0 <= sk.continuous_envs < cfg.num_envs,
          f"in [0, num_envs = {cfg.num_envs})")  # fmt: skip
    from torchrl_sileo.agents.sileo import LATENT_LEARNERS

    check("agent.skills.latent_learner", sk.latent_learner, sk.latent_learner in LATENT_LEARNERS,
          f"one of {LATENT_LEARNERS}")  # fmt: skip
    check("agent.skills.num_generators", sk.num_generators,
          isinstance(sk.num_generators, int) and sk.num_generators > 0, "a positive integer")  # fmt: skip
    for key in ("sphere_dim", "sphere_hidden", "sphere_steps"):
        value, least = getattr(sk, key), 2 if key == "sphere_dim" else 1
        check(
            f"agent.skills.{key}", value, isinstance(value, int) and value >= least, f"an integer >= {least}"
        )
    dim = sk.subspace_dim
    check("agent.skills.subspace_dim", dim, dim is None or (isinstance(dim, int) and dim >= 2),
          "null or an integer >= 2")  # fmt: skip
    check("agent.skills.rotation_coef", sk.rotation_coef, sk.rotation_coef >= 0, ">= 0")
    check("agent.skills.rotation_lr", sk.rotation_lr, sk.rotation_lr > 0, "> 0")
    tol = sk.rotation_label_tolerance
    check("agent.skills.rotation_label_tolerance", tol,
          tol is None or (_finite_number(tol) and tol >= 0), "null or a finite number >= 0")  # fmt: skip
    from torchrl_sileo.planners import TERMINALS

    check("agent.skills.terminal", sk.terminal, sk.terminal is None or sk.terminal in TERMINALS,
          f"one of {TERMINALS}, or null (the dynamics space's default)")  # fmt: skip
    steps = sk.reward_tune_steps
    check("agent.skills.reward_tune_steps", steps, isinstance(steps, int) and steps >= 0, "an integer >= 0")
    check("agent.skills.reward_tune_consistency", sk.reward_tune_consistency,
          _finite_number(sk.reward_tune_consistency) and sk.reward_tune_consistency >= 0, "a finite number >= 0")  # fmt: skip
    subspace = cfg.agent.dynamics_space == "latent" and sk.latent_learner == "wahba"
    subspace = subspace and dim is not None and dim < cfg.model.latent_dim
    check("agent.skills.reward_tune_steps", steps, steps == 0 or subspace,
          "0 unless the rotations share a subspace of TD-MPC2's latent (agent.dynamics_space=latent, "
          "agent.skills.latent_learner=wahba, agent.skills.subspace_dim below model.latent_dim)")  # fmt: skip
    if cfg.agent.dynamics_space == "latent":
        check("agent.skills.prune_sphere_map", sk.prune_sphere_map, sk.prune_sphere_map is None,
              "null with agent.dynamics_space=latent (the sphere of TD-MPC2's latent is fixed)")  # fmt: skip


def _get(cfg: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        cfg = getattr(cfg, part)
    return cfg


def config_dict(cfg: TrainConfig) -> dict:
    """``cfg`` as plain dicts and lists: what a checkpoint saves, a resume compares and the logger records."""
    return OmegaConf.to_container(OmegaConf.structured(cfg))


def seed_steps(cfg: TrainConfig) -> int:
    """Agent steps of uniformly random actions before training: ``max(1000, 5 * episode_length)`` by default."""
    return cfg.seed_steps if cfg.seed_steps is not None else max(1000, 5 * cfg.task.episode_length)


#: The overrides left out of a sweep run's folder name, because the path holds them already (seed, task, agent,
#: model size) or they have no effect on what a run computes.
SWEEP_DIR_EXCLUDED = frozenset({
    "seed", "task", "task.name", "agent", "agent.name", "model", "model.size", "sweep", "logger", "logger.backend",
    "logger.project", "logger.entity", "logger.group", "logger.log_every", "progress", "run_dir", "resume",
    "device", "num_threads",
})  # fmt: skip
_MAX_DIRNAME = 200  # a file name holds at most 255 bytes


def sweep_setting_dirname(sweep_dir: str, overrides: Sequence[str], params: dict | None = None) -> str:
    """The folder name of a sweep run's setting: its overrides of the swept keys, seed and
    :data:`SWEEP_DIR_EXCLUDED` left out (``"."`` when nothing but those is swept).

    The swept keys are those of ``hydra.sweeper.params`` and the sweep overrides (``key=a,b``) of the
    multirun's command line, read from ``<sweep_dir>/multirun.yaml`` (hydra's basic sweeper writes it before the
    first job); without that file, every override but the excluded ones counts. Keys are sorted, ``key=value`` joined
    by commas, as ``hydra.job.override_dirname``; a name longer than 200 characters is cut and ends with a hash
    of the whole, so two settings never share a folder. The ``sweep_setting`` resolver of
    ``configs/train.yaml``'s ``hydra.sweep.subdir``.

    Args:
        sweep_dir: ``hydra.sweep.dir``.
        overrides: the job's overrides (``hydra.overrides.task``), one value per key.
        params: ``hydra.sweeper.params``.

    Examples:
        >>> import tempfile
        >>> from omegaconf import OmegaConf
        >>> sweep = tempfile.mkdtemp()
        >>> OmegaConf.save({"hydra": {"overrides": {"task": ["seed=1,2", "budget=tiny"]}}}, f"{sweep}/multirun.yaml")
        >>> sweep_setting_dirname(sweep, ["seed=2", "agent.skills.deviation=3.0", "budget=tiny"],
        ...                       {"agent.skills.deviation": "1.0,3.0"})
        'agent.skills.deviation=3.0'
        >>> sweep_setting_dirname(sweep, ["seed=2", "budget=tiny"])
        '.'
        >>> sweep_setting_dirname("/no/multirun.yaml", ["seed=2", "budget=tiny"])
        'budget=tiny'
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    master = Path(sweep_dir) / "multirun.yaml"
    swept = None  # unknown: every override counts
    if master.exists():
        command_line = parser.parse_overrides(list(OmegaConf.load(master).hydra.overrides.task))
        swept = set(params or {}) | {o.key_or_group for o in command_line if o.is_sweep_override()}
    items = []
    for override in parser.parse_overrides(list(overrides)):
        key = override.key_or_group
        if key not in SWEEP_DIR_EXCLUDED and (swept is None or key in swept):
            items.append(f"{key}={override.get_value_element_as_str()}".replace("/", "_"))
    name = ",".join(sorted(items)) or "."
    if len(name) > _MAX_DIRNAME:
        name = f"{name[: _MAX_DIRNAME - 13]}-{hashlib.sha1(name.encode()).hexdigest()[:12]}"
    return name


# At import, not in register_configs: a launcher's job process (submitit, joblib) unpickles the task function,
# which imports this module, and resolves hydra.sweep.subdir there without running the recipe's module code.
OmegaConf.register_new_resolver("sweep_setting", sweep_setting_dirname, replace=True)


def register_configs() -> None:
    """Register the schemas; the yaml files in ``configs/`` extend them (``defaults: [<group>_schema]``).

    torchrl (its config package, imported for the TD-MPC2 module factories) and the hydra launcher plugins
    register nodes named like our ``configs/logger/*.yaml`` and ``configs/hydra/launcher/*.yaml``; hydra would
    validate our files against those schemas (a deprecated behaviour that warns or fails), so they are dropped
    from the store here: our files are complete configs.
    """
    import torchrl.trainers.algorithms.configs  # noqa: F401  (registers torchrl's nodes)
    from hydra.core.plugins import Plugins

    Plugins.instance()  # the one-time plugin scan registers the launchers' nodes

    cs = ConfigStore.instance()
    for name in ("wandb", "csv", "none"):
        cs.repo.get("logger", {}).pop(f"{name}.yaml", None)
    launchers = cs.repo.get("hydra", {}).get("launcher", {})
    for name in ("joblib", "submitit_local", "submitit_slurm"):
        launchers.pop(f"{name}.yaml", None)
    cs.store(name="train_schema", node=TrainConfig)
    cs.store(group="task", name="task_schema", node=TaskConfig)
    cs.store(group="agent", name="agent_schema", node=AgentConfig)
    cs.store(group="model", name="model_schema", node=ModelConfig)
    cs.store(group="logger", name="logger_schema", node=LoggerConfig)
