"""The rotation of each primitive skill, solved from its Wahba statistics under an identity prior (paper, A.3).

:class:`PrimitiveRotations` is the learning half of :class:`~torchrl_sileo.RotationWorldModel`: it owns one
rotation of SO(n) per primitive slot, the streamed statistics it is solved from, and the rule that says when a
fitted rotation may be predicted with. It works on points of the sphere; the embedding of observations and the
composite skills belong to the world model.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import torch
from torch import nn

from torchrl_sileo._validation import check_integer, check_real
from torchrl_sileo.geometry import RotationAccumulator, solve_wahba
from torchrl_sileo.geometry._checks import check_rotation

__all__ = ["PrimitiveRotations"]

logger = logging.getLogger(__name__)


class PrimitiveRotations(nn.Module):
    """One rotation of SO(n) per primitive slot, solved from streamed Wahba statistics under an identity prior.

    :meth:`add` accumulates ``B_k = sum w y' y^T`` per slot (decayed by ``forgetting``, A.3) and :meth:`solve`
    re-solves slots in one batched SVD.

    **A statistically sound fit.** "No change" is the right prior for a short step, so a rotation is solved from
    ``B_k + identity_prior * I``: as if ``identity_prior * n`` transitions of isotropically spread points had left
    them unchanged (``E[y y^T] = I / n`` on S^(n-1)). The prior fades as data accumulates and makes every optimum
    unique; without it (``identity_prior=0``) a fit from fewer than ``n - 1`` transitions is not unique (rank of
    ``B_k`` below ``n - 1``) and a fit from a few more lies far from the identity. A slot is **usable** once it is
    fitted, its optimum is unique (unless ``allow_non_unique``) and it has ``min_transitions`` transitions (counted
    without forgetting since its last reset); a planted rotation (:meth:`plant`) is usable at once.

    Args:
        num_slots: K, the number of primitive slots.
        sphere_dim: n, the size of the points (``d + 1`` for observations of size ``d``).

    Keyword Args:
        forgetting: decay factor of the statistics per transition of a slot, in ``(0, 1]``. Defaults to 1.
        identity_prior: strength of the identity prior, in pseudo transitions per dimension. Defaults to 2.
        min_transitions: transitions a fitted slot needs to be usable. Defaults to 0.
        allow_non_unique: whether slots with a non-unique optimum are usable. Defaults to ``False``.
        resolve_every: :meth:`solve_due` re-solves the slots with this many new transitions; ``None`` (default):
            only :meth:`solve` does.
        dtype: ``torch.float32`` (default) or ``torch.float64``.
        device: device of the buffers.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import random_rotation
        >>> r = random_rotation(3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        >>> slots = PrimitiveRotations(2, 3, identity_prior=0.0, min_transitions=3, dtype=torch.float64)
        >>> y = torch.nn.functional.normalize(torch.randn(10, 3, dtype=torch.float64), dim=-1)
        >>> slots.add(torch.zeros(10, dtype=torch.long), y, y @ r.T)
        >>> slots.solve()
        >>> torch.allclose(slots.rotations[0], r), slots.usable.tolist()
        (True, [True, False])
    """

    rotations: torch.Tensor
    fitted: torch.Tensor
    planted: torch.Tensor
    unique: torch.Tensor
    transitions: torch.Tensor
    pending: torch.Tensor

    def __init__(
        self,
        num_slots: int,
        sphere_dim: int,
        *,
        forgetting: float = 1.0,
        identity_prior: float = 2.0,
        min_transitions: int = 0,
        allow_non_unique: bool = False,
        resolve_every: int | None = None,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        self.num_slots = check_integer("num_slots", num_slots)
        self.sphere_dim = n = check_integer("sphere_dim", sphere_dim, minimum=2)
        self.identity_prior = check_real("identity_prior", identity_prior, minimum=0.0)
        self.min_transitions = check_integer("min_transitions", min_transitions, minimum=0)
        self.allow_non_unique = bool(allow_non_unique)
        self.resolve_every = None if resolve_every is None else check_integer("resolve_every", resolve_every)
        self.accumulator = RotationAccumulator(
            num_slots, n, forgetting=forgetting, dtype=dtype, device=device
        )
        self._init_rotations(torch.eye(n, dtype=dtype, device=device).expand(num_slots, n, n).clone())
        # fitted: solved from transitions or planted; unique: that optimum is unique (A.3); transitions: observed
        # since the slot's last reset, without forgetting; pending: observed since its last solve
        for name, dtype_ in (("fitted", torch.bool), ("planted", torch.bool), ("unique", torch.bool),
                             ("transitions", torch.long), ("pending", torch.long)):  # fmt: skip
            self.register_buffer(name, torch.zeros(num_slots, dtype=dtype_, device=device))

    def extra_repr(self) -> str:
        return (
            f"num_slots={self.num_slots}, sphere_dim={self.sphere_dim}, identity_prior={self.identity_prior:g}, "
            f"min_transitions={self.min_transitions}"
        )

    # The one place the rotations are stored and written: a learner with another parameterisation of the
    # rotations (:class:`~torchrl_sileo.latent.GeneratorRotations`) overrides these two.
    def _init_rotations(self, identity: torch.Tensor) -> None:
        """Create the storage of the rotations, ``(K, n, n)`` identities."""
        self.register_buffer("rotations", identity)

    def _write_rotations(self, slots: torch.Tensor, rotations: torch.Tensor) -> None:
        """Set the rotations of ``slots`` ``(S,)`` to ``rotations`` ``(S, n, n)``."""
        self.rotations[slots] = rotations

    def rotations_of(self, slots: torch.Tensor) -> torch.Tensor:
        """``(S, n, n)``: the rotations of ``slots`` ``(S,)`` alone (a gradient learner computes only those)."""
        return self.rotations[slots]

    @property
    def subspace(self) -> torch.Tensor | None:
        """``None``: every rotation may turn the whole sphere. A learner whose rotations share one subspace
        (:class:`~torchrl_sileo.world_model.SubspaceRotations`) returns its orthonormal basis ``(n, r)``, so that
        the model rotates ``r`` coordinates instead of ``n``."""
        return None

    @property
    def forgetting(self) -> float:
        """The statistics' decay factor per transition (the accumulator's)."""
        return self.accumulator.forgetting

    @property
    def usable(self) -> torch.Tensor:
        """``(K,)`` bool: slots whose rotation may be predicted with."""
        enough = self.planted | (self.transitions >= self.min_transitions)
        return self.fitted & enough & (self.unique | self.allow_non_unique)

    def indices(self, indices: torch.Tensor | Sequence[int] | int, name: str) -> torch.Tensor:
        """``indices`` as a flat long tensor of slots on the buffers' device.

        Raises:
            ValueError: naming ``name``, for non-integer indices or indices out of ``[0, K)``.
        """
        index = torch.as_tensor(indices, device=self.fitted.device)  # a buffer: no rotation is computed
        if index.dtype.is_floating_point or index.dtype == torch.bool:
            raise ValueError(f"{name} must hold integer skill indices, got dtype {index.dtype}.")
        index = index.reshape(-1).long()
        if index.numel() and not bool(((index >= 0) & (index < self.num_slots)).all()):
            raise ValueError(f"{name} must be in [0, {self.num_slots}), got {index.tolist()}.")
        return index

    def add(
        self,
        slot: torch.Tensor,
        points: torch.Tensor,
        next_points: torch.Tensor,
        weights: torch.Tensor | None = None,
    ) -> None:
        """Accumulate transitions ``points (N, n) -> next_points (N, n)`` of slots ``slot (N,)`` (long, in range)."""
        self.accumulator.add(slot, points, next_points, weights)
        counts = torch.bincount(slot, minlength=self.num_slots)
        self.pending.add_(counts)
        self.transitions.add_(counts)

    def solve_due(self) -> None:
        """Re-solve the slots with at least ``resolve_every`` transitions since their last solve (none without)."""
        if self.resolve_every is not None:
            due = self.pending >= self.resolve_every
            if bool(due.any()):
                self.solve(due.nonzero().squeeze(-1))

    def solve(self, slots: torch.Tensor | Sequence[int] | None = None) -> None:
        """Re-solve the rotations of ``slots`` (default: every slot with data) in one batched SVD; a slot without
        data keeps its rotation."""
        slots = self._slots_to_solve(slots)
        if slots.numel() == 0:
            return
        acc = self.accumulator
        eye = torch.eye(self.sphere_dim, dtype=self.rotations.dtype, device=self.rotations.device)
        rotation, unique = solve_wahba(acc.B[slots] + self.identity_prior * eye)
        has_data = acc.count[slots] > 0
        self._write_rotations(slots, torch.where(has_data[:, None, None], rotation, self.rotations[slots]))
        self._mark_solved(slots, has_data, unique)

    def _slots_to_solve(self, slots: torch.Tensor | Sequence[int] | None) -> torch.Tensor:
        """``slots`` as indices, or every slot with data when ``None``."""
        if slots is None:
            return (self.accumulator.count > 0).nonzero().squeeze(-1)
        return self.indices(slots, "slots")

    def _mark_solved(self, slots: torch.Tensor, has_data: torch.Tensor, unique: torch.Tensor) -> None:
        """The bookkeeping of a solve of ``slots``: those ``has_data`` are fitted, no longer planted, and
        ``unique`` as solved; every one of them has no pending transition."""
        self.unique[slots] = torch.where(has_data, unique, self.unique[slots])
        self.fitted[slots] |= has_data
        self.planted[slots] &= ~has_data
        self.pending[slots] = 0
        logger.debug("re-solved %d primitive rotations", slots.numel())

    def plant(self, slot: int, rotation: torch.Tensor) -> None:
        """Set the rotation of ``slot`` to a known ``(n, n)`` rotation (usable at once); its statistics are
        forgotten.

        Raises:
            ValueError: for a slot out of range, a wrong shape, or a matrix that is not a rotation.
        """
        index = self.indices(slot, "index")
        n = self.sphere_dim
        if not isinstance(rotation, torch.Tensor) or rotation.shape != (n, n):
            got = tuple(rotation.shape) if isinstance(rotation, torch.Tensor) else type(rotation).__name__
            raise ValueError(f"rotation must be a ({n}, {n}) tensor, got {got}.")
        check_rotation(rotation.to(self.rotations.dtype), "rotation")
        self.reset(index)
        self._write_rotations(index, rotation.to(self.rotations).expand(index.numel(), n, n))
        self.fitted[index] = True
        self.planted[index] = True
        self.unique[index] = True

    def reset(self, slots: torch.Tensor | Sequence[int]) -> None:
        """Forget the statistics and rotations of ``slots`` (back to the identity, unfitted)."""
        slots = self.indices(slots, "skills")
        self.accumulator.reset(slots)
        eye = torch.eye(self.sphere_dim, dtype=self.rotations.dtype, device=self.rotations.device)
        self._write_rotations(slots, eye.expand(slots.numel(), -1, -1))
        for flag in (self.fitted, self.planted, self.unique):
            flag[slots] = False
        self.pending[slots] = 0
        self.transitions[slots] = 0
