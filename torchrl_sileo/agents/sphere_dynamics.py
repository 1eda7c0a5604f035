"""The base of TD-MPC2 dynamics that move SimNorm's latent on its sphere: the dynamics MLP's call, SimNorm in and out.

A subclass says how a point of :class:`~torchrl_sileo.latent.simplex.SimplexSphere`'s sphere moves
(:meth:`SphereDynamics.move`); the base maps the latent onto the sphere and back, and takes the two calls of the
MLP it replaces: the concatenation ``(..., L + A)`` of latent and action (as
:class:`~torchrl_sileo.agents.BatchedTdMpc2Planner` calls it) or the two tensors (as a
:class:`~tensordict.nn.TensorDictModule` with ``in_keys=["latent", "action"]`` calls it).
"""

from __future__ import annotations

import torch
from torch import nn

from torchrl_sileo._validation import check_integer
from torchrl_sileo.latent.simplex import SimplexSphere

__all__ = ["SphereDynamics"]


class SphereDynamics(nn.Module):
    """TD-MPC2's dynamics ``(latent, action) -> next latent`` as ``unembed(move(embed(z), z, a))``.

    Args:
        latent_dim: L, the latent size, a multiple of ``simnorm_dim``.
        action_dim: A, the action size.
        simnorm_dim: the size of SimNorm's groups.
    """

    def __init__(self, latent_dim: int, action_dim: int, simnorm_dim: int) -> None:
        super().__init__()
        self.latent_dim = check_integer("latent_dim", latent_dim, minimum=2)
        self.action_dim = check_integer("action_dim", action_dim)
        self.sphere = SimplexSphere(latent_dim, simnorm_dim)

    def move(self, points: torch.Tensor, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The next points ``(..., L)`` of the sphere from ``points = embed(latent)`` and ``action``."""
        raise NotImplementedError

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        """The next SimNorm latent ``(..., L)`` from ``(latent, action)`` or their concatenation."""
        if len(inputs) == 1:
            latent, action = inputs[0].split((self.latent_dim, self.action_dim), dim=-1)
        elif len(inputs) == 2:
            latent, action = inputs
        else:
            raise TypeError(
                f"{type(self).__name__} takes (latent, action) or their concatenation, got {len(inputs)} tensors."
            )
        return self.sphere.unembed(self.move(self.sphere.embed(latent), latent, action))
