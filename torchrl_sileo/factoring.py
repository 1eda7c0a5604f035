"""Factoring a target rotation into a short sequence of skills (paper, section 3.4).

The paper recasts long-horizon planning as an approximate factoring problem: given a rotation ``S`` for a task or
sub-task (fitted by Wahba's problem from matched start and goal observations), find skills whose product
approximates ``S``, using the geodesic distance as the objective of a hill climber; the paper leaves concrete
implementations to future work. This module implements the simplest complete form: a beam search over skill
sequences of length up to ``max_length``, ranked by the geodesic distance of their product to the target.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from torchrl_sileo.geometry import geodesic_distance
from torchrl_sileo.geometry._checks import check_rotation

__all__ = ["FactoringResult", "factor_rotation"]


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
