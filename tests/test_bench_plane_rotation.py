"""The plane rotation of ``benchmarks/bench_dynamics_offline.py`` against known answers: its step is the exact
matrix exponential of its rank-2 generator, and a direction chosen towards any point of the sphere reaches it."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_dynamics_offline import PlaneRotation  # noqa: E402

pytestmark = pytest.mark.timeout(60)


class _Planted(nn.Module):
    """A body that returns fixed directions, whatever its input."""

    def __init__(self, directions: torch.Tensor) -> None:
        super().__init__()
        # the output layer that PlaneRotation scales at the start; its output is not used
        self.out = nn.Linear(1, directions.shape[-1])
        self.directions = directions

    def __getitem__(self, index: int) -> nn.Linear:
        return self.out

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        return self.directions


def _points(g: torch.Generator, n: int, dim: int) -> torch.Tensor:
    x = torch.randn(n, dim, generator=g, dtype=torch.float64)
    return x / x.norm(dim=-1, keepdim=True)


def _inputs(u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A latent and an action for the body's call (the planted body ignores them)."""
    return torch.zeros_like(u), torch.zeros(*u.shape[:-1], 2, dtype=u.dtype)


def test_the_step_is_the_exponential_of_its_rank_two_generator():
    g = torch.Generator().manual_seed(0)
    u, d = _points(g, 6, 16), 0.7 * torch.randn(6, 16, generator=g, dtype=torch.float64)
    step = PlaneRotation(16, 2, _Planted(d))
    tangent = d - (d * u).sum(-1, keepdim=True) * u
    generator = tangent.unsqueeze(-1) * u.unsqueeze(-2) - u.unsqueeze(-1) * tangent.unsqueeze(-2)
    exact = (torch.linalg.matrix_exp(generator) @ u.unsqueeze(-1)).squeeze(-1)
    assert torch.allclose(step.move(u, *_inputs(u)), exact, atol=1e-12)
    assert torch.allclose(generator, -generator.mT)  # the generator is in so(16): the step is a rotation


def test_any_point_is_one_step_away():
    g = torch.Generator().manual_seed(1)
    u, target = _points(g, 5, 16), _points(g, 5, 16)
    cos = (u * target).sum(-1, keepdim=True)
    towards = target - cos * u  # the tangent direction of the geodesic to the target, of length sin(angle)
    d = towards / towards.norm(dim=-1, keepdim=True) * torch.arccos(cos)
    step = PlaneRotation(16, 2, _Planted(d))
    assert torch.allclose(step.move(u, *_inputs(u)), target, atol=1e-12)
    assert float(torch.arccos(cos).max()) > math.pi / 4  # the targets are far, not a linearisation
