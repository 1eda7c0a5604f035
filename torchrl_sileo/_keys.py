"""Tensordict keys as data: the ``_AcceptedKeys`` + ``set_keys`` convention of torchrl's losses, for modules.

A module lists its keys in an ``_AcceptedKeys`` dataclass; ``set_keys(name=key)`` renames one without
subclassing (``None`` restores the default), exactly as ``torchrl.objectives.LossModule.set_keys``, and the
module refreshes its ``in_keys``/``out_keys`` in :meth:`AcceptsKeys._keys_changed`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

from tensordict.utils import NestedKey

__all__ = ["AcceptsKeys", "next_key"]


def next_key(key: NestedKey) -> NestedKey:
    """The ``("next", ...)`` counterpart of a key; a key already under ``"next"`` is returned as is.

    Examples:
        >>> next_key("observation"), next_key(("agent", "obs")), next_key(("next", "reward"))
        (('next', 'observation'), ('next', 'agent', 'obs'), ('next', 'reward'))
    """
    if isinstance(key, tuple):
        return key if key and key[0] == "next" else ("next", *key)
    return ("next", key)


class AcceptsKeys:
    """Mixin giving a module ``tensor_keys`` (an instance of its ``_AcceptedKeys``) and ``set_keys``."""

    _AcceptedKeys: ClassVar[type]
    tensor_keys: Any

    def _init_keys(self, **keys: NestedKey | None) -> None:
        self.tensor_keys = self._AcceptedKeys()
        self.set_keys(**keys)

    def set_keys(self, **keys: NestedKey | None) -> None:
        """Rename tensordict keys: ``set_keys(observation="obs")``; ``None`` restores a key's default."""
        fields = {f.name for f in dataclasses.fields(self._AcceptedKeys)}
        for name in keys:
            if name not in fields:
                raise ValueError(
                    f"{name} is not an accepted tensordict key; accepted keys are {sorted(fields)}."
                )
        default, before = self._AcceptedKeys(), dataclasses.replace(self.tensor_keys)
        for name, key in keys.items():
            setattr(self.tensor_keys, name, getattr(default, name) if key is None else key)
        try:
            self._keys_changed()
        except Exception:
            self.tensor_keys = before  # a refused renaming changes nothing
            self._keys_changed()
            raise

    def _keys_changed(self) -> None:
        """Refresh whatever depends on the keys (``in_keys``/``out_keys``); called after every ``set_keys``."""
