"""Rotations over a learned sphere of TD-MPC2's latent: the SimNorm read-out and the fit the agent runs at prunings."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from torchrl_sileo import RotationWorldModel
from torchrl_sileo.agents import LearnedSphereFit
from torchrl_sileo.agents.reward_tuning import window_starts
from torchrl_sileo.geometry import random_rotation
from torchrl_sileo.latent import GeneratorRotations, LearnedSphereEmbedding, SimNormProjection, rotation_log
from torchrl_sileo.world_model import PrimitiveRotations

pytestmark = pytest.mark.timeout(120)

N, K = 4, 2


def test_the_simnorm_projection_clamps_and_renormalises_each_group():
    project = SimNormProjection(8, simnorm_dim=4)
    x = torch.tensor([[2.0, -1.0, 1.0, 0.0, 0.1, 0.2, 0.3, 0.4]])
    torch.testing.assert_close(project(x), torch.tensor([[2 / 3, 0.0, 1 / 3, 0.0, 0.1, 0.2, 0.3, 0.4]]))
    z = torch.randn(5, 2, 4).softmax(-1).flatten(-2)
    torch.testing.assert_close(project(z), z)  # points of the simplices stay where they are
    assert torch.equal(project(torch.full((1, 8), -1.0)), torch.zeros(1, 8))  # no direction: left at 0
    with pytest.raises(ValueError, match=r"latent_dim \(10\) must be a multiple of simnorm_dim \(4\)"):
        SimNormProjection(10, simnorm_dim=4)


def test_a_readout_maps_what_unembed_returns_and_leaves_decode_alone():
    torch.manual_seed(0)
    plain = LearnedSphereEmbedding(8, 6, hidden=8, linear_path=True)
    read = LearnedSphereEmbedding(8, 6, hidden=8, linear_path=True, readout=SimNormProjection(8, 4))
    read.load_state_dict(plain.state_dict())  # the read-out has no parameters
    plain.fit(torch.rand(50, 8))
    read.fit(torch.rand(50, 8))
    points = nn.functional.normalize(torch.randn(3, 6), dim=-1)
    decoded = torch.addcmul(read.loc, read.decode(points), read.scale)
    torch.testing.assert_close(read.unembed(points), SimNormProjection(8, 4)(decoded))
    with pytest.raises(ValueError, match="readout must be a torch.nn.Module or None, got function"):
        LearnedSphereEmbedding(8, 6, readout=lambda x: x)
    with pytest.raises(ValueError, match="readout is given but decoder=False"):
        LearnedSphereEmbedding(8, 6, decoder=False, readout=SimNormProjection(8, 4))


def _world(steps: int = 600, episode: int = 50, seed: int = 0):
    """One trajectory of episodes whose hidden state on S^(N-1) moves by K planted rotations, observed through an
    invertible affine lift: the transitions in time order, the skills, and the episodes' last steps."""
    g = torch.Generator().manual_seed(seed)
    rotations = random_rotation(N, (K,), generator=g, dtype=torch.float64)
    rotations = torch.linalg.matrix_exp(0.3 * rotation_log(rotations))  # moderate angles
    lift = torch.randn(N, N, generator=g, dtype=torch.float64) + 2 * torch.eye(N, dtype=torch.float64)
    skill = torch.randint(K, (steps,), generator=g)
    states = []
    for t in range(steps):
        if t % episode == 0:
            y = nn.functional.normalize(torch.randn(N, generator=g, dtype=torch.float64), dim=0)
        states.append(y)
        y = rotations[skill[t]] @ y
        states.append(y)
    pairs = torch.stack(states).reshape(steps, 2, N) @ lift.T + 1.0
    boundary = (torch.arange(steps) % episode) == episode - 1
    return pairs[:, 0].float(), pairs[:, 1].float(), skill, boundary


def _model(seed: int = 0) -> RotationWorldModel:
    torch.manual_seed(seed)
    return RotationWorldModel(
        N, K, embedding=LearnedSphereEmbedding(N, 6, hidden=32, linear_path=True),
        primitives=GeneratorRotations(K, 6), min_transitions=0,
    )  # fmt: skip


def _error(model, x, x_next, skill, boundary, starts, k: int) -> tuple[float, float]:
    """Mean error of the state k steps on predicted open loop from the windows at ``starts``, and no change's."""
    state = x[starts]
    for j in range(k):
        state = model.predict(state, skill[starts + j])
    target = x_next[starts + k - 1]
    return float((state - target).norm(dim=-1).mean()), float((x[starts] - target).norm(dim=-1).mean())


def test_the_fit_learns_planted_rotations_seen_through_an_affine_lift():
    x, x_next, skill, boundary = _world()
    train = torch.arange(len(x)) < 500  # ten episodes train, the last two are held out
    model = _model()
    # no input noise (a noiseless world) and a larger step than the agent's: 0.06-0.09 of no change's error on
    # three seeds of the world and of the model
    fit = LearnedSphereFit(300, horizon=3, batch_size=64, input_noise=0.0, lr=3e-3)
    windows = fit(model, x, x_next, skill, train, boundary, generator=torch.Generator().manual_seed(0))
    assert windows == 500  # one per training transition
    assert model.usable_mask.tolist() == [True, True]
    with torch.no_grad():
        for k in (1, 2, 3):
            starts = window_starts(~train, boundary, k)
            error, no_change = _error(model, x, x_next, skill, boundary, starts, k)
            assert error < 0.2 * no_change, (k, error, no_change)


def test_the_standardisation_is_set_once_and_the_model_is_kept_between_fits():
    x, x_next, skill, boundary = _world(steps=100)
    valid = torch.ones(100, dtype=torch.bool)
    model = _model()
    fit = LearnedSphereFit(5, horizon=3, batch_size=8)
    fit(model, x, x_next, skill, valid, boundary, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(model.embedding.loc, torch.cat([x, x_next]).mean(0))
    loc, before = model.embedding.loc.clone(), {k: v.clone() for k, v in model.state_dict().items()}
    fit(model, x + 5.0, x_next + 5.0, skill, valid, boundary, generator=torch.Generator().manual_seed(1))
    assert torch.equal(model.embedding.loc, loc)  # frozen once set
    assert not torch.equal(model.primitives.generators, before["primitives.generators"])  # trained on


def test_no_valid_transition_or_bad_input_changes_nothing_and_names_the_problem():
    x, x_next, skill, boundary = _world(steps=40)
    model = _model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    fit = LearnedSphereFit(5, horizon=3)
    gaps = torch.zeros(40, dtype=torch.bool)  # no valid transition
    assert fit(model, x, x_next, skill, gaps, boundary) == 0
    with pytest.raises(
        ValueError, match=r"every input must hold the same 40 transitions, got lengths \[39, 40\]"
    ):
        fit(model, x, x_next[:-1], skill, gaps, boundary)
    closed = RotationWorldModel(
        N, K, embedding=LearnedSphereEmbedding(N, 6, hidden=8), primitives=PrimitiveRotations(K, 6)
    )
    with pytest.raises(ValueError, match="needs primitives=GeneratorRotations"):
        fit(closed, x, x_next, skill, gaps, boundary)
    with pytest.raises(
        ValueError, match="embedding=LearnedSphereEmbedding.*got an embedding of type SphereEmbedding"
    ):
        fit(RotationWorldModel(N, K), x, x_next, skill, gaps, boundary)
    for key, value in model.state_dict().items():
        assert torch.equal(value, before[key]), key
    with pytest.raises(ValueError, match="steps"):
        LearnedSphereFit(0)
    with pytest.raises(ValueError, match="rho"):
        LearnedSphereFit(5, rho=1.5)
