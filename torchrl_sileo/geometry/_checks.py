"""Input validation shared by the geometry functions: errors that name the argument and what was seen."""

from __future__ import annotations

import torch

__all__ = ["check_finite", "check_rotation", "check_square", "orthogonal_det", "rotation_tolerance"]


def check_finite(x: torch.Tensor, name: str) -> None:
    """Raise ``ValueError`` naming ``name`` if ``x`` holds a nan or an inf."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}.")
    # a sum is finite when every term is (barring overflow, which the exact check below then rules out)
    if x.is_floating_point() and not bool(torch.isfinite(x.sum())) and not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).sum())
        raise ValueError(f"{name} holds {bad} non-finite value(s) (nan or inf); shape {tuple(x.shape)}.")


def check_square(x: torch.Tensor, name: str, *, min_size: int = 2) -> int:
    """Check that ``x`` is a batch of square ``(..., n, n)`` matrices with ``n >= min_size``; return ``n``."""
    if x.ndim < 2 or x.shape[-1] != x.shape[-2]:
        raise ValueError(f"{name} must have shape (..., n, n), got {tuple(x.shape)}.")
    n = x.shape[-1]
    if n < min_size:
        raise ValueError(f"{name} must be at least {min_size} x {min_size} (n >= {min_size}), got n = {n}.")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}.")
    return n


def orthogonal_det(q: torch.Tensor) -> torch.Tensor:
    """Determinants (+-1) of orthogonal matrices ``(..., n, n)``, from a Householder QR instead of an LU.

    LAPACK's ``geqrf`` writes ``Q = H_1 ... H_n R`` with ``H_i = I - tau_i v_i v_i^T``: a reflection (determinant
    -1) where ``tau_i != 0`` (real ``tau`` is 0 or in [1, 2]) and the identity where ``tau_i = 0``. For an
    orthogonal ``Q``, ``R`` is orthogonal and upper triangular, so diagonal with entries +-1. Hence
    ``det Q = (-1)^#{tau_i != 0} * prod sign(R_ii)``, exact however the rounding falls, since every factor is a
    sign that cannot be near zero.

    Why not ``torch.linalg.det``: torch computes a batched determinant by LU factorisations run inside
    ``at::parallel_for``, and with MKL (torch 2.13.0+cpu) that nested threading livelocks in
    ``mkl_lapack_dgetrf`` once ``torch.set_num_threads`` has been called, for batches of matrices of size
    about 200 and more (``det``, ``slogdet``, ``lu_factor``, ``solve`` and ``inv`` all go through it). Batched
    QR loops over the batch on the calling thread, so MKL's own threads are never nested. QR takes twice the
    flops of LU: with one thread it costs 1.4x to 2.4x the batched LU determinant at n = 25 to 224, with two
    threads up to 7x (the LU then factors two matrices at once); at n = 224 that is a tenth of the SVD it
    follows in :func:`~torchrl_sileo.geometry.solve_wahba` (``benchmarks/bench_geometry.py --only det``).

    Examples:
        >>> import torch
        >>> q = torch.eye(3).expand(2, 3, 3).clone()
        >>> q[1, :, 0] *= -1  # a reflection
        >>> orthogonal_det(q)
        tensor([ 1., -1.])
    """
    a, tau = torch.geqrf(q.detach())
    sign = torch.diagonal(a, dim1=-2, dim2=-1).sign().prod(-1)
    reflections = (tau != 0).sum(-1)
    return torch.where(reflections % 2 == 1, -sign, sign)


def rotation_tolerance(dtype: torch.dtype) -> float:
    """Largest accepted ``max |R^T R - I|`` for a matrix to count as a rotation: 1e-3 below float64, else 1e-6."""
    return 1e-6 if dtype == torch.float64 else 1e-3


def check_rotation(r: torch.Tensor, name: str) -> int:
    """Check that ``r`` is a batch of rotations: square, finite, orthogonal and of determinant +1; return ``n``.

    The orthogonality tolerance is :func:`rotation_tolerance`, so products of many float32 rotations still pass;
    pass them through :func:`~torchrl_sileo.geometry.project_to_so` when drift accumulates further.
    """
    n = check_square(r, name)
    check_finite(r, name)
    eye = torch.eye(n, dtype=r.dtype, device=r.device)
    err = (r.detach().mT @ r.detach() - eye).abs().amax() if r.numel() else torch.zeros(())
    tol = rotation_tolerance(r.dtype)
    if float(err) > tol:
        raise ValueError(
            f"{name} is not a rotation: max |R^T R - I| = {float(err):.3g} > {tol:g} (shape {tuple(r.shape)}); "
            "use project_to_so for the nearest rotation."
        )
    if r.numel() and bool((orthogonal_det(r.detach()) < 0).any()):
        raise ValueError(f"{name} holds a reflection (determinant -1), not a rotation in SO(n).")
    return n
