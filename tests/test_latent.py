"""Rotations over a learned latent: planted worlds, gradients, composites, the invariant, state and bad input."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_sileo import RotationWorldModel, SkillLibrary
from torchrl_sileo.geometry import random_rotation, rotation_angles
from torchrl_sileo.latent import (
    GeneratorRotations,
    LatentModelTrainer,
    LatentRotationLoss,
    LearnedSphereEmbedding,
    rotation_log,
)
from torchrl_sileo.world_model import PrimitiveRotations

N, K = 5, 3


def planted_rotations(seed: int = 0, scale: float = 0.4) -> torch.Tensor:
    """K rotations of SO(N) at moderate angles (exp of a random generator)."""
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(K, N, N, generator=g, dtype=torch.float64) * scale
    return torch.linalg.matrix_exp(a - a.mT)


def sphere_slices(rotations: torch.Tensor, batch: int, horizon: int, seed: int, lift=None) -> TensorDict:
    """Slices of a world whose state z on S^(N-1) moves by the planted rotations; observations are ``lift(z)``."""
    g = torch.Generator().manual_seed(seed)
    z = nn.functional.normalize(torch.randn(batch, N, generator=g, dtype=torch.float64), dim=-1)
    skill = torch.randint(K, (batch, horizon), generator=g)
    states = [z]
    for t in range(horizon):
        states.append((rotations[skill[:, t]] @ states[-1].unsqueeze(-1)).squeeze(-1))
    states = torch.stack(states, 1).float()
    obs = states if lift is None else lift(states)
    return TensorDict(
        {"observation": obs[:, :-1], "skill": skill, ("next", "observation"): obs[:, 1:]},
        batch_size=[batch, horizon],
    )


def identity_embedding(decoder: bool = True) -> LearnedSphereEmbedding:
    """A known encoder: the observation is the point of the sphere itself (the projection keeps it)."""
    return LearnedSphereEmbedding(
        N, N, encoder_net=nn.Identity(), decoder_net=nn.Identity() if decoder else None, decoder=decoder
    )


def test_closed_form_recovers_planted_rotations_under_a_known_encoder():
    planted = planted_rotations()
    model = RotationWorldModel(N, K, embedding=identity_embedding(), identity_prior=0.0, min_transitions=0)
    data = sphere_slices(planted, 200, 1, seed=1).reshape(-1)
    model.fit(data)
    torch.testing.assert_close(model.rotations.double(), planted, atol=1e-5, rtol=0)
    assert model.usable_mask.all()


def test_generators_recover_planted_rotations_under_a_known_encoder():
    planted = planted_rotations()
    torch.manual_seed(0)
    model = RotationWorldModel(N, K, embedding=identity_embedding(), primitives=GeneratorRotations(K, N))
    trainer = LatentModelTrainer(LatentRotationLoss(model, reconstruction_coef=0.0), lr=0.02)
    data = sphere_slices(planted, 256, 3, seed=2)
    trainer.train(lambda: data, steps=400, progress=False)
    with torch.no_grad():
        learned = model.rotations.double()
    assert (learned - planted).abs().max() < 2e-3
    assert model.usable_mask.all()


def test_a_learned_encoder_makes_planted_skills_rotations():
    """Observations are an unknown affine lift of the sphere state: the encoder must learn a latent in which the
    skills are rotations; held-out predictions decoded to observations beat no change by far, at k = 1 and 3."""
    planted = planted_rotations(scale=0.3)
    g = torch.Generator().manual_seed(3)
    lift_matrix, offset = torch.randn(N, N + 3, generator=g), torch.randn(N + 3, generator=g)

    def lift(z):
        return z @ lift_matrix + offset

    torch.manual_seed(0)
    embedding = LearnedSphereEmbedding(N + 3, 16, hidden=64)
    model = RotationWorldModel(N + 3, K, embedding=embedding, primitives=GeneratorRotations(K, 16))
    train, test = sphere_slices(planted, 512, 3, 4, lift), sphere_slices(planted, 256, 3, 5, lift)
    embedding.fit(train["observation"])
    trainer = LatentModelTrainer(LatentRotationLoss(model))
    gen = torch.Generator().manual_seed(0)
    trainer.train(lambda: train[torch.randint(512, (128,), generator=gen)], steps=300, progress=False)
    with torch.no_grad():
        z = embedding.embed(test["observation"][:, 0])
        for t in range(3):
            z = (model.rotations[test["skill"][:, t]] @ z.unsqueeze(-1)).squeeze(-1)
            if t in (0, 2):
                error = (embedding.unembed(z) - test["next", "observation"][:, t]).pow(2).mean()
                still = (test["observation"][:, 0] - test["next", "observation"][:, t]).pow(2).mean()
                assert error / still < 0.15, (t, float(error / still))


def test_generator_gradients_match_finite_differences():
    g = torch.Generator().manual_seed(0)
    y = torch.randn(6, 4, generator=g, dtype=torch.float64)

    def full(a):
        slots = GeneratorRotations(2, 4, dtype=torch.float64)
        return torch.linalg.matrix_exp(a - a.mT) @ y.mT, slots

    a = (torch.randn(2, 4, 4, generator=g, dtype=torch.float64) * 0.5).requires_grad_()
    assert torch.autograd.gradcheck(lambda a: full(a)[0], (a,))
    # the module's own path: a loss on its rotations, against a central difference in one coordinate
    slots = GeneratorRotations(2, 4, num_generators=3, dtype=torch.float64)
    with torch.no_grad():
        slots.coefficients.copy_(torch.randn(2, 3, generator=g, dtype=torch.float64))
    target = random_rotation(4, generator=g, dtype=torch.float64)

    def loss() -> torch.Tensor:
        return (slots.rotations[1] @ y.mT - target @ y.mT).pow(2).sum()

    loss().backward()
    eps = 1e-6
    for param in (slots.coefficients, slots.basis):
        index = (1, 2) if param.ndim == 2 else (0, 1, 3)
        with torch.no_grad():
            param[index] += eps
            up = loss()
            param[index] -= 2 * eps
            down = loss()
            param[index] += eps
        assert float(param.grad[index]) == pytest.approx(float((up - down) / (2 * eps)), rel=1e-5, abs=1e-8)


@pytest.mark.parametrize("num_generators", [None, 10])
def test_closed_form_writes_are_exact_logarithms(num_generators):
    """solve / plant store the rotation's logarithm: exp gives the rotation back (a basis that spans so(5))."""
    slots = GeneratorRotations(K, N, num_generators=num_generators, identity_prior=0.0, dtype=torch.float64)
    planted = planted_rotations()
    slots.plant(1, planted[1])
    y = nn.functional.normalize(torch.randn(50, N, dtype=torch.float64), dim=-1)
    slots.add(torch.zeros(50, dtype=torch.long), y, y @ planted[0].mT)
    slots.solve([0])
    with torch.no_grad():
        torch.testing.assert_close(slots.rotations[:2], planted[:2], atol=1e-8, rtol=0)
    assert slots.usable.tolist() == [True, True, False]
    slots.reset([1])
    with torch.no_grad():
        torch.testing.assert_close(slots.rotations[1], torch.eye(N, dtype=torch.float64))


def test_rotation_log_matches_scipy_angles():
    r = planted_rotations()
    g = rotation_log(r)
    torch.testing.assert_close(g, -g.mT)
    torch.testing.assert_close(torch.linalg.matrix_exp(g), r, atol=1e-10, rtol=0)
    # the angles of exp(G) are the magnitudes of G's eigenvalues
    angles = torch.linalg.eigvals(g).imag.abs().sort(-1).values
    torch.testing.assert_close(angles, rotation_angles(r).abs().sort(-1).values, atol=1e-8, rtol=0)


def test_rotations_are_cached_without_gradients_and_fresh_with_them():
    slots = GeneratorRotations(K, N)
    with torch.no_grad():
        first = slots.rotations
        assert slots.rotations is first
        slots.generators.add_(0.1)
        assert slots.rotations is not first
    assert slots.rotations.requires_grad


def test_composites_are_products_of_latent_rotations():
    library = SkillLibrary(2, max_skills=4)
    a = library.add_primitive(torch.tensor([1.0, 0.0]), step=0)
    b = library.add_primitive(torch.tensor([0.0, 1.0]), step=0)
    ab = library.add_composite(a, b, step=0)
    torch.manual_seed(0)
    embedding = LearnedSphereEmbedding(3, 6, hidden=16)
    model = RotationWorldModel(3, library=library, embedding=embedding, primitives=GeneratorRotations(4, 6))
    with pytest.raises(ValueError, match="without a rotation"):
        model.verify()  # active skills whose primitives have not been learned yet
    with torch.no_grad():
        model.primitives.generators.normal_()
    model.primitives.mark_learned([a, b])
    model.verify()
    with torch.no_grad():
        r = model.rotations
        torch.testing.assert_close(model.skill_rotations()[ab], r[b] @ r[a])
        x = torch.randn(7, 3)
        expected = embedding.unembed(embedding.embed(x) @ (r[b] @ r[a]).mT)
        torch.testing.assert_close(model.predict(x, torch.full((7,), ab)), expected, atol=1e-5, rtol=1e-5)
        trajectory = model.predict_trajectory(x, torch.full((7,), ab))
        torch.testing.assert_close(trajectory[:, -1], expected, atol=1e-5, rtol=1e-5)


def test_state_dict_round_trip_keeps_predictions():
    torch.manual_seed(0)

    def build():
        return RotationWorldModel(4, K, embedding=LearnedSphereEmbedding(4, 6, hidden=16),
                                  primitives=GeneratorRotations(K, 6, num_generators=4))  # fmt: skip

    model, copy = build(), build()
    model.embedding.fit(torch.randn(50, 4) * 2)
    with torch.no_grad():
        model.primitives.coefficients.normal_()
    model.primitives.mark_learned([0, 1, 2])
    copy.load_state_dict(model.state_dict())
    x, skill = torch.randn(5, 4), torch.tensor([0, 1, 2, 1, 0])
    with torch.no_grad():
        torch.testing.assert_close(copy.predict(x, skill), model.predict(x, skill))
    assert copy.usable_mask.all()


def test_wahba_learner_keeps_decoder_in_agreement_after_its_last_refit():
    """The closed-form learner ends with alignment steps: its last refit is followed by encoder/decoder steps."""
    torch.manual_seed(0)
    embedding = LearnedSphereEmbedding(N, 8, hidden=32)
    model = RotationWorldModel(N, K, embedding=embedding, min_transitions=0)
    trainer = LatentModelTrainer(LatentRotationLoss(model))
    refits = []
    trainer.refit = lambda transitions: refits.append(len(refits)) or model.fit(transitions)
    data = sphere_slices(planted_rotations(), 64, 3, 6)
    trainer.train(
        lambda: data, steps=30, refit=data.reshape(-1), refit_every=10, align_steps=12, progress=False
    )
    assert len(refits) == 2  # steps 0 and 10; step 20 is within the last 12 steps
    assert isinstance(model.primitives, PrimitiveRotations) and model.usable_mask.all()


def _random_model(sphere_dim: int = 6) -> RotationWorldModel:
    torch.manual_seed(0)
    embedding = LearnedSphereEmbedding(N, sphere_dim, hidden=8)
    model = RotationWorldModel(N, K, embedding=embedding, primitives=GeneratorRotations(K, sphere_dim))
    with torch.no_grad():
        model.primitives.generators.normal_(std=0.3)
    model.primitives.mark_learned(list(range(K)))
    return model


def test_the_reencoded_loss_scores_the_chain_that_predict_runs():
    """``reencode=True``: each step's terms are those of ``RotationWorldModel.predict`` chained step by step."""
    model = _random_model()
    data = sphere_slices(planted_rotations(), 16, 3, seed=8)
    model.embedding.fit(data["observation"].reshape(-1, N))
    rho, horizon = 0.5, data.shape[1]
    emb = model.embedding
    with torch.no_grad():
        chained = LatentRotationLoss(model, rho=rho, reencode=True)(data)
        in_latent = LatentRotationLoss(model, rho=rho)(data)
        x, prediction, consistency = data["observation"][:, 0], 0.0, 0.0
        for t in range(horizon):
            skill, target = data["skill"][:, t], data["next", "observation"][:, t]
            rotated = (model.rotations[skill] @ emb.embed(x).unsqueeze(-1)).squeeze(-1)
            consistency += rho**t * (rotated - emb.embed(target)).pow(2).sum(-1).mean()
            x = model.predict(x, skill)
            prediction += rho**t * (emb.standardise(x) - emb.standardise(target)).pow(2).mean()
    torch.testing.assert_close(chained["loss_prediction"], prediction / horizon, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(chained["loss_consistency"], consistency / horizon, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(chained["loss_reconstruction"], in_latent["loss_reconstruction"])
    # a random decoder is no inverse of its encoder: the two chains part after the first step
    assert not torch.allclose(chained["loss_prediction"], in_latent["loss_prediction"], rtol=1e-3)


def test_the_reencoded_loss_equals_the_latent_one_under_an_exact_encoder_and_trains_through_the_chain():
    planted = planted_rotations()
    model = RotationWorldModel(N, K, embedding=identity_embedding(), primitives=GeneratorRotations(K, N))
    data = sphere_slices(planted, 32, 3, seed=9)
    chained = LatentRotationLoss(model, reencode=True)(data)
    in_latent = LatentRotationLoss(model)(data)
    for key in in_latent.keys():
        torch.testing.assert_close(chained[key], in_latent[key])
    learned = _random_model()
    learned.embedding.fit(data["observation"].reshape(-1, N))
    sum(LatentRotationLoss(learned, reencode=True)(data).values()).backward()
    for name, param in learned.named_parameters():
        assert param.grad is not None and torch.isfinite(param.grad).all() and param.grad.abs().sum() > 0, (
            name
        )


def test_the_cosine_schedule_follows_its_formula_and_each_run_restarts_at_lr():
    import math

    torch.manual_seed(0)
    model = RotationWorldModel(
        N, K, embedding=LearnedSphereEmbedding(N, 6, hidden=8), primitives=GeneratorRotations(K, 6)
    )
    data = sphere_slices(planted_rotations(), 8, 3, 7)
    for schedule, expected in (
        ("cosine", [0.1 * (1 + math.cos(math.pi * i / 4)) / 2 for i in range(4)]),
        ("constant", [0.1] * 4),
    ):
        trainer = LatentModelTrainer(LatentRotationLoss(model), lr=0.1, lr_schedule=schedule)
        group = trainer.optimizer.param_groups[0]
        for _ in range(2):  # a second run starts again at lr
            seen = []
            trainer.train(
                lambda seen=seen, group=group: seen.append(group["lr"]) or data, steps=4, progress=False
            )
            assert seen == pytest.approx(expected, abs=1e-12), schedule


def test_input_noise_perturbs_only_the_start_of_each_rollout():
    """The noisy loss equals the clean loss on a batch whose first observations carry the same noise draw, except
    for the reconstruction, which sees the clean observations."""
    model = RotationWorldModel(
        N, K, embedding=identity_embedding(), primitives=GeneratorRotations(K, N, init_std=0.3)
    )
    data = sphere_slices(planted_rotations(), 16, 3, seed=11)
    torch.manual_seed(5)
    noisy = LatentRotationLoss(model, input_noise=0.1)(data)
    torch.manual_seed(5)
    moved = data.clone()
    moved["observation"][:, 0] += 0.1 * torch.randn_like(data["observation"][:, 0])
    by_hand, clean = LatentRotationLoss(model)(moved), LatentRotationLoss(model)(data)
    for key in ("loss_consistency", "loss_prediction"):
        torch.testing.assert_close(noisy[key], by_hand[key])
        assert not torch.allclose(noisy[key], clean[key]), key
    torch.testing.assert_close(noisy["loss_reconstruction"], clean["loss_reconstruction"])


@pytest.mark.parametrize("linear_path", [False, True])
def test_a_linear_path_sits_beside_each_network(linear_path):
    torch.manual_seed(0)
    embedding = LearnedSphereEmbedding(N, 6, hidden=8, linear_path=linear_path)
    x = torch.randn(4, N)
    if linear_path:  # with the networks' last layers at zero, the map is the linear path alone
        for net in (embedding.encoder.module[0], embedding.decoder.module):
            torch.nn.init.zeros_(net.net[-1].weight)
            torch.nn.init.zeros_(net.net[-1].bias)
        encoder, decoder = embedding.encoder.module[0].linear, embedding.decoder.module.linear
        points = nn.functional.normalize(encoder(x), dim=-1)
        torch.testing.assert_close(embedding.embed(x), points)
        torch.testing.assert_close(embedding.decode(points), decoder(points))
    else:
        assert not any("linear" in name for name, _ in embedding.named_modules())
    copy = LearnedSphereEmbedding(N, 6, hidden=8, linear_path=linear_path)
    copy.load_state_dict(embedding.state_dict())
    torch.testing.assert_close(copy.unembed(copy.embed(x)), embedding.unembed(embedding.embed(x)))


# ---------------------------------------------------------------------------------------------- bad input
def test_bad_construction_is_refused_with_a_named_argument():
    emb = LearnedSphereEmbedding(4, 6, hidden=8)
    with pytest.raises(ValueError, match="observation_dim"):
        LearnedSphereEmbedding(0)
    with pytest.raises(ValueError, match="sphere_dim"):
        LearnedSphereEmbedding(4, 1)
    with pytest.raises(ValueError, match="encoder_net"):
        LearnedSphereEmbedding(4, encoder_net="mlp")
    with pytest.raises(ValueError, match="decoder_net"):
        LearnedSphereEmbedding(4, decoder=False, decoder_net=nn.Identity())
    with pytest.raises(ValueError, match="observation_dim=3"):
        RotationWorldModel(3, K, embedding=emb)
    with pytest.raises(ValueError, match="sphere_scale cannot be set beside embedding"):
        RotationWorldModel(4, K, embedding=emb, sphere_scale=2.0)
    with pytest.raises(ValueError, match="3 slots of sphere_dim 6"):
        RotationWorldModel(4, K, embedding=emb, primitives=GeneratorRotations(K, 5))
    with pytest.raises(ValueError, match="primitives must be"):
        RotationWorldModel(4, K, embedding=emb, primitives=nn.Linear(2, 2))
    with pytest.raises(ValueError, match="num_generators"):
        GeneratorRotations(K, 6, num_generators=0)
    with pytest.raises(ValueError, match="LearnedSphereEmbedding"):
        LatentRotationLoss(RotationWorldModel(4, K))
    with pytest.raises(ValueError, match="no decoder"):
        LearnedSphereEmbedding(4, 6, decoder=False).unembed(torch.zeros(2, 6))
    no_decoder = RotationWorldModel(4, K, embedding=LearnedSphereEmbedding(4, 6, hidden=8, decoder=False))
    with pytest.raises(ValueError, match="reencode=True .* without a decoder"):
        LatentRotationLoss(no_decoder, reencode=True)
    with pytest.raises(ValueError, match="reencode must be a bool"):
        LatentRotationLoss(RotationWorldModel(4, K, embedding=emb), reencode="yes")
    with pytest.raises(ValueError, match="input_noise"):
        LatentRotationLoss(RotationWorldModel(4, K, embedding=emb), input_noise=-0.1)
    with pytest.raises(ValueError, match="input_noise .* needs no encoder"):
        LatentRotationLoss(RotationWorldModel(4, K, embedding=emb), encoder=nn.Identity(), input_noise=0.1)
    with pytest.raises(ValueError, match="linear_path must be a bool"):
        LearnedSphereEmbedding(4, 6, linear_path=1)
    with pytest.raises(ValueError, match="lr_schedule must be one of"):
        LatentModelTrainer(LatentRotationLoss(RotationWorldModel(4, K, embedding=emb)), lr_schedule="step")


def test_bad_batches_change_nothing_learned():
    torch.manual_seed(0)
    model = RotationWorldModel(
        N, K, embedding=LearnedSphereEmbedding(N, 6, hidden=8), primitives=GeneratorRotations(K, 6)
    )
    trainer = LatentModelTrainer(LatentRotationLoss(model))
    good = sphere_slices(planted_rotations(), 8, 3, 7)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    bad_batches = {
        "no skill at key 'skill'": good.exclude("skill"),
        r"slices \[B, H\]": good.reshape(-1),
        "integer skill indices": good.clone().set("skill", good["skill"].float()),
        r"primitive slots in \[0, 3\)": good.clone().set("skill", good["skill"] + K),
    }
    for message, batch in bad_batches.items():
        with pytest.raises(ValueError, match=message):
            trainer.step(batch)
    with pytest.raises(ValueError, match="steps"):
        trainer.train(lambda: good, steps=0)
    closed = RotationWorldModel(N, K, embedding=LearnedSphereEmbedding(N, 6, hidden=8))
    with pytest.raises(ValueError, match="refit must hold transitions"):
        LatentModelTrainer(LatentRotationLoss(closed)).train(lambda: good, steps=2)
    with pytest.raises(ValueError, match="at least 2 observations"):
        model.embedding.fit(torch.zeros(1, N))
    with pytest.raises(ValueError, match="finite"):
        model.embedding.fit(torch.full((4, N), float("nan")))
    for key, value in model.state_dict().items():
        assert torch.equal(value, before[key]), key
