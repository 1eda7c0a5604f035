"""Mish with one exponential for inference: the same function as ``torch.nn.Mish``, faster on CPU when no gradient
is taken (planning), and ATen's own kernel when one is (training)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

#: Inside the exponential x is clamped here, where ``2 / d`` vanishes in float32.
_CLAMP = 20.0


class FastMish(nn.Module):
    """``x * tanh(softplus(x))`` computed as ``x - 2 x / d`` with ``d = (e^x + 1)^2 + 1`` in eval mode without a
    gradient (planning), and as ATen's ``mish`` in training mode or when a gradient is needed.

    ``tanh(log(1 + e^x)) = ((1 + e^x)^2 - 1) / ((1 + e^x)^2 + 1) = 1 - 2 / d``, so one ``exp`` replaces the
    ``exp``/``log1p``/``tanh`` chain of the ATen kernel, which is not vectorised on CPU and takes as long as
    all of TD-MPC2's matrix products in a planning call. In training the formula loses: autograd saves and
    replays each of its passes (a hand-written gradient in a few in-place passes was still slower than ATen's
    fused ``mish_backward`` in TD-MPC2's update, ``benchmarks/speed.md``), and its several passes lose to ATen's
    one on tensors larger than the L2 cache (the update's no-grad targets), so in training mode ATen's kernel
    runs: the update is torchrl's, op for op. ``x`` is clamped at 20 inside the exponential; the result matches
    ``torch.nn.functional.mish`` to about 1e-6.

    Examples:
        >>> x = torch.linspace(-30, 30, 101)
        >>> bool(torch.allclose(FastMish()(x), torch.nn.functional.mish(x), atol=1e-5))
        True
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training or (torch.is_grad_enabled() and x.requires_grad):
            return F.mish(x)
        e = x.clamp(max=_CLAMP).exp_()
        d = e + 1
        # d * d, not square_: square_ has no vmap batching rule (the Q ensemble runs under vmap)
        return torch.addcdiv(x, x, (d * d).add_(1), value=-2.0)


def use_fast_mish(module: nn.Module) -> nn.Module:
    """Replace every ``nn.Mish`` inside ``module`` by :class:`FastMish` (in place); returns ``module``."""
    for parent in module.modules():
        for name, child in parent.named_children():
            if isinstance(child, nn.Mish):
                setattr(parent, name, FastMish())
    return module
