"""Matching two skill sets by geodesic distance, and the task distance it defines (paper, 3.3 and 4.4).

The paper matches the skills of the current task to those of a reference task with a variant of Gale–Shapley on
the geodesic distances between their rotations, and reports the task distance as the mean ± standard deviation
of the matched distances (Table 1). ``method="optimal"`` gives the minimum-total-distance assignment instead
(:func:`scipy.optimize.linear_sum_assignment`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from torchrl_sileo.geometry.distances import pairwise_geodesic_distance

__all__ = ["SkillMatching", "match_skills", "task_distance"]

METHODS = ("gale_shapley", "optimal")  #: the matchings match_skills knows


class SkillMatching(NamedTuple):
    """Matched index pairs ``(i in set_a, j in set_b)``, shape ``(p, 2)``, sorted by ``i``, and their distances."""

    pairs: torch.Tensor
    distances: torch.Tensor


def _gale_shapley(cost: np.ndarray) -> np.ndarray:
    """Proposer-optimal stable matching for ``cost (p, q)``, ``p <= q``: row ``i`` is matched to ``col[i]``.

    Rows propose in order of increasing cost (ties by index); a column keeps the proposer of lowest cost.
    Every row ends matched, since there are at least as many columns.
    """
    p, q = cost.shape
    prefs = np.argsort(cost, axis=1, kind="stable")
    # rank[j, i]: the position of row i in column j's preference order
    rank = np.empty((q, p), dtype=np.int64)
    rank[np.arange(q)[:, None], np.argsort(cost.T, axis=1, kind="stable")] = np.arange(p)[None, :]
    holder = np.full(q, -1, dtype=np.int64)
    next_choice = np.zeros(p, dtype=np.int64)
    free = list(range(p - 1, -1, -1))
    while free:
        i = free.pop()
        j = prefs[i, next_choice[i]]
        next_choice[i] += 1
        current = holder[j]
        if current < 0:
            holder[j] = i
        elif rank[j, i] < rank[j, current]:
            holder[j] = i
            free.append(current)
        else:
            free.append(i)
    col = np.empty(p, dtype=np.int64)
    taken = holder >= 0
    col[holder[taken]] = np.nonzero(taken)[0]
    return col


def match_skills(
    set_a: torch.Tensor,
    set_b: torch.Tensor,
    method: str = "gale_shapley",
) -> SkillMatching:
    """Match the rotations of ``set_a (m, n, n)`` to those of ``set_b (k, n, n)`` by geodesic distance.

    The smaller set is matched fully (``min(m, k)`` pairs). With ``"gale_shapley"`` the smaller set proposes
    (``set_a`` when ``m == k``) and the result is stable: no skill of either set prefers (is closer to) a
    partner that also prefers it over its own. With ``"optimal"`` the total distance is minimal.

    Args:
        set_a: rotations of the first task's skills.
        set_b: rotations of the second task's skills.
        method: ``"gale_shapley"`` (the paper's) or ``"optimal"``.

    Returns:
        A :class:`SkillMatching` of index pairs and their geodesic distances.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import match_skills, random_rotation
        >>> a = random_rotation(3, (4,), generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        >>> perm = torch.tensor([2, 0, 3, 1])
        >>> match_skills(a, a[perm]).pairs[:, 1].tolist()   # a[i] sits at position perm^-1[i] in b
        [1, 3, 0, 2]
    """
    if method not in METHODS:
        raise ValueError(f"Unknown matching method {method!r}; choose one of {list(METHODS)}.")
    dist = pairwise_geodesic_distance(set_a, set_b)
    m, k = dist.shape
    if m == 0 or k == 0:
        raise ValueError(f"both skill sets must be non-empty, got {m} and {k} rotations.")
    transpose = k < m
    cost = (dist.T if transpose else dist).cpu().numpy()
    if method == "optimal":
        rows, cols = linear_sum_assignment(cost)
    else:
        rows, cols = np.arange(cost.shape[0]), _gale_shapley(cost)
    if transpose:
        rows, cols = cols, rows
    order = np.argsort(rows, kind="stable")
    pairs = torch.as_tensor(np.stack([rows[order], cols[order]], axis=1), device=dist.device)
    return SkillMatching(pairs, dist[pairs[:, 0], pairs[:, 1]])


def task_distance(
    set_a: torch.Tensor, set_b: torch.Tensor, method: str = "gale_shapley"
) -> tuple[torch.Tensor, torch.Tensor]:
    """The task distance of the paper's Table 1: mean and standard deviation of the matched skill distances.

    The standard deviation has Bessel's correction (0 for a single pair). See :func:`match_skills`.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import random_rotation, task_distance
        >>> a = random_rotation(3, (5,), generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        >>> mean, std = task_distance(a, a)
        >>> float(mean) < 1e-6
        True
    """
    matched = match_skills(set_a, set_b, method).distances
    std = (
        matched.std() if matched.numel() > 1 else torch.zeros((), dtype=matched.dtype, device=matched.device)
    )
    return matched.mean(), std
