import pytest
import torch
from tensordict import TensorDict

from torchrl_sileo import GeodesicLoss
from torchrl_sileo.geometry import geodesic_distance, random_rotation


def _batch(seed=0):
    g = torch.Generator().manual_seed(seed)
    return random_rotation(4, (6,), generator=g, dtype=torch.float64), random_rotation(
        4, (6,), generator=g, dtype=torch.float64
    )


def test_default_keys_and_value():
    rot, target = _batch()
    loss = GeodesicLoss()
    assert loss.in_keys == ["rotation", "target_rotation"]
    assert loss.out_keys == ["loss_geodesic"]
    out = loss(TensorDict({"rotation": rot, "target_rotation": target}, batch_size=[6]))
    assert set(out.keys()) == {"loss_geodesic"}
    torch.testing.assert_close(out["loss_geodesic"], geodesic_distance(rot, target).mean())


def test_set_keys_nested_and_reductions():
    rot, target = _batch(1)
    loss = GeodesicLoss(squared=True, reduction="none")
    loss.set_keys(rotation=("skill", "rotation"), target_rotation="goal")
    assert loss.in_keys == [("skill", "rotation"), "goal"]
    td = TensorDict({"skill": {"rotation": rot}, "goal": target}, batch_size=[6])
    torch.testing.assert_close(loss(td)["loss_geodesic"], geodesic_distance(rot, target).square())
    loss.set_keys(rotation=None)  # back to the default
    assert loss.tensor_keys.rotation == "rotation"
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(rotations="x")
    with pytest.raises(ValueError, match="reduction must be one of"):
        GeodesicLoss(reduction="max")


def test_gradient_descent_reaches_target():
    _, target = _batch(2)
    param = torch.zeros(6, 4, 4, dtype=torch.float64, requires_grad=True)  # skew generators
    loss = GeodesicLoss()
    opt = torch.optim.Adam([param], lr=0.05)
    for _ in range(300):
        rot = torch.linalg.matrix_exp(param - param.mT)
        value = loss(TensorDict({"rotation": rot, "target_rotation": target}, batch_size=[6]))[
            "loss_geodesic"
        ]
        opt.zero_grad()
        value.backward()
        assert torch.isfinite(param.grad).all()
        opt.step()
    assert float(value.detach()) < 0.05


def test_shape_mismatch():
    rot, target = _batch(3)
    with pytest.raises(ValueError, match="same shape"):
        GeodesicLoss()(TensorDict({"rotation": rot, "target_rotation": target[:3]}, batch_size=[]))
