"""Cache keys for tensors: the tensors themselves and their version counters.

A key of ``(id(t), t._version)`` is unsound: once ``t`` is freed, CPython gives its address, and so its id, to the
next object it allocates, often a tensor of the same role at the same version, and the cache then answers with a
result computed from the freed tensor. :class:`TensorVersions` holds the tensors it keys on, so that no other tensor
can take their ids while the key lives, and compares them by identity.
"""

from __future__ import annotations

import torch

__all__ = ["TensorVersions"]


class TensorVersions:
    """A cache key equal to another while both hold the same tensor objects at the same version counters.

    Every in-place write to a tensor (an optimiser step, ``copy_``, ``load_state_dict``, an indexed assignment)
    advances its version counter; a new tensor object in a tensor's place (a reassigned buffer, a recomputed result)
    is a different object. Either makes the key differ. The key holds its tensors alive: a cache keeps at most one
    superseded generation of them.

    Examples:
        >>> a = torch.zeros(3)
        >>> key = TensorVersions(a)
        >>> key == TensorVersions(a)
        True
        >>> _ = a.add_(1.0)  # an in-place write
        >>> key == TensorVersions(a), key == TensorVersions(torch.zeros(3))
        (False, False)
    """

    __slots__ = ("tensors", "versions")

    def __init__(self, *tensors: torch.Tensor) -> None:
        self.tensors = tensors
        self.versions = tuple(t._version for t in tensors)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, TensorVersions) or len(other.tensors) != len(self.tensors):
            return False
        return self.versions == other.versions and all(
            a is b for a, b in zip(self.tensors, other.tensors, strict=True)
        )

    __hash__ = None  # type: ignore[assignment]  # mutable tensors: keys are compared, never hashed
