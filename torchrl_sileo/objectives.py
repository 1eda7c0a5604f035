"""Losses on rotations: the paper's geodesic distance as a TorchRL ``LossModule``."""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule
from torchrl.objectives.utils import _reduce

from torchrl_sileo.geometry import geodesic_distance

__all__ = ["GeodesicLoss"]

_REDUCTIONS = ("mean", "sum", "none")


class GeodesicLoss(LossModule):
    """Geodesic distance (paper, section 3.3) between predicted and target rotations, as a TorchRL loss.

    Reads ``(..., n, n)`` rotations under the ``"rotation"`` and ``"target_rotation"`` keys (rename them with
    :meth:`set_keys`) and writes ``"loss_geodesic"``: the distance ``||log(R^T R_target)||_F`` (or its square)
    reduced over the batch. Differentiable, with finite gradients also at zero distance.

    Keyword Args:
        squared: use the squared distance (smooth everywhere but at the cut locus). Defaults to ``False``.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_sileo import GeodesicLoss
        >>> from torchrl_sileo.geometry import random_rotation
        >>> target = random_rotation(3, (4,), generator=torch.Generator().manual_seed(0))
        >>> rotation = target.clone().requires_grad_()
        >>> loss = GeodesicLoss()
        >>> loss.set_keys(target_rotation="goal")
        >>> out = loss(TensorDict({"rotation": rotation, "goal": target}, batch_size=[4]))
        >>> out["loss_geodesic"].backward()
        >>> float(out["loss_geodesic"]) < 1e-5, bool(torch.isfinite(rotation.grad).all())
        (True, True)
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys, set with ``.set_keys(key_name=key_value)``.

        Attributes:
            rotation (NestedKey): the predicted rotations. Defaults to ``"rotation"``.
            target_rotation (NestedKey): the target rotations. Defaults to ``"target_rotation"``.
        """

        rotation: NestedKey = "rotation"
        target_rotation: NestedKey = "target_rotation"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(self, *, squared: bool = False, reduction: str = "mean") -> None:
        if reduction not in _REDUCTIONS:
            raise ValueError(f"reduction must be one of {list(_REDUCTIONS)}, got {reduction!r}.")
        super().__init__()
        self.squared = squared
        self.reduction = reduction

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        return [self.tensor_keys.rotation, self.tensor_keys.target_rotation]

    @property
    def out_keys(self) -> list[NestedKey]:
        return ["loss_geodesic"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Return a TensorDict with ``"loss_geodesic"`` from a TensorDict holding both rotation keys."""
        keys = self.tensor_keys
        rotation, target = tensordict.get(keys.rotation, None), tensordict.get(keys.target_rotation, None)
        for name, key, value in (
            ("rotation", keys.rotation, rotation),
            ("target_rotation", keys.target_rotation, target),
        ):
            if value is None:
                raise ValueError(
                    f"the input has no {name} at key {key!r} (keys: {list(tensordict.keys(True, True))}); rename the "
                    f"key with set_keys({name}=...)."
                )
        if rotation.shape != target.shape:
            raise ValueError(
                f"{self.tensor_keys.rotation!r} and {self.tensor_keys.target_rotation!r} must have the same shape, "
                f"got {tuple(rotation.shape)} and {tuple(target.shape)}."
            )
        distance = geodesic_distance(rotation, target)
        loss = distance.square() if self.squared else distance
        return TensorDict({"loss_geodesic": _reduce(loss, self.reduction)}, batch_size=[])
