"""TD-MPC2's SimNorm latent as a sphere: square roots of the simplices, rotated, squared back.

TD-MPC2 keeps its latent ``z`` in R^L as ``G = L / V`` groups of ``V`` entries, each a softmax (SimNorm): a
product of probability simplices, not a sphere. The entrywise square root maps each simplex onto the positive
orthant of a unit sphere S^(V-1) (``sum_j (sqrt p_j)^2 = 1``), so ``u = sqrt(z) / sqrt(G)`` is a point of the
unit sphere S^(L-1) of R^L. :class:`SimplexSphere` is that map and its inverse ``z = normalise_groups(u * u)``
(each group's squares divided by their sum), which undoes the map exactly and maps any point of R^L with no
all-zero group back onto SimNorm's product of simplices. A rotation of S^(L-1) then acts on TD-MPC2's latent as
``z' = normalise_groups((R sqrt(z / G))^2)``: whole-vector rotations, the groups renormalised after them.

It is the embedding of a :class:`~torchrl_sileo.RotationWorldModel` whose "observations" are TD-MPC2 latents
(the SILEO agent's ``dynamics_space="latent"``): the rotations act on TD-MPC2's encoder latent and TD-MPC2's
reward head and Q-functions read the rotated latent directly.
"""

from __future__ import annotations

import torch
from torch import nn

from torchrl_sileo._validation import check_integer

__all__ = ["SimNormProjection", "SimplexSphere"]


class SimplexSphere(nn.Module):
    """The fixed map between TD-MPC2's SimNorm latent (``G`` simplices of ``V`` entries) and the sphere S^(L-1).

    ``embed(z) = sqrt(z / G)`` and ``unembed(u) = normalise_groups(u * u)``; the map has no parameters
    and no standardisation (``normalization="none"``), so a model built on it has nothing to fit but rotations.

    Args:
        latent_dim: L, the size of the latent.
        simnorm_dim: V, the size of each SimNorm group (TD-MPC2's ``simnorm_dim``, 8). ``L`` must be a multiple.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import random_rotation
        >>> sphere = SimplexSphere(16, simnorm_dim=8)
        >>> z = torch.randn(5, 2, 8).softmax(-1).reshape(5, 16)  # two SimNorm groups
        >>> u = sphere.embed(z)
        >>> bool(torch.allclose(u.norm(dim=-1), torch.ones(5))), bool(torch.allclose(sphere.unembed(u), z))
        (True, True)
        >>> moved = sphere.unembed(u @ random_rotation(16, generator=torch.Generator().manual_seed(0)).T)
        >>> bool(torch.allclose(moved.reshape(5, 2, 8).sum(-1), torch.ones(5, 2))), bool((moved >= 0).all())
        (True, True)
    """

    #: The map is fixed, with no standardisation to fit and nothing to standardise.
    normalization = "none"
    standardised = True

    def __init__(self, latent_dim: int, simnorm_dim: int = 8) -> None:
        super().__init__()
        latent_dim, self.simnorm_dim = _simnorm_sizes(latent_dim, simnorm_dim)
        self.observation_dim = self.sphere_dim = latent_dim
        self.groups = latent_dim // self.simnorm_dim

    def extra_repr(self) -> str:
        return f"latent_dim={self.sphere_dim}, simnorm_dim={self.simnorm_dim}"

    def embed(self, latent: torch.Tensor) -> torch.Tensor:
        """Points ``sqrt(z / G)`` of the unit sphere, ``(..., L)``; differentiable (entries below 1e-12 are
        clamped there, so that the square root's gradient stays finite), no input checks."""
        return (latent.clamp_min(1e-12) / self.groups).sqrt()

    def unembed(self, points: torch.Tensor) -> torch.Tensor:
        """SimNorm latents ``(..., L)``: each group's squared entries over their sum."""
        return _normalise_groups(points * points, self.simnorm_dim)

    def draw(self, noise: torch.Tensor) -> torch.Tensor:
        """A latent of SimNorm's product of simplices from standard normal ``noise`` ``(..., L)``."""
        return self.unembed(noise)

    def fit(self, observations: torch.Tensor) -> None:
        """A no-op: the map has nothing to fit."""

    def fit_if_unset(self, observations: torch.Tensor) -> bool:
        """Never fits (returns ``False``): the map has nothing to fit."""
        return False

    def update(self, observations: torch.Tensor) -> None:
        """A no-op: the map has no running statistics."""

    def same_as(self, other: object) -> bool:
        """Whether ``other`` is the same map (another :class:`SimplexSphere` of the same sizes)."""
        return isinstance(other, SimplexSphere) and (other.sphere_dim, other.simnorm_dim) == (
            self.sphere_dim,
            self.simnorm_dim,
        )


def _simnorm_sizes(latent_dim: int, simnorm_dim: int) -> tuple[int, int]:
    """``(latent_dim, simnorm_dim)`` checked: a latent of at least 2 entries that SimNorm splits into groups.

    Raises:
        ValueError: naming the argument, for sizes that are not integers in range or that SimNorm cannot split.
    """
    latent_dim = check_integer("latent_dim", latent_dim, minimum=2)
    simnorm_dim = check_integer("simnorm_dim", simnorm_dim)
    if latent_dim % simnorm_dim:
        raise ValueError(
            f"latent_dim ({latent_dim}) must be a multiple of simnorm_dim ({simnorm_dim}): SimNorm splits the "
            "latent into groups of simnorm_dim entries."
        )
    return latent_dim, simnorm_dim


def _normalise_groups(entries: torch.Tensor, simnorm_dim: int) -> torch.Tensor:
    """Non-negative ``entries`` ``(..., L)``, each group of ``simnorm_dim`` divided by its sum."""
    groups = entries.unflatten(-1, (-1, simnorm_dim))
    return (groups / groups.sum(-1, keepdim=True).clamp_min(1e-12)).flatten(-2)


class SimNormProjection(nn.Module):
    """Any vector of R^L back onto TD-MPC2's SimNorm latent: each group clamped at 0 and divided by its sum.

    The read-out of a model that predicts TD-MPC2 latents through a network of its own (a
    :class:`~torchrl_sileo.latent.LearnedSphereEmbedding`'s decoder, ``readout=``): TD-MPC2's reward head and
    Q-functions then read latents of the kind its encoder writes. Points already on the simplices are left as they
    are. A group with no positive entry is left at 0 (it has no direction on its simplex).

    Args:
        latent_dim: L, the size of the latent.
        simnorm_dim: V, the size of each SimNorm group (TD-MPC2's ``simnorm_dim``, 8). ``L`` must be a multiple.

    Examples:
        >>> import torch
        >>> project = SimNormProjection(16, simnorm_dim=8)
        >>> z = torch.randn(5, 2, 8).softmax(-1).reshape(5, 16)
        >>> bool(torch.allclose(project(z), z))
        True
        >>> moved = project(z + 0.1 * torch.randn(5, 16))
        >>> bool(torch.allclose(moved.reshape(5, 2, 8).sum(-1), torch.ones(5, 2))), bool((moved >= 0).all())
        (True, True)
    """

    def __init__(self, latent_dim: int, simnorm_dim: int = 8) -> None:
        super().__init__()
        self.latent_dim, self.simnorm_dim = _simnorm_sizes(latent_dim, simnorm_dim)

    def extra_repr(self) -> str:
        return f"latent_dim={self.latent_dim}, simnorm_dim={self.simnorm_dim}"

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        return _normalise_groups(latent.clamp_min(0.0), self.simnorm_dim)
