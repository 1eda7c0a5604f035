"""Skill pruning (SILEO, section 3.2, Algorithm 1): cluster actions into primitives, split overused skills.

:func:`prune_skills` edits the :class:`~torchrl_sileo.skills.SkillLibrary` (the owner of the skill graph) and
returns what it decided, a :class:`PruningSummary`: the new primitives with the transitions labelled to them,
the composites and the retirements. It does not touch any dynamics model: the caller fits the new primitives'
rotations from ``summary.labelled()`` (``RotationWorldModel.fit``), and composites follow from the library.
"""

from __future__ import annotations

import dataclasses
import logging
import warnings
from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_sileo._validation import (
    check_finite_tensor,
    check_integer,
    check_one_of,
    check_probability,
    check_real,
)
from torchrl_sileo.skills.clustering import kmedoids
from torchrl_sileo.skills.continuations import buffer_returns, split_overused
from torchrl_sileo.skills.data import as_transitions, primitive_transitions
from torchrl_sileo.skills.library import SkillLibrary
from torchrl_sileo.skills.occurrences import continues, label, occurrences, overuse_threshold

__all__ = ["PruningConfig", "PruningSummary", "prune_skills"]

logger = logging.getLogger(__name__)

THRESHOLDS = ("mean_std", "median_mad")


@dataclasses.dataclass
class PruningConfig:
    """The knobs of :func:`prune_skills`, each validated at construction.

    Attributes:
        num_primitives: K-medoids clusters per call (the paper uses 16).
        min_frequency: a cluster becomes a primitive when it holds at least this fraction of the transitions.
        min_distance: ... and its medoid is at least this far (Euclidean, action space) from every live
            primitive.
        threshold: ``"mean_std"`` (``mean + deviation * std`` of the occurrences, the paper's rule) or
            ``"median_mad"`` (``median + deviation * MAD``).
        deviation: the accepted deviation ``k`` of the threshold (paper: 2).
        min_continuation_fraction: a composite ``a then b`` is created when it occurs at least this fraction of
            ``a``'s occurrences.
        max_continuations: most composites created from one ``a`` per call (``None``: all that qualify).
        discount: discount of a composite's estimated return when a value module ranks them (``None``: 0.99,
            or the agent's discount).
        min_age: skills younger than this many steps are never retired.
        retire_unused: retire active skills that do not occur in the buffer.
        min_expected_occurrences: retirement needs evidence: it runs only when the buffer holds at least this
            many transitions per active skill, so that a skill used as often as the others would have been
            seen about this many times (the chance that a Poisson count of mean 5 is 0 is 0.7 %).
        composites: split overused skills into composites (``False``: the paper's ablation without them).
        kmedoids_kwargs: extra keyword arguments of :func:`~torchrl_sileo.skills.kmedoids`.
    """

    num_primitives: int = 16
    min_frequency: float = 0.01
    min_distance: float = 0.0
    threshold: str = "mean_std"
    deviation: float = 2.0
    min_continuation_fraction: float = 0.1
    max_continuations: int | None = None
    discount: float | None = None
    min_age: int = 0
    retire_unused: bool = True
    min_expected_occurrences: float = 5.0
    composites: bool = True
    kmedoids_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        check_integer("num_primitives", self.num_primitives)
        check_probability("min_frequency", self.min_frequency)
        check_probability("min_continuation_fraction", self.min_continuation_fraction)
        check_real("min_distance", self.min_distance, minimum=0.0)
        check_one_of("threshold", self.threshold, THRESHOLDS)
        check_real("deviation", self.deviation, minimum=0.0)
        if self.max_continuations is not None:
            check_integer("max_continuations", self.max_continuations)
        if self.discount is not None:
            check_probability("discount", self.discount, allow_zero=False)
        check_integer("min_age", self.min_age, minimum=0)
        check_real("min_expected_occurrences", self.min_expected_occurrences, minimum=0.0)


@dataclasses.dataclass
class PruningSummary:
    """What one :func:`prune_skills` call decided (:meth:`as_dict` gives scalars for a logger).

    Attributes:
        primitives, composites, retired: the skill ids added as primitives, added as composites and retired.
        transitions: the buffer's transitions ``(N,)`` (observation, next observation) with ``"skill"``, the
            live primitive nearest to the action executed (Algorithm 1's EXTRACT); :meth:`labelled` selects
            those of some skills, to fit their rotations.
        occurrence_entropy, num_active, num_transitions, threshold: the library after the call, the buffer's
            size and the last overuse threshold.
    """

    primitives: list[int]
    composites: list[int]
    retired: list[int]
    transitions: TensorDictBase
    occurrence_entropy: float
    num_active: int
    num_transitions: int
    threshold: float

    def labelled(self, skills: list[int] | torch.Tensor | None = None) -> TensorDictBase:
        """The transitions labelled to ``skills`` (default: the new primitives)."""
        skills = torch.as_tensor(self.primitives if skills is None else skills, dtype=torch.long)
        return self.transitions[torch.isin(self.transitions.get("skill"), skills.to(self.transitions.device))]

    def as_dict(self) -> dict[str, float]:
        """The decision as ``{name: scalar}``, for a logger."""
        return {
            "pruning/primitives_added": float(len(self.primitives)),
            "pruning/composites_added": float(len(self.composites)),
            "pruning/retired": float(len(self.retired)),
            "pruning/occurrence_entropy": self.occurrence_entropy,
            "pruning/num_active": float(self.num_active),
            "pruning/threshold": self.threshold,
        }


def prune_skills(
    library: SkillLibrary,
    data: TensorDictBase | Any,
    *,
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
    world_model: Any = None,
) -> PruningSummary:
    """Run SILEO's pruning (Algorithm 1) on a buffer of successive transitions.

    1. **Actions**: those stored with the observations, or ``policy(observation)`` when a policy is given.
    2. **CLUSTER**: :func:`~torchrl_sileo.skills.kmedoids` into ``num_primitives`` medoids.
    3. **Criterion** (the paper's two): a medoid becomes a primitive when its cluster holds at least
       ``min_frequency`` of the transitions and it lies at least ``min_distance`` from the closest live primitive
       (active, or retired but still executed by an active composite), and is not one of them.
    4. **Retirement** (repeated pruning), before anything is added so that freed slots take the new skills:
       active skills that do not occur in the buffer (counted with the accepted medoids' transitions set apart),
       are at least ``min_age`` steps old and are not ``protected`` are retired, when the buffer is large enough
       (``min_expected_occurrences``). One primitive always stays.
    5. **EXTRACT + BUILD**: the accepted medoids become primitives; every transition is labelled with the live
       primitive nearest to the action it *executed* (the stored action; the policy's where none is stored),
       and returned, so that the caller fits the new primitives' rotations from the transitions they explain.
    6. **GET OCCURRENCES** of every active skill in the buffer's trajectories (module
       :mod:`~torchrl_sileo.skills.occurrences`).
    7. **Composites** of the overused skills (module :mod:`~torchrl_sileo.skills.continuations`), ranked by the
       estimated return with a ``value`` module, by frequency otherwise.

    The library's occurrence counts are then set to the buffer's, so that the buffer size is the paper's third
    knob (with the pruning frequency and the accepted deviation).

    Args:
        library: the :class:`SkillLibrary` to extend (and retire from).
        data: a TensorDict of transitions with time last (``(T,)`` or ``(B, T)``) holding ``observation_key``,
            ``action_key`` (primitive actions), ``("next", observation_key)`` and, when present,
            ``("next", done_key)``, ``("next", reward_key)`` and ``("collector", "traj_ids")``; or a torchrl
            ``ReplayBuffer`` of such transitions (read in insertion order). Skill-level transitions written by
            ``SkillPruner`` (with ``("next", primitives_key)``) are first unrolled with
            :func:`~torchrl_sileo.skills.data.primitive_transitions`.

    Keyword Args:
        policy: optional TensorDict module writing ``action_key`` from ``observation_key``; its actions are
            clustered instead of the stored ones.
        value: optional TensorDict module writing ``value_key`` from ``observation_key``; ranks composites.
        config: the :class:`PruningConfig` (defaults when ``None``).
        step: the training step, stored as the new skills' creation step.
        protected: skill ids never retired (executing skills, the planner's current plan).
        generator: optional CPU generator of the clustering.
        world_model: deprecated: fit the decision yourself, ``world_model.fit(summary.labelled(),
            summary.primitives)``; given, that is done here.

    Returns:
        A :class:`PruningSummary`.

    Raises:
        ValueError: on an empty buffer, non-finite actions, or a policy or actions of the wrong size; the library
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
        >>> len(summary.primitives), lib.num_active >= 3, summary.transitions.shape
        (3, True, torch.Size([300]))
    """
    config = PruningConfig() if config is None else config
    td = as_transitions(data)
    if ("next", primitives_key) in td.keys(True):
        td = primitive_transitions(td, primitives_key=primitives_key, done_key=done_key)
    td, follows = continues(td, done_key)
    actions, executed = _actions(library, td, policy, observation_key, action_key)
    if protected is not None:
        protected = library.check_ids(torch.as_tensor(protected), "protected", allow_padding=True).flatten()
    backup = {k: v.clone() for k, v in library.state_dict().items()}
    try:
        summary = _prune(library, td, follows, actions, executed, value, config, step, protected, generator,
                         (observation_key, reward_key, value_key))  # fmt: skip
    except BaseException:
        library.load_state_dict(backup)
        raise
    if world_model is not None:
        warnings.warn(
            "prune_skills(world_model=...) is deprecated: fit the decision with "
            "world_model.fit(summary.labelled(), summary.primitives).",
            DeprecationWarning,
            stacklevel=2,
        )
        if summary.primitives:
            world_model.fit(summary.labelled(), summary.primitives)
    return summary


def _actions(library, td, policy, observation_key, action_key) -> tuple[torch.Tensor, torch.Tensor]:
    """Step 1: the actions to cluster and the actions executed, ``(N, action_dim)`` each, validated."""
    n = td.shape[0]
    stored = td.get(action_key, None)
    if policy is None and stored is None:
        raise ValueError(f"data has no actions at {action_key!r} and no policy was given.")
    out = []
    for source, actions in (("the policy's actions", None if policy is None else policy(td.select(observation_key).clone()).get(action_key)),
                            (f"data[{action_key!r}]", stored)):  # fmt: skip
        if actions is None:
            continue
        if actions.shape != (n, library.action_dim):
            raise ValueError(
                f"{source} must have shape ({n}, {library.action_dim}), got {tuple(actions.shape)}."
            )
        out.append(check_finite_tensor("actions", actions.detach().to(library.primitive_action)))
    return out[0], out[-1]


def _prune(
    library, td, follows, actions, executed, value, config, step, protected, generator, keys
) -> PruningSummary:
    observation_key, reward_key, value_key = keys
    n = actions.shape[0]
    # 2. CLUSTER, 3. criterion: frequent medoids, away from the live primitives and from each other.
    res = kmedoids(actions, min(config.num_primitives, n), generator=generator, **config.kmedoids_kwargs)
    accepted = torch.bincount(res.labels, minlength=res.medoids.shape[0]).double() / n >= config.min_frequency
    accepted &= ~(res.medoids.unsqueeze(1) == res.medoids.unsqueeze(0)).all(-1).tril(-1).any(1)
    live = library.live_primitives()
    if live.numel():
        nearest = torch.cdist(res.medoids, library.primitive_action[live]).min(1).values
        accepted &= (nearest >= config.min_distance) & (nearest > 0)
    candidates = res.medoids[accepted]
    # 4. Retirement first, so that the slots it frees can take the new skills.
    retired: list[int] = []
    if config.retire_unused and bool(library.active.any()):
        if n >= config.min_expected_occurrences * library.num_active:
            counts = occurrences(library, label(library, executed, candidates), follows).counts
            retired = _retire(library, counts, protected, config, step)
    # 5. EXTRACT + BUILD: the new primitives and the transitions labelled to them.
    new_primitives: list[int] = []
    for medoid in candidates:
        if not library.has_free_slot():
            warnings.warn(
                f"max_skills={library.max_skills} reached: remaining medoids dropped.", stacklevel=4
            )
            break
        new_primitives.append(library.add_primitive(medoid, step))
    if not bool(library.is_primitive.any()):
        raise ValueError("no primitive skill: no cluster met the criterion and the library has none.")
    labels = label(library, executed)
    transitions = td.select(observation_key, ("next", observation_key), strict=False).set("skill", labels)
    # 6. GET OCCURRENCES, 7. composites of the overused skills.
    occ = occurrences(library, labels, follows)
    returns = None if value is None else buffer_returns(td, value, observation_key, reward_key, value_key)
    if config.composites:
        composites, threshold = split_overused(library, occ, returns, config, step)
    else:
        composites, threshold = (
            [],
            overuse_threshold(occ.counts[library.active_ids()], config.threshold, config.deviation),
        )
    active = library.active_ids()
    library.set_occurrences(active, occ.counts[active].to(library.occurrences.dtype))
    summary = PruningSummary(
        primitives=new_primitives, composites=composites, retired=retired, transitions=transitions,
        occurrence_entropy=float(library.occurrence_entropy()), num_active=library.num_active,
        num_transitions=n, threshold=threshold,
    )  # fmt: skip
    logger.info("pruning: %s", summary.as_dict())
    return summary


def _retire(library, counts, protected, config, step) -> list[int]:
    """Retire the active skills that did not occur, are old enough and are not protected; one primitive stays."""
    candidates = library.active & (counts == 0) & (step - library.created_step >= config.min_age)
    if protected is not None:
        candidates[protected[protected >= 0]] = False
    ids = candidates.nonzero().squeeze(-1)
    if bool((library.is_primitive & ~candidates).sum() == 0):
        ids = ids[~library.is_primitive[ids]]
    if ids.numel():
        library.retire(ids)
    return ids.tolist()
