"""Mish with one exponential and a hand-written gradient: the same function as ``torch.nn.Mish``, faster on CPU."""

from __future__ import annotations

import torch
from torch import nn

#: Inside the exponential x is clamped here, where ``1 - 2 / d`` is 1 in float32.
_CLAMP = 20.0


def _denominator(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``e = exp(min(x, 20))`` and ``d = (e + 1)^2 + 1``."""
    e = x.clamp(max=_CLAMP).exp_()
    return e, (e + 1).square_().add_(1)


class _MishFunction(torch.autograd.Function):
    """Mish with its gradient in a few in-place passes: ``mish'(x) = 1 - 2 / d + 4 x e (e + 1) / d^2``."""

    generate_vmap_rule = True  # the Q ensemble runs its networks under torch.vmap

    @staticmethod
    def forward(x: torch.Tensor) -> torch.Tensor:
        _, d = _denominator(x)
        return torch.addcdiv(x, x, d, value=-2.0)

    @staticmethod
    def setup_context(ctx, inputs: tuple[torch.Tensor], output: torch.Tensor) -> None:
        ctx.save_for_backward(inputs[0])

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (x,) = ctx.saved_tensors
        e, d = _denominator(x)
        r = d.reciprocal_()
        slope = e.mul_(e + 1).mul_(x).mul_(r).mul_(r).mul_(4.0)
        return slope.sub_(r, alpha=2.0).add_(1.0).mul_(grad)


class FastMish(nn.Module):
    """``x * tanh(softplus(x))`` computed as ``x - 2 x / d`` with ``d = (e^x + 1)^2 + 1``, and its gradient
    ``1 - 2 / d + 4 x e^x (e^x + 1) / d^2`` written out (an autograd function saving only ``x``).

    ``tanh(log(1 + e^x)) = ((1 + e^x)^2 - 1) / ((1 + e^x)^2 + 1) = 1 - 2 / d``, so one ``exp`` replaces the
    ``exp``/``log1p``/``tanh`` chain of the ATen kernel, which is not vectorised on CPU and takes as long as
    all of TD-MPC2's matrix products in a planning call. Composed of torch operations, the same formula would be
    slower than ATen in training: autograd would save and replay each of its eight passes; the gradient is
    therefore hand-written, recomputing ``e^x`` from the saved input. ``x`` is clamped at 20 inside the
    exponential, where ``2 / d`` vanishes in float32; the result and its gradient match
    ``torch.nn.functional.mish`` to about 1e-6.

    Examples:
        >>> x = torch.linspace(-30, 30, 101)
        >>> bool(torch.allclose(FastMish()(x), torch.nn.functional.mish(x), atol=1e-5))
        True
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled() and x.requires_grad:
            return _MishFunction.apply(x)
        _, d = _denominator(x)
        return torch.addcdiv(x, x, d, value=-2.0)


def use_fast_mish(module: nn.Module) -> nn.Module:
    """Replace every ``nn.Mish`` inside ``module`` by :class:`FastMish` (in place); returns ``module``."""
    for parent in module.modules():
        for name, child in parent.named_children():
            if isinstance(child, nn.Mish):
                setattr(parent, name, FastMish())
    return module
