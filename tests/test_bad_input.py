"""Bad input, one table-driven contract per component (as torchrl's transform contracts).

Each case feeds one kind of bad input (a wrong shape, a non-finite value, an out-of-range skill, an all-false
mask, an empty buffer, a bad setting) to a public entry point, and checks that the error is a ``ValueError``
whose message names the argument, and that nothing the component had learned changed (its ``state_dict``).
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, ReplayBuffer

from torchrl_sileo import (
    DiscreteMPPIPlanner,
    GeodesicLoss,
    PruningConfig,
    RotationWorldModel,
    SkillLibrary,
    SkillPruner,
    SkillSet,
    choose_sphere_scale,
    estimate_basis_change,
    match_skill_sets,
    prune_skills,
    substitute_skills,
)
from torchrl_sileo.geometry import (
    RotationAccumulator,
    compose,
    from_sphere,
    geodesic_distance,
    match_skills,
    pairwise_geodesic_distance,
    random_rotation,
    rotation_angles,
    solve_wahba,
    to_sphere,
    wahba,
)

NAN = float("nan")


def _state(module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in module.state_dict().items()}


def _check(module, call: Callable[[], object], match: str) -> None:
    before = None if module is None else _state(module)
    with pytest.raises(ValueError, match=match):
        call()
    if module is not None:
        after = module.state_dict()
        assert after.keys() == before.keys()
        for key, value in before.items():
            assert torch.equal(after[key], value), f"{key} changed on bad input"


# ------------------------------------------------------------------------------------------------ geometry
R3 = random_rotation(3, (2,), generator=torch.Generator().manual_seed(0))
GEOMETRY = {
    "to_sphere non-finite": (lambda: to_sphere(torch.tensor([NAN, 0.0])), "x holds 1 non-finite"),
    "to_sphere integers": (lambda: to_sphere(torch.tensor([1, 2])), "x must be a floating-point tensor"),
    "from_sphere off the sphere": (
        lambda: from_sphere(torch.tensor([2.0, 0.0, 0.0])),
        "y must hold points of the unit sphere",
    ),
    "wahba integers": (
        lambda: wahba(torch.ones(4, 3, dtype=torch.long), torch.ones(4, 3)),
        "before must be a floating-point",
    ),
    "wahba mixed dtypes": (
        lambda: wahba(torch.randn(4, 3), torch.randn(4, 3, dtype=torch.float64)),
        "before and after must have the same dtype",
    ),
    "wahba shapes": (
        lambda: wahba(torch.randn(4, 3), torch.randn(5, 3)),
        "before and after must have the same shape",
    ),
    "wahba weights": (
        lambda: wahba(torch.randn(4, 3), torch.randn(4, 3), -torch.ones(4)),
        "weights must be non-negative",
    ),
    "solve_wahba shape": (lambda: solve_wahba(torch.randn(3, 4)), r"b must have shape \(\.\.\., n, n\)"),
    "geodesic not a rotation": (
        lambda: geodesic_distance(2 * torch.eye(3), torch.eye(3)),
        "a is not a rotation",
    ),
    "geodesic batches": (
        lambda: geodesic_distance(R3, random_rotation(3, (3,))),
        "a and b must have broadcasting batch shapes",
    ),
    "compose not a rotation": (lambda: compose(torch.eye(3), 2 * torch.eye(3)), "b is not a rotation"),
    "rotation_angles reflection": (
        lambda: rotation_angles(torch.diag(torch.tensor([-1.0, 1, 1]))),
        "r holds a reflection",
    ),
    "pairwise shape": (
        lambda: pairwise_geodesic_distance(torch.eye(3), R3),
        r"a must have shape \(count, n, n\)",
    ),
    "match method": (lambda: match_skills(R3, R3, method="greedy"), "Unknown matching method 'greedy'"),
    "random_rotation size": (lambda: random_rotation(1), "n must be >= 2"),
}


@pytest.mark.parametrize("case", sorted(GEOMETRY))
def test_geometry(case):
    call, match = GEOMETRY[case]
    _check(None, call, match)


def test_accumulator():
    acc = RotationAccumulator(3, 4)
    acc.add(torch.tensor([0, 1]), torch.randn(2, 4), torch.randn(2, 4))
    for call, match in [
        (
            lambda: acc.add(torch.tensor([0, 3]), torch.randn(2, 4), torch.randn(2, 4)),
            r"actions must lie in \[0, 3\)",
        ),
        (
            lambda: acc.add(torch.tensor([0, 1]), torch.randn(2, 4), torch.full((2, 4), NAN)),
            "after holds 8 non-finite",
        ),
        (
            lambda: acc.add(torch.tensor([0.0, 1.0]), torch.randn(2, 4), torch.randn(2, 4)),
            "actions must be an integer",
        ),
    ]:
        _check(acc, call, match)


def test_geodesic_loss_names_its_keys():
    loss = GeodesicLoss()
    _check(
        loss,
        lambda: loss(TensorDict({"target_rotation": R3}, [2])),
        r"no rotation at key 'rotation'.*set_keys\(rotation",
    )


# ------------------------------------------------------------------------------------------------ world model
def _model() -> RotationWorldModel:
    g = torch.Generator().manual_seed(1)
    model = RotationWorldModel(4, max_skills=3, normalization="running", resolve_every=4)
    x = torch.randn(12, 4, generator=g)
    model.observe(model.transitions_batch(x, torch.zeros(12, dtype=torch.long), x + 0.01))
    model.set_rotation(1, random_rotation(5, generator=g))
    return model


def _transitions(x=None, skill=None, y=None) -> TensorDict:
    x = torch.randn(3, 4) if x is None else x
    return TensorDict({"observation": x, "skill": torch.zeros(3, dtype=torch.long) if skill is None else skill,
                       ("next", "observation"): x + 0.01 if y is None else y}, [x.shape[0]])  # fmt: skip


WORLD_MODEL = {
    "observe wrong size": (
        lambda m: m.observe(_transitions(torch.randn(3, 5), y=torch.randn(3, 5))),
        r"'observation' must have shape \(\.\.\., 4\)",
    ),
    "observe non-finite": (
        lambda m: m.observe(_transitions(torch.full((3, 4), NAN))),
        "'observation' holds 12 non-finite",
    ),
    "observe skill range": (
        lambda m: m.observe(_transitions(skill=torch.tensor([0, 3, 1]))),
        r"'skill' must be in \[0, 3\)",
    ),
    "observe float skill": (
        lambda m: m.observe(_transitions(skill=torch.zeros(3))),
        "'skill' must hold integer skill indices",
    ),
    "observe huge values": (
        lambda m: m.observe(_transitions(torch.full((3, 4), 1e20))),
        "observations are too large for torch.float32",
    ),
    "observe weights": (
        lambda m: m.observe(_transitions(), weights=-torch.ones(3)),
        "weights must be non-negative",
    ),
    "forward unusable": (
        lambda m: m(TensorDict({"observation": torch.zeros(2, 4), "skill": torch.tensor([2, 1])}, [2])),
        r"'skill' holds skills that are not usable: \[2\]",
    ),
    "forward shape": (
        lambda m: m(TensorDict({"observation": torch.zeros(2, 3), "skill": torch.tensor([1, 1])}, [2])),
        r"'observation' must have shape \(\.\.\., 4\)",
    ),
    "forward non-finite": (
        lambda m: m(TensorDict({"observation": torch.full((2, 4), NAN), "skill": torch.tensor([1, 1])}, [2])),
        "'observation' holds 8 non-finite",
    ),
    "set_rotation not a rotation": (
        lambda m: m.set_rotation(2, 2 * torch.eye(5)),
        "rotation is not a rotation",
    ),
    "set_rotation shape": (lambda m: m.set_rotation(2, torch.eye(4)), r"rotation must be a \(5, 5\) tensor"),
    "fit_normalization one row": (
        lambda m: m.fit_normalization(torch.zeros(1, 4)),
        "observations must hold at least 2",
    ),
    "solve out of range": (lambda m: m.solve([5]), r"skills must be in \[0, 3\)"),
    "choose_sphere_scale empty grid": (
        lambda m: choose_sphere_scale(m, _transitions(), candidates=()),
        "candidates must hold at least one sphere scale",
    ),
    "choose_sphere_scale zero scale": (
        lambda m: choose_sphere_scale(m, _transitions(), candidates=(1.0, 0.0)),
        r"candidates\[1\] must be a finite number > 0.0, got 0.0",
    ),
    "choose_sphere_scale nan scale": (
        lambda m: choose_sphere_scale(m, _transitions(), candidates=(NAN,)),
        r"candidates\[0\] must be a finite number",
    ),
    "choose_sphere_scale one fold": (
        lambda m: choose_sphere_scale(m, _transitions(), folds=1),
        "folds must be an integer >= 2",
    ),
    "choose_sphere_scale too few transitions": (
        lambda m: choose_sphere_scale(m, _transitions(), folds=4),
        "transitions must hold at least folds=4 transitions",
    ),
    "choose_sphere_scale too few episodes": (
        lambda m: choose_sphere_scale(m, _transitions(), episode=torch.tensor([0, 0, 1])),
        "episode must hold at least folds=3 distinct episodes",
    ),
    "choose_sphere_scale episode shape": (
        lambda m: choose_sphere_scale(m, _transitions(), episode=torch.arange(4)),
        r"episode must have the transitions' batch shape \(3,\)",
    ),
    "choose_sphere_scale float episode": (
        lambda m: choose_sphere_scale(m, _transitions(), episode=torch.zeros(3)),
        "episode must be an integer tensor",
    ),
    "choose_sphere_scale non-finite": (
        lambda m: choose_sphere_scale(m, _transitions(torch.full((3, 4), NAN))),
        "'observation' holds 12 non-finite",
    ),
    "observe missing skill": (
        lambda m: m.observe(_transitions().exclude("skill")),
        "'skill' is missing from the input tensordict",
    ),
    "fit missing next observation": (
        lambda m: m.fit(_transitions().exclude(("next", "observation"))),
        r"\('next', 'observation'\) is missing from the input tensordict",
    ),
    "forward missing skill": (
        lambda m: m(TensorDict({"observation": torch.zeros(2, 4)}, [2])),
        "'skill' is missing from the input tensordict",
    ),
}


@pytest.mark.parametrize("case", sorted(WORLD_MODEL))
def test_world_model(case):
    model = _model()
    call, match = WORLD_MODEL[case]
    _check(model, lambda: call(model), match)


def test_world_model_empty_batch_changes_nothing_and_settings_are_checked():
    model = _model()
    before = _state(model)
    model.observe(
        _transitions(torch.zeros(0, 4), skill=torch.zeros(0, dtype=torch.long), y=torch.zeros(0, 4))
    )
    assert all(torch.equal(model.state_dict()[k], v) for k, v in before.items())
    for kwargs, match in [({"identity_prior": -1.0}, "identity_prior"), ({"min_transitions": -2}, "min_transitions"),
                          ({"forgetting": 0.0}, "forgetting"), ({"sphere_map": "mercator"}, "sphere_map"),
                          ({"normalization": "minmax"}, "normalization"), ({"resolve_every": 0}, "resolve_every")]:  # fmt: skip
        with pytest.raises(ValueError, match=match):
            RotationWorldModel(4, 3, **kwargs)
    library = SkillLibrary(1, max_skills=4)
    with pytest.raises(ValueError, match=r"max_skills must be the library's \(4\)"):
        RotationWorldModel(4, 3, library=library)
    library.add_composite(library.add_primitive(torch.zeros(1), step=0), 0, step=0)
    composite_model = RotationWorldModel(4, library=library)
    _check(composite_model, lambda: composite_model.observe(_transitions(skill=torch.tensor([0, 1, 0]))),
           r"'skill' must name primitive skills of the library, got \[1\]")  # fmt: skip


# ------------------------------------------------------------------------------------------------ planner
def _planner():
    model = RotationWorldModel(2, max_skills=3, normalization="none")
    model.set_rotation(0, torch.eye(3))
    model.set_rotation(1, random_rotation(3, generator=torch.Generator().manual_seed(2)))
    reward = TensorDictModule(lambda x: -x.norm(dim=-1, keepdim=True), in_keys=[("next", "observation")],
                              out_keys=[("next", "reward")])  # fmt: skip
    return model, DiscreteMPPIPlanner(model, reward, num_samples=8, num_elites=2, iterations=1)


PLANNER = {
    "observation non-finite": ({"observation": torch.full((1, 2), NAN)}, "'observation' holds 2 non-finite"),
    "observation size": (
        {"observation": torch.zeros(1, 3)},
        "'observation' must end with the dynamics' observation_dim=2",
    ),
    "all-false mask": (
        {"observation": torch.zeros(1, 2), "skill_mask": torch.zeros(1, 3, dtype=torch.bool)},
        "at least one usable skill",
    ),
    "mask size": (
        {"observation": torch.zeros(1, 2), "skill_mask": torch.ones(1, 4, dtype=torch.bool)},
        "'skill_mask' must end with num_skills=3",
    ),
    "warm start non-finite": (
        {"observation": torch.zeros(1, 2), "_sileo_prev_logits": torch.full((1, 3, 3), NAN)},
        "warm start\\) must be finite",
    ),
    "prior out of range": (
        {"observation": torch.zeros(1, 2), "skill_prior": torch.full((1, 1, 3), 7)},
        r"'skill_prior' must hold skill indices in \[0, 3\)",
    ),
    "prior dtype": (
        {"observation": torch.zeros(1, 2), "skill_prior": torch.zeros(1, 1, 3)},
        "'skill_prior' must be an integer tensor",
    ),
}


@pytest.mark.parametrize("case", sorted(PLANNER))
def test_planner(case):
    model, planner = _planner()
    inputs, match = PLANNER[case]
    _check(model, lambda: planner(TensorDict(inputs, [1])), match)


def test_planner_settings():
    model, planner = _planner()
    reward = planner.reward_module
    for kwargs, match in [({"horizon": 0}, "horizon"), ({"num_elites": 9}, "num_elites"), ({"discount": 1.5}, "discount"),
                          ({"temperature": NAN}, "temperature"), ({"uniform_weight": 2.0}, "uniform_weight"),
                          ({"num_skills": 4}, r"num_skills must be the dynamics' \(3\)")]:  # fmt: skip
        with pytest.raises(ValueError, match=match):
            DiscreteMPPIPlanner(model, reward, **{"num_samples": 8, "num_elites": 2, **kwargs})
    with pytest.raises(ValueError, match="reward_module must be a TensorDict module"):
        DiscreteMPPIPlanner(model, None)
    keys = planner.tensor_keys.prev_logits
    with pytest.raises(ValueError, match="prev_logits must be a private key"):
        planner.set_keys(prev_logits="logits")
    assert planner.tensor_keys.prev_logits == keys  # a refused renaming changes nothing


# ------------------------------------------------------------------------------------------------ skills
def _library() -> SkillLibrary:
    lib = SkillLibrary(2, max_skills=6, max_length=3)
    a = lib.add_primitive(torch.tensor([1.0, 0.0]), step=0)
    lib.add_composite(a, lib.add_primitive(torch.tensor([0.0, 1.0]), step=0), step=0)
    return lib


LIBRARY = {
    "add_primitive shape": (
        lambda lib: lib.add_primitive(torch.zeros(3), step=0),
        r"action must have shape \(2,\)",
    ),
    "add_primitive non-finite": (
        lambda lib: lib.add_primitive(torch.tensor([NAN, 0.0]), step=0),
        "action holds 1 non-finite",
    ),
    "add_primitive step": (
        lambda lib: lib.add_primitive(torch.zeros(2), step=-1),
        "step must be a non-negative integer",
    ),
    "add_composite inactive": (lambda lib: lib.add_composite(0, 4, step=0), "refers to inactive skills"),
    "add_composite too long": (lambda lib: lib.add_composite(2, 2, step=0), "exceeds max_length=3"),
    "record out of range": (lambda lib: lib.record(torch.tensor([0, 9])), r"skill_ids must be in \[0, 6\)"),
    "nearest_primitive non-finite": (
        lambda lib: lib.nearest_primitive(torch.tensor([NAN, 0.0])),
        "action holds 1 non-finite",
    ),
    "nearest_primitive shape": (
        lambda lib: lib.nearest_primitive(torch.zeros(3)),
        r"action must have shape \(\.\.\., 2\)",
    ),
    "set_occurrences negative": (
        lambda lib: lib.set_occurrences([0], torch.tensor(-1.0)),
        "values must be finite and >= 0",
    ),
}


@pytest.mark.parametrize("case", sorted(LIBRARY))
def test_library(case):
    lib = _library()
    call, match = LIBRARY[case]
    _check(lib, lambda: call(lib), match)


def _buffer(n: int = 60) -> TensorDict:
    g = torch.Generator().manual_seed(3)
    obs = torch.randn(n + 1, 3, generator=g)
    return TensorDict({"observation": obs[:-1], "action": torch.randn(n, 2, generator=g).clamp(-1, 1),
                       ("next", "observation"): obs[1:]}, [n])  # fmt: skip


PRUNING = {
    "empty buffer": (
        lambda lib: prune_skills(lib, ReplayBuffer(storage=LazyTensorStorage(8))),
        "the replay buffer holds no transitions",
    ),
    "empty data": (lambda lib: prune_skills(lib, _buffer()[:0]), "data holds no transitions"),
    "no time dimension": (lambda lib: prune_skills(lib, _buffer()[0]), "data must have a time dimension"),
    "non-finite actions": (
        lambda lib: prune_skills(lib, _buffer().set("action", torch.full((60, 2), NAN))),
        "actions holds 120 non-finite",
    ),
    "actions of the wrong size": (
        lambda lib: prune_skills(lib, _buffer().set("action", torch.zeros(60, 3))),
        r"data\['action'\] must have shape \(60, 2\)",
    ),
    "no actions": (
        lambda lib: prune_skills(lib, _buffer().exclude("action")),
        "data has no actions at 'action'",
    ),
    "protected out of range": (
        lambda lib: prune_skills(lib, _buffer(), protected=torch.tensor([9])),
        r"protected must be in \[0, 6\)",
    ),
    "not a buffer": (
        lambda lib: prune_skills(lib, [1, 2, 3]),
        "data must be a TensorDict or a torchrl ReplayBuffer",
    ),
}


@pytest.mark.parametrize("case", sorted(PRUNING))
def test_pruning(case):
    lib = _library()
    call, match = PRUNING[case]
    _check(lib, lambda: call(lib), match)


def test_pruning_config_and_pruner():
    for kwargs, match in [({"num_primitives": 0}, "num_primitives"), ({"min_frequency": 1.5}, "min_frequency"),
                          ({"threshold": "mode"}, "threshold"), ({"deviation": -1.0}, "deviation"),
                          ({"min_expected_occurrences": -1.0}, "min_expected_occurrences")]:  # fmt: skip
        with pytest.raises(ValueError, match=match):
            PruningConfig(**kwargs)
    with pytest.raises(ValueError, match="library must be a SkillLibrary"):
        SkillPruner(object())


REWARD_MODEL = {
    "fit missing reward": (
        lambda m: m.fit(TensorDict({("next", "observation"): torch.zeros(3, 2)}, [3])),
        r"\('next', 'reward'\) is missing",
    ),
    "fit wrong size": (
        lambda m: m.fit(
            TensorDict(
                {("next", "observation"): torch.zeros(3, 5), ("next", "reward"): torch.zeros(3, 1)}, [3]
            )
        ),
        r"\('next', 'observation'\) must be a floating tensor of shape \(\.\.\., 2\)",
    ),
    "fit non-finite": (
        lambda m: m.fit(
            TensorDict(
                {("next", "observation"): torch.zeros(3, 2), ("next", "reward"): torch.full((3, 1), NAN)}, [3]
            )
        ),
        r"\('next', 'reward'\) holds 3 non-finite",
    ),
}


@pytest.mark.parametrize("case", sorted(REWARD_MODEL))
def test_reward_model(case):
    from torchrl_sileo import QuadraticRewardModel

    model = QuadraticRewardModel(2)
    call, match = REWARD_MODEL[case]
    _check(model, lambda: call(model), match)


# ------------------------------------------------------------------------------------------------ transfer
def _skill_set(rotations) -> SkillSet:
    library = SkillLibrary(2, max_skills=4)
    model = RotationWorldModel(3, library=library, normalization="none", dtype=torch.float64)
    for r in rotations:
        model.set_rotation(library.add_primitive(torch.zeros(2), step=0), r)
    return SkillSet(model, library)


def test_transfer():
    rotations = random_rotation(4, (3,), generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    current, reference = _skill_set(rotations), _skill_set(rotations[[2, 0, 1]])
    for call, match in [
        (lambda: match_skill_sets(current, reference, torch.zeros(5, 4)), r"observations must have shape \(N, 3\)"),
        (lambda: match_skill_sets(current, reference, torch.full((5, 3), NAN)), "observations must be finite"),
        (lambda: match_skill_sets(current, reference, method="greedy"), "Unknown matching method"),
        (lambda: match_skill_sets(current, reference, basis="procrustes"), "basis must be one of"),
        (lambda: substitute_skills(current, reference, match_skill_sets(current, reference), substitute="all"), "substitute must be one of"),
    ]:  # fmt: skip
        _check(current.dynamics, call, match)
        _check(current.library, call, match)
    points = torch.nn.functional.normalize(torch.randn(2, 5, dtype=torch.float64), dim=-1)
    _check(None, lambda: estimate_basis_change(points, points), "the basis change is not unique")
    _check(None, lambda: estimate_basis_change(points, points, group="SE"), "group must be one of")
    _check(None, lambda: estimate_basis_change(points, points * NAN, group="O"), "non-finite")
