"""Skill transfer between tasks: basis change, matching and substitution of skills (paper, 3.3 and 4.4).

Two agents that learned skills on two tasks (a *reference* task and the *current* one) each hold rotations
acting on their own embedding of observations on the sphere, ``p_ref(o)`` and ``p_cur(o)``. Section 3.3
compares them in three steps, each a function here:

1. :func:`estimate_basis_change` approximates one embedding by the other: the orthogonal map ``I`` with
   ``I p_ref(o) ~ p_cur(o)`` over shared observations (Wahba's problem again), a rotation by default and any
   element of O(n) on request, as section 3.3 allows: two independently learned encoders may differ by a
   reflection, and ``I R I^T`` is a rotation either way. Agents that embed observations the same way (same
   normalisation and sphere map) get the identity.
2. :func:`match_skill_sets` expresses the reference rotations in the current basis, ``I R I^T``, matches them to
   the current ones by Gale–Shapley on the geodesic distance (or the optimal assignment), and reports the task
   distance as mean ± std of the matched distances (Table 1's "action distance").
3. :func:`substitute_skills` replaces each matched current skill by its reference partner (the paper's
   "substituting the actions of the current task with their equivalent in the previous task"): its control
   (the primitive's action) and/or its dynamics (the accumulated Wahba statistics, conjugated by ``I``, so the
   rotation becomes ``I R I^T`` and online updates continue from the reference's data; a planted reference
   rotation without statistics is moved as is). Composites built on a
   substituted primitive follow.

A skill set is anything with a ``dynamics`` :class:`~torchrl_sileo.RotationWorldModel` and a ``library``
:class:`~torchrl_sileo.SkillLibrary` sharing slots: a :class:`~torchrl_sileo.SileoAgent`, or a
:class:`SkillSet`.
"""

from __future__ import annotations

import warnings
from typing import NamedTuple, Protocol

import torch

from torchrl_sileo.geometry import match_skills, wahba
from torchrl_sileo.geometry._checks import check_finite
from torchrl_sileo.skills.library import SkillLibrary
from torchrl_sileo.world_model import RotationWorldModel

__all__ = [
    "BasisChange",
    "SkillSet",
    "SkillTransfer",
    "estimate_basis_change",
    "match_skill_sets",
    "substitute_skills",
]

SUBSTITUTES = ("both", "actions", "rotations")  #: what substitute_skills may replace
BASES = ("estimate", "orthogonal", "identity")  #: the basis changes match_skill_sets knows
_GROUPS = ("SO", "O")


class HasSkills(Protocol):
    """A skill set: a dynamics model and a library whose slots agree (:class:`SkillSet`, ``SileoAgent``).

    A skill set whose rotations act on a learned latent of the observations (``SileoAgent`` with
    ``dynamics_space="latent"``) also has an ``observation_encoder`` (observations to the dynamics' states); the
    transfer then embeds observations through it.
    """

    dynamics: RotationWorldModel
    library: SkillLibrary


class SkillSet(NamedTuple):
    """The dynamics and the library of one task's skills, slot ``k`` of one being skill ``k`` of the other."""

    dynamics: RotationWorldModel
    library: SkillLibrary

    @property
    def rotations(self) -> RotationWorldModel:
        """Deprecated alias of ``dynamics``, kept for one release."""
        warnings.warn(
            "SkillSet.rotations is deprecated: use SkillSet.dynamics.", DeprecationWarning, stacklevel=2
        )
        return self.dynamics


class BasisChange(NamedTuple):
    """``rotation``: ``I`` in SO(n) (or O(n), see :func:`estimate_basis_change`) with ``I p_ref(o) ~ p_cur(o)``;
    ``residual``: the mean angle (radians) left between ``I p_ref(o)`` and ``p_cur(o)`` over the observations
    used (0 for the same embedding)."""

    rotation: torch.Tensor
    residual: torch.Tensor


class SkillTransfer(NamedTuple):
    """A matching of current skills to reference skills.

    ``pairs[i] = (current skill id, reference skill id)``, sorted by current id; ``distances[i]`` their geodesic
    distance in the current basis; ``mean`` and ``std`` the task distance (Table 1); ``basis`` the basis change;
    ``dimension`` the observation dimension d (the rotations are in SO(d + 1)).
    """

    pairs: torch.Tensor
    distances: torch.Tensor
    mean: torch.Tensor
    std: torch.Tensor
    basis: BasisChange
    dimension: int


def estimate_basis_change(
    reference_points: torch.Tensor, current_points: torch.Tensor, *, group: str = "SO"
) -> BasisChange:
    """The orthogonal map that best maps one embedding of observations onto another (paper, 3.3 and A.4).

    Args:
        reference_points: ``(N, n)`` unit vectors, the reference agent's embedding ``p_ref(o_i)``.
        current_points: ``(N, n)`` unit vectors, the current agent's embedding ``p_cur(o_i)`` of the same
            observations.

    Keyword Args:
        group: ``"SO"`` (default): ``I`` is a rotation, Wahba's problem, unique from ``n - 1`` points in general
            position. ``"O"``: ``I`` is any orthogonal map, the orthogonal Procrustes problem (as
            :func:`scipy.linalg.orthogonal_procrustes`), unique from ``n`` points; section 3.3 asks for
            ``I`` in O(n), and two independently learned encoders may well differ by a reflection, where the
            rotation nearest to the best map is ambiguous. ``I R I^T`` is a rotation in both cases.

    Returns:
        A :class:`BasisChange`.

    Raises:
        ValueError: on mismatched shapes, non-finite values, an unknown ``group``, or points that do not determine
            a unique map (a correlation of rank below ``n - 1`` for SO(n), ``n`` for O(n), as with too few points
            in general position; or, in SO(n), a best orthogonal map that is a reflection with an ambiguous nearest
            rotation). The map is computed in float64 and returned in the points' dtype.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import random_rotation
        >>> g = torch.Generator().manual_seed(0)
        >>> basis = random_rotation(5, generator=g, dtype=torch.float64)
        >>> points = torch.nn.functional.normalize(torch.randn(20, 5, generator=g, dtype=torch.float64), dim=-1)
        >>> change = estimate_basis_change(points, points @ basis.T)
        >>> torch.allclose(change.rotation, basis), float(change.residual) < 1e-6
        (True, True)
        >>> mirror = torch.diag(torch.tensor([-1.0, 1, 1, 1, 1], dtype=torch.float64))  # a reflection
        >>> change = estimate_basis_change(points, points @ mirror.T, group="O")
        >>> torch.allclose(change.rotation, mirror), float(change.residual) < 1e-6
        (True, True)
    """
    for name, points in (("reference_points", reference_points), ("current_points", current_points)):
        if points.ndim != 2:
            raise ValueError(f"{name} must have shape (N, n), got {tuple(points.shape)}.")
    if reference_points.shape != current_points.shape:
        raise ValueError(
            f"reference_points and current_points must have the same shape, got "
            f"{tuple(reference_points.shape)} and {tuple(current_points.shape)}."
        )
    if group not in _GROUPS:
        raise ValueError(f"group must be one of {list(_GROUPS)}, got {group!r}.")
    num, n = reference_points.shape
    # In float64: directions that an embedding uses only weakly (a learned encoder's) correlate at products of
    # small singular values, which a float32 correlation would round away.
    ref, cur = reference_points.double(), current_points.double()
    if group == "O":
        rotation, unique = _procrustes(ref, cur)
    else:
        rotation, unique = wahba(ref, cur, return_unique=True)
    if not bool(unique):
        values = torch.linalg.svdvals(cur.mT @ ref)
        rank = int((values > n * torch.finfo(ref.dtype).eps * values[0]).sum())
        needed = n if group == "O" else n - 1
        why = (
            f"the correlation of the two embeddings over the {num} observations has rank {rank} of {n} (at "
            f"least {needed} is needed in {group}({n})): too few observations in general position, or "
            "embeddings that do not share enough directions"
            if rank < needed
            else "the best orthogonal map between the two embeddings is a reflection, and the rotation nearest to "
            "it is not unique (the two weakest directions of the points' correlation are equally strong); "
            "group='O' looks for the orthogonal map itself"
        )
        raise ValueError(f"the basis change is not unique: {why}.")
    rotation = rotation.to(reference_points.dtype)
    return BasisChange(rotation, _mean_angle(reference_points @ rotation.mT, current_points))


def _procrustes(
    reference_points: torch.Tensor, current_points: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The orthogonal ``I`` minimising ``sum_i |I ref_i - cur_i|^2``: ``U V^T`` from the SVD of ``cur^T ref``,
    unique where that matrix has full rank."""
    check_finite(reference_points, "reference_points")
    check_finite(current_points, "current_points")
    profile = current_points.mT @ reference_points
    u, s, vh = torch.linalg.svd(profile)
    unique = s[-1] > profile.shape[-1] * torch.finfo(profile.dtype).eps * s[0]
    return u @ vh, unique


def _conjugate(basis: torch.Tensor, rotations: torch.Tensor) -> torch.Tensor:
    """``I X I^T``: matrices of the reference basis expressed in the current one (``I`` = ``basis``)."""
    return basis @ rotations.to(basis) @ basis.mT


def _mean_angle(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean angle (radians) between matched unit vectors, rows of ``a`` and ``b``."""
    return torch.arccos((a * b).sum(-1).clamp(-1.0, 1.0)).mean()


def _usable_primitives(skills: HasSkills, name: str) -> torch.Tensor:
    ids = skills.library.primitive_ids()
    ids = ids[skills.dynamics.primitive_usable[ids]]
    if ids.numel() == 0:
        raise ValueError(
            f"{name} has no primitive skill with a usable rotation: a primitive needs at least "
            f"{skills.dynamics.observation_dim} transitions in general position for a unique rotation "
            f"(prune first, or train longer)."
        )
    return ids


def match_skill_sets(
    current: HasSkills,
    reference: HasSkills,
    observations: torch.Tensor | None = None,
    *,
    method: str = "gale_shapley",
    basis: str = "estimate",
) -> SkillTransfer:
    """Match the current task's primitive skills to the reference task's, in a common basis.

    Only primitives whose rotation is usable (defined and unique) take part, as in the paper's section 4.4.
    Every skill of the smaller set is matched; with ``"gale_shapley"`` the current skills propose when the
    sets have the same size (see :func:`~torchrl_sileo.geometry.match_skills`).

    Args:
        current: the current task's skill set (an object with ``dynamics`` and ``library``).
        reference: the reference task's skill set.
        observations: ``(N, d)`` env observations embedded by both to estimate the basis change (for instance
            from both replay buffers), through each set's ``observation_encoder`` where it has one. ``None`` is
            allowed only when the two embed observations the same way (never assumed of two encoders); the
            basis change is then the identity.

    Keyword Args:
        method: ``"gale_shapley"`` (the paper's) or ``"optimal"``.
        basis: ``"estimate"`` (default: :func:`estimate_basis_change` on ``observations``, a rotation; the
            identity when the two embed observations the same way), ``"orthogonal"`` (the same in O(n),
            ``group="O"``: for two independently learned embeddings, which may differ by a reflection) or
            ``"identity"`` (compare the rotations as they are: exact
            for equal embeddings, and otherwise the approximation that both agents' observation spaces are one;
            with ``observations`` the residual tells how far apart the embeddings are).

    Returns:
        A :class:`SkillTransfer`.

    Examples:
        >>> import torch
        >>> from torchrl_sileo import RotationWorldModel, SkillLibrary
        >>> from torchrl_sileo.geometry import random_rotation
        >>> def skill_set(rotations):
        ...     model = RotationWorldModel(3, max_skills=4, normalization="none")
        ...     library = SkillLibrary(2, max_skills=4)
        ...     for r in rotations:
        ...         model.set_rotation(library.add_primitive(torch.randn(2), step=0), r)
        ...     return SkillSet(model, library)
        >>> rotations = random_rotation(4, (3,), generator=torch.Generator().manual_seed(0))
        >>> current, reference = skill_set(rotations), skill_set(rotations[[2, 0, 1]])
        >>> transfer = match_skill_sets(current, reference)
        >>> transfer.pairs.tolist(), float(transfer.mean) < 1e-3
        ([[0, 1], [1, 2], [2, 0]], True)
    """
    cur, ref = current.dynamics, reference.dynamics
    if cur.sphere_dim != ref.sphere_dim:
        raise ValueError(
            f"the two skill sets act on observations of different sizes ({cur.observation_dim} and "
            f"{ref.observation_dim}); a transfer needs the same observation space."
        )
    if basis not in BASES:
        raise ValueError(f"basis must be one of {list(BASES)}, got {basis!r}.")
    encoders = [getattr(skills, "observation_encoder", None) for skills in (current, reference)]
    points = None
    if observations is not None:
        if observations.ndim != 2 or (encoders[0] is None and observations.shape[-1] != cur.observation_dim):
            raise ValueError(
                f"observations must have shape (N, {cur.observation_dim}), got {tuple(observations.shape)}."
            )
        if not bool(torch.isfinite(observations).all()):
            raise ValueError("observations must be finite, got nan or inf values.")
        cur_points, ref_points = (
            skills.dynamics.embed(observations if encode is None else encode(observations))
            for skills, encode in zip((current, reference), encoders, strict=True)
        )
        points = ref_points.to(cur.rotations), cur_points
    eye = torch.eye(cur.sphere_dim, dtype=cur.rotations.dtype, device=cur.rotations.device)
    same = cur.embedding.same_as(ref.embedding) and encoders == [None, None]
    if basis != "identity" and points is not None:
        change = estimate_basis_change(*points, group="O" if basis == "orthogonal" else "SO")
    elif basis == "identity" or same:
        residual = _mean_angle(*points) if points is not None else eye.new_zeros(())
        change = BasisChange(eye, residual)
    else:
        raise ValueError(
            "observations are needed to estimate the basis change: the two skill sets embed observations "
            "differently (normalisation, sphere map or encoder); or pass basis='identity'."
        )
    current_ids = _usable_primitives(current, "current")
    reference_ids = _usable_primitives(reference, "reference")
    moved = _conjugate(change.rotation, ref.rotations[reference_ids])
    matching = match_skills(cur.rotations[current_ids], moved, method)
    pairs = torch.stack([current_ids[matching.pairs[:, 0]], reference_ids[matching.pairs[:, 1]]], dim=1)
    distances = matching.distances
    std = distances.std() if distances.numel() > 1 else distances.new_zeros(())
    return SkillTransfer(pairs, distances, distances.mean(), std, change, cur.observation_dim)


def substitute_skills(
    current: HasSkills, reference: HasSkills, transfer: SkillTransfer, *, substitute: str = "both"
) -> None:
    """Replace each matched current skill by its reference partner, in place.

    Args:
        current: the current skill set (changed).
        reference: the reference skill set (read only).
        transfer: the matching of :func:`match_skill_sets` between these two sets.

    Keyword Args:
        substitute: ``"both"`` (default: the partner's action and dynamics), ``"actions"`` (the primitive's
            action only; the current rotation stays) or ``"rotations"`` (the dynamics only: the accumulated
            statistics ``I B I^T`` and their rotation ``I R I^T``).

    Examples:
        >>> import torch
        >>> from torchrl_sileo import RotationWorldModel, SkillLibrary
        >>> from torchrl_sileo.geometry import random_rotation
        >>> def skill_set(rotations, actions):
        ...     model = RotationWorldModel(3, max_skills=4, normalization="none")
        ...     library = SkillLibrary(2, max_skills=4)
        ...     for r, a in zip(rotations, actions):
        ...         model.set_rotation(library.add_primitive(a, step=0), r)
        ...     return SkillSet(model, library)
        >>> g = torch.Generator().manual_seed(0)
        >>> current = skill_set(random_rotation(4, (2,), generator=g), torch.zeros(2, 2))
        >>> reference = skill_set(random_rotation(4, (2,), generator=g), torch.ones(2, 2))
        >>> transfer = match_skill_sets(current, reference)
        >>> substitute_skills(current, reference, transfer)
        >>> current.library.primitive_action[:2].tolist()
        [[1.0, 1.0], [1.0, 1.0]]
    """
    if substitute not in SUBSTITUTES:
        raise ValueError(f"substitute must be one of {list(SUBSTITUTES)}, got {substitute!r}.")
    cur, ref = current.dynamics, reference.dynamics
    pairs = transfer.pairs
    if pairs.ndim != 2 or pairs.shape[-1] != 2 or pairs.numel() == 0:
        raise ValueError(f"transfer.pairs must have shape (p, 2) with p > 0, got {tuple(pairs.shape)}.")
    c, r = pairs[:, 0], pairs[:, 1]
    for name, skills, ids in (("current", current, c), ("reference", reference, r)):
        if not bool(skills.library.is_primitive[ids].all()):
            raise ValueError(f"transfer.pairs must name primitive skills of {name}, got {ids.tolist()}.")
    if substitute in ("both", "actions"):
        current.library.primitive_action[c] = reference.library.primitive_action[r].to(
            current.library.primitive_action
        )
    if substitute in ("both", "rotations"):
        cur_acc, ref_acc = cur.primitives.accumulator, ref.primitives.accumulator
        i = transfer.basis.rotation.to(cur_acc.B)
        cur_acc.B[c] = _conjugate(i, ref_acc.B[r])
        cur_acc.count[c] = ref_acc.count[r].to(cur_acc.count)
        cur.primitives.transitions[c] = ref.primitives.transitions[r].to(cur.primitives.transitions)
        fitted = ref_acc.count[r] > 0
        cur.solve(c[fitted])
        # planted reference rotations (set_rotation, no statistics) are moved directly
        planted = _conjugate(i, ref.rotations[r[~fitted]]).to(cur.rotations)
        for skill, rotation in zip(c[~fitted].tolist(), planted, strict=True):
            cur.set_rotation(skill, rotation)
