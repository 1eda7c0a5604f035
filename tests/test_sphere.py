import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from torchrl_sileo.geometry import (
    from_sphere,
    from_sphere_geodesic,
    sphere_map,
    to_sphere,
    to_sphere_geodesic,
)
from torchrl_sileo.geometry.sphere import POLE_EPS

points = arrays("float64", st.tuples(st.integers(1, 6), st.integers(1, 8)), elements=st.floats(-50, 50))


@settings(max_examples=60, deadline=None)
@given(points, st.floats(0.1, 10))
def test_stereographic_round_trip_and_unit_norm(x, scale):
    x = torch.as_tensor(x)
    y = to_sphere(x, scale)
    assert y.shape == (*x.shape[:-1], x.shape[-1] + 1)
    torch.testing.assert_close(y.norm(dim=-1), torch.ones(x.shape[:-1], dtype=x.dtype))
    torch.testing.assert_close(from_sphere(y, scale), x, rtol=1e-9, atol=1e-9)


def test_stereographic_matches_paper_formula():
    x = torch.tensor([[0.3, -1.5, 2.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    sq = (x**2).sum(-1, keepdim=True)
    expected = 2 / (sq + 1) * torch.cat([x, (sq - 1) / 2], -1)
    torch.testing.assert_close(to_sphere(x), expected)
    # inverse: pi^-1(y) = y_{1:d} / (1 - y_{d+1})
    y = to_sphere(x)
    torch.testing.assert_close(from_sphere(y), y[:, :-1] / (1 - y[:, -1:]))
    # scale divides first
    torch.testing.assert_close(to_sphere(4 * x, scale=4.0), to_sphere(x))


def test_stereographic_float32_far_from_origin():
    x = torch.tensor([[300.0, -400.0]])  # |x| = 500: y_{d+1} rounds to 1 in float32
    torch.testing.assert_close(from_sphere(to_sphere(x)), x, rtol=1e-5, atol=0)


def test_from_sphere_clamps_at_pole():
    pole = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    out = from_sphere(pole)
    assert torch.isfinite(out).all()
    near = torch.tensor([1e-9, 0.0, math.sqrt(1 - 1e-18)], dtype=torch.float64)
    out = from_sphere(near)
    assert torch.isfinite(out).all()
    assert out.norm() <= math.sqrt(2 / POLE_EPS) * 1.01


@settings(max_examples=60, deadline=None)
@given(arrays("float64", st.tuples(st.integers(1, 5), st.integers(1, 6)), elements=st.floats(-1.7, 1.7)))
def test_geodesic_round_trip(x):
    x = torch.as_tensor(x)  # |x| < pi for d <= 3; rescale larger rows into the ball
    norms = x.norm(dim=-1, keepdim=True)
    x = torch.where(norms > 3.0, x * 3.0 / norms, x)
    y = to_sphere_geodesic(x)
    torch.testing.assert_close(y.norm(dim=-1), torch.ones(x.shape[:-1], dtype=x.dtype))
    torch.testing.assert_close(from_sphere_geodesic(y), x, rtol=1e-9, atol=1e-9)


def test_geodesic_map_is_isometric_from_pole():
    x = torch.tensor([[0.4, 0.3], [2.0, -1.0]], dtype=torch.float64)
    y = to_sphere_geodesic(x)
    pole = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    arc = torch.arccos((y * pole).sum(-1))
    torch.testing.assert_close(arc, x.norm(dim=-1))
    # antipode: finite
    assert torch.isfinite(from_sphere_geodesic(-pole)).all()


@pytest.mark.parametrize("name", ["stereographic", "geodesic"])
def test_sphere_map_by_name(name):
    smap = sphere_map(name)
    x = torch.randn(5, 4, dtype=torch.float64)
    torch.testing.assert_close(smap.from_sphere(smap.to_sphere(x, 3.0), 3.0), x)


def test_bad_input():
    with pytest.raises(ValueError, match="Unknown sphere map 'cubic'"):
        sphere_map("cubic")
    with pytest.raises(ValueError, match="non-finite"):
        to_sphere(torch.tensor([1.0, float("nan")]))
    with pytest.raises(ValueError, match="scale must be positive"):
        to_sphere(torch.ones(3), scale=0.0)
    with pytest.raises(ValueError, match=r"y must have shape \(\.\.\., d\) with d >= 2"):
        from_sphere(torch.ones(1))
