"""The linear probe of ``benchmarks/bench_dynamics_report.py`` against known answers: a planted linear read-out
is recovered with the least ridge, and a target that the latent does not hold is shrunk with the most."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_dynamics_report import PROBE_RIDGES, _ridge_apply, fit_probe  # noqa: E402

pytestmark = pytest.mark.timeout(60)


def _episodes(signal: bool, noise: float) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Three episodes of latents ``(150, 12)`` and targets ``(150, 5)``: a planted affine map of the latent plus
    noise, or noise alone."""
    g = torch.Generator().manual_seed(0)
    draw = lambda *shape: torch.randn(*shape, generator=g, dtype=torch.float64)  # noqa: E731
    weight, bias = draw(12, 5), draw(5)
    latents = [draw(150, 12) for _ in range(3)]
    return latents, [(z @ weight + bias) * signal + noise * draw(150, 5) for z in latents]


def test_probe_recovers_a_planted_linear_map():
    latents, targets = _episodes(signal=True, noise=1e-3)
    weight, ridge = fit_probe(latents[:2], targets[:2])
    missed = (_ridge_apply(latents[2], weight) - targets[2]).pow(2).sum() / (
        targets[2] - targets[2].mean(0)
    ).pow(2).sum()
    assert ridge == PROBE_RIDGES[0]
    assert missed < 1e-4  # 1 - R^2 on the held-out episode: the noise's 1e-3 squared over unit-scale targets


def test_probe_shrinks_what_the_latent_does_not_hold():
    latents, targets = _episodes(signal=False, noise=1.0)
    _, ridge = fit_probe(latents, targets)
    assert ridge == PROBE_RIDGES[-1]
