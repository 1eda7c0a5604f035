"""torchrl-sileo: SILEO skills as rotations in SO(d), as TorchRL components."""

from __future__ import annotations

__version__ = "0.1.0"

from torchrl_sileo.agents import (  # noqa: E402, F401
    BatchedTdMpc2Planner,
    FastMish,
    SampledPairTdMpc2Loss,
    TdMpc2Agent,
    make_tdmpc2_modules,
    tdmpc2_discount,
)
