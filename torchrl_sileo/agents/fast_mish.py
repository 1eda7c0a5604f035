"""Mish with one exponential: the same function as ``torch.nn.Mish``, about 3x faster on CPU."""

from __future__ import annotations

import torch
from torch import nn


class FastMish(nn.Module):
    """``x * tanh(softplus(x))`` computed as ``x * n / (n + 2)`` with ``n = e^x (e^x + 2)``.

    ``tanh(log(1 + e^x)) = ((1 + e^x)^2 - 1) / ((1 + e^x)^2 + 1) = n / (n + 2)``, so one ``exp`` replaces the
    ``exp``/``log1p``/``tanh`` chain of the ATen kernel, which is not vectorised on CPU and takes as long as
    all of TD-MPC2's matrix products in a planning call. ``x`` is clamped at 20 inside the exponential, where
    ``n / (n + 2)`` is 1 in float32; the result matches ``torch.nn.functional.mish`` to about 1e-6.

    Examples:
        >>> x = torch.linspace(-30, 30, 101)
        >>> bool(torch.allclose(FastMish()(x), torch.nn.functional.mish(x), atol=1e-5))
        True
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        e = torch.exp(x.clamp(max=20.0))
        n = e * (e + 2)
        return x * n / (n + 2)


def use_fast_mish(module: nn.Module) -> nn.Module:
    """Replace every ``nn.Mish`` inside ``module`` by :class:`FastMish` (in place); returns ``module``."""
    for parent in module.modules():
        for name, child in parent.named_children():
            if isinstance(child, nn.Mish):
                setattr(parent, name, FastMish())
    return module
