"""Rotations that share one subspace: ``R_k = I + U (Q_k - I) U^T``, the closed form solved in ``r`` dimensions.

A rotation of S^(n-1) holds ``n (n - 1) / 2`` parameters and costs ``n^2`` multiply-adds per point. When the
points move within a few directions (a learned latent whose steps span far fewer than ``n`` of them), every skill
can turn the same ``r``-dimensional subspace, spanned by the orthonormal columns of a shared ``U (n, r)``, and leave
its complement fixed: ``R_k y = y + U (Q_k - I) U^T y`` with ``Q_k`` in SO(r). Products stay in that form
(``R_a R_b = I + U (Q_a Q_b - I) U^T``), so a composite's rotation is still the exact product of its primitives',
and one prediction costs ``2 n r + r^2`` multiply-adds instead of ``n^2``.

The closed form survives the restriction: the Wahba cost of ``R_k`` over transitions ``y -> y'`` is a constant
plus that of ``Q_k`` over the projected pairs ``U^T y -> U^T y'``, whose attitude profile is ``U^T B_k U``. So the
statistics stay the full ``B_k`` of :class:`~torchrl_sileo.world_model.PrimitiveRotations` (streamed, decayed,
reset as before), a new basis needs no new data, and every slot is re-solved under it at once.

A slot may also carry a correction ``C_k`` in SO(r) (:meth:`SubspaceRotations.correct`), a further turn learned
from something the statistics do not hold (the reward, :class:`~torchrl_sileo.agents.RewardTuning`): every solve
writes ``Q_k = solve(U^T B_k U) C_k``, so that the correction outlasts the online re-solves, until the basis moves.
"""

from __future__ import annotations

import torch

from torchrl_sileo._cache import TensorVersions
from torchrl_sileo._validation import check_finite_tensor, check_integer
from torchrl_sileo.geometry import project_to_so, solve_wahba
from torchrl_sileo.geometry._checks import check_rotation, rotation_tolerance
from torchrl_sileo.world_model.primitives import PrimitiveRotations

__all__ = ["SubspaceRotations"]


class SubspaceRotations(PrimitiveRotations):
    """One rotation per primitive slot, every one turning the same ``r``-dimensional subspace of R^n.

    ``R_k = I + U (Q_k - I) U^T``: ``U (n, r)`` orthonormal, shared (:attr:`subspace`), and ``Q_k`` in SO(r) per
    slot (:attr:`subspace_rotations`), solved in closed form from ``U^T (B_k) U + identity_prior * I``, the
    projection of the same streamed Wahba statistics as :class:`~torchrl_sileo.world_model.PrimitiveRotations`
    (uniqueness is that of the ``r``-dimensional problem). :meth:`fit_basis` chooses ``U`` as the ``r`` leading
    principal directions (uncentred) of vectors it is given, the transitions' displacements ``y' - y`` (the
    directions they move in: exact for transitions of rotations that share a subspace) or their points, and
    re-solves every slot under it. Until then ``U`` is the first ``r`` coordinate axes. :class:`~torchrl_sileo.RotationWorldModel` predicts with the ``r``-dimensional form.

    ``rotations`` are the ``(K, n, n)`` matrices, derived from ``U`` and the ``Q_k`` and cached until either
    changes; a rotation written (:meth:`~torchrl_sileo.world_model.PrimitiveRotations.plant`) must act within the subspace.

    Args:
        num_slots: K, the number of primitive slots.
        sphere_dim: n, the size of the points.
        subspace_dim: r, the size of the shared subspace, in ``[2, n]``.

    Keyword Args:
        **kwargs: the :class:`~torchrl_sileo.world_model.PrimitiveRotations` options (``identity_prior``,
            ``min_transitions``, ``forgetting``, ``resolve_every``, ``dtype``, ...).

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import random_rotation
        >>> g = torch.Generator().manual_seed(0)
        >>> basis = torch.linalg.qr(torch.randn(6, 3, generator=g, dtype=torch.float64))[0]
        >>> q = random_rotation(3, generator=g, dtype=torch.float64)
        >>> planted = torch.eye(6, dtype=torch.float64) + basis @ (q - torch.eye(3, dtype=torch.float64)) @ basis.T
        >>> y = torch.nn.functional.normalize(torch.randn(40, 6, generator=g, dtype=torch.float64), dim=-1)
        >>> slots = SubspaceRotations(2, 6, 3, identity_prior=0.0, dtype=torch.float64)
        >>> slots.add(torch.zeros(40, dtype=torch.long), y, y @ planted.T)
        >>> slots.fit_basis(y @ planted.T - y)  # the displacements span the planted subspace
        >>> bool(torch.allclose(slots.rotations[0], planted)), slots.usable.tolist()
        (True, [True, False])
    """

    def __init__(self, num_slots: int, sphere_dim: int, subspace_dim: int, **kwargs) -> None:
        n = check_integer("sphere_dim", sphere_dim, minimum=2)
        self.subspace_dim = check_integer("subspace_dim", subspace_dim, minimum=2, maximum=n)
        self._cached: tuple[object, torch.Tensor] | None = None
        super().__init__(num_slots, sphere_dim, **kwargs)

    def _init_rotations(self, identity: torch.Tensor) -> None:
        r = self.subspace_dim
        like = dict(dtype=identity.dtype, device=identity.device)
        self.register_buffer("basis", torch.eye(identity.shape[-1], r, **like))
        self.register_buffer("small", torch.eye(r, **like).expand(identity.shape[0], r, r).clone())
        self.register_buffer("correction", self.small.clone())

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        # checkpoints written before the corrections existed hold none: every slot uncorrected
        state_dict.setdefault(prefix + "correction", torch.eye(self.subspace_dim).expand_as(self.correction))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def extra_repr(self) -> str:
        return super().extra_repr() + f", subspace_dim={self.subspace_dim}"

    @property
    def subspace(self) -> torch.Tensor:
        """``(n, r)``: the orthonormal basis ``U`` of the subspace every rotation turns."""
        return self.basis

    @property
    def subspace_rotations(self) -> torch.Tensor:
        """``(K, r, r)``: the rotations ``Q_k`` in the coordinates of :attr:`subspace`."""
        return self.small

    def lift(self, small: torch.Tensor) -> torch.Tensor:
        """``I + U (Q - I) U^T``: the rotations of the sphere ``(..., n, n)`` that turn :attr:`subspace` by
        ``small`` ``(..., r, r)`` (in its coordinates) and leave its complement fixed; what
        :meth:`~torchrl_sileo.world_model.PrimitiveRotations.plant` takes."""
        u, eye = self.basis, torch.eye(self.subspace_dim, dtype=small.dtype, device=small.device)
        full = u @ (small - eye) @ u.mT
        return full + torch.eye(self.sphere_dim, dtype=small.dtype, device=small.device)

    @property
    def rotations(self) -> torch.Tensor:  # type: ignore[override]
        """``(K, n, n)``: ``I + U (Q_k - I) U^T``, cached until the basis or a ``Q_k`` changes."""
        key = TensorVersions(self.basis, self.small)
        if self._cached is None or self._cached[0] != key:
            self._cached = (key, self.lift(self.small))
        return self._cached[1]

    def rotations_of(self, slots: torch.Tensor) -> torch.Tensor:
        return self.lift(self.small[slots])

    def _write_rotations(self, slots: torch.Tensor, rotations: torch.Tensor) -> None:
        small = self.basis.mT @ rotations.to(self.basis) @ self.basis
        error = (self.lift(small) - rotations.to(self.basis)).abs().amax() if len(slots) else 0.0
        if error > rotation_tolerance(self.basis.dtype):
            raise ValueError(
                f"rotation must act within the {self.subspace_dim}-dimensional subspace (I + U (Q - I) U^T with "
                f"U the subspace's basis), but differs from its restriction by {float(error):.3g}; fit the basis "
                "to points it moves first (fit_basis), or use PrimitiveRotations."
            )
        self.small[slots] = small
        self.correction[slots] = torch.eye(self.subspace_dim, dtype=small.dtype, device=small.device)

    def correct(self, slots: torch.Tensor | list[int], rotations: torch.Tensor) -> None:
        """Turn the rotations of ``slots`` further by ``rotations`` ``(S, r, r)`` in SO(r), in the coordinates of
        :attr:`subspace`: ``Q_k <- Q_k C`` now, and every later solve writes its closed form times the slot's
        corrections (their product, in order) until :meth:`fit_basis` or a planted rotation clears them.

        Raises:
            ValueError: for slots out of range, rotations of another shape, or matrices that are not rotations;
                nothing changes then.
        """
        slots = self.indices(slots, "slots")
        r = self.subspace_dim
        if not isinstance(rotations, torch.Tensor) or rotations.shape != (slots.numel(), r, r):
            got = tuple(rotations.shape) if isinstance(rotations, torch.Tensor) else type(rotations).__name__
            raise ValueError(f"rotations must have shape ({slots.numel()}, {r}, {r}), got {got}.")
        if slots.numel():
            check_rotation(rotations, "rotations")
        rotations = rotations.to(self.small)
        self.correction[slots] = self.correction[slots] @ rotations
        self.small[slots] = self.small[slots] @ rotations

    def solve(self, slots: torch.Tensor | list[int] | None = None) -> None:
        """Re-solve ``Q_k`` of ``slots`` (default: every slot with data) from ``U^T B_k U`` in one batched SVD; a
        slot without data keeps its rotation."""
        slots = self._slots_to_solve(slots)
        if slots.numel() == 0:
            return
        u, acc = self.basis, self.accumulator
        eye = torch.eye(self.subspace_dim, dtype=u.dtype, device=u.device)
        small, unique = solve_wahba(u.mT @ acc.B[slots] @ u + self.identity_prior * eye)
        small = small @ self.correction[slots]
        has_data = acc.count[slots] > 0
        self.small[slots] = torch.where(has_data[:, None, None], small, self.small[slots])
        self._mark_solved(slots, has_data, unique)

    def fit_basis(self, vectors: torch.Tensor) -> None:
        """Make :attr:`subspace` the ``r`` leading eigenvectors of ``V^T V`` for ``vectors`` ``V (N, n)`` and
        re-solve every slot with data under it.

        ``vectors`` are the transitions' displacements ``y' - y`` (the subspace that leaves the least motion
        unmodelled: the Wahba cost of ``R_k`` is that of ``Q_k`` plus the motion outside the subspace) or their
        points ``y`` and ``y'`` (the subspace the points have most weight in; the SILEO agent's choice on TD-MPC2's
        latent, ``benchmarks/RESULTS.md``).

        A slot without data (a planted one) keeps the rotation of ``S^(r-1)`` nearest to its restriction
        ``U^T R_k U``: unchanged when it acts within the new subspace.

        Raises:
            ValueError: for vectors of another size, non-finite ones, or fewer than ``r`` of them (the basis would
                not be determined by them); nothing changes then.
        """
        vectors = check_finite_tensor("vectors", vectors)
        if vectors.ndim != 2 or vectors.shape[-1] != self.sphere_dim:
            raise ValueError(f"vectors must have shape (N, {self.sphere_dim}), got {tuple(vectors.shape)}.")
        if vectors.shape[0] < self.subspace_dim:
            raise ValueError(
                f"fit_basis needs at least subspace_dim ({self.subspace_dim}) vectors to determine the subspace, "
                f"got {vectors.shape[0]}."
            )
        vectors = vectors.to(self.basis)
        _, eigenvectors = torch.linalg.eigh(vectors.mT @ vectors)
        unsolved = (self.accumulator.count == 0).nonzero().squeeze(-1)
        kept = self.rotations_of(unsolved)
        self.basis.copy_(eigenvectors[:, -self.subspace_dim :].flip(-1))
        self.small[unsolved] = project_to_so(self.basis.mT @ kept @ self.basis)
        self.correction.copy_(torch.eye(self.subspace_dim, dtype=self.basis.dtype, device=self.basis.device))
        self.solve()
