"""TD-MPC2's dynamics as a rotation of its latent whose generator depends on the latent and the action.

:class:`~torchrl_sileo.agents.ActionRotationDynamics` turns the latent by ``R(a)``, a function of the action
alone: the actions then act as a group representation, but on walker-walk that model predicts its latent no
better than "no change" (``benchmarks/RESULTS.md``, the learning curves). :class:`StateRotationDynamics` keeps
every step a rotation of SimNorm's sphere but lets its generator see where it acts::

    z' = unembed(exp(A(z, a)) embed(z)),    A(z, a) = sum_i w_i(z, a) G_i,    G_i = P_i - P_i^T in so(L),

with ``k`` learned generators ``G_i`` and their weights ``w(z, a)`` from a small MLP of the latent and the
action. ``exp(A) u`` is applied by ``terms`` Taylor terms ``A^n u / n!`` without forming any ``(L, L)`` matrix
(each term is one product with the stacked generators), then put back on the sphere; :meth:`StateRotationDynamics.rotation` gives the
exact ``exp(A(z, a))`` for analysis. A trajectory's rotation is the product of its steps' rotations
(:meth:`StateRotationDynamics.trajectory_rotation`), each read at the latent its step starts from: a cocycle over the latent, not a
representation of the actions alone.
"""

from __future__ import annotations

import torch
from torch import nn

from torchrl_sileo._validation import check_integer, check_real
from torchrl_sileo.agents.sphere_dynamics import SphereDynamics

__all__ = ["StateRotationDynamics"]


class StateRotationDynamics(SphereDynamics):
    """TD-MPC2's dynamics ``(latent, action) -> next latent`` as ``unembed(exp(A(z, a)) embed(z))``, ``A`` in so(L).

    ``A(z, a) = sum_i w_i(z, a) G_i`` with ``generators`` learned skew-symmetric ``G_i`` and weights ``w`` from an
    MLP ``[z, a] -> hidden -> generators``. The maps are :class:`~torchrl_sileo.latent.simplex.SimplexSphere`'s,
    so SimNorm latents go to SimNorm latents. It is called as the MLP it replaces: on the concatenation
    ``(..., L + A)`` of latent and action, or on the two tensors.

    Args:
        latent_dim: L, the latent size, a multiple of ``simnorm_dim``.
        action_dim: A, the action size.

    Keyword Args:
        generators: k, the number of generators. Defaults to 8.
        hidden: the width of the weight MLP. Defaults to 64.
        terms: the Taylor terms of ``exp(A) u``; the error before renormalising is at most
            ``exp(|A|) |A|^(terms + 1) / (terms + 1)!``, ``|A|`` the spectral norm. Defaults to 4.
        init_scale: the standard deviation of the generators' entries times ``L`` at the start (near the
            identity). Defaults to 0.1.
        simnorm_dim: the size of SimNorm's groups. Defaults to 8.
        device: where the parameters live.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.agents import StateRotationDynamics
        >>> dynamics = StateRotationDynamics(16, 2)
        >>> z, a = torch.randn(4, 2, 8).softmax(-1).reshape(4, 16), torch.rand(4, 2) * 2 - 1
        >>> nxt = dynamics(torch.cat((z, a), -1))  # the MLP's call
        >>> nxt.shape, bool(torch.allclose(nxt.reshape(4, 2, 8).sum(-1), torch.ones(4, 2)))
        (torch.Size([4, 16]), True)
        >>> r = dynamics.rotation(z, a)  # the exact step rotations, (4, 16, 16), in SO(16)
        >>> bool(torch.allclose(r @ r.mT, torch.eye(16).expand(4, 16, 16), atol=1e-5))
        True
    """

    def __init__(
        self,
        latent_dim: int,
        action_dim: int,
        *,
        generators: int = 8,
        hidden: int = 64,
        terms: int = 4,
        init_scale: float = 0.1,
        simnorm_dim: int = 8,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__(latent_dim, action_dim, simnorm_dim)
        self.num_generators = check_integer("generators", generators)
        self.terms = check_integer("terms", terms)
        check_integer("hidden", hidden)
        check_real("init_scale", init_scale, minimum=0.0)
        #: ``P_i`` ``(k, L, L)``: the generators are ``P_i - P_i^T``
        self.raw = nn.Parameter(
            torch.randn(generators, latent_dim, latent_dim, device=device) * (init_scale / latent_dim)
        )
        self.weights = nn.Sequential(
            nn.Linear(latent_dim + action_dim, hidden, device=device),
            nn.Mish(),
            nn.Linear(hidden, generators, device=device),
        )

    def extra_repr(self) -> str:
        return (
            f"latent_dim={self.latent_dim}, action_dim={self.action_dim}, generators={self.num_generators}, "
            f"terms={self.terms}, simnorm_dim={self.sphere.simnorm_dim}"
        )

    def generators(self) -> torch.Tensor:
        """The skew-symmetric generators ``G_i = P_i - P_i^T``, ``(k, L, L)``."""
        return self.raw - self.raw.mT

    def generator(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``A(z, a) = sum_i w_i(z, a) G_i`` ``(..., L, L)`` for latents ``(..., L)`` and actions ``(..., A)``."""
        return torch.einsum("...k,kij->...ij", self._weights(latent, action), self.generators())

    def rotation(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The exact step rotations ``exp(A(z, a))`` ``(..., L, L)`` (one matrix exponential per sample)."""
        return torch.linalg.matrix_exp(self.generator(latent, action))

    def trajectory_rotation(self, latent: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The rotation of the trajectories that start at ``latent`` ``(..., L)`` and take ``actions``
        ``(..., T, A)``, first step first: ``exp(A(z_{T-1}, a_T)) ... exp(A(z_0, a_1))`` with ``z_t`` this
        module's own rollout, ``(..., L, L)``."""
        product = torch.eye(self.latent_dim, dtype=latent.dtype, device=latent.device).expand(
            *latent.shape[:-1], self.latent_dim, self.latent_dim
        )
        for action in actions.unbind(-2):
            product = self.rotation(latent, action) @ product
            latent = self(latent, action)
        return product

    def rotate(self, points: torch.Tensor, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``exp(A(z, a)) u`` for points ``u`` ``(..., L)`` of the sphere by ``terms`` Taylor terms, put back
        on the sphere; no ``(L, L)`` matrix is formed (``A^n u = sum_i w_i G_i (A^(n-1) u)``)."""
        weights = self._weights(latent, action).unsqueeze(-1)
        stacked = self.generators().flatten(0, 1).mT  # (L, k L): every G_i v from one product
        term = out = points
        for n in range(1, self.terms + 1):
            term = ((term @ stacked).unflatten(-1, (self.num_generators, self.latent_dim)) * weights).sum(
                -2
            ) / n
            out = out + term
        return out / out.norm(dim=-1, keepdim=True)

    def _weights(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.weights(torch.cat((latent, action), -1))

    def move(self, points: torch.Tensor, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``exp(A(z, a)) u`` (:meth:`rotate`)."""
        return self.rotate(points, latent, action)
