"""Rotations as exponentials of skew-symmetric generators, learned by gradient (paper, section 5).

:class:`GeneratorRotations` is the gradient learner beside the closed-form
:class:`~torchrl_sileo.world_model.PrimitiveRotations`: the same slots, statistics and usability rule, but each
rotation is ``R_k = exp(G_k)`` with ``G_k`` in so(n), a differentiable function of parameters, so that the
rotations train end to end with a learned embedding (:class:`~torchrl_sileo.latent.LatentRotationLoss`).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import torch
from torch import nn

from torchrl_sileo._cache import TensorVersions
from torchrl_sileo._validation import check_integer
from torchrl_sileo.world_model.primitives import PrimitiveRotations

__all__ = ["GeneratorRotations", "rotation_log"]


def rotation_log(rotations: torch.Tensor) -> torch.Tensor:
    """The principal logarithm of rotations ``(..., n, n)``: skew-symmetric ``G`` with ``exp(G) = R``.

    Computed by :func:`scipy.linalg.logm` in float64 on the host, one matrix at a time, and made exactly
    skew-symmetric; meant for writes (a closed-form solve, a planted rotation), not for a hot path. A rotation
    with an angle of exactly pi has no unique logarithm: one of them is returned.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import random_rotation
        >>> r = random_rotation(4, (2,), generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        >>> g = rotation_log(r)
        >>> bool(torch.allclose(g, -g.mT)), bool(torch.allclose(torch.linalg.matrix_exp(g), r, atol=1e-10))
        (True, True)
    """
    flat = rotations.detach().reshape(-1, *rotations.shape[-2:]).cpu().double().numpy()
    logs = np.stack([np.real(scipy.linalg.logm(r)) for r in flat]) if len(flat) else flat.copy()
    out = torch.from_numpy(logs).reshape(rotations.shape)
    return (0.5 * (out - out.mT)).to(rotations)


class GeneratorRotations(PrimitiveRotations):
    """One rotation per primitive slot, ``R_k = exp(G_k)`` with ``G_k`` skew-symmetric, learned by gradient.

    With ``num_generators=None`` (default) each slot has its own generator ``G_k = A_k - A_k^T`` (``n (n - 1) / 2``
    free parameters). With ``num_generators=m`` the slots share a basis: ``G_k = sum_i c_ki (B_i - B_i^T)``, ``m``
    generators learned for all slots and ``m`` coefficients per slot, which is what few transitions per skill
    can support (Homomorphism Autoencoder, Keurti et al., ICML 2023: ``rho = exp o phi``).

    Everything :class:`~torchrl_sileo.world_model.PrimitiveRotations` does still holds: the Wahba statistics,
    :meth:`~torchrl_sileo.world_model.PrimitiveRotations.solve` (the closed-form rotation, written as its logarithm: a warm start for gradient training),
    :meth:`~torchrl_sileo.world_model.PrimitiveRotations.plant`,
    :meth:`~torchrl_sileo.world_model.PrimitiveRotations.reset` and the usability rule. :attr:`rotations` is differentiable while gradients are
    enabled, and cached (same tensor until a parameter changes) when they are not. A slot trained by gradient is
    marked usable by :meth:`mark_learned`.

    Args:
        num_slots: K, the number of primitive slots.
        sphere_dim: n, the size of the points.

    Keyword Args:
        num_generators: size of the shared basis of generators; ``None`` (default): one generator per slot.
        init_std: standard deviation of the initial shared basis (``num_generators`` only). Defaults to 0.1.
        **kwargs: the :class:`~torchrl_sileo.world_model.PrimitiveRotations` options (``identity_prior``,
            ``min_transitions``, ``dtype``, ...).

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import random_rotation
        >>> target = random_rotation(3, generator=torch.Generator().manual_seed(0))
        >>> slots = GeneratorRotations(2, 3)
        >>> y = torch.nn.functional.normalize(torch.randn(64, 3), dim=-1)
        >>> optimizer = torch.optim.Adam(slots.parameters(), lr=0.05)
        >>> for _ in range(300):
        ...     loss = (y @ slots.rotations[0].mT - y @ target.mT).pow(2).sum(-1).mean()
        ...     optimizer.zero_grad()
        ...     loss.backward()
        ...     optimizer.step()
        >>> slots.mark_learned([0])
        >>> bool(torch.allclose(slots.rotations[0], target, atol=1e-3)), slots.usable.tolist()
        (True, [True, False])
    """

    def __init__(
        self,
        num_slots: int,
        sphere_dim: int,
        *,
        num_generators: int | None = None,
        init_std: float = 0.1,
        **kwargs,
    ) -> None:
        super().__init__(num_slots, sphere_dim, **kwargs)
        self._cached: tuple[object, torch.Tensor] | None = None
        if num_generators is not None:
            check_integer("num_generators", num_generators)
            n, like = sphere_dim, self.generators
            del self.generators
            self.basis = nn.Parameter(
                torch.randn(num_generators, n, n, dtype=like.dtype, device=like.device) * init_std
            )
            self.coefficients = nn.Parameter(like.new_zeros(num_slots, num_generators))
        self.num_generators = num_generators

    def _init_rotations(self, identity: torch.Tensor) -> None:
        self.generators = nn.Parameter(torch.zeros_like(identity))

    def extra_repr(self) -> str:
        return super().extra_repr() + f", num_generators={self.num_generators}"

    def skew(self, slots: torch.Tensor | None = None) -> torch.Tensor:
        """``(K, n, n)``: the generators ``G_k`` (skew-symmetric); ``(S, n, n)`` for ``slots`` ``(S,)`` only."""
        if self.num_generators is None:
            a = self.generators if slots is None else self.generators[slots]
            return a - a.mT
        coefficients = self.coefficients if slots is None else self.coefficients[slots]
        return torch.einsum("ki,inm->knm", coefficients, self.basis - self.basis.mT)

    def rotations_of(self, slots: torch.Tensor) -> torch.Tensor:
        """``(S, n, n)``: ``exp(G_k)`` for ``slots`` ``(S,)`` alone, differentiable (one matrix exponential per
        slot asked for, not per slot of the model: what a loss over a few skills needs)."""
        if not torch.is_grad_enabled():
            return self.rotations[slots]
        return torch.linalg.matrix_exp(self.skew(slots))

    @property
    def rotations(self) -> torch.Tensor:  # type: ignore[override]
        """``(K, n, n)``: ``exp(G_k)``; differentiable under gradients, else cached until a parameter changes.

        Without gradients only the slots with a non-zero generator pay a matrix exponential: the others are
        exactly the identity (an agent's library has far fewer primitives than slots)."""
        if torch.is_grad_enabled():
            return torch.linalg.matrix_exp(self.skew())
        key = TensorVersions(*self.parameters())
        if self._cached is None or self._cached[0] != key:
            self._cached = (key, self._exponentials())
        return self._cached[1]

    def _exponentials(self) -> torch.Tensor:
        """``exp(G_k)`` of every slot, the identity where ``G_k = 0``."""
        a = self.generators if self.num_generators is None else self.coefficients
        moved = a.detach().flatten(1).ne(0).any(-1).nonzero().flatten()
        identity = torch.eye(self.sphere_dim, dtype=a.dtype, device=a.device)
        out = identity.expand(self.num_slots, -1, -1).clone()
        return out.index_put((moved,), torch.linalg.matrix_exp(self.skew(moved)))

    @torch.no_grad()
    def _write_rotations(self, slots: torch.Tensor, rotations: torch.Tensor) -> None:
        log = rotation_log(rotations)
        if self.num_generators is None:
            self.generators[slots] = 0.5 * log
            return
        # the coefficients whose generator is nearest to the logarithm (exact when the basis spans it)
        basis = (self.basis - self.basis.mT).reshape(self.num_generators, -1).mT
        solution = torch.linalg.lstsq(basis.double(), log.reshape(len(slots), -1).mT.double()).solution
        self.coefficients[slots] = solution.mT.to(self.coefficients)

    def mark_learned(self, slots: torch.Tensor | list[int]) -> None:
        """Mark ``slots`` as trained by gradient: fitted and usable at once, as a planted rotation is."""
        index = self.indices(slots, "slots")
        for flag in (self.fitted, self.planted, self.unique):
            flag[index] = True
