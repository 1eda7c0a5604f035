"""Products of many rotations with many points, ``R_{k_i} y_i`` for a batch, by the fastest path for the shape.

One prediction of :class:`~torchrl_sileo.RotationWorldModel` is one such product: N points of S^(n-1), each
rotated by one of K rotations. The arithmetic is N n^2 multiply-adds whatever the path; what differs is how many
times the rotations are read and how well the product uses the matrix units, so :func:`rotate_points` picks a
path by shape (``path="auto"``, thresholds measured by ``benchmarks/bench_scaling.py``):

- ``"sparse"``: one sparse (N, K n) x dense (K n, n) product, each row of the left factor holding one
  sample in the columns of its skill (no copy of any n x n matrix); fastest for small n, where a
  prediction is bounded by per-operation overhead, not arithmetic.
- ``"padded"``: the samples sorted into one zero-padded ``(K, m, n)`` block per skill and one batched
  product with the ``(K, n, n)`` rotations (one call, each rotation read once, up to about twice the
  multiply-adds); fastest for medium n (about 40 to 128).
- ``"buckets"``: the samples sorted by skill, one dense GEMM ``Y_k R_k^T`` per skill present (each rotation
  read once, no padding); fastest from n of about 128 when buckets hold several samples.
- ``"dense"``: one GEMM against all the skills (``N K n^2`` multiply-adds), then a gather; only for a
  handful of small rotations (``K n <= 64``).
"""

from __future__ import annotations

import warnings

import torch

from torchrl_sileo._validation import check_one_of

__all__ = ["PRODUCT_PATHS", "product_path", "rotate_points"]

# The sparse CSR product is a stable use of a "beta" API; keep its notice quiet.
warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta state")

#: The paths of :func:`rotate_points`.
PRODUCT_PATHS = ("auto", "sparse", "padded", "buckets", "dense")
# Thresholds of the "auto" path, measured by benchmarks/bench_scaling.py (benchmarks/RESULTS.md).
_DENSE_MAX_WIDTH = 64  # K n up to this: one dense product against every skill
_PADDED_MIN_DIM = 40  # n from this: one batched product over padded skill buckets
_BUCKETS_MIN_DIM = 128  # n from this: one GEMM per skill bucket


def _rotate_sparse(y: torch.Tensor, skill: torch.Tensor, transposed: torch.Tensor) -> torch.Tensor:
    """``R_skill y`` as one sparse (N, K n) x dense (K n, n) product: sample i fills the n columns of its skill."""
    num, n = y.shape
    columns = (skill.unsqueeze(-1) * n + torch.arange(n, device=y.device)).reshape(-1)
    rows = torch.arange(0, num * n + 1, n, device=y.device)
    samples = torch.sparse_csr_tensor(
        rows, columns, y.reshape(-1), size=(num, transposed.shape[0] * n), check_invariants=False
    )
    return samples @ transposed.reshape(-1, n)


def _rotate_buckets(y: torch.Tensor, skill: torch.Tensor, transposed: torch.Tensor) -> torch.Tensor:
    """``R_skill y`` with the samples sorted by skill: one ``(N_k, n) x (n, n)`` GEMM per skill present."""
    order = torch.argsort(skill)
    used, counts = torch.unique_consecutive(skill[order], return_counts=True)
    ordered = y[order]
    out = torch.empty_like(ordered)
    start = 0
    for k, count in zip(used.tolist(), counts.tolist(), strict=True):
        torch.mm(ordered[start : start + count], transposed[k], out=out[start : start + count])
        start += count
    return torch.empty_like(y).index_copy_(0, order, out)


def _rotate_padded(y: torch.Tensor, skill: torch.Tensor, transposed: torch.Tensor) -> torch.Tensor:
    """``R_skill y`` as one batched product: the samples of each skill in a ``(K, m, n)`` block (``m`` the largest
    bucket, zero padding), times ``(K, n, n)``, then gathered back."""
    num_skills, n = transposed.shape[:2]
    order = torch.argsort(skill)
    counts = torch.bincount(skill, minlength=num_skills)
    ordered_skill = skill[order]
    position = torch.arange(y.shape[0], device=y.device) - (torch.cumsum(counts, 0) - counts)[ordered_skill]
    width = int(counts.max()) if y.shape[0] else 0
    slot = ordered_skill * width + position
    blocks = y.new_zeros(num_skills * width, n).index_copy_(0, slot, y[order])
    out = torch.bmm(blocks.view(num_skills, width, n), transposed).view(-1, n)
    return torch.empty_like(y).index_copy_(0, order, out.index_select(0, slot))


def _rotate_dense(y: torch.Tensor, skill: torch.Tensor, transposed: torch.Tensor) -> torch.Tensor:
    """``R_skill y`` as one GEMM against every skill, ``(N, n) x (n, K n)``, then a gather of each sample's block."""
    num_skills, n = transposed.shape[:2]
    every = y @ transposed.permute(1, 0, 2).reshape(n, num_skills * n)
    return every.view(-1, num_skills, n)[torch.arange(y.shape[0], device=y.device), skill]


def product_path(samples: int, skills: int, n: int) -> str:
    """The path ``"auto"`` takes for ``samples`` points and ``skills`` rotations of size ``n``.

    Examples:
        >>> product_path(512, 64, 25), product_path(512, 64, 68), product_path(512, 64, 224), product_path(4, 2, 5)
        ('sparse', 'padded', 'buckets', 'dense')
    """
    if skills * n <= _DENSE_MAX_WIDTH:
        return "dense"
    if samples < 2 * skills or n < _PADDED_MIN_DIM:
        return "sparse"
    return "buckets" if n >= _BUCKETS_MIN_DIM else "padded"


def rotate_points(
    points: torch.Tensor, index: torch.Tensor, transposed: torch.Tensor, path: str = "auto"
) -> torch.Tensor:
    """``R_{index_i} points_i`` for points ``(N, n)``, indices ``(N,)`` and ``transposed`` ``(K, n, n)`` holding the
    rotations' transposes ``R_k^T`` (the right-hand operands of the products); no input checks.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import random_rotation
        >>> r = random_rotation(3, (4,), generator=torch.Generator().manual_seed(0))
        >>> y, k = torch.randn(6, 3), torch.tensor([0, 1, 2, 3, 3, 0])
        >>> expected = (r[k] @ y.unsqueeze(-1)).squeeze(-1)
        >>> all(torch.allclose(rotate_points(y, k, r.mT.contiguous(), p), expected, atol=1e-6)
        ...     for p in ("sparse", "padded", "buckets", "dense"))
        True
    """
    path = check_one_of("path", path, PRODUCT_PATHS)
    if path == "auto":
        path = product_path(points.shape[0], transposed.shape[0], transposed.shape[-1])
    return _KERNELS[path](points, index, transposed)


_KERNELS = {
    "sparse": _rotate_sparse,
    "padded": _rotate_padded,
    "buckets": _rotate_buckets,
    "dense": _rotate_dense,
}
