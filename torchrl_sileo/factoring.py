"""Factoring a target rotation into a short sequence of skills (paper, section 3.4).

The paper recasts long-horizon planning as an approximate factoring problem: given a rotation ``S`` for a task or
sub-task (fitted by Wahba's problem from matched start and goal observations), find skills whose product
approximates ``S``, using the geodesic distance as the objective of a hill climber; the paper leaves concrete
implementations to future work. This module implements the simplest complete form: a beam search over skill
sequences of length up to ``max_length``, ranked by the geodesic distance of their product to the target, with
:func:`fit_target_rotation` (the target from matched observations, in a world model's sphere embedding) and
:func:`sequence_rotation` (the product of a sequence). ``recipes/factoring.py`` shows what it finds.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple, Protocol

import torch

from torchrl_sileo.geometry import compose, geodesic_distance, wahba
from torchrl_sileo.geometry._checks import check_rotation

__all__ = ["FactoringResult", "factor_rotation", "fit_target_rotation", "sequence_rotation"]


class _SphereEmbedding(Protocol):
    def embed(self, observation: torch.Tensor) -> torch.Tensor: ...


class FactoringResult(NamedTuple):
    """The best sequence found (skill indices, first executed first), its distance, and the best per length.

    ``best_per_length[l]`` is the smallest distance found with exactly ``l`` skills (``l = 0`` is the identity).
    """

    sequence: list[int]
    distance: float
    best_per_length: list[float]


def factor_rotation(
    target: torch.Tensor,
    skills: torch.Tensor,
    *,
    max_length: int = 4,
    beam_width: int = 32,
    mask: torch.Tensor | None = None,
) -> FactoringResult:
    """Find a sequence of skills whose rotation product ``R_sL ... R_s1`` is closest to ``target``.

    Beam search: each depth extends every kept sequence by every allowed skill (one batched product and one
    batched geodesic distance over ``beam_width * K`` candidates) and keeps the ``beam_width`` closest products.
    With ``beam_width >= K ** (max_length - 1)`` it is exhaustive.

    Args:
        target: ``(n, n)`` rotation to factor.
        skills: ``(K, n, n)`` skill rotations.

    Keyword Args:
        max_length: longest sequence considered.
        beam_width: sequences kept per depth.
        mask: optional ``(K,)`` boolean tensor of the skills that may be used.

    Returns:
        A :class:`FactoringResult`; the best sequence may be shorter than ``max_length`` (or empty).

    Examples:
        >>> import torch
        >>> from torchrl_sileo.factoring import factor_rotation
        >>> from torchrl_sileo.geometry import random_rotation
        >>> skills = random_rotation(4, (5,), generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        >>> target = skills[3] @ skills[1] @ skills[4]       # skill 4, then 1, then 3
        >>> result = factor_rotation(target, skills, max_length=3)
        >>> result.sequence, result.distance < 1e-9
        ([4, 1, 3], True)
    """
    n = check_rotation(target, "target")
    if target.ndim != 2:
        raise ValueError(f"target must have shape (n, n), got {tuple(target.shape)}.")
    if skills.ndim != 3 or check_rotation(skills, "skills") != n:
        raise ValueError(f"skills must have shape (K, {n}, {n}), got {tuple(skills.shape)}.")
    if max_length < 1:
        raise ValueError(f"max_length must be >= 1, got {max_length}.")
    if beam_width < 1:
        raise ValueError(f"beam_width must be >= 1, got {beam_width}.")
    allowed = torch.arange(skills.shape[0], device=skills.device)
    if mask is not None:
        if mask.shape != skills.shape[:1] or mask.dtype != torch.bool:
            raise ValueError(
                f"mask must be a boolean tensor of shape ({skills.shape[0]},), got {mask.shape}."
            )
        allowed = allowed[mask]
        if allowed.numel() == 0:
            raise ValueError("mask allows no skill.")
    candidates = skills[allowed]
    eye = torch.eye(n, dtype=target.dtype, device=target.device)
    best_distance = float(geodesic_distance(eye, target))
    best_sequence: list[int] = []
    best_per_length = [best_distance]
    beam = eye[None]
    sequences = torch.zeros(1, 0, dtype=torch.long, device=skills.device)
    with torch.no_grad():
        for _ in range(max_length):
            products = candidates[None] @ beam[:, None]  # (beam, K, n, n): skill applied after the sequence
            dist = geodesic_distance(products, target).flatten()
            keep = torch.argsort(dist)[:beam_width]
            parent, child = keep // candidates.shape[0], keep % candidates.shape[0]
            beam = products.flatten(0, 1)[keep]
            sequences = torch.cat([sequences[parent], allowed[child, None]], dim=1)
            depth_best = float(dist[keep[0]])
            best_per_length.append(depth_best)
            if depth_best < best_distance:
                best_distance, best_sequence = depth_best, sequences[0].tolist()
    return FactoringResult(best_sequence, best_distance, best_per_length)


def sequence_rotation(skills: torch.Tensor, sequence: Sequence[int] | torch.Tensor) -> torch.Tensor:
    """The rotation ``R_sL ... R_s1`` of executing ``sequence`` (first skill first); the identity when empty.

    Args:
        skills: ``(K, n, n)`` skill rotations.
        sequence: skill indices, first executed first.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.factoring import sequence_rotation
        >>> from torchrl_sileo.geometry import random_rotation
        >>> skills = random_rotation(3, (4,), generator=torch.Generator().manual_seed(0))
        >>> torch.allclose(sequence_rotation(skills, [2, 0]), skills[0] @ skills[2])
        True
        >>> torch.equal(sequence_rotation(skills, []), torch.eye(3))
        True
    """
    if skills.ndim != 3 or skills.shape[-1] != skills.shape[-2]:
        raise ValueError(f"skills must have shape (K, n, n), got {tuple(skills.shape)}.")
    index = torch.as_tensor(sequence, dtype=torch.long, device=skills.device).reshape(-1)
    if index.numel() and bool(((index < 0) | (index >= skills.shape[0])).any()):
        raise ValueError(f"sequence must hold skill indices in [0, {skills.shape[0]}), got {index.tolist()}.")
    rotation = torch.eye(skills.shape[-1], dtype=skills.dtype, device=skills.device)
    for skill in skills[index]:
        rotation = compose(rotation, skill)
    return rotation


def fit_target_rotation(
    start: torch.Tensor,
    goal: torch.Tensor,
    embedding: _SphereEmbedding | None = None,
    weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The rotation ``S`` of a task or sub-task, ``S p(start_i) ~ p(goal_i)`` in least squares (paper, 3.4).

    ``p`` is ``embedding.embed`` (of a :class:`~torchrl_sileo.RotationWorldModel`: its
    normalisation, then its sphere map), so ``S`` lives where the model's skill rotations do and can be
    factored into them with :func:`factor_rotation`. Without ``embedding``, ``start`` and ``goal`` are taken
    as points of the sphere already. ``S`` solves Wahba's problem on the matched pairs; it is unique once the
    pairs span at least ``n - 1`` directions of ``R^n`` (see :func:`~torchrl_sileo.geometry.wahba`).

    Args:
        start: ``(N, d)`` observations of the start region.
        goal: ``(N, d)`` matched observations of the goal region.
        embedding: object with an ``embed(observation)`` method (to S^d); ``None`` for sphere points.
        weights: optional non-negative ``(N,)`` weights of the pairs.

    Returns:
        ``(rotation, unique)``: the ``(n, n)`` rotation and a boolean scalar tensor.

    Examples:
        >>> import torch
        >>> from torchrl_sileo import RotationWorldModel
        >>> from torchrl_sileo.factoring import fit_target_rotation, factor_rotation
        >>> from torchrl_sileo.geometry import random_rotation
        >>> g = torch.Generator().manual_seed(0)
        >>> model = RotationWorldModel(4, max_skills=3, normalization="none", dtype=torch.float64)
        >>> for k, r in enumerate(random_rotation(5, (3,), generator=g, dtype=torch.float64)):
        ...     model.set_rotation(k, r)
        >>> start = torch.randn(10, 4, generator=g, dtype=torch.float64)
        >>> goal = model.predict(model.predict(start, torch.full((10,), 2)), torch.full((10,), 0))
        >>> target, unique = fit_target_rotation(start, goal, model)
        >>> factor_rotation(target, model.rotations, max_length=2).sequence, bool(unique)
        ([2, 0], True)
    """
    if start.ndim != 2 or goal.shape != start.shape:
        raise ValueError(
            f"start and goal must both have shape (N, d), got {tuple(start.shape)} and {tuple(goal.shape)}."
        )
    before = start if embedding is None else embedding.embed(start)
    after = goal if embedding is None else embedding.embed(goal)
    return wahba(before, after, weights, return_unique=True)
