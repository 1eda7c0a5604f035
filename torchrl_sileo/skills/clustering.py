"""K-medoids clustering in torch: k-medoids++ seeding, FasterPAM-style eager swaps, CLARA-style sampling.

SILEO (section 2 and appendix A.4) clusters the agent's continuous actions into primitive skills with K-medoids.
The reference implementation of FasterPAM (the ``kmedoids`` package) is GPL-3; this module is an independent
torch implementation (MIT) that runs on the device of its input and never builds an ``n x n`` matrix for large
``n``.

Algorithm (Schubert & Rousseeuw, "Fast and eager k-medoids clustering", Information Systems 101, 2021):

* **Seeding** (k-medoids++): the first medoid is drawn uniformly, every next one with probability
  proportional to the squared distance to its nearest chosen medoid.
* **Swaps** (FasterPAM): every point keeps the distance to its nearest medoid ``dn``, to its second nearest
  ``ds`` and the index of the nearest. The *removal loss* of medoid ``m`` is ``sum_{o: nearest(o)=m} ds - dn``.
  The change of the loss when candidate ``c`` replaces medoid ``m`` is, for all ``k`` medoids at once,
  ``delta[m] = removal_loss[m] + sum_o min(d(o, c) - dn(o), 0) + sum_{o: nearest(o)=m} (clamp(d(o, c), dn, ds) - ds)``,
  an ``O(n)`` evaluation per candidate instead of PAM's ``O(n k)``. Candidates are scanned cyclically in blocks
  of ``block_size`` (the block's ``delta`` is one matrix product, which keeps GPUs busy); the best improving swap
  of a block is applied at once (eagerly) and the scan continues with the next block. The search stops when a
  full cycle over the points finds no swap gaining more than 1e-6 of the loss, or after ``max_iter`` cycles.
  Deltas are accumulated in float64, so rounding can never make the search cycle.
* **Sampling** (CLARA, Kaufman & Rousseeuw 1990): when ``n > sample_size``, the swaps run on ``num_samples``
  random subsets of ``sample_size`` points (each subset contains the best medoids found so far), every point of
  the full set is then assigned to the subset's medoids in chunks, and the medoids with the lowest full loss are
  kept. Memory is ``O(sample_size**2 + chunk * k)``; with the defaults a 50k x 38 buffer needs about 70 MB.

The loss is the sum over all points of the Euclidean distance to the nearest medoid (as in ``kmedoids``).
"""

from __future__ import annotations

import logging
from typing import NamedTuple

import torch

from torchrl_sileo._validation import check_integer

__all__ = ["KMedoidsResult", "kmedoids"]

logger = logging.getLogger(__name__)

_ASSIGN_CHUNK = 8192


class KMedoidsResult(NamedTuple):
    """The result of :func:`kmedoids`.

    Attributes:
        medoid_indices: ``(k,)`` long tensor, indices of the medoids in the input points.
        medoids: ``(k, d)`` tensor, the medoids themselves (``x[medoid_indices]``).
        labels: ``(n,)`` long tensor, index in ``0..k-1`` of each point's nearest medoid.
        loss: 0-dim float64 tensor, sum of the Euclidean distances of the points to their nearest medoid.
    """

    medoid_indices: torch.Tensor
    medoids: torch.Tensor
    labels: torch.Tensor
    loss: torch.Tensor


def _pairwise(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.cdist(a, b)


def _self_distances(x: torch.Tensor) -> torch.Tensor:
    # cdist's matrix-product mode is fast but leaves d(o, o) at rounding level; the swaps need it exactly 0.
    dist = _pairwise(x, x)
    dist.diagonal().zero_()
    return dist


def _seed(dist: torch.Tensor, k: int, generator: torch.Generator | None) -> torch.Tensor:
    """k-medoids++ seeding on a dense ``(n, n)`` distance matrix; returns ``(k,)`` indices."""
    n = dist.shape[0]
    first = torch.randint(n, (1,), generator=generator).to(dist.device)
    medoids = [first]
    nearest = dist[first[0]].clone()
    for _ in range(1, k):
        weights = nearest.double().square()
        total = weights.sum()
        # All remaining points coincide with a medoid: fall back to any point not chosen yet.
        chosen = torch.cat(medoids)
        fallback = torch.ones(n, dtype=torch.float64, device=dist.device)
        fallback[chosen] = 0.0
        weights = torch.where(total > 0, weights, fallback)
        nxt = torch.multinomial(weights.cpu(), 1, generator=generator).to(dist.device)
        medoids.append(nxt)
        nearest = torch.minimum(nearest, dist[nxt[0]])
    return torch.cat(medoids)


def _nearest_two(dmed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Distance to the nearest and second nearest medoid, and the nearest's index, from ``(n, k)``."""
    if dmed.shape[1] == 1:
        # No second medoid: any value above every d(o, c) makes the swap formula exact, and by the triangle
        # inequality d(o, c) <= d(o, m) + d(m, c) <= 2 max(dn).
        dn = dmed[:, 0]
        big = 2 * dn.max() + 1.0
        return dn, big.expand_as(dn).clone(), torch.zeros_like(dn, dtype=torch.long)
    vals, idx = dmed.topk(2, dim=1, largest=False)
    return vals[:, 0], vals[:, 1], idx[:, 0]


def _swap_deltas(
    dc: torch.Tensor, dn: torch.Tensor, ds: torch.Tensor, onehot: torch.Tensor, removal: torch.Tensor
) -> torch.Tensor:
    """FasterPAM's loss change ``(B, k)`` when candidate ``c`` (row of ``dc = d(c, .)``) replaces medoid ``m``.

    ``dn``/``ds``: distances of every point to its nearest and second nearest medoid, ``onehot`` ``(n, k)``
    the nearest medoid of each point, ``removal`` ``(k,)`` the removal losses. Per-point terms are in the
    distances' dtype (an error of at most one ulp each), sums in float64.
    """
    shared = (dc - dn).clamp(max=0.0).sum(1, keepdim=True, dtype=torch.float64)  # points that move to c
    own = (torch.maximum(torch.minimum(dc, ds), dn) - ds).double() @ onehot  # correction for m's points
    return removal + shared + own


def _fasterpam(
    dist: torch.Tensor, medoids: torch.Tensor, max_iter: int, block_size: int
) -> tuple[torch.Tensor, int]:
    """FasterPAM-style eager swaps on a dense distance matrix; returns the medoids and the number of swaps."""
    n = dist.shape[0]
    k = medoids.shape[0]
    medoids = medoids.clone()
    is_medoid = torch.zeros(n, dtype=torch.bool, device=dist.device)
    is_medoid[medoids] = True
    dmed = dist[:, medoids]
    dn, ds, near = _nearest_two(dmed)
    arange_k = torch.arange(k, device=dist.device)
    onehot = (near.unsqueeze(1) == arange_k).double()  # (n, k): nearest medoid of each point
    removal = (ds.double() - dn.double()) @ onehot  # (k,): removal loss of each medoid
    n_swaps = 0
    pos = 0
    cycles = 0
    since_swap = 0
    while since_swap < n and cycles < max_iter:
        end = min(pos + block_size, n)
        cand = torch.arange(pos, end, device=dist.device)
        pos = end % n
        cycles += int(pos == 0)
        since_swap += cand.shape[0]
        delta = _swap_deltas(dist[cand], dn, ds, onehot, removal)  # the matrix is symmetric: row c is d(c, .)
        delta = delta.masked_fill(is_medoid[cand].unsqueeze(1), float("inf")).flatten()
        best = delta.argmin()
        # One host sync per block: whether to swap decides what the next block sees.
        # A swap must gain more than 1e-6 of the loss: float32 rounding of the per-point terms (at most one
        # ulp, ~6e-8 relative, each) can then never make the search cycle.
        if bool(delta[best] < -1e-6 * dn.double().sum().clamp(min=1.0)):
            b, m = divmod(int(best), k)
            c = cand[b]
            is_medoid[medoids[m]] = False
            is_medoid[c] = True
            medoids[m] = c
            dmed[:, m] = dist[:, c]
            dn, ds, near = _nearest_two(dmed)
            onehot = (near.unsqueeze(1) == arange_k).double()
            removal = (ds.double() - dn.double()) @ onehot
            n_swaps += 1
            since_swap = 0
    return medoids, n_swaps


def _assign(x: torch.Tensor, medoids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Labels and float64 loss of all points of ``x`` against ``medoids``, in chunks."""
    labels = []
    loss = torch.zeros((), dtype=torch.float64, device=x.device)
    for start in range(0, x.shape[0], _ASSIGN_CHUNK):
        d = _pairwise(x[start : start + _ASSIGN_CHUNK], medoids)
        val, idx = d.min(dim=1)
        labels.append(idx)
        loss = loss + val.double().sum()
    return torch.cat(labels), loss


def _validate(x: torch.Tensor, k: int, max_iter: int, sample_size: int | None, num_samples: int) -> None:
    if not isinstance(x, torch.Tensor) or x.ndim != 2:
        shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"x must be a 2-D tensor of shape (n, d), got {shape}.")
    if not x.is_floating_point():
        raise ValueError(f"x must be a floating point tensor, got dtype {x.dtype}.")
    n = x.shape[0]
    if n == 0:
        raise ValueError("x must hold at least one point, got shape (0, d).")
    if not isinstance(k, int) or k < 1 or k > n:
        raise ValueError(f"k must be an integer in [1, n={n}], got {k!r}.")
    if not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).any(1).sum())
        raise ValueError(f"x must be finite, got {bad} rows with NaN or inf.")
    check_integer("max_iter", max_iter)
    if sample_size is not None and sample_size < k:
        raise ValueError(f"sample_size must be >= k={k}, got {sample_size}.")
    check_integer("num_samples", num_samples)


def kmedoids(
    x: torch.Tensor,
    k: int,
    *,
    max_iter: int = 100,
    sample_size: int | None = None,
    num_samples: int = 5,
    block_size: int = 256,
    max_full: int = 8192,
    generator: torch.Generator | None = None,
) -> KMedoidsResult:
    """Clusters the rows of ``x`` into ``k`` clusters around medoids (points of ``x``).

    Runs k-medoids++ seeding and FasterPAM-style eager swaps on the device of ``x``; see the module docstring
    for the algorithm and the sampling scheme.

    Args:
        x: ``(n, d)`` floating point tensor of points (e.g. actions).
        k: number of medoids, ``1 <= k <= n``.

    Keyword Args:
        max_iter: maximum number of full cycles of swap candidates (per sample). Defaults to 100.
        sample_size: points per CLARA sample. ``None`` (default) uses the full ``n x n`` distance matrix when
            ``n <= max_full`` and samples of ``max(max_full // 2, 40 + 2 * k)`` points otherwise. When
            ``sample_size >= n`` the full matrix is used.
        num_samples: number of CLARA samples; the medoids with the lowest loss on all points are kept.
            Defaults to 5. Ignored in full mode.
        block_size: swap candidates evaluated together (one ``(block_size, n)`` slice). Defaults to 256.
        max_full: largest ``n`` clustered with the full distance matrix when ``sample_size`` is ``None``.
            Defaults to 8192 (a 256 MiB float32 matrix).
        generator: optional CPU :class:`torch.Generator` for the seeding and the samples.

    Returns:
        A :class:`KMedoidsResult` ``(medoid_indices, medoids, labels, loss)``.

    Raises:
        ValueError: if ``x`` is not a finite 2-D floating point tensor, ``k`` is not in ``[1, n]``, or an option
            is out of range.

    Examples:
        >>> import torch
        >>> g = torch.Generator().manual_seed(0)
        >>> centres = torch.tensor([[0.0, 0.0], [5.0, 5.0], [-5.0, 5.0]])
        >>> x = (centres.repeat_interleave(50, 0) + 0.1 * torch.randn(150, 2, generator=g))
        >>> res = kmedoids(x, 3, generator=g)
        >>> res.medoids.shape, res.labels.shape
        (torch.Size([3, 2]), torch.Size([150]))
        >>> torch.cdist(centres, res.medoids).min(1).values.max() < 0.3
        tensor(True)
    """
    _validate(x, k, max_iter, sample_size, num_samples)
    n = x.shape[0]
    if sample_size is None:
        sample_size = n if n <= max_full else max(max_full // 2, 40 + 2 * k)
    if sample_size >= n:
        dist = _self_distances(x)
        medoids, n_swaps = _fasterpam(dist, _seed(dist, k, generator), max_iter, block_size)
        del dist
        labels, loss = _assign(x, x[medoids])
        logger.debug("kmedoids: full mode, n=%d, k=%d, %d swaps", n, k, n_swaps)
        return KMedoidsResult(medoids, x[medoids], labels, loss)

    best: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
    for i in range(num_samples):
        perm = torch.randperm(n, generator=generator).to(x.device)
        if best is None:
            idx = perm[:sample_size]
        else:
            rest = perm[~torch.isin(perm, best[0])]
            idx = torch.cat([best[0], rest[: sample_size - k]])
        dist = _self_distances(x[idx])
        if best is None:
            init = _seed(dist, k, generator)
        else:
            init = torch.arange(k, device=x.device)  # the previous best medoids head the sample
        local, n_swaps = _fasterpam(dist, init, max_iter, block_size)
        del dist
        medoids = idx[local]
        labels, loss = _assign(x, x[medoids])
        logger.debug("kmedoids: sample %d, %d swaps, loss %s", i, n_swaps, loss)
        if best is None or bool(loss < best[2]):
            best = (medoids, labels, loss)
    medoids, labels, loss = best
    return KMedoidsResult(medoids, x[medoids], labels, loss)
