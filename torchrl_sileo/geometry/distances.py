"""Angles of a rotation and distances between rotations (paper, section 3.3).

The paper's geodesic distance is :math:`d(A, B) = \\sqrt{\\sum_{i=1}^n \\lambda_i^2}` over the phases
:math:`\\lambda_i \\in [0, \\pi]` of the ``n`` eigenvalues of :math:`A^T B`, i.e. the Frobenius norm of the
principal logarithm of :math:`A^T B`.

Everything here uses half-angle forms: the singular values of ``A - B`` are :math:`2 \\sin(\\lambda_i / 2)`
(``A - B = A (I - A^T B)`` and ``I - A^T B`` is normal with eigenvalues :math:`1 - e^{\\pm i \\lambda}`). ``A - B``
is formed directly, so nothing cancels against 1 and float32 keeps a relative accuracy of about 1e-6 at angles
of 1e-4, where the arccos of the symmetric part's eigenvalues returns 0.
"""

from __future__ import annotations

import torch

from torchrl_sileo._validation import check_integer
from torchrl_sileo.geometry._checks import check_rotation

__all__ = ["chordal_distance", "geodesic_distance", "pairwise_geodesic_distance", "rotation_angles"]


def _check_pair(a: torch.Tensor, b: torch.Tensor) -> None:
    """Two batches of rotations of the same size whose batch shapes broadcast."""
    na = check_rotation(a, "a")
    nb = check_rotation(b, "b")
    if na != nb:
        raise ValueError(f"a and b must have the same size n, got {tuple(a.shape)} and {tuple(b.shape)}.")
    try:
        torch.broadcast_shapes(a.shape[:-2], b.shape[:-2])
    except RuntimeError:
        raise ValueError(
            f"a and b must have broadcasting batch shapes, got {tuple(a.shape[:-2])} and {tuple(b.shape[:-2])}."
        ) from None


def _angles_from_half_chords(s: torch.Tensor) -> torch.Tensor:
    """Angles ``2 asin(s / 2)`` from half-chord lengths ``s = 2 sin(angle / 2)`` in ``[0, 2]``."""
    return 2 * torch.asin((s / 2).clamp(0, 1))


def _squared_angles_from_gram(lam: torch.Tensor) -> torch.Tensor:
    """``angle^2`` from ``lam = (2 sin(angle / 2))^2``, smooth at ``lam = 0`` so gradients stay finite there.

    ``angle^2 = lam * (asin(u) / u)^2`` with ``u = sqrt(lam) / 2``; below ``lam = 1e-4`` the ratio is its Taylor
    series in ``u^2 = lam / 4`` (error below 1e-13), so no square root of zero is differentiated.
    """
    lam = lam.clamp(0, 4)
    small = lam < 1e-4
    lam_safe = torch.where(small, torch.ones_like(lam), lam)
    u = (lam_safe.sqrt() / 2).clamp(max=1 - torch.finfo(lam.dtype).eps)
    ratio_big = torch.asin(u) / u
    u2 = lam / 4
    ratio_small = 1 + u2 / 6 + 3 * u2**2 / 40 + 5 * u2**3 / 112
    ratio = torch.where(small, ratio_small, ratio_big)
    return lam * ratio**2


def _safe_sqrt(x: torch.Tensor) -> torch.Tensor:
    """``sqrt`` with a zero (not infinite) gradient at 0."""
    positive = x > 0
    return torch.where(positive, torch.where(positive, x, torch.ones_like(x)).sqrt(), torch.zeros_like(x))


def _geodesic_from_difference(diff: torch.Tensor) -> torch.Tensor:
    gram = diff.mT @ diff
    lam = torch.linalg.eigvalsh(gram)
    return _safe_sqrt(_squared_angles_from_gram(lam).sum(-1))


def rotation_angles(r: torch.Tensor) -> torch.Tensor:
    """The phases in ``[0, pi]`` of the ``n`` eigenvalues of each rotation, in decreasing order.

    A rotation by ``t`` in one plane of R^n has angles ``(t, t, 0, ..., 0)``: each conjugate pair
    :math:`e^{\\pm i t}` counts twice, as in the paper's sum over all eigenvalues. Computed as
    ``2 asin(s / 2)`` from the singular values ``s`` of ``R - I``.

    Args:
        r: ``(..., n, n)`` rotations.

    Returns:
        ``(..., n)`` angles.

    Examples:
        >>> import math, torch
        >>> from torchrl_sileo.geometry import rotation_angles
        >>> t = 0.5
        >>> r = torch.tensor([[math.cos(t), -math.sin(t), 0.0], [math.sin(t), math.cos(t), 0.0], [0.0, 0.0, 1.0]])
        >>> rotation_angles(r)
        tensor([0.5000, 0.5000, 0.0000])
    """
    n = check_rotation(r, "r")
    eye = torch.eye(n, dtype=r.dtype, device=r.device)
    return _angles_from_half_chords(torch.linalg.svdvals(r - eye))


def geodesic_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The paper's geodesic distance ``||log(A^T B)||_F`` between rotations, batched and broadcasting.

    Symmetric, invariant under conjugation (``d(P A P^T, P B P^T) = d(A, B)``) and under left or right
    multiplication by a common rotation; differentiable, with finite (zero) gradients at zero distance.

    Args:
        a: ``(..., n, n)`` rotations.
        b: rotations broadcasting with ``a``.

    Returns:
        The distances, of the broadcast batch shape.

    Examples:
        >>> import math, torch
        >>> from torchrl_sileo.geometry import geodesic_distance
        >>> t = 0.3
        >>> r = torch.tensor([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]], dtype=torch.float64)
        >>> math.isclose(float(geodesic_distance(torch.eye(2, dtype=torch.float64), r)), math.sqrt(2) * t)
        True
    """
    _check_pair(a, b)
    return _geodesic_from_difference(a - b)


def chordal_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The chordal distance ``||A - B||_F = sqrt(sum_i (2 sin(angle_i / 2))^2)``, batched and broadcasting.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import chordal_distance
        >>> chordal_distance(torch.eye(2), -torch.eye(2))
        tensor(2.8284)
    """
    _check_pair(a, b)
    return torch.linalg.matrix_norm(a - b)


def pairwise_geodesic_distance(
    a: torch.Tensor,
    b: torch.Tensor,
    *,
    chunk_size: int = 32,
) -> torch.Tensor:
    """Exact geodesic distances between every rotation of ``a (m, n, n)`` and of ``b (k, n, n)``: ``(m, k)``.

    Pairs are processed in chunks of ``chunk_size`` so at most ``chunk_size`` difference and Gram matrices exist
    at once (never ``m * k`` matrices). Each chunk is one batched matmul and one batched symmetric eigenvalue
    solve, on the calling thread: LAPACK is never called from worker threads, where MKL's threaded routines
    report parameter errors or stall after ``torch.set_num_threads`` changes. No gradients are tracked.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import geodesic_distance, pairwise_geodesic_distance, random_rotation
        >>> g = torch.Generator().manual_seed(0)
        >>> a = random_rotation(4, (3,), generator=g, dtype=torch.float64)
        >>> b = random_rotation(4, (2,), generator=g, dtype=torch.float64)
        >>> d = pairwise_geodesic_distance(a, b)
        >>> d.shape, torch.allclose(d, geodesic_distance(a[:, None], b[None]))
        (torch.Size([3, 2]), True)
    """
    for name, x in (("a", a), ("b", b)):
        if x.ndim != 3:
            raise ValueError(f"{name} must have shape (count, n, n), got {tuple(x.shape)}.")
    na = check_rotation(a, "a")
    nb = check_rotation(b, "b")
    if na != nb:
        raise ValueError(f"a and b must have the same size n, got {tuple(a.shape)} and {tuple(b.shape)}.")
    check_integer("chunk_size", chunk_size)
    m, k = a.shape[0], b.shape[0]
    out = torch.empty(m * k, dtype=a.dtype, device=a.device)
    if m * k == 0:
        return out.view(m, k)
    ia = torch.arange(m, device=a.device).repeat_interleave(k)
    ib = torch.arange(k, device=a.device).repeat(m)

    with torch.no_grad():
        for start in range(0, m * k, chunk_size):
            stop = min(start + chunk_size, m * k)
            out[start:stop] = _geodesic_from_difference(a[ia[start:stop]] - b[ib[start:stop]])
    return out.view(m, k)
