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
    """Determinants (+-1) of orthogonal matrices, re-done one matrix at a time where the batched one is off.

    torch 2.13.0+cpu's batched ``det`` of 224 x 224 matrices returns garbage (about 1e-54) after
    ``torch.set_num_threads`` has been changed and set back to 2 threads, while single-matrix ``det`` stays right;
    an orthogonal matrix's determinant must be +-1, so a batched value off by more than 1e-2 is recomputed.
    """
    det = torch.linalg.det(q)
    off = (det.abs() - 1).abs() > 1e-2
    if q.ndim > 2 and bool(off.any()):
        flat, bad = det.reshape(-1).clone(), off.reshape(-1).nonzero().flatten()
        mats = q.reshape(-1, *q.shape[-2:])
        flat[bad] = torch.stack([torch.linalg.det(mats[i]) for i in bad.tolist()])
        det = flat.reshape(det.shape)
    return det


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
