import math

import numpy as np
import pytest
import scipy.linalg
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_sileo.geometry import (
    chordal_distance,
    geodesic_distance,
    pairwise_geodesic_distance,
    random_rotation,
    rotation_angles,
)


def _logm_distance(a: torch.Tensor, b: torch.Tensor) -> float:
    log = scipy.linalg.logm((a.T @ b).double().numpy())
    return float(np.linalg.norm(np.real(log)))


def _planar_rotation(n: int, angles: list[float], dtype=torch.float64) -> torch.Tensor:
    r = torch.eye(n, dtype=dtype)
    for i, t in enumerate(angles):
        c, s = math.cos(t), math.sin(t)
        r[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = torch.tensor([[c, -s], [s, c]], dtype=dtype)
    return r


@pytest.mark.parametrize("n", [2, 3, 7, 24])
def test_geodesic_distance_against_scipy_logm(n):
    g = torch.Generator().manual_seed(n)
    a = random_rotation(n, (6,), generator=g, dtype=torch.float64)
    b = random_rotation(n, (6,), generator=g, dtype=torch.float64)
    ours = geodesic_distance(a, b)
    ref = torch.tensor([_logm_distance(x, y) for x, y in zip(a, b, strict=True)], dtype=torch.float64)
    torch.testing.assert_close(ours, ref, rtol=1e-8, atol=1e-8)


def test_rotation_angles_known_planes():
    r = _planar_rotation(5, [0.3, 2.5])
    torch.testing.assert_close(
        rotation_angles(r), torch.tensor([2.5, 2.5, 0.3, 0.3, 0.0], dtype=torch.float64), rtol=0, atol=1e-12
    )
    eye = torch.eye(5, dtype=torch.float64)
    torch.testing.assert_close(
        geodesic_distance(eye, r), torch.tensor(math.sqrt(2 * (0.3**2 + 2.5**2))).double()
    )


@pytest.mark.parametrize("t", [1e-5, 1e-3, math.pi - 1e-3, math.pi - 1e-6, math.pi])
def test_small_and_near_pi_angles_float64(t):
    p = random_rotation(6, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    a = p @ _planar_rotation(6, [0.7, 0.2, 1.1]) @ p.T
    b = a @ (p @ _planar_rotation(6, [t]) @ p.T)
    d = float(geodesic_distance(a, b))
    assert d == pytest.approx(math.sqrt(2) * t, rel=1e-7, abs=1e-12)


def test_float32_small_angles():
    # relative error <= 1e-4 at angles of 1e-4, on float32 inputs; the arccos of the eigenvalues of the
    # symmetric part of A^T B fails this (it rounds cos(1e-4) to 1 and returns 0)
    t = 1e-4
    p = random_rotation(8, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    a64 = p @ _planar_rotation(8, [0.9, 0.4]) @ p.T
    b64 = a64 @ (p @ _planar_rotation(8, [t, t]) @ p.T)
    a32, b32 = a64.float(), b64.float()
    expected = 2 * t  # two planes, each angle counted twice
    d32 = float(geodesic_distance(a32, b32))
    assert abs(d32 - expected) / expected <= 1e-4
    sym = (a32.T @ b32 + b32.T @ a32) / 2
    naive = float(torch.arccos(torch.linalg.eigvalsh(sym).clamp(-1, 1)).square().sum().sqrt())
    assert abs(naive - expected) / expected > 1e-4


settings_rot = settings(max_examples=25, deadline=None)


@settings_rot
@given(st.integers(2, 9), st.integers(0, 10_000))
def test_metric_properties(n, seed):
    g = torch.Generator().manual_seed(seed)
    a, b, c, p = random_rotation(n, (4,), generator=g, dtype=torch.float64)
    dab = geodesic_distance(a, b)
    torch.testing.assert_close(dab, geodesic_distance(b, a))  # symmetry
    torch.testing.assert_close(dab, geodesic_distance(p @ a @ p.T, p @ b @ p.T))  # conjugation
    torch.testing.assert_close(dab, geodesic_distance(p @ a, p @ b))  # left invariance
    assert dab <= geodesic_distance(a, c) + geodesic_distance(c, b) + 1e-9  # triangle inequality
    assert float(geodesic_distance(a, a)) < 1e-6
    # the chordal distance is ||A - B||_F and never exceeds the geodesic one
    torch.testing.assert_close(chordal_distance(a, b), torch.linalg.matrix_norm(a - b))
    assert chordal_distance(a, b) <= dab + 1e-12


def test_broadcasting():
    g = torch.Generator().manual_seed(5)
    a = random_rotation(4, (3, 1), generator=g, dtype=torch.float64)
    b = random_rotation(4, (1, 5), generator=g, dtype=torch.float64)
    d = geodesic_distance(a, b)
    assert d.shape == (3, 5)
    torch.testing.assert_close(d[2, 4], geodesic_distance(a[2, 0], b[0, 4]))


@pytest.mark.parametrize("chunk_size", [1, 4, 64])
def test_pairwise_matches_broadcast(chunk_size):
    g = torch.Generator().manual_seed(6)
    a = random_rotation(10, (7,), generator=g, dtype=torch.float64)
    b = random_rotation(10, (5,), generator=g, dtype=torch.float64)
    d = pairwise_geodesic_distance(a, b, chunk_size=chunk_size)
    torch.testing.assert_close(d, geodesic_distance(a[:, None], b[None]))
    assert d.shape == (7, 5)
    torch.testing.assert_close(d[3, 2], torch.tensor(_logm_distance(a[3], b[2]), dtype=torch.float64))


def test_gradients_finite_at_zero_distance():
    a = random_rotation(5, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    b = a.clone().requires_grad_()
    d = geodesic_distance(a, b)
    d.backward()
    assert torch.isfinite(b.grad).all()
    # and the gradient is right away from zero: compare with finite differences along a tangent direction
    k = torch.randn(5, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(8))
    k = k - k.T
    b = (a @ torch.linalg.matrix_exp(0.3 * k)).requires_grad_()
    geodesic_distance(a, b).backward()
    eps = 1e-6
    step = b.detach() @ torch.linalg.matrix_exp(eps * k)
    fd = (geodesic_distance(a, step) - geodesic_distance(a, b.detach())) / eps
    assert float((b.grad * (b.detach() @ k)).sum()) == pytest.approx(float(fd), rel=1e-4)


def test_bad_input():
    with pytest.raises(ValueError, match="a is not a rotation"):
        geodesic_distance(2 * torch.eye(3), torch.eye(3))
    with pytest.raises(ValueError, match="b holds a reflection"):
        geodesic_distance(torch.eye(3), torch.diag(torch.tensor([-1.0, 1.0, 1.0])))
    with pytest.raises(ValueError, match="same size n"):
        geodesic_distance(torch.eye(3), torch.eye(4))
    with pytest.raises(ValueError, match=r"a must have shape \(count, n, n\)"):
        pairwise_geodesic_distance(torch.eye(3), torch.eye(3)[None])
    with pytest.raises(ValueError, match="at least 2 x 2"):
        rotation_angles(torch.ones(1, 1))
