"""RotationWorldModel against planted rotations, chained predictions and its own state; ImaginedSkillEnv specs."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import check_env_specs

from torchrl_sileo import (
    ImaginedSkillEnv,
    RotationWorldModel,
    SkillLibrary,
    SphereEmbedding,
    prediction_error,
)
from torchrl_sileo.geometry import geodesic_distance, random_rotation, sphere_map

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _observations(count: int, dim: int, generator: torch.Generator, dtype=torch.float32) -> torch.Tensor:
    """DMControl-like observations: some coordinates of order 1, some "velocities" of order 10."""
    scale = torch.ones(dim, dtype=dtype)
    scale[dim // 2 :] = 10.0
    return torch.randn(count, dim, generator=generator, dtype=dtype) * scale + 0.5


def _planted(
    dim: int,
    num_skills: int,
    generator: torch.Generator,
    dtype=torch.float32,
    device="cpu",
    library: SkillLibrary | None = None,
    **kwargs,
):
    """A model whose first ``num_skills`` slots hold Haar-random rotations, normalisation fitted on data; with
    ``library``, those slots are the library's primitives (added here)."""
    if library is None:
        kwargs["max_skills"] = num_skills + 3
    kwargs.setdefault("identity_prior", 0.0)  # planted rotations: tests of the exact solver
    model = RotationWorldModel(
        dim, library=library, normalization="fixed", dtype=dtype, device=device, **kwargs
    )
    model.fit_normalization(_observations(512, dim, generator, dtype).to(device))
    for index in range(num_skills):
        if library is not None:
            assert library.add_primitive(torch.zeros(library.action_dim), step=0) == index
        model.set_rotation(index, random_rotation(dim + 1, generator=generator, dtype=dtype).to(device))
    return model


def _transitions(truth: RotationWorldModel, skills: torch.Tensor, generator: torch.Generator) -> TensorDict:
    before = _observations(len(skills), truth.observation_dim, generator, truth.rotations.dtype).to(
        skills.device
    )
    after = truth.predict(before, skills)
    return TensorDict({"observation": before, "skill": skills, ("next", "observation"): after}, [len(skills)])


def _snapshot(model: RotationWorldModel) -> dict[str, torch.Tensor]:
    return {key: value.clone() for key, value in model.state_dict().items()}


def _assert_same_state(model: RotationWorldModel, snapshot: dict[str, torch.Tensor]) -> None:
    state = model.state_dict()
    assert state.keys() == snapshot.keys()
    for key, value in snapshot.items():
        assert torch.equal(state[key], value), key


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype,tol", [(torch.float32, 2e-3), (torch.float64, 1e-8)])
@pytest.mark.parametrize("sphere", ["stereographic", "geodesic"])
def test_recovers_planted_rotations(device, dtype, tol, sphere):
    generator = torch.Generator().manual_seed(0)
    dim, num_skills = 8, 3
    truth = _planted(dim, num_skills, generator, dtype, device, sphere_map=sphere)
    learner = RotationWorldModel(
        dim,
        identity_prior=0.0,
        max_skills=num_skills + 3,
        normalization="fixed",
        sphere_map=sphere,
        resolve_every=40,
        dtype=dtype,
        device=device,
    )
    learner.fit_normalization(torch.stack([truth.loc - truth.scale, truth.loc + truth.scale]))
    torch.testing.assert_close(learner.scale, truth.scale * 2**0.5)
    learner.scale.copy_(truth.scale)
    for _ in range(8):
        skills = torch.randint(num_skills, (32,), generator=generator).to(device)
        learner.observe(_transitions(truth, skills, generator))
    assert learner.usable_mask[:num_skills].all() and not learner.usable_mask[num_skills:].any()
    distance = geodesic_distance(learner.rotations[:num_skills], truth.rotations[:num_skills])
    assert float(distance.max()) < tol
    assert learner.rotations.dtype == dtype and learner.rotations.device.type == device


def test_uniqueness_needs_enough_transitions_and_gates_usability():
    generator = torch.Generator().manual_seed(1)
    dim = 5
    truth = _planted(dim, 1, generator)
    for allow in (False, True):
        model = RotationWorldModel(
            dim,
            max_skills=2,
            normalization="fixed",
            allow_non_unique=allow,
            identity_prior=0.0,
            min_transitions=0,
        )
        model.load_state_dict(
            {**model.state_dict(), "embedding.loc": truth.loc, "embedding.scale": truth.scale}
        )
        model.observe(
            _transitions(truth, torch.zeros(3, dtype=torch.long), generator)
        )  # 3 < d: rank deficient
        model.solve()
        assert bool(model.defined[0]) and not bool(model.primitives.unique[0])
        assert bool(model.usable_mask[0]) == allow
        td = TensorDict({"observation": torch.zeros(2, dim), "skill": torch.zeros(2, dtype=torch.long)}, [2])
        if not allow:
            with pytest.raises(ValueError, match="not usable"):
                model(td)
        model.observe(_transitions(truth, torch.zeros(12, dtype=torch.long), generator))
        model.solve([0])
        assert bool(model.primitives.unique[0]) and bool(model.usable_mask[0])
        assert float(geodesic_distance(model.rotations[0], truth.rotations[0])) < 2e-3


def test_resolve_schedule_and_on_demand():
    generator = torch.Generator().manual_seed(2)
    truth = _planted(4, 2, generator)
    model = RotationWorldModel(4, max_skills=2, normalization="fixed", resolve_every=10, identity_prior=0.0)
    model.load_state_dict({**model.state_dict(), "embedding.loc": truth.loc, "embedding.scale": truth.scale})
    model.observe(_transitions(truth, torch.tensor([0] * 9 + [1] * 3), generator))
    assert model.defined.tolist() == [False, False] and model.primitives.pending.tolist() == [9, 3]
    model.observe(_transitions(truth, torch.tensor([0]), generator))
    assert model.defined.tolist() == [True, False] and model.primitives.pending.tolist() == [0, 3]
    on_demand = RotationWorldModel(4, max_skills=2, normalization="fixed", identity_prior=0.0)
    on_demand.load_state_dict(
        {**on_demand.state_dict(), "embedding.loc": truth.loc, "embedding.scale": truth.scale}
    )
    on_demand.observe(_transitions(truth, torch.tensor([1] * 30), generator))
    assert not on_demand.defined.any()
    on_demand.solve()
    assert on_demand.usable_mask.tolist() == [False, True]


def test_forgetting_tracks_a_changed_skill():
    generator = torch.Generator().manual_seed(3)
    old, new = _planted(4, 1, generator), _planted(4, 1, generator)
    new.load_state_dict({**new.state_dict(), "embedding.loc": old.loc, "embedding.scale": old.scale})
    distances = {}
    for forgetting in (1.0, 0.9):
        model = RotationWorldModel(
            4, max_skills=1, normalization="fixed", forgetting=forgetting, identity_prior=0.0
        )
        model.load_state_dict({**model.state_dict(), "embedding.loc": old.loc, "embedding.scale": old.scale})
        model.observe(_transitions(old, torch.zeros(200, dtype=torch.long), generator))
        model.observe(_transitions(new, torch.zeros(200, dtype=torch.long), generator))
        model.solve()
        distances[forgetting] = float(geodesic_distance(model.rotations[0], new.rotations[0]))
    assert distances[0.9] < 1e-3 < distances[1.0]


def test_composites_equal_chained_primitives_and_follow_them():
    generator = torch.Generator().manual_seed(4)
    library = SkillLibrary(1, max_skills=6, max_length=4)
    model = _planted(6, 3, generator, dtype=torch.float64, library=library)
    c012 = library.add_composite(library.add_composite(0, 1, step=0), 2, step=0)  # slots 3, 4
    c0120 = library.add_composite(c012, 0, step=0)  # a composite of a composite: 0, 1, 2, 0
    assert model.duration.tolist() == [1, 1, 1, 2, 3, 4]
    assert library.is_composite.tolist() == [False, False, False, True, True, True]
    x = _observations(16, 6, generator, torch.float64)

    def chain(x, skills):
        for skill in skills:
            x = model.predict(x, torch.full((len(x),), skill))
        return x

    td = TensorDict({"observation": x, "skill": torch.full((16,), c0120)}, [16])
    torch.testing.assert_close(model(td)["next", "observation"], chain(x, [0, 1, 2, 0]), rtol=1e-9, atol=1e-9)
    # the trajectory: the observations after each primitive step, the last one repeated past the end
    model.set_keys(trajectory="trajectory")
    out = model(TensorDict({"observation": x[:2], "skill": torch.tensor([c012, 1])}, [2]))
    assert out["trajectory"].shape == (2, 4, 6)
    torch.testing.assert_close(out["trajectory"][0, 1], chain(x[:1], [0, 1])[0], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(out["trajectory"][0, 3], out["next", "observation"][0])
    torch.testing.assert_close(out["trajectory"][1, 2], chain(x[1:2], [1])[0], rtol=1e-9, atol=1e-9)
    model.set_keys(trajectory=None)
    # re-solving a primitive changes the composites built on it
    other = _planted(6, 1, generator, dtype=torch.float64)
    other.load_state_dict({**other.state_dict(), "embedding.loc": model.loc, "embedding.scale": model.scale})
    model.observe(_transitions(other, torch.zeros(40, dtype=torch.long), generator))
    model.solve([0])
    torch.testing.assert_close(model.rotations[0], other.rotations[0], rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(
        model.predict(x, torch.full((16,), c012)), chain(x, [0, 1, 2]), rtol=1e-9, atol=1e-9
    )
    torch.testing.assert_close(
        model.skill_rotations()[c012], model.rotations[2] @ model.rotations[1] @ model.rotations[0]
    )
    # a primitive without a rotation makes its composites unusable; the model then fails verify()
    model.reset([1])
    assert model.usable_mask.tolist() == [True, False, True, False, False, False]
    with pytest.raises(ValueError, match=r"skills \[1, 3, 4, 5\] are active"):
        model.verify()
    # a retired primitive that an active composite executes keeps its rotation and still predicts
    model.set_rotation(1, random_rotation(7, generator=generator, dtype=torch.float64))
    library.retire([1])
    model.verify()
    assert model.usable_mask.tolist() == [True, False, True, True, True, True]


def test_state_dict_round_trip():
    generator = torch.Generator().manual_seed(5)
    truth = _planted(5, 2, generator)
    kwargs = {"normalization": "running", "forgetting": 0.99, "resolve_every": 16, "identity_prior": 1.5}
    library = SkillLibrary(1, max_skills=4)
    for _ in range(2):
        library.add_primitive(torch.zeros(1), step=0)
    library.add_composite(0, 1, step=0)
    model = RotationWorldModel(5, library=library, **kwargs)
    model.observe(_transitions(truth, torch.randint(2, (40,), generator=generator), generator))
    clone = RotationWorldModel(5, library=library, **kwargs)
    clone.load_state_dict(model.state_dict())
    _assert_same_state(clone, _snapshot(model))
    batch = _transitions(truth, torch.randint(2, (24,), generator=generator), generator)
    model.observe(batch.clone())
    clone.observe(batch.clone())
    model.solve()
    clone.solve()
    _assert_same_state(clone, _snapshot(model))
    td = TensorDict({"observation": batch["observation"], "skill": torch.full((24,), 2)}, [24])
    torch.testing.assert_close(
        model(td.clone())["next", "observation"], clone(td.clone())["next", "observation"]
    )
    assert {
        "primitives.accumulator.B", "primitives.accumulator.count", "primitives.rotations", "primitives.fitted",
        "primitives.unique", "primitives.pending", "primitives.planted", "primitives.transitions", "embedding.loc",
        "embedding.scale", "embedding.stat_m2", "embedding.stat_mean", "embedding.stat_count", "embedding.stored_sphere_scale",
    } == set(model.state_dict())  # fmt: skip
    # a checkpoint written before the primitives' buffers moved under ``primitives`` still loads
    old = {k.removeprefix("primitives."): v for k, v in model.state_dict().items()}
    clone = RotationWorldModel(5, library=library, **kwargs)
    clone.load_state_dict(old)
    _assert_same_state(clone, _snapshot(model))


def test_bad_input_raises_and_changes_nothing():
    generator = torch.Generator().manual_seed(6)
    library = SkillLibrary(1, max_skills=5)
    model = _planted(4, 2, generator, library=library, resolve_every=4)
    library.add_composite(0, 1, step=0)
    model.observe(_transitions(model, torch.tensor([0, 1, 1]), generator))
    snapshot = _snapshot(model)
    good = _transitions(model, torch.tensor([0, 1]), generator)
    nan = good["observation"].clone()
    nan[0, 1] = float("nan")
    bad_observe = {
        "must have shape": good.clone()
        .set("observation", torch.zeros(2, 5))
        .set(("next", "observation"), torch.zeros(2, 5)),
        "shape of": good.clone().set(("next", "observation"), torch.zeros(2, 1, 4)),
        r"in \[0, 5\)": good.clone().set("skill", torch.tensor([0, 5])),
        "primitive skills of the library": good.clone().set("skill", torch.tensor([2, 0])),
        "'observation'.*finite": good.clone().set("observation", nan),
        r"\('next', 'observation'\).*finite": good.clone().set(("next", "observation"), nan),
        "batch shape": TensorDict(
            {
                "observation": good["observation"],
                "skill": torch.tensor([0, 1, 1]),
                "next": good["next"].to_dict(),
            },
            [],
        ),
        "integer": good.clone().set("skill", torch.tensor([0.0, 1.0])),
    }
    for message, td in bad_observe.items():
        with pytest.raises(ValueError, match=message):
            model.observe(td)
        _assert_same_state(model, snapshot)
    bad_forward = {
        "must have shape": TensorDict({"observation": torch.zeros(2, 3), "skill": torch.tensor([0, 1])}, [2]),
        r"in \[0, 5\)": TensorDict({"observation": torch.zeros(2, 4), "skill": torch.tensor([-1, 1])}, [2]),
        "not usable": TensorDict({"observation": torch.zeros(2, 4), "skill": torch.tensor([3, 1])}, [2]),
        "finite": TensorDict({"observation": nan, "skill": torch.tensor([0, 1])}, [2]),
    }
    for message, td in bad_forward.items():
        with pytest.raises(ValueError, match=message):
            model(td)
        _assert_same_state(model, snapshot)
    for call, message in [
        (lambda: model.set_rotation(0, 2 * torch.eye(5)), "not a rotation"),
        (lambda: model.set_rotation(2, torch.eye(5)), "primitive skills of the library"),
        (lambda: model.fit_normalization(torch.zeros(1, 4)), "at least 2"),
    ]:
        with pytest.raises(ValueError, match=message):
            call()
        _assert_same_state(model, snapshot)
    with pytest.raises(ValueError, match="normalization"):
        RotationWorldModel(4, 2, normalization="minmax")
    with pytest.raises(ValueError, match="sphere_map"):
        RotationWorldModel(4, 2, sphere_map="mercator")
    with pytest.raises(ValueError, match="forgetting"):
        RotationWorldModel(4, 2, forgetting=0.0)


def test_prediction_error_one_and_k_step_skip_done_windows():
    generator = torch.Generator().manual_seed(7)
    model = _planted(4, 2, generator)
    skills = torch.randint(2, (2, 10), generator=generator)

    def segment(start, steps):
        states = [start]
        for step in steps.unbind(-1):
            states.append(model.predict(states[-1], step))
        return torch.stack(states, 1)

    # two episodes of 5 steps each, the second starting far away; done on the last step of the first
    first = segment(_observations(2, 4, generator), skills[:, :5])
    second = segment(_observations(2, 4, generator) + 50.0, skills[:, 5:])
    done = torch.zeros(2, 10, 1, dtype=torch.bool)
    done[:, 4] = True
    trajectory = TensorDict(
        {
            "observation": torch.cat([first[:, :-1], second[:, :-1]], 1),
            "skill": skills,
            ("next", "observation"): torch.cat([first[:, 1:], second[:, 1:]], 1),
            ("next", "done"): done,
        },
        [2, 10],
    )
    assert float(prediction_error(model, trajectory, 1)) < 1e-3
    assert float(prediction_error(model, trajectory, 3)) < 1e-3
    # no change: the mean distance of the 3-step windows' ends from their starts, on the windows inside episodes
    inside = [(b, t) for b in range(2) for t in (0, 1, 2, 5, 6, 7)]
    expected = torch.stack([(trajectory["next", "observation"][b, t + 2] - trajectory["observation"][b, t]).norm()
                            for b, t in inside]).mean()  # fmt: skip
    torch.testing.assert_close(prediction_error(model, trajectory, 3, baseline=True), expected)
    del trajectory["next", "done"]
    assert float(prediction_error(model, trajectory, 1)) < 1e-3
    assert float(prediction_error(model, trajectory, 3)) > 1.0  # now windows cross the episode boundary
    noisy = trajectory.clone()
    noisy["next", "observation"] = noisy["next", "observation"] + 0.1
    torch.testing.assert_close(prediction_error(model, noisy, 1), torch.tensor(0.2), atol=2e-3, rtol=0)


def test_imagined_env_specs_and_rollout():
    generator = torch.Generator().manual_seed(8)
    library = SkillLibrary(1, max_skills=5)
    model = _planted(4, 2, generator, library=library)
    library.add_primitive(torch.ones(1), step=0)  # slot 2: a primitive without a rotation
    library.add_composite(0, 1, step=0)  # slot 3; slot 4 stays empty
    reward = TensorDictModule(
        lambda x: -x.norm(dim=-1, keepdim=True),
        in_keys=[("next", "observation")],
        out_keys=[("next", "reward")],
    )
    done = TensorDictModule(
        lambda x: x.norm(dim=-1, keepdim=True) > 1e6,
        in_keys=[("next", "observation")],
        out_keys=[("next", "done")],
    )
    env = ImaginedSkillEnv(model, reward, done_module=done, batch_size=[3])
    check_env_specs(env)
    start = TensorDict({"observation": _observations(3, 4, generator)}, [3])
    rollout = env.rollout(6, tensordict=start, auto_reset=False)
    assert rollout.shape == (3, 6)
    assert not bool((rollout["skill"] == 2).any()) and not bool((rollout["skill"] == 4).any())
    expected = model.predict(rollout["observation"], rollout["skill"])
    torch.testing.assert_close(rollout["next", "observation"], expected)
    torch.testing.assert_close(rollout["next", "reward"], -expected.norm(dim=-1, keepdim=True))
    torch.testing.assert_close(rollout["observation"][:, 1:], rollout["next", "observation"][:, :-1])


def test_planner_rolls_out_the_imagined_env():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_sileo import DiscreteMPPIPlanner

    generator = torch.Generator().manual_seed(9)
    model = _planted(4, 3, generator)  # slots 3..5 undefined
    goal = torch.tensor([1.0, -1.0, 0.5, 0.0])
    reward = TensorDictModule(
        lambda x: -(x - goal).norm(dim=-1, keepdim=True),
        in_keys=[("next", "observation")],
        out_keys=[("next", "reward")],
    )
    env = ImaginedSkillEnv(model, reward, batch_size=[4])
    planner = DiscreteMPPIPlanner(model, reward, horizon=1, num_samples=32, num_elites=4)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(3, planner, tensordict=TensorDict({"observation": torch.zeros(4, 4)}, [4]))
    assert rollout.shape == (4, 3) and bool((rollout["skill"] < 3).all())
    # horizon 1, no value: the greedy skill, by enumeration of the three usable ones
    candidates = torch.stack([model.predict(rollout["observation"], torch.full((4, 3), k)) for k in range(3)])
    greedy = (candidates - goal).norm(dim=-1).argmin(0)
    assert torch.equal(rollout["skill"], greedy)


@pytest.mark.parametrize("sphere", ["stereographic", "geodesic"])
def test_unembed_inverts_embed_and_predict_goes_through_both(sphere):
    g = torch.Generator().manual_seed(11)
    model = _planted(5, 2, g, torch.float64, sphere_map=sphere)
    x = _observations(16, 5, g, torch.float64)
    y = model.embed(x)
    torch.testing.assert_close(y.norm(dim=-1), torch.ones(16, dtype=torch.float64))
    torch.testing.assert_close(model.unembed(y), x)
    # normalisation first: the embedding of the normalisation's mean is the sphere map of the origin
    origin = model.embed(model.loc[None])
    torch.testing.assert_close(origin, sphere_map(sphere).to_sphere(torch.zeros(1, 5, dtype=torch.float64)))
    skill = torch.tensor([0, 1] * 8)
    torch.testing.assert_close(
        model.predict(x, skill), model.unembed((model.rotations[skill] @ y[..., None])[..., 0])
    )


def _small_rotation(n: int, angle: float, generator: torch.Generator) -> torch.Tensor:
    a = torch.randn(n, n, generator=generator, dtype=torch.float64)
    a = a - a.mT
    return torch.linalg.matrix_exp(a * (angle / a.norm()))


def test_identity_prior_is_pseudo_no_change_transitions_and_fades_with_data():
    generator = torch.Generator().manual_seed(12)
    dim, n = 6, 7
    truth = RotationWorldModel(dim, max_skills=1, normalization="none", dtype=torch.float64)
    truth.set_rotation(0, _small_rotation(n, 0.3, generator))

    def fitted(count: int, prior: float, seed: int = 0, noise: float = 0.05) -> RotationWorldModel:
        model = RotationWorldModel(
            dim, max_skills=1, normalization="none", dtype=torch.float64, identity_prior=prior
        )
        g = torch.Generator().manual_seed(seed)
        x = torch.randn(count, dim, generator=g, dtype=torch.float64)
        noisy = noise * torch.randn(count, dim, generator=g, dtype=torch.float64)
        y = truth.predict(x, torch.zeros(count, dtype=torch.long)) + noisy
        model.observe(model.transitions_batch(x, torch.zeros(count, dtype=torch.long), y))
        model.solve()
        return model

    # the prior is the Wahba solution with n pseudo-transitions e_i -> e_i of weight `prior` added to B
    model = fitted(5, 2.0)
    with_pseudo, unique = solve_wahba_reference(
        model.primitives.accumulator.B[0] + 2.0 * torch.eye(n, dtype=torch.float64)
    )
    torch.testing.assert_close(model.rotations[0], with_pseudo)
    # 5 transitions: no unique optimum without the prior, a unique one with it
    assert not bool(fitted(5, 0.0).primitives.unique[0]) and bool(model.primitives.unique[0]) and bool(unique)
    # few noisy transitions of a small rotation (0.3 rad): over 10 draws the prior halves the error; many: it fades
    few = [
        sum(
            float(geodesic_distance(fitted(8, p, seed, 0.2).rotations[0], truth.rotations[0]))
            for seed in range(10)
        )
        for p in (0.0, 2.0)
    ]
    assert few[1] < 0.7 * few[0]
    many = [fitted(4000, p).rotations[0] for p in (0.0, 2.0)]
    assert float(geodesic_distance(many[0], many[1])) < 0.01


def solve_wahba_reference(b: torch.Tensor):
    """Wahba's solution by scipy's orthogonal Procrustes (the maximiser of tr(R^T B)), sign-corrected to SO(n)."""
    import numpy as np
    from scipy.linalg import svd

    u, _, vh = svd(b.numpy())
    d = np.ones(b.shape[0])
    d[-1] = np.sign(np.linalg.det(u @ vh))
    return torch.from_numpy(u @ np.diag(d) @ vh), torch.tensor(True)


def test_a_fitted_skill_is_usable_from_min_transitions_a_planted_one_at_once():
    generator = torch.Generator().manual_seed(13)
    truth = _planted(4, 1, generator)
    model = RotationWorldModel(4, max_skills=2, normalization="fixed")
    assert model.primitives.min_transitions == 8  # 2 d by default
    model.load_state_dict({**model.state_dict(), "embedding.loc": truth.loc, "embedding.scale": truth.scale})
    model.observe(_transitions(truth, torch.zeros(7, dtype=torch.long), generator))
    model.solve()
    assert bool(model.primitives.unique[0]) and not bool(
        model.usable_mask[0]
    )  # the prior makes it unique, not usable
    model.observe(_transitions(truth, torch.zeros(1, dtype=torch.long), generator))
    model.solve()
    assert int(model.primitives.transitions[0]) == 8 and bool(model.usable_mask[0])
    model.set_rotation(1, truth.rotations[0])
    assert bool(model.usable_mask[1]) and int(model.primitives.transitions[1]) == 0
    model.reset([0])
    assert not bool(model.usable_mask[0]) and int(model.primitives.transitions[0]) == 0


@pytest.mark.parametrize("sphere", ["stereographic", "geodesic"])
@pytest.mark.parametrize("dim,num_skills", [(1, 2), (6, 3), (120, 5)])
def test_every_prediction_path_gives_the_reference_prediction(sphere, dim, num_skills):
    """The sparse, bucketed and dense products and the fused embedding agree with the plain formula
    ``p^-1(R_k p(x))`` (float64), for primitives, composites and trajectories; ``auto`` picks one by shape."""
    g = torch.Generator().manual_seed(21)
    library = SkillLibrary(1, max_skills=num_skills + 2, max_length=3)
    model = _planted(dim, num_skills, g, torch.float64, library=library, sphere_map=sphere)
    composite = library.add_composite(0, num_skills - 1, step=0)
    x = _observations(64, dim, g, torch.float64)
    x[0] = model.loc  # the sphere map's pole of the origin
    skill = torch.randint(num_skills, (64,), generator=g)
    skill[::7] = composite
    rotations = model.skill_rotations()
    plain = sphere_map(sphere)
    scale = model.embedding.sphere_scale

    def embed(v):
        return plain.to_sphere((v - model.loc) / model.scale, scale)

    def unembed(y):
        return plain.from_sphere(y, scale) * model.scale + model.loc

    reference = unembed((rotations[skill] @ embed(x)[..., None])[..., 0])
    model.set_keys(trajectory="trajectory")
    outputs = {}
    for path in ("sparse", "padded", "buckets", "dense", "auto"):
        model.prediction_path = path
        outputs[path] = model(TensorDict({"observation": x, "skill": skill}, [64]))
        torch.testing.assert_close(model.predict(x, skill), reference, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(outputs[path]["next", "observation"], reference, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(outputs[path]["trajectory"], outputs["sparse"]["trajectory"])
    # the fused embedding is the plain map, also for a point 1e20 standard deviations away
    far = x[:2].clone()
    far[1, 0] = model.loc[0] + 1e20 * model.scale[0]
    torch.testing.assert_close(model.embed(far), embed(far))
    torch.testing.assert_close(model.unembed(model.embed(x)), unembed(embed(x)))
    assert model.rotation_path(512, 64) == (
        "sparse" if dim + 1 < 40 else "padded" if dim + 1 < 128 else "buckets"
    )
    with pytest.raises(ValueError, match="prediction_path"):
        RotationWorldModel(3, max_skills=2, prediction_path="fast")


def test_checked_call_raises_as_before_with_one_synchronisation():
    g = torch.Generator().manual_seed(22)
    model = _planted(4, 2, g)
    x = _observations(8, 4, g)
    td = TensorDict({"observation": x, "skill": torch.zeros(8, dtype=torch.long)}, [8])
    assert model(td)["next", "observation"].shape == (8, 4)
    for skill, match in ((torch.full((8,), 9), r"in \[0, 5\)"), (torch.full((8,), 3), "not usable: \\[3\\]")):
        with pytest.raises(ValueError, match=match):
            model(TensorDict({"observation": x, "skill": skill}, [8]))
    bad = x.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        model(TensorDict({"observation": bad, "skill": torch.zeros(8, dtype=torch.long)}, [8]))
    # the cached usability follows a change of the rotations' state
    model.set_rotation(3, torch.eye(5))
    assert model(TensorDict({"observation": x, "skill": torch.full((8,), 3)}, [8]))[
        "next", "observation"
    ].shape
    model.reset([3])
    with pytest.raises(ValueError, match="not usable"):
        model(TensorDict({"observation": x, "skill": torch.full((8,), 3)}, [8]))


def test_moved_attributes_warn_and_return_the_primitives():
    model = RotationWorldModel(3, max_skills=2, min_transitions=5)
    for name in ("fitted", "unique", "transitions", "accumulator", "min_transitions"):
        with pytest.warns(FutureWarning, match=f"model.primitives.{name}"):
            assert getattr(model, name) is getattr(model.primitives, name)
    with pytest.raises(AttributeError, match="no attribute 'fited'"):
        model.fited  # noqa: B018


def test_not_usable_error_says_why_for_each_skill():
    generator = torch.Generator().manual_seed(21)
    truth = _planted(4, 2, generator)
    library = SkillLibrary(1, max_skills=5, max_length=2)
    a, b, c = (library.add_primitive(torch.tensor([float(i)]), step=0) for i in range(3))
    ab = library.add_composite(a, b, step=0)
    model = RotationWorldModel(4, library=library, normalization="none", identity_prior=0.0)
    assert model.primitives.min_transitions == 8
    model.observe(_transitions(truth, torch.full((3,), a), generator))  # 3 < d + 1: not unique, and too few
    model.observe(_transitions(truth, torch.full((7,), b), generator))  # unique, 7 of 8 transitions
    model.solve()
    td = TensorDict({"observation": torch.zeros(4, 4), "skill": torch.tensor([a, b, c, ab])}, [4])
    with pytest.raises(ValueError, match="not usable") as error:
        model(td)
    message = str(error.value)
    assert f"{a}: its rotation is not unique and too few transitions (3 of the 8 needed)" in message
    assert f"{b}: too few transitions (7 of the 8 needed)" in message
    assert f"{c}: never fitted" in message
    assert f"{ab}: composite whose primitive {a}: its rotation is not unique" in message


def test_a_missing_key_is_named_as_missing():
    model = RotationWorldModel(2, max_skills=2, normalization="none")
    data = TensorDict({"observation": torch.zeros(3, 2), ("next", "observation"): torch.zeros(3, 2)}, [3])
    for call in (model.fit, model.observe, model):
        with pytest.raises(ValueError, match="'skill' is missing from the input tensordict"):
            call(data)


def test_fit_fits_a_standardisation_that_was_never_fitted():
    # fit() on an unfitted standardisation is fit_normalization on the transitions' observations, then fit().
    generator = torch.Generator().manual_seed(3)
    truth = _planted(3, 1, generator)
    data = _transitions(truth, torch.zeros(400, dtype=torch.long), generator)
    data["observation"] = data["observation"] * 5 + 40
    data["next", "observation"] = data["next", "observation"] * 5 + 40
    for normalization in ("fixed", "running"):
        model = RotationWorldModel(3, max_skills=2, normalization=normalization)
        model.fit(data[:300])
        both = torch.cat([data[:300]["observation"], data[:300]["next", "observation"]])
        torch.testing.assert_close(model.loc, both.mean(0))
        torch.testing.assert_close(model.scale, both.std(0))
        explicit = RotationWorldModel(3, max_skills=2, normalization="fixed")
        explicit.fit_normalization(both)
        explicit.fit(data[:300])
        torch.testing.assert_close(model.rotations, explicit.rotations)
        held = data[300:]
        error = (model.predict(held["observation"], held["skill"]) - held["next", "observation"]).norm(dim=-1)
        no_change = (held["observation"] - held["next", "observation"]).norm(dim=-1)
        assert float(error.mean()) < float(no_change.mean())
    # a fitted standardisation is kept as it is
    model.fit_normalization(torch.randn(10, 3, generator=generator))
    loc = model.loc.clone()
    model.fit(data)
    assert torch.equal(model.loc, loc)


def test_observe_warns_when_a_fixed_standardisation_was_never_fitted():
    generator = torch.Generator().manual_seed(4)
    truth = _planted(3, 1, generator)
    model = RotationWorldModel(3, max_skills=2, normalization="fixed")
    with pytest.warns(UserWarning, match="never fitted"):
        model.observe(_transitions(truth, torch.zeros(10, dtype=torch.long), generator))


def test_caches_answer_for_the_tensors_they_were_given_not_for_freed_ones_that_took_their_ids():
    """A cache keyed on ``id(t)`` and ``t._version`` answers a new tensor that took the id of a freed one at the
    same version with the freed one's result (CPython gives a freed object's address to the next one it makes: each
    tensor here is made by one call, right after the one before it is dropped). The caches hold what they key on, so
    each answer is that of the tensor given: the composites of given rotations, the transposed rotations, and the
    embedding's statistics after a buffer is replaced twice between reads."""
    library = SkillLibrary(2, max_skills=3)
    a, b = (library.add_primitive(torch.eye(2)[i], step=0) for i in range(2))
    ab = library.add_composite(a, b, step=0)
    skills = RotationWorldModel(2, library=library, normalization="fixed")._composites
    g = torch.Generator().manual_seed(0)
    for value in random_rotation(3, (8, 3), generator=g):
        rotations = value.clone()
        torch.testing.assert_close(skills.rotations(rotations)[ab], value[b] @ value[a], rtol=0, atol=0)
        del rotations
    for _ in range(8):
        first = torch.randn(3, 3, 3, generator=g)
        skills.transposed(first, "primitive")
        del first
        second = torch.randn(3, 3, 3, generator=g)
        torch.testing.assert_close(skills.transposed(second, "primitive"), second.mT, rtol=0, atol=0)
        del second
    embedding, x = SphereEmbedding(3, normalization="fixed"), torch.randn(4, 3, generator=g)
    for _ in range(8):
        embedding.embed(x)
        embedding.loc = torch.randn(3, generator=g)
        embedding.loc = torch.randn(3, generator=g)
        z = (x - embedding.loc) / embedding.scale
        torch.testing.assert_close(
            embedding.embed(x), sphere_map("stereographic").to_sphere(z, embedding.sphere_scale)
        )
