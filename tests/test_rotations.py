import pytest
import torch
from scipy.stats import kstest, special_ortho_group

from torchrl_sileo.geometry import compose, invert, project_to_so, random_rotation, rotation_angles


def test_random_rotation_is_in_so_n():
    r = random_rotation(6, (50,), generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    eye = torch.eye(6, dtype=torch.float64)
    torch.testing.assert_close(r.mT @ r, eye.expand_as(r))
    torch.testing.assert_close(torch.linalg.det(r), torch.ones(50, dtype=torch.float64))


def test_random_rotation_is_haar_like_scipy():
    # the rotation angle of Haar SO(3) samples: compare its distribution with scipy's special_ortho_group
    ours = random_rotation(3, (2000,), generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    ref = torch.as_tensor(special_ortho_group.rvs(3, size=2000, random_state=2))
    ours_angle = rotation_angles(ours)[:, 0].numpy()
    ref_angle = rotation_angles(ref)[:, 0].numpy()
    assert kstest(ours_angle, ref_angle).pvalue > 1e-3


def test_compose_order_and_invert_identities():
    g = torch.Generator().manual_seed(3)
    a, b, c = random_rotation(5, (3,), generator=g, dtype=torch.float64)
    x = torch.randn(5, generator=g, dtype=torch.float64)
    torch.testing.assert_close(compose(a, b) @ x, b @ (a @ x))  # "a then b"
    torch.testing.assert_close(compose(compose(a, b), c), compose(a, compose(b, c)))
    eye = torch.eye(5, dtype=torch.float64)
    torch.testing.assert_close(compose(a, invert(a)), eye)
    torch.testing.assert_close(invert(compose(a, b)), compose(invert(b), invert(a)))


def test_project_to_so_removes_drift():
    g = torch.Generator().manual_seed(4)
    steps = random_rotation(8, (400,), generator=g)
    product = torch.eye(8)
    for r in steps:
        product = compose(product, r)
    fixed = project_to_so(product)
    eye = torch.eye(8)
    assert (fixed.mT @ fixed - eye).abs().max() < (product.mT @ product - eye).abs().max() + 1e-7
    assert (fixed.mT @ fixed - eye).abs().max() < 1e-5
    assert torch.linalg.det(fixed) > 0
    # projecting a rotation returns it
    torch.testing.assert_close(project_to_so(steps[0].double()), steps[0].double())
    # projecting a reflection gives a rotation
    reflection = torch.diag(torch.tensor([-1.0, 1.0, 1.0]))
    assert torch.linalg.det(project_to_so(reflection)) == pytest.approx(1.0)


def test_bad_input():
    with pytest.raises(ValueError, match="n must be >= 2"):
        random_rotation(1)
    with pytest.raises(ValueError, match=r"a must have shape \(\.\.\., n, n\)"):
        compose(torch.ones(3, 2), torch.eye(3))
    with pytest.raises(ValueError, match="same size n"):
        compose(torch.eye(3), torch.eye(4))
    with pytest.raises(ValueError, match="non-finite"):
        project_to_so(torch.full((3, 3), float("nan")))
