"""Wahba's problem on SO(n): the rotation that best maps observations before an action onto those after it.

Given pairs ``(before_k, after_k)`` and weights ``w_k >= 0``, the minimiser of
:math:`\\sum_k w_k |after_k - R\\, before_k|^2` over :math:`R \\in SO(n)` is
:math:`R = U \\operatorname{diag}(1, \\dots, 1, \\det U \\det V) V^T` where :math:`B = U S V^T` is the SVD of the
attitude profile matrix :math:`B = \\sum_k w_k\\, after_k\\, before_k^T` (de Ruiter & Forbes, 2013; the paper's
section 2 and appendix A.3). The solution is unique when ``rank(B) >= n - 1`` and, if the determinant correction
flips a direction, the two smallest singular values differ.

:class:`RotationAccumulator` keeps ``B`` per action as a stream (no transitions stored, optional exponential
forgetting) and solves all actions at once in one batched SVD.
"""

from __future__ import annotations

import torch
from torch import nn

from torchrl_sileo._validation import check_integer, check_real
from torchrl_sileo.geometry._checks import check_finite, check_square, orthogonal_det

__all__ = ["RotationAccumulator", "solve_wahba", "wahba"]


def solve_wahba(b: torch.Tensor, *, rtol: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve Wahba's problem from attitude profile matrices ``B = sum_k w_k after_k before_k^T``.

    Args:
        b: ``(..., n, n)`` attitude profile matrices.

    Keyword Args:
        rtol: singular values below ``rtol * s_max`` count as zero; default ``n * eps`` of the dtype, as
            :func:`torch.linalg.matrix_rank`.

    Returns:
        ``(rotation, unique)``: the optimal rotations ``(..., n, n)`` (determinant +1) and a boolean ``(...)``
        tensor, ``True`` where the optimum is unique. A ``B`` of zeros (no data) gives the identity, not unique.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import random_rotation, solve_wahba
        >>> r = random_rotation(4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        >>> before = torch.randn(8, 4, dtype=torch.float64)
        >>> after = before @ r.mT
        >>> r_hat, unique = solve_wahba(after.mT @ before)
        >>> torch.allclose(r_hat, r), bool(unique)
        (True, True)
    """
    n = check_square(b, "b")
    check_finite(b, "b")
    u, s, vh = torch.linalg.svd(b)
    r0 = u @ vh
    sign = orthogonal_det(r0).sign()
    # U diag(1, ..., 1, sign) V^T = U V^T - (1 - sign) u_n v_n^T
    r = r0 - ((1 - sign)[..., None, None] * u[..., :, -1:]) @ vh[..., -1:, :]
    if rtol is None:
        rtol = n * torch.finfo(b.dtype).eps
    tol = rtol * s[..., 0]
    rank_ok = s[..., -2] > tol
    distinct = (s[..., -2] - s[..., -1]) > tol
    unique = rank_ok & ((sign > 0) | distinct)
    eye = torch.eye(n, dtype=b.dtype, device=b.device).expand_as(r)
    r = torch.where((s[..., :1] > 0)[..., None], r, eye)
    return r, unique


def _check_pairs(before: torch.Tensor, after: torch.Tensor, weights: torch.Tensor | None) -> None:
    for name, x in (("before", before), ("after", after)):
        check_finite(x, name)
        if not x.is_floating_point():
            raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}.")
        if x.ndim < 2:
            raise ValueError(f"{name} must have shape (..., N, n), got {tuple(x.shape)}.")
    if before.dtype != after.dtype:
        raise ValueError(f"before and after must have the same dtype, got {before.dtype} and {after.dtype}.")
    if before.shape != after.shape:
        raise ValueError(
            f"before and after must have the same shape, got {tuple(before.shape)} and {tuple(after.shape)}."
        )
    if before.shape[-1] < 2:
        raise ValueError(
            f"the dimension n must be >= 2, got n = {before.shape[-1]} (shape {tuple(before.shape)})."
        )
    if weights is not None:
        check_finite(weights, "weights")
        if weights.shape != before.shape[:-1]:
            raise ValueError(
                f"weights must have shape {tuple(before.shape[:-1])} (one per pair), got {tuple(weights.shape)}."
            )
        if bool((weights < 0).any()):
            raise ValueError(f"weights must be non-negative, got a minimum of {float(weights.min()):.3g}.")


def wahba(
    before: torch.Tensor,
    after: torch.Tensor,
    weights: torch.Tensor | None = None,
    *,
    return_unique: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """The rotation ``R`` in SO(n) minimising ``sum_k w_k |after_k - R before_k|^2``, batched.

    Args:
        before: ``(..., N, n)`` points before the action.
        after: ``(..., N, n)`` the same points after it.
        weights: optional non-negative ``(..., N)`` weights.

    Keyword Args:
        return_unique: also return whether each solution is unique (``rank(B) >= n - 1``, see
            :func:`solve_wahba`), so a skill fitted from too few transitions can be flagged.

    Returns:
        ``(..., n, n)`` rotations, and with ``return_unique`` a boolean ``(...)`` tensor.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import random_rotation, wahba
        >>> g = torch.Generator().manual_seed(0)
        >>> r = random_rotation(3, generator=g, dtype=torch.float64)
        >>> before = torch.randn(2, 3, generator=g, dtype=torch.float64)   # 2 pairs: rank 2 = n - 1
        >>> r_hat, unique = wahba(before, before @ r.mT, return_unique=True)
        >>> torch.allclose(r_hat, r), bool(unique)
        (True, True)
        >>> _, unique = wahba(before[:1], before[:1] @ r.mT, return_unique=True)  # one pair is not enough
        >>> bool(unique)
        False
    """
    _check_pairs(before, after, weights)
    weighted = after if weights is None else after * weights[..., None]
    r, unique = solve_wahba(weighted.mT @ before)
    return (r, unique) if return_unique else r


class RotationAccumulator(nn.Module):
    """Streaming Wahba solver: one attitude profile matrix ``B`` and weight count per action.

    Each transition ``(action, before, after, w)`` adds ``w * after before^T`` to its action's ``B`` in
    O(n^2), with no transition stored. With ``forgetting = lam < 1``, every transition of an action first
    multiplies that action's ``B`` and ``count`` by ``lam`` (within a batch, in the order given), so recent
    transitions dominate; the effective memory is ``1 / (1 - lam)`` transitions. A batch of transitions of many
    actions is added in one batched matrix product over action-sorted, padded chunks.

    Args:
        num_actions: number of actions (skills).
        n: dimension of the points (``d + 1`` for d-dimensional observations on the sphere).

    Keyword Args:
        forgetting: ``lam`` in ``(0, 1]``; 1 keeps everything.
        dtype: dtype of ``B``; float64 helps for long streams.
        device: device of the buffers.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.geometry import RotationAccumulator, random_rotation
        >>> g = torch.Generator().manual_seed(0)
        >>> rots = random_rotation(5, (3,), generator=g, dtype=torch.float64)
        >>> acc = RotationAccumulator(3, 5, dtype=torch.float64)
        >>> actions = torch.arange(30) % 3
        >>> before = torch.randn(30, 5, generator=g, dtype=torch.float64)
        >>> after = (rots[actions] @ before[..., None]).squeeze(-1)
        >>> acc.add(actions, before, after)
        >>> r_hat, unique = acc.solve()
        >>> torch.allclose(r_hat, rots), unique.tolist()
        (True, [True, True, True])
    """

    B: torch.Tensor
    count: torch.Tensor

    def __init__(
        self,
        num_actions: int,
        n: int,
        *,
        forgetting: float = 1.0,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        check_integer("num_actions", num_actions)
        check_integer("n", n, minimum=2)
        check_real("forgetting", forgetting, minimum=0.0, maximum=1.0, open_minimum=True)
        self.num_actions = num_actions
        self.n = n
        self.forgetting = float(forgetting)
        self.register_buffer("B", torch.zeros(num_actions, n, n, dtype=dtype, device=device))
        self.register_buffer("count", torch.zeros(num_actions, dtype=dtype, device=device))

    def extra_repr(self) -> str:
        return f"num_actions={self.num_actions}, n={self.n}, forgetting={self.forgetting}"

    def _check_actions(self, actions: torch.Tensor, name: str = "actions") -> None:
        if not isinstance(actions, torch.Tensor) or actions.dtype not in (torch.int32, torch.int64):
            got = actions.dtype if isinstance(actions, torch.Tensor) else type(actions).__name__
            raise ValueError(f"{name} must be an integer tensor of action indices, got {got}.")
        if actions.numel() and (int(actions.min()) < 0 or int(actions.max()) >= self.num_actions):
            raise ValueError(
                f"{name} must lie in [0, {self.num_actions}), got values in "
                f"[{int(actions.min())}, {int(actions.max())}]."
            )

    def add(
        self,
        actions: torch.Tensor,
        before: torch.Tensor,
        after: torch.Tensor,
        weights: torch.Tensor | None = None,
    ) -> None:
        """Add a batch of transitions: ``actions (N,)``, ``before``/``after`` ``(N, n)``, ``weights (N,)``.

        The inputs are validated before any state changes, so a bad batch leaves the accumulator as it was.
        """
        _check_pairs(before, after, weights)
        if before.ndim != 2 or before.shape[-1] != self.n:
            raise ValueError(f"before and after must have shape (N, {self.n}), got {tuple(before.shape)}.")
        self._check_actions(actions)
        if actions.shape != before.shape[:1]:
            raise ValueError(f"actions must have shape ({before.shape[0]},), got {tuple(actions.shape)}.")
        if actions.numel() == 0:
            return
        actions = actions.long().to(self.B.device)
        counts = torch.bincount(actions, minlength=self.num_actions)
        order = torch.argsort(actions, stable=True)
        a_sorted = actions[order]
        starts = torch.cumsum(counts, 0) - counts
        pos_sorted = torch.arange(actions.numel(), device=actions.device) - starts[a_sorted]
        pos = torch.empty_like(pos_sorted).index_copy_(0, order, pos_sorted)  # rank within its action
        if weights is not None:
            weights = weights.to(self.B)
        if self.forgetting < 1:
            lam = self.forgetting
            later = (counts[actions] - 1 - pos).to(self.B)
            decay_w = lam**later
            weights = decay_w if weights is None else weights * decay_w
            decay = lam ** counts.to(self.B)
            self.B.mul_(decay[:, None, None])
            self.count.mul_(decay)
        owner, contrib = self._grouped_outer(
            actions, pos, counts, before.to(self.B), after.to(self.B), weights
        )
        self.B.index_add_(0, owner, contrib)
        self.count.index_add_(
            0, actions, torch.ones_like(self.count[actions]) if weights is None else weights
        )

    def _grouped_outer(
        self,
        actions: torch.Tensor,
        pos: torch.Tensor,
        counts: torch.Tensor,
        x: torch.Tensor,
        y: torch.Tensor,
        weights: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-action sums of ``w y x^T``, as one batched matmul over padded chunks of ``length`` rows.

        Each padded slot gathers its row (padding slots gather row 0 with weight 0). The chunk length is the
        largest count when counts are balanced (one chunk per action) and twice the mean count otherwise, so
        padding at most triples the rows.
        """
        used = int((counts > 0).sum())
        mean = -(-actions.numel() // used)
        length = max(1, min(int(counts.max()), 2 * mean))
        chunks = -(-counts // length)
        first_chunk = torch.cumsum(chunks, 0) - chunks
        slot = (first_chunk[actions] + pos // length) * length + pos % length
        num_chunks = int(chunks.sum())
        rows = num_chunks * length
        source = torch.zeros(rows, dtype=torch.long, device=x.device).index_copy_(
            0, slot, torch.arange(actions.numel(), device=x.device)
        )
        slot_weight = torch.zeros(rows, 1, dtype=x.dtype, device=x.device).index_copy_(
            0, slot, torch.ones_like(x[:, :1]) if weights is None else weights[:, None]
        )
        px = torch.index_select(x, 0, source).view(num_chunks, length, self.n)
        py = torch.index_select(y, 0, source).mul_(slot_weight).view(num_chunks, length, self.n)
        owner = torch.repeat_interleave(torch.arange(self.num_actions, device=counts.device), chunks)
        return owner, py.mT @ px

    def solve(self, actions: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Rotations and uniqueness flags of ``actions`` (all by default), in one batched SVD."""
        if actions is None:
            return solve_wahba(self.B)
        self._check_actions(actions)
        return solve_wahba(self.B[actions.long()])

    def reset(self, actions: torch.Tensor | None = None) -> None:
        """Forget everything accumulated for ``actions`` (all by default)."""
        if actions is None:
            self.B.zero_()
            self.count.zero_()
            return
        self._check_actions(actions)
        self.B[actions.long()] = 0
        self.count[actions.long()] = 0
