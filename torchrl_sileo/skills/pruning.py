"""Skill pruning (SILEO, section 3.2, Algorithm 1): cluster actions into primitives, split overused skills.

One call of :func:`prune_skills` on a buffer of successive transitions:

1. **Actions**: those stored with the observations, or ``policy(observation)`` when a policy is given.
2. **CLUSTER**: :func:`~torchrl_sileo.skills.kmedoids` into ``num_primitives`` medoids.
3. **Criterion** (the paper's two): a medoid becomes a primitive skill when its cluster holds at least
   ``min_frequency`` of the transitions and it lies at least ``min_distance`` from the closest live primitive
   (active, or retired but still executed by an active composite), and is not one of them.
4. **Retirement** (repeated pruning), before anything is added so that freed slots take the new skills: active
   skills that do not occur in the buffer (counted with the accepted medoids' transitions set apart), are at
   least ``min_age`` steps old and are not ``protected`` (executing, or in the planner's plan) are retired.
5. **EXTRACT + BUILD**: the accepted medoids become primitives; every transition is labelled with its nearest
   live primitive; with a world model, each new primitive's slot is reset, fed its transitions and solved,
   which gives its rotation. A skill without enough transitions for a unique rotation is kept, marked not
   unique, with a warning.
6. **Occurrences** of every active skill are counted in the buffer's trajectories: where its primitive sequence
   starts within one trajectory, less the positions its composites claimed (older composites claim first).
7. **Composites**: while a not yet split skill ``a`` occurs more than the threshold (``mean + deviation * std``
   of the occurrences, or ``median + deviation * MAD``), each continuation ``b`` (a skill that follows ``a``)
   gives ``c = a then b`` when ``c`` occurs at least ``min_continuation_fraction`` of ``a``'s occurrences. With
   a value module the candidates are ranked by their estimated return ``sum_i gamma^i r_i + gamma^L V(s_L)``
   (the "most rewarding continuations"), otherwise by frequency; at most ``max_continuations`` per ``a``.
   ``c``'s occurrences are subtracted from ``a``'s. Every skill is split at most once per call and the library
   has at most ``max_skills`` slots, so the loop terminates.

The library's occurrence counts are then set to the buffer's counts, so that the buffer size is the paper's
third knob (with the pruning frequency and the accepted deviation).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.trainers import TrainerHookBase

from torchrl_sileo.skills.clustering import kmedoids
from torchrl_sileo.skills.library import SkillLibrary

if TYPE_CHECKING:
    from torchrl_sileo.world_model import RotationWorldModel

__all__ = ["PruningConfig", "PruningSummary", "SkillPruningHook", "primitive_transitions", "prune_skills"]

logger = logging.getLogger(__name__)

_MATCH_CHUNK = 4096


@dataclasses.dataclass
class PruningConfig:
    """The knobs of :func:`prune_skills`, each validated at construction.

    Attributes:
        num_primitives: K-medoids clusters per call (the paper uses 16).
        min_frequency: a cluster becomes a primitive when it holds at least this fraction of the transitions.
        min_distance: ... and its medoid is at least this far (Euclidean, action space) from every active
            primitive.
        threshold: ``"mean_std"`` (``mean + deviation * std`` of the occurrences, the paper's rule) or
            ``"median_mad"`` (``median + deviation * MAD``).
        deviation: the accepted deviation ``k`` of the threshold (paper: 2).
        min_continuation_fraction: a composite ``a then b`` is created when it occurs at least this fraction of
            ``a``'s occurrences.
        max_continuations: most composites created from one ``a`` per call (``None``: all that qualify).
        discount: discount of the estimated return of a composite when a value module is given.
        min_age: skills younger than this many steps are never retired.
        retire_unused: retire active skills that do not occur in the buffer.
        composites: split overused skills into composites (``False``: the paper's ablation without them).
        kmedoids_kwargs: extra keyword arguments of :func:`~torchrl_sileo.skills.kmedoids`.
    """

    num_primitives: int = 16
    min_frequency: float = 0.01
    min_distance: float = 0.0
    threshold: Literal["mean_std", "median_mad"] = "mean_std"
    deviation: float = 2.0
    min_continuation_fraction: float = 0.1
    max_continuations: int | None = None
    discount: float = 0.99
    min_age: int = 0
    retire_unused: bool = True
    composites: bool = True
    kmedoids_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.num_primitives, int) or self.num_primitives < 1:
            raise ValueError(f"num_primitives must be an integer >= 1, got {self.num_primitives!r}.")
        for name in ("min_frequency", "min_continuation_fraction"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value!r}.")
        if not (math.isfinite(self.min_distance) and self.min_distance >= 0):
            raise ValueError(f"min_distance must be finite and >= 0, got {self.min_distance!r}.")
        if self.threshold not in ("mean_std", "median_mad"):
            raise ValueError(f"threshold must be 'mean_std' or 'median_mad', got {self.threshold!r}.")
        if not (math.isfinite(self.deviation) and self.deviation >= 0):
            raise ValueError(f"deviation must be finite and >= 0, got {self.deviation!r}.")
        if self.max_continuations is not None and self.max_continuations < 1:
            raise ValueError(f"max_continuations must be >= 1 or None, got {self.max_continuations!r}.")
        if not 0.0 < self.discount <= 1.0:
            raise ValueError(f"discount must be in (0, 1], got {self.discount!r}.")
        if self.min_age < 0:
            raise ValueError(f"min_age must be >= 0, got {self.min_age!r}.")


@dataclasses.dataclass
class PruningSummary:
    """What one pruning call did, for logging (:meth:`as_dict` gives scalars)."""

    primitives: list[int]
    composites: list[int]
    retired: list[int]
    not_unique: list[int]
    occurrence_entropy: float
    num_active: int
    num_transitions: int
    threshold: float

    def as_dict(self) -> dict[str, float]:
        return {
            "pruning/primitives_added": float(len(self.primitives)),
            "pruning/composites_added": float(len(self.composites)),
            "pruning/retired": float(len(self.retired)),
            "pruning/not_unique": float(len(self.not_unique)),
            "pruning/occurrence_entropy": self.occurrence_entropy,
            "pruning/num_active": float(self.num_active),
            "pruning/threshold": self.threshold,
        }


# --------------------------------------------------------------------------- data
def _as_tensordict(data: Any) -> TensorDictBase:
    """A TensorDict of transitions in time order from a TensorDict or a torchrl ReplayBuffer."""
    if isinstance(data, TensorDictBase):
        return data
    if not (hasattr(data, "storage") and hasattr(data, "__len__")):
        raise ValueError(f"data must be a TensorDict or a torchrl ReplayBuffer, got {type(data).__name__}.")
    n = len(data)
    if n == 0:
        raise ValueError("data holds no transitions: the replay buffer is empty.")
    td = data[:n]
    # A full circular storage overwrites its oldest entries: start from the write cursor to keep time order.
    write_count = getattr(data, "write_count", n)
    cursor = write_count % n if write_count > n and td.ndim == 1 else 0
    return torch.cat([td[cursor:], td[:cursor]]) if cursor else td


def primitive_transitions(
    td: TensorDictBase,
    *,
    primitives_key: NestedKey = "primitives",
    observation_keys: list[NestedKey] | None = None,
    done_key: NestedKey = "done",
) -> TensorDictBase:
    """Unrolls skill-level transitions (as written by ``SkillPruner``) into the primitive transitions they ran.

    ``td`` has batch dims ``(..., T)`` and ``("next", primitives_key)`` of batch ``(..., T, max_length)``
    recorded with ``record_observations=True``. The result has batch ``(M,)``, in time order, with the
    observations before (the skill's start for the first primitive, the previous primitive's outcome after
    that) and after each primitive, its action, its reward, ``("next", done_key)`` on the last primitive of a
    skill that ended the episode, and ``("collector", "traj_ids")`` (the input's, or one id per leading row)
    so that trajectories stay apart.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv
        >>> from torchrl_sileo.skills import SkillLibrary, SkillPruner
        >>> lib = SkillLibrary(7, max_skills=4, max_length=2)
        >>> a = lib.add_primitive(torch.full((7,), 0.5), step=0)
        >>> ab = lib.add_composite(a, a, step=0)
        >>> rollout = TransformedEnv(ContinuousActionVecMockEnv(), SkillPruner(lib)).rollout(3)
        >>> prim = primitive_transitions(rollout)
        >>> prim.shape[0] == int(rollout["next", "skill_length"].sum())
        True
    """
    prim = td.get(("next", primitives_key))
    batch = td.batch_size
    dim = len(batch)
    valid = prim.get("valid")
    if observation_keys is None:
        observation_keys = [k for k in prim.keys(True, True) if k not in ("action", "reward", "valid")]
    out = TensorDict(batch_size=prim.batch_size, device=prim.device)
    for key in observation_keys:
        after = prim.get(key)
        before = torch.cat([td.get(key).unsqueeze(dim), after.narrow(dim, 0, after.shape[dim] - 1)], dim)
        out.set(key, before)
        out.set(("next", key), after)
    out.set("action", prim.get("action"))
    out.set(("next", "reward"), prim.get("reward"))
    last = valid & ~torch.cat([valid.narrow(dim, 1, valid.shape[dim] - 1), valid.new_zeros(*batch, 1)], dim)
    done = td.get(("next", done_key)).reshape(*batch, 1) & last
    out.set(("next", done_key), done.unsqueeze(-1))
    traj = td.get(("collector", "traj_ids"), None)
    if traj is None:
        rows = batch[:-1].numel()
        traj = torch.arange(rows, device=valid.device).reshape(*batch[:-1], 1).expand(batch)
    out.set(("collector", "traj_ids"), traj.reshape(batch).unsqueeze(-1).expand(valid.shape))
    return out.reshape(-1)[valid.reshape(-1)]


def _flatten(td: TensorDictBase, done_key: NestedKey) -> tuple[TensorDictBase, torch.Tensor]:
    """Flattens ``(..., T)`` transitions to ``(N,)`` and says which transition continues the previous one."""
    if td.batch_dims == 0:
        raise ValueError(
            f"data must have at least one batch dimension (time), got batch_size {td.batch_size}."
        )
    if td.batch_size.numel() == 0:
        raise ValueError(f"data holds no transitions, got batch_size {td.batch_size}.")
    time = td.batch_size[-1]
    flat = td.reshape(-1)
    n = flat.shape[0]
    follows = torch.ones(n, dtype=torch.bool, device=flat.device)  # follows[t]: transition t continues t - 1
    follows[torch.arange(0, n, time, device=flat.device)] = False
    done = flat.get(("next", done_key), None)
    if done is not None:
        done = done.reshape(n, -1).any(-1)
        follows[1:] &= ~done[:-1]
    traj = flat.get(("collector", "traj_ids"), None)
    if traj is not None:
        traj = traj.reshape(n)
        follows[1:] &= traj[1:] == traj[:-1]
    return flat, follows


def _windows(labels: torch.Tensor, follows: torch.Tensor, length: int) -> torch.Tensor:
    """``(N, length)`` primitive ids of the windows starting at each transition, ``-2`` where invalid."""
    n = labels.shape[0]
    idx = torch.arange(n, device=labels.device).unsqueeze(1) + torch.arange(length, device=labels.device)
    inside = idx < n
    idx = idx.clamp(max=n - 1)
    win = labels[idx]
    # A window is valid when each of its later transitions continues the previous one.
    ok = inside.clone()
    ok[:, 1:] &= follows[idx[:, 1:]]
    ok = ok.cumprod(1).bool()
    return torch.where(ok, win, torch.full_like(win, -2))


def _matches(
    windows: dict[int, torch.Tensor], sequences: torch.Tensor, lengths: torch.Tensor
) -> torch.Tensor:
    """``(S, N)`` bool: skill ``s`` (primitive sequence, ``-1`` padded) occurs at transition ``t``."""
    n = next(iter(windows.values())).shape[0]
    out = torch.zeros(sequences.shape[0], n, dtype=torch.bool, device=sequences.device)
    for length in lengths.unique().tolist():
        rows = (lengths == length).nonzero().squeeze(-1)
        seqs = sequences[rows, :length]
        win = windows[length]
        for start in range(0, n, _MATCH_CHUNK):
            chunk = win[start : start + _MATCH_CHUNK]
            out[rows, start : start + _MATCH_CHUNK] = (chunk.unsqueeze(0) == seqs.unsqueeze(1)).all(-1)
    return out


def _threshold(occ: torch.Tensor, config: PruningConfig) -> float:
    occ = occ.double()
    if config.threshold == "mean_std":
        return float(occ.mean() + config.deviation * occ.std(unbiased=False))
    median = occ.median()
    return float(median + config.deviation * (occ - median).abs().median())


# ------------------------------------------------------------------------ pruning
def prune_skills(
    library: SkillLibrary,
    data: TensorDictBase | Any,
    *,
    world_model: RotationWorldModel | None = None,
    policy: Callable[[TensorDictBase], TensorDictBase] | None = None,
    value: Callable[[TensorDictBase], TensorDictBase] | None = None,
    config: PruningConfig | None = None,
    step: int = 0,
    protected: torch.Tensor | None = None,
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
    reward_key: NestedKey = "reward",
    done_key: NestedKey = "done",
    value_key: NestedKey = "state_value",
    primitives_key: NestedKey = "primitives",
    generator: torch.Generator | None = None,
) -> PruningSummary:
    """Runs SILEO's pruning (Algorithm 1) on a buffer of successive transitions; see the module docstring.

    Args:
        library: the :class:`SkillLibrary` to extend (and retire from).
        data: a TensorDict of transitions with a time dimension last (``(T,)`` or ``(B, T)``), holding
            ``observation_key``, ``action_key`` (primitive actions), ``("next", observation_key)`` and, when
            present, ``("next", done_key)``, ``("next", reward_key)`` and ``("collector", "traj_ids")``; or a
            torchrl ``ReplayBuffer`` of such transitions (read in insertion order). Skill-level transitions
            written by ``SkillPruner`` (with ``("next", primitives_key)``) are first unrolled with
            :func:`primitive_transitions`.

    Keyword Args:
        world_model: optional :class:`~torchrl_sileo.RotationWorldModel` (same ``max_skills``, skill id ==
            slot): the new primitives' slots are reset, fed their transitions and solved; new composites get
            the product of their primitives' rotations. Uniqueness is then the world model's. Restored with
            the library on error.
        policy: optional TensorDict module writing ``action_key`` from ``observation_key``; its actions are
            clustered instead of the stored ones.
        value: optional TensorDict module writing ``value_key`` from ``observation_key``; ranks composites by
            estimated return.
        config: the :class:`PruningConfig` (defaults when ``None``).
        step: the training step, stored as the new skills' creation step.
        protected: skill ids never retired (executing skills, the planner's current plan).
        generator: optional CPU generator of the clustering.

    Returns:
        A :class:`PruningSummary`.

    Raises:
        ValueError: on an empty buffer, non-finite actions or a policy/actions of the wrong size; the library
            is left unchanged.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> g = torch.Generator().manual_seed(0)
        >>> centres = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
        >>> which = torch.randint(3, (300,), generator=g)
        >>> obs = torch.randn(300, 4, generator=g)
        >>> data = TensorDict(
        ...     {"observation": obs, "action": centres[which] + 0.01 * torch.randn(300, 2, generator=g),
        ...      ("next", "observation"): obs.roll(-1, 0)}, batch_size=[300])
        >>> lib = SkillLibrary(2, max_skills=32, max_length=4)
        >>> summary = prune_skills(lib, data, config=PruningConfig(num_primitives=3), generator=g)
        >>> len(summary.primitives), lib.num_active >= 3
        (3, True)
    """
    config = PruningConfig() if config is None else config
    td = _as_tensordict(data)
    if ("next", primitives_key) in td.keys(True):
        td = primitive_transitions(td, primitives_key=primitives_key, done_key=done_key)
    td, follows = _flatten(td, done_key)
    n = td.shape[0]
    if policy is not None:
        actions = policy(td.select(observation_key).clone()).get(action_key)
    else:
        actions = td.get(action_key, None)
        if actions is None:
            raise ValueError(f"data has no actions at {action_key!r} and no policy was given.")
    if actions.shape != (n, library.action_dim):
        source = "the policy's actions" if policy is not None else f"data[{action_key!r}]"
        raise ValueError(f"{source} must have shape ({n}, {library.action_dim}), got {tuple(actions.shape)}.")
    actions = actions.detach().to(library.primitive_action)
    if not bool(torch.isfinite(actions).all()):
        raise ValueError(
            f"actions must be finite, got {int((~torch.isfinite(actions)).any(1).sum())} bad rows."
        )
    if protected is not None:
        protected = library._check_ids(torch.as_tensor(protected), "protected", allow_padding=True).flatten()
    if world_model is not None:
        obs_dim = td.get(observation_key).shape[-1]
        if world_model.max_skills != library.max_skills or world_model.observation_dim != obs_dim:
            raise ValueError(
                f"world_model must have max_skills={library.max_skills} (the library's) and observation_dim="
                f"{obs_dim} (the data's), got {world_model.max_skills} and {world_model.observation_dim}."
            )
        if world_model.max_composite_length < library.max_length:
            raise ValueError(
                f"world_model.max_composite_length must be >= the library's max_length={library.max_length}, "
                f"got {world_model.max_composite_length}."
            )

    backup = {k: v.clone() for k, v in library.state_dict().items()}
    model_backup = (
        None if world_model is None else {k: v.clone() for k, v in world_model.state_dict().items()}
    )
    try:
        return _prune(
            library,
            td,
            follows,
            actions,
            world_model,
            value,
            config,
            step,
            protected,
            observation_key,
            reward_key,
            value_key,
            generator,
        )
    except BaseException:
        library.load_state_dict(backup)
        if model_backup is not None:
            world_model.load_state_dict(model_backup)
        raise


def _prune(
    library: SkillLibrary,
    td: TensorDictBase,
    follows: torch.Tensor,
    actions: torch.Tensor,
    world_model: RotationWorldModel | None,
    value: Callable[[TensorDictBase], TensorDictBase] | None,
    config: PruningConfig,
    step: int,
    protected: torch.Tensor | None,
    observation_key: NestedKey,
    reward_key: NestedKey,
    value_key: NestedKey,
    generator: torch.Generator | None,
) -> PruningSummary:
    n = actions.shape[0]
    # CLUSTER + criterion
    res = kmedoids(actions, min(config.num_primitives, n), generator=generator, **config.kmedoids_kwargs)
    freq = torch.bincount(res.labels, minlength=res.medoids.shape[0]).double() / n
    accepted = freq >= config.min_frequency
    # A medoid equal to an existing primitive, or to an earlier medoid (duplicate points), is never a new skill.
    same = (res.medoids.unsqueeze(1) == res.medoids.unsqueeze(0)).all(-1).tril(-1).any(1)
    accepted &= ~same
    live = _live_primitives(library)
    if live.numel():
        nearest = torch.cdist(res.medoids, library.primitive_action[live]).min(1).values
        accepted &= (nearest >= config.min_distance) & (nearest > 0)
    candidates = res.medoids[accepted]

    # Retirement (repeated pruning) comes first, so that the slots it frees can take the new skills: the
    # existing skills' occurrences are counted with the candidates' transitions set apart.
    retired: list[int] = []
    if bool(library.active.any()) and config.retire_unused:
        _, occ_all = _occurrences(library, _label(library, actions, candidates), follows)
        retired = _retire(library, occ_all, protected, config, step)

    new_primitives: list[int] = []
    for medoid in candidates:
        if not _has_free_slot(library):
            warnings.warn(
                f"max_skills={library.max_skills} reached: remaining medoids dropped.", stacklevel=3
            )
            break
        new_primitives.append(library.add_primitive(medoid, step))
    if not bool(library.is_primitive.any()):
        raise ValueError("no primitive skill: no cluster met the criterion and the library has none.")

    # EXTRACT + BUILD: label transitions with their nearest primitive; new skills' transitions feed the model.
    labels = _label(library, actions)
    not_unique = _build(library, td, labels, new_primitives, world_model, observation_key)
    (windows, positions), occ_all = _occurrences(library, labels, follows)

    values = _returns_inputs(td, value, observation_key, reward_key, value_key, n)
    if config.composites:
        composites, threshold = _split(
            library, windows, positions, occ_all, values, config, step, world_model
        )
    else:
        composites, threshold = [], _threshold(occ_all[library.active_ids()], config)
    active = library.active_ids()
    library.set_occurrences(active, occ_all[active].to(library.occurrences.dtype))
    summary = PruningSummary(
        primitives=new_primitives,
        composites=composites,
        retired=retired,
        not_unique=not_unique,
        occurrence_entropy=float(library.occurrence_entropy()),
        num_active=library.num_active,
        num_transitions=n,
        threshold=threshold,
    )
    logger.info("pruning: %s", summary.as_dict())
    return summary


def _occurrences(
    library: SkillLibrary, labels: torch.Tensor, follows: torch.Tensor
) -> tuple[tuple[dict[int, torch.Tensor], torch.Tensor], torch.Tensor]:
    """Where each active skill occurs in the labelled trajectories, and how often.

    A skill occurs where its primitive sequence starts, less the positions claimed by its composites
    (``c = a then b`` claims the positions of ``a`` that ``b`` follows; older composites claim first).
    Returns the windows by length, the ``(max_skills, N)`` positions and the ``(max_skills,)`` counts.
    """
    n = labels.shape[0]
    windows = {length: _windows(labels, follows, length) for length in range(1, library.max_length + 1)}
    # Retired skills still referenced by active composites are counted too: they are those composites' parents.
    active = library.active_ids()
    live = (library.active | library._referenced()).nonzero().squeeze(-1)
    positions = torch.zeros(library.max_skills, n, dtype=torch.bool, device=labels.device)
    positions[live] = _matches(windows, library.sequence[live], library.length[live])
    composites = active[library.parent[active] >= 0]
    for c in composites[library.created_step[composites].argsort(stable=True)].tolist():
        parent = int(library.parent[c])
        positions[c] &= positions[parent]
        positions[parent] &= ~positions[c]
    return (windows, positions), positions.sum(1).double()


def _live_primitives(library: SkillLibrary) -> torch.Tensor:
    """Ids of the primitives that can still be executed: active, or retired but part of an active composite."""
    live = (library.parent < 0) & (library.length == 1) & (library.active | library._referenced())
    return live.nonzero().squeeze(-1)


def _label(
    library: SkillLibrary, actions: torch.Tensor, candidates: torch.Tensor | None = None
) -> torch.Tensor:
    """The nearest live primitive of each action: active, or retired but still executed by an active composite.

    With ``candidates`` (medoids not added yet), actions nearest to a candidate get ``-3``, which no skill
    sequence matches.
    """
    ids = _live_primitives(library)
    reference = library.primitive_action[ids]
    if candidates is not None:
        reference = torch.cat([reference, candidates])
    if reference.shape[0] == 0:
        return torch.full((actions.shape[0],), -3, dtype=torch.long, device=actions.device)
    nearest = torch.cdist(actions, reference).argmin(1)
    apart = torch.full_like(nearest, -3)
    return (
        torch.where(nearest < ids.numel(), ids[nearest.clamp(max=max(ids.numel() - 1, 0))], apart)
        if ids.numel()
        else apart
    )


def _has_free_slot(library: SkillLibrary) -> bool:
    return bool((~library.active & ~library._referenced()).any())


def _build(
    library: SkillLibrary,
    td: TensorDictBase,
    labels: torch.Tensor,
    new_primitives: list[int],
    world_model: RotationWorldModel | None,
    observation_key: NestedKey,
) -> list[int]:
    """Feeds the new skills' transitions to the world model and solves their rotations; marks which are
    unique and returns the others."""
    if not new_primitives:
        return []
    new = torch.tensor(new_primitives, device=labels.device)
    mine = torch.isin(labels, new)
    counts = torch.bincount(labels[mine], minlength=library.max_skills)[new]
    if world_model is not None:
        slots = new.to(world_model.rotations.device)
        world_model.reset_skills(slots)  # a reused slot starts empty
        if bool(mine.any()):
            obs_key = world_model.observation_key
            batch = TensorDict(
                {
                    obs_key: td.get(observation_key)[mine],
                    world_model.skill_key: labels[mine],
                    ("next", obs_key): td.get(("next", observation_key))[mine],
                },
                batch_size=[int(mine.sum())],
            )
            world_model.observe(batch)
            world_model.solve(slots)
        unique = world_model.unique[slots].to(new.device)
        reason = "too few or too degenerate transitions for a unique rotation"
    else:
        obs_dim = td.get(observation_key).shape[-1]
        unique = counts >= obs_dim + 1  # d + 1 points on S^d span its ambient space (paper section 3.1)
        reason = f"fewer than {obs_dim + 1} transitions"
    library.mark_rotation_unique(new[unique])
    not_unique = new[~unique].tolist()
    if not_unique:
        warnings.warn(
            f"skills {not_unique} ({counts[~unique].tolist()} transitions) have {reason}: their rotations are "
            "not unique yet and they are marked so.",
            stacklevel=4,
        )
    return not_unique


def _retire(
    library: SkillLibrary,
    occ_all: torch.Tensor,
    protected: torch.Tensor | None,
    config: PruningConfig,
    step: int,
) -> list[int]:
    """Retires the active skills that did not occur, are old enough and are not protected."""
    candidates = library.active & (occ_all == 0) & (step - library.created_step >= config.min_age)
    if protected is not None:
        candidates[protected[protected >= 0]] = False
    ids = candidates.nonzero().squeeze(-1)
    # Keep at least one primitive: nothing could be executed otherwise.
    if bool((library.is_primitive & ~candidates).sum() == 0):
        ids = ids[~library.is_primitive[ids]]
    if ids.numel():
        library.retire(ids)
    return ids.tolist()


def _returns_inputs(
    td: TensorDictBase,
    value: Callable[[TensorDictBase], TensorDictBase] | None,
    observation_key: NestedKey,
    reward_key: NestedKey,
    value_key: NestedKey,
    n: int,
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Rewards ``(N,)`` and the value of each transition's next observation ``(N,)``, or ``None``."""
    if value is None:
        return None
    reward = td.get(("next", reward_key), None)
    reward = torch.zeros(n) if reward is None else reward.reshape(n, -1).sum(-1)
    nxt = TensorDict({observation_key: td.get(("next", observation_key))}, batch_size=[n])
    with torch.no_grad():
        v = value(nxt).get(value_key).reshape(n, -1)[:, 0]
    return reward.double(), v.double()


def _estimated_return(
    starts: torch.Tensor, length: int, values: tuple[torch.Tensor, torch.Tensor], config: PruningConfig
) -> torch.Tensor:
    """Mean over the start indices ``starts`` of ``sum_i gamma^i r_{t+i} + gamma^L V(s_{t+L})``."""
    reward, v = values
    if starts.numel() == 0:
        return torch.tensor(float("-inf"), dtype=torch.float64)
    idx = starts.unsqueeze(1) + torch.arange(length, device=starts.device)
    disc = config.discount ** torch.arange(length, dtype=torch.float64, device=starts.device)
    ret = (reward[idx] * disc).sum(1) + config.discount**length * v[idx[:, -1]]
    return ret.mean()


def _continuations(
    library: SkillLibrary, a: int, active: torch.Tensor, windows: dict[int, torch.Tensor], pos: torch.Tensor
) -> tuple[list[int], torch.Tensor, torch.Tensor] | None:
    """Candidate composites ``a then b``: the ``b`` whose first primitive follows ``a`` somewhere, whose
    composite fits in ``max_length`` and does not exist yet. Returns the ``b`` ids, sequences and lengths."""
    la = int(library.length[a])
    if la >= library.max_length:
        return None
    followers = windows[la + 1][pos, -1]
    followers = followers[followers >= 0].unique()
    lengths = library.length[active]
    ok = (lengths + la <= library.max_length) & torch.isin(library.sequence[active, 0], followers)
    conts = active[ok]
    if conts.numel() == 0:
        return None
    existing = {
        tuple(row[:n]) for row, n in zip(library.sequence[active].tolist(), lengths.tolist(), strict=True)
    }
    seq_a = library.sequence[a, :la].tolist()
    rows, bs = [], []
    for b, seq_b, lb in zip(
        conts.tolist(), library.sequence[conts].tolist(), library.length[conts].tolist(), strict=True
    ):
        seq = seq_a + seq_b[:lb]
        if tuple(seq) not in existing:
            rows.append(seq + [-1] * (library.max_length - len(seq)))
            bs.append(b)
    if not bs:
        return None
    padded = torch.tensor(rows, dtype=torch.long, device=active.device)
    return bs, padded, (padded >= 0).sum(1)


def _split(
    library: SkillLibrary,
    windows: dict[int, torch.Tensor],
    positions: torch.Tensor,
    occ_all: torch.Tensor,
    values: tuple[torch.Tensor, torch.Tensor] | None,
    config: PruningConfig,
    step: int,
    world_model: RotationWorldModel | None,
) -> tuple[list[int], float]:
    """The composite phase of Algorithm 1; returns the new composites and the last threshold."""
    composites: list[int] = []
    split: set[int] = set()
    threshold = float("nan")
    while True:
        active = library.active_ids()
        occ = occ_all[active]
        threshold = _threshold(occ, config)
        over = (occ > threshold) & ~torch.isin(active, torch.tensor(sorted(split), dtype=torch.long))
        if not bool(over.any()):
            break
        a = int(active[over][occ[over].argmax()])
        split.add(a)
        pos = positions[a].nonzero().squeeze(-1)  # a's unclaimed occurrences
        found = _continuations(library, a, active, windows, pos) if pos.numel() else None
        if found is None:
            continue
        bs, padded, lengths = found
        # hits[r, i]: candidate r occurs at a's occurrence pos[i].
        hits = torch.zeros(len(bs), pos.numel(), dtype=torch.bool, device=pos.device)
        for length in lengths.unique().tolist():
            rows = (lengths == length).nonzero().squeeze(-1)
            win = windows[length][pos]
            hits[rows] = (win.unsqueeze(0) == padded[rows, :length].unsqueeze(1)).all(-1)
        if values is not None:
            score = torch.stack(
                [_estimated_return(pos[hits[r]], int(lengths[r]), values, config) for r in range(len(bs))]
            )
        else:
            score = hits.sum(1).double()
        minimum = max(config.min_continuation_fraction * float(occ_all[a]), 1.0)
        free = torch.ones_like(pos, dtype=torch.bool)
        made = 0
        for row in score.argsort(descending=True, stable=True).tolist():
            # Claims are exclusive: better ranked composites take their positions from a first.
            claim = hits[row] & free
            count = float(claim.sum())
            if count < minimum:
                continue
            if config.max_continuations is not None and made >= config.max_continuations:
                break
            if not _has_free_slot(library):
                warnings.warn(
                    f"max_skills={library.max_skills} reached: composite search stopped.", stacklevel=4
                )
                return composites, threshold
            c = library.add_composite(a, bs[row], step)
            seq_c = library.sequence[c, : int(library.length[c])]
            unique = bool(library.rotation_unique[seq_c].all())
            if world_model is not None:
                world_model.reset_skills([c])
                # The rotation is the product of the primitives' rotations, once they all have one.
                if bool(world_model.defined[seq_c.to(world_model.defined.device)].all()):
                    world_model.set_composite(c, seq_c)
                unique = bool(world_model.unique[c])
            library.mark_rotation_unique([c], unique)
            composites.append(c)
            made += 1
            free &= ~claim
            positions[c, pos[claim]] = True
            positions[a, pos[claim]] = False
            occ_all[c] = count
            occ_all[a] -= count
    return composites, threshold


class SkillPruningHook(TrainerHookBase):
    """Prunes the skills every ``every`` collected frames from the trainer's replay buffer (torchrl trainer hook).

    Register it once on a :class:`torchrl.trainers.Trainer` (or torchrl's TD-MPC2 trainer):
    ``hook.register(trainer)`` adds it to the ``"post_steps"`` stage. At each call where the trainer's
    ``collected_frames`` has passed the next multiple of ``every``, the last ``buffer_size`` transitions of
    ``trainer.replay_buffer`` (all of them when ``None``) are pruned with :func:`prune_skills`. ``protected``
    is an optional callable returning the skill ids that must not be retired (e.g. the planner's plan). The
    summaries are kept in :attr:`summaries` for logging.

    Args:
        target: a :class:`SkillLibrary`, or a ``SkillPruner`` transform (its library and config, and its mask
            is refreshed after pruning).

    Keyword Args:
        every: pruning frequency in collected frames (the paper's first knob).
        buffer_size: number of most recent transitions considered (the paper's third knob).
        config: the :class:`PruningConfig` (the transform's, or the defaults, when ``None``).
        protected: optional callable returning the ids never retired.
        **prune_kwargs: forwarded to :func:`prune_skills` (``world_model``, ``policy``, ``value``, keys).

    Examples:
        >>> from torchrl_sileo.skills import SkillLibrary
        >>> hook = SkillPruningHook(SkillLibrary(6), every=10_000, buffer_size=50_000)
        >>> hook.state_dict()
        {'next_frame': 10000}
    """

    def __init__(
        self,
        target: Any,
        *,
        every: int,
        buffer_size: int | None = None,
        config: PruningConfig | None = None,
        protected: Callable[[], torch.Tensor] | None = None,
        **prune_kwargs: Any,
    ):
        if not isinstance(every, int) or every < 1:
            raise ValueError(f"every must be an integer >= 1, got {every!r}.")
        if buffer_size is not None and buffer_size < 1:
            raise ValueError(f"buffer_size must be >= 1 or None, got {buffer_size!r}.")
        library = target if isinstance(target, SkillLibrary) else getattr(target, "library", None)
        if not isinstance(library, SkillLibrary):
            raise ValueError(f"target must be a SkillLibrary or a SkillPruner, got {type(target).__name__}.")
        self.target = target
        self.library = library
        self.every = every
        self.buffer_size = buffer_size
        self.config = config if config is not None else getattr(target, "pruning", PruningConfig())
        self.protected = protected
        self.prune_kwargs = prune_kwargs
        self.next_frame = every
        self.summaries: list[PruningSummary] = []
        self._trainer = None

    def register(self, trainer: Any, name: str = "skill_pruning") -> None:
        self._trainer = trainer
        trainer.register_module(name, self)
        trainer.register_op("post_steps", self)

    def state_dict(self) -> dict[str, Any]:
        return {"next_frame": self.next_frame}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.next_frame = int(state_dict["next_frame"])

    def maybe_prune(self, replay_buffer: Any, frames: int) -> PruningSummary | None:
        """Prunes from ``replay_buffer`` if ``frames`` has reached the next pruning frame (for hand-written loops)."""
        if frames < self.next_frame or len(replay_buffer) == 0:
            return None
        self.next_frame = (frames // self.every + 1) * self.every
        data = _as_tensordict(replay_buffer)
        if self.buffer_size is not None and data.shape[0] > self.buffer_size:
            data = data[-self.buffer_size :]
        protected = self.protected() if self.protected is not None else None
        summary = prune_skills(
            self.library, data, config=self.config, step=frames, protected=protected, **self.prune_kwargs
        )
        if hasattr(self.target, "update_mask"):
            self.target.update_mask()
        self.summaries.append(summary)
        return summary

    def __call__(self) -> None:
        if self._trainer is None:
            raise RuntimeError("SkillPruningHook must be registered on a trainer (hook.register(trainer)).")
        self.maybe_prune(self._trainer.replay_buffer, int(self._trainer.collected_frames))
