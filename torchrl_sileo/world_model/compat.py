"""Compatibility of :class:`~torchrl_sileo.RotationWorldModel` with the time before its primitives' state moved
to ``model.primitives``: old checkpoints still load, and the moved attributes are deprecated aliases."""

from __future__ import annotations

import warnings

import torch

__all__ = ["MOVED_ATTRIBUTES", "move_old_state", "moved_attribute"]

# Buffers that lived on the model before they moved to its ``primitives`` (old checkpoints still load).
_MOVED_STATE = ("rotations", "fitted", "planted", "unique", "transitions", "pending", "accumulator.B",
                "accumulator.count")  # fmt: skip
#: Attributes that moved to ``primitives``: deprecated aliases on the model for one release.
MOVED_ATTRIBUTES = frozenset({"fitted", "planted", "unique", "transitions", "pending", "accumulator",
                              "identity_prior", "min_transitions", "allow_non_unique", "forgetting",
                              "resolve_every"})  # fmt: skip


def moved_attribute(model: torch.nn.Module, name: str) -> object:
    """``model.primitives.<name>`` for one of :data:`MOVED_ATTRIBUTES`, with a ``FutureWarning`` pointing at the
    code that read ``model.<name>`` (called from the model's ``__getattr__``)."""
    warnings.warn(
        f"RotationWorldModel.{name} is deprecated: use model.primitives.{name}.",
        FutureWarning,
        stacklevel=3,
    )
    return getattr(model.primitives, name)


def move_old_state(module: torch.nn.Module, state_dict: dict, prefix: str, *args) -> None:
    """Rename the primitives' buffers of a checkpoint written before they moved to ``primitives`` (a
    ``load_state_dict`` pre-hook of the model)."""
    for name in _MOVED_STATE:
        if prefix + name in state_dict and prefix + "primitives." + name not in state_dict:
            state_dict[prefix + "primitives." + name] = state_dict.pop(prefix + name)
