"""Sphere maps: observations in R^d onto the unit sphere S^d in R^(d+1) and back (paper, appendix A.1).

Two maps are offered, picked by name in configs through :func:`sphere_map`:

- ``"stereographic"`` (A.1.1), the paper's :math:`\\pi`, conformal: it preserves angles, so a rotation learned on
  the sphere reads directly in the original space. ``0`` goes to the south pole ``(0, ..., 0, -1)``, infinity to
  the north pole ``e_(d+1)``.
- ``"geodesic"`` (A.1.2), normal geodesic coordinates about ``x0 = e_(d+1)``: isometric along geodesics through
  ``x0`` (``|x|`` is the arc length from ``x0``), injective on the open ball ``|x / scale| < pi``.

Both take a ``scale``: ``x / scale`` is mapped. Raw DMControl observations hold velocities of magnitude 10 and
more, which the stereographic map squashes against the pole; normalise them (or choose ``scale``) first.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch

from torchrl_sileo.geometry._checks import check_finite

__all__ = [
    "SPHERE_MAPS",
    "SphereMap",
    "from_sphere",
    "from_sphere_geodesic",
    "sphere_map",
    "to_sphere",
    "to_sphere_geodesic",
]

#: Smallest denominator ``1 - y_(d+1)`` used by :func:`from_sphere`; so ``|x| / scale <= sqrt(2 / POLE_EPS)``.
POLE_EPS = 1e-12


def _check_points(x: torch.Tensor, name: str, min_dim: int) -> None:
    check_finite(x, name)
    if x.ndim < 1 or x.shape[-1] < min_dim:
        raise ValueError(f"{name} must have shape (..., d) with d >= {min_dim}, got {tuple(x.shape)}.")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}.")


def _check_unit(y: torch.Tensor) -> None:
    if y.numel() and float((y.norm(dim=-1) - 1).abs().max()) > 1e-3:
        worst = float((y.norm(dim=-1) - 1).abs().max())
        raise ValueError(
            f"y must hold points of the unit sphere (norm 1), got norms off by up to {worst:.3g}."
        )


def _check_scale(scale: float | torch.Tensor) -> None:
    if isinstance(scale, torch.Tensor):
        if not bool((scale > 0).all()) or not bool(torch.isfinite(scale).all()):
            raise ValueError("scale must be positive and finite everywhere.")
    elif not (scale > 0 and math.isfinite(scale)):
        raise ValueError(f"scale must be positive and finite, got {scale}.")


def to_sphere(x: torch.Tensor, scale: float | torch.Tensor = 1.0) -> torch.Tensor:
    """Inverse stereographic projection :math:`\\pi` of ``x / scale`` onto the unit sphere (paper, A.1.1).

    :math:`\\pi(x) = \\frac{2}{|x|^2 + 1} \\left(x, \\frac{|x|^2 - 1}{2}\\right)`.

    Args:
        x: points of shape ``(..., d)``.
        scale: positive float or tensor broadcasting with ``x``; ``x / scale`` is mapped.

    Returns:
        Unit vectors of shape ``(..., d + 1)``.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import to_sphere, from_sphere
        >>> x = torch.tensor([[0.0, 0.0], [1.0, 0.0]])
        >>> to_sphere(x)
        tensor([[ 0.,  0., -1.],
                [ 1.,  0.,  0.]])
        >>> torch.allclose(from_sphere(to_sphere(x)), x)
        True
    """
    _check_points(x, "x", 1)
    _check_scale(scale)
    return _stereographic_up(x, scale)


#: Inputs larger than this (in ``x / scale``, any component) are scaled down before squaring, so that
#: :func:`to_sphere` never overflows: a huge point maps next to the pole, never to nan.
_SQUARE_SAFE = 1e15


def _stereographic_up(x: torch.Tensor, scale: float | torch.Tensor) -> torch.Tensor:
    x = x / scale
    # x = m x' with m >= 1 chosen so that |x'|^2 cannot overflow; m = 1 for every ordinary input.
    m = (x.abs().amax(-1, keepdim=True) / _SQUARE_SAFE).clamp_min(1.0)
    x = x / m
    sq = (x * x).sum(-1, keepdim=True)
    inv = 1 / m
    return torch.cat([2 * x / (m * sq + inv), (sq - inv * inv) / (sq + inv * inv)], dim=-1)


def from_sphere(y: torch.Tensor, scale: float | torch.Tensor = 1.0) -> torch.Tensor:
    """Stereographic projection :math:`\\pi^{-1}(y) = y_{1:d} / (1 - y_{d+1})`, times ``scale``.

    The denominator is computed without cancellation, as :math:`|y_{1:d}|^2 / (1 + y_{d+1})` on the northern
    hemisphere, and clamped below at :data:`POLE_EPS` (1e-12): a point at or next to the pole ``e_(d+1)`` maps to
    a finite point with ``|x| / scale <= sqrt(2 / POLE_EPS)`` (about 1.4e6), never to inf or nan.
    ``y`` must lie on the unit sphere (norms within 1e-3 of 1, a ``ValueError`` otherwise); it is not
    renormalised.

    Args:
        y: points on the sphere, of shape ``(..., d + 1)``.
        scale: positive float or tensor broadcasting with the output ``(..., d)``.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import from_sphere
        >>> from_sphere(torch.tensor([0.0, 0.0, 1.0]))  # the pole: clamped, finite
        tensor([0., 0.])
    """
    _check_points(y, "y", 2)
    _check_unit(y)
    _check_scale(scale)
    return _stereographic_down(y, scale)


def _stereographic_down(y: torch.Tensor, scale: float | torch.Tensor) -> torch.Tensor:
    head, last = y[..., :-1], y[..., -1:]
    # 1 - y_last = |head|^2 / (1 + y_last) on the sphere; used where y_last > 0 (the clamp only guards the
    # branch torch.where discards).
    north = (head * head).sum(-1, keepdim=True) / (1 + last).clamp_min(1.0)
    denom = torch.where(last > 0, north, 1 - last).clamp_min(POLE_EPS)
    return head / denom * scale


def to_sphere_geodesic(x: torch.Tensor, scale: float | torch.Tensor = 1.0) -> torch.Tensor:
    """Isometric map by normal geodesic coordinates about the pole ``e_(d+1)`` (paper, A.1.2).

    ``x / scale`` goes to the point at arc length ``r = |x / scale|`` from ``e_(d+1)`` in the direction of ``x``:
    :math:`(\\sin(r)\\, x / r, \\cos r)`. Injective on the open ball ``r < pi``; points beyond wrap around.

    Examples:
        >>> import math, torch
        >>> from torchrl_sileo.geometry import to_sphere_geodesic
        >>> y = to_sphere_geodesic(torch.tensor([math.pi / 2, 0.0]))  # a quarter circle from the pole
        >>> torch.allclose(y, torch.tensor([1.0, 0.0, 0.0]), atol=1e-6)
        True
    """
    _check_points(x, "x", 1)
    _check_scale(scale)
    return _geodesic_up(x, scale)


def _geodesic_up(x: torch.Tensor, scale: float | torch.Tensor) -> torch.Tensor:
    x = x / scale
    r = x.norm(dim=-1, keepdim=True)
    return torch.cat([x * torch.sinc(r / math.pi), torch.cos(r)], dim=-1)


def from_sphere_geodesic(y: torch.Tensor, scale: float | torch.Tensor = 1.0) -> torch.Tensor:
    """Inverse of :func:`to_sphere_geodesic`: ``atan2(|y_{1:d}|, y_{d+1}) * y_{1:d} / |y_{1:d}|``, times ``scale``.

    The antipode ``-e_(d+1)`` (arc length pi) has no direction: it is the one singular point of these
    coordinates, and this function returns ``0`` for it rather than nan.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import from_sphere_geodesic, to_sphere_geodesic
        >>> x = torch.tensor([0.3, -1.2, 2.0])
        >>> torch.allclose(from_sphere_geodesic(to_sphere_geodesic(x)), x, atol=1e-6)
        True
    """
    _check_points(y, "y", 2)
    _check_unit(y)
    _check_scale(scale)
    return _geodesic_down(y, scale)


def _geodesic_down(y: torch.Tensor, scale: float | torch.Tensor) -> torch.Tensor:
    head, last = y[..., :-1], y[..., -1:]
    s = head.norm(dim=-1, keepdim=True)
    theta = torch.atan2(s, last)
    tiny = torch.finfo(y.dtype).tiny
    # theta / s -> 1 / last as s -> 0 near the reference pole; the antipode (last < 0, s = 0) maps to 0.
    ratio = torch.where(
        s > tiny, theta / s.clamp_min(tiny), torch.where(last > 0, 1 / last, torch.zeros_like(s))
    )
    return head * ratio * scale


class SphereMap(NamedTuple):
    """A named pair of maps ``R^d -> S^d`` and back, as :func:`sphere_map` returns."""

    name: str
    to_sphere: Callable[..., torch.Tensor]
    from_sphere: Callable[..., torch.Tensor]


_SPHERE_MAPS = {
    "stereographic": SphereMap("stereographic", to_sphere, from_sphere),
    "geodesic": SphereMap("geodesic", to_sphere_geodesic, from_sphere_geodesic),
}

#: The same maps without input checks (no host synchronisation), for callers that validated their inputs once:
#: the world model's prediction path.
SPHERE_MAPS = {
    "stereographic": SphereMap("stereographic", _stereographic_up, _stereographic_down),
    "geodesic": SphereMap("geodesic", _geodesic_up, _geodesic_down),
}


def sphere_map(name: str) -> SphereMap:
    """Return the sphere map called ``name``: ``"stereographic"`` or ``"geodesic"``.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import sphere_map
        >>> smap = sphere_map("geodesic")
        >>> y = smap.to_sphere(torch.zeros(3))
        >>> y
        tensor([0., 0., 0., 1.])
    """
    try:
        return _SPHERE_MAPS[name]
    except KeyError:
        raise ValueError(f"Unknown sphere map {name!r}; choose one of {sorted(_SPHERE_MAPS)}.") from None
