"""torchrl-sileo: SILEO skills as rotations in SO(d), as TorchRL components."""

from __future__ import annotations

__version__ = "0.1.0"
