"""Rotations in SO(n): composition of skills, inverse, projection onto SO(n) and Haar sampling."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from torchrl_sileo.geometry._checks import check_finite, check_rotation, check_square, orthogonal_det
from torchrl_sileo.geometry.wahba import solve_wahba

__all__ = ["compose", "invert", "project_to_so", "random_rotation"]


def compose(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The rotation of skill ``a`` followed by skill ``b``: ``R_b @ R_a`` (the paper's ``b o a``), batched.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import compose, random_rotation
        >>> a, b = random_rotation(3, (2,), generator=torch.Generator().manual_seed(0))
        >>> x = torch.randn(3)
        >>> torch.allclose(compose(a, b) @ x, b @ (a @ x), atol=1e-6)
        True
    """
    if check_rotation(a, "a") != check_rotation(b, "b"):
        raise ValueError(f"a and b must have the same size n, got {tuple(a.shape)} and {tuple(b.shape)}.")
    return b @ a


def invert(r: torch.Tensor) -> torch.Tensor:
    """The inverse of a rotation, its transpose (batched).

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import invert, random_rotation
        >>> r = random_rotation(4, generator=torch.Generator().manual_seed(0))
        >>> torch.allclose(invert(r) @ r, torch.eye(4), atol=1e-6)
        True
    """
    check_square(r, "r")
    return r.mT


def project_to_so(m: torch.Tensor) -> torch.Tensor:
    """The rotation nearest to ``m`` in Frobenius norm (removes the drift of long products), batched.

    It is the maximiser of ``tr(R^T M)`` over SO(n), i.e. Wahba's solution for ``B = M``.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import project_to_so, random_rotation
        >>> r = random_rotation(5, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        >>> torch.allclose(project_to_so(r + 1e-3 * torch.randn(5, 5, dtype=torch.float64)), r, atol=1e-2)
        True
    """
    check_square(m, "m")
    check_finite(m, "m")
    return solve_wahba(m)[0]


def random_rotation(
    n: int,
    batch_shape: Sequence[int] | int = (),
    *,
    generator: torch.Generator | None = None,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Rotations drawn from the Haar (uniform) measure on SO(n), of shape ``(*batch_shape, n, n)``.

    QR of a Gaussian matrix with the signs of ``diag(R)`` folded into ``Q`` (Mezzadri, 2007) is Haar on O(n);
    flipping the first column where the determinant is -1 makes it Haar on SO(n).

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import random_rotation
        >>> r = random_rotation(3, (2,), generator=torch.Generator().manual_seed(0))
        >>> r.shape, torch.linalg.det(r).round().tolist()
        (torch.Size([2, 3, 3]), [1.0, 1.0])
    """
    if n < 2:
        raise ValueError(f"n must be >= 2, got {n}.")
    batch_shape = (batch_shape,) if isinstance(batch_shape, int) else tuple(batch_shape)
    dtype = dtype or torch.get_default_dtype()
    z = torch.randn(*batch_shape, n, n, generator=generator, dtype=dtype, device=device)
    q, r = torch.linalg.qr(z)
    q = q * torch.diagonal(r, dim1=-2, dim2=-1).sign()[..., None, :]
    det_sign = orthogonal_det(q).sign()
    flip = torch.ones(*batch_shape, n, dtype=dtype, device=q.device)
    flip[..., 0] = det_sign
    return q * flip[..., None, :]
