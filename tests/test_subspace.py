"""Rotations that share one subspace: planted answers, scipy's Kabsch solution, exact composites, the fast
prediction path against the whole-sphere one, bad input, and the SILEO agent on TD-MPC2's latent."""

from __future__ import annotations

import pytest
import torch
from scipy.spatial.transform import Rotation
from tensordict import TensorDict

from tests.test_sileo_agent import _sileo_run, _tiny_agent
from tests.test_train_recipe import _compose
from torchrl_sileo import RotationWorldModel, SimplexSphere, SkillLibrary, SubspaceRotations
from torchrl_sileo.agents.trainer import OnlineTrainer
from torchrl_sileo.config import validate
from torchrl_sileo.geometry import random_rotation
from torchrl_sileo.world_model import PrimitiveRotations

F64 = torch.float64


def _planted(n: int, r: int, count: int, seed: int = 0):
    """A random orthonormal ``U (n, r)`` and ``count`` rotations ``I + U (Q - I) U^T``."""
    g = torch.Generator().manual_seed(seed)
    basis = torch.linalg.qr(torch.randn(n, r, generator=g, dtype=F64))[0]
    q = random_rotation(r, (count,), generator=g, dtype=F64)
    return basis, q, torch.eye(n, dtype=F64) + basis @ (q - torch.eye(r, dtype=F64)) @ basis.T


def _points(count: int, n: int, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(count, n, generator=g, dtype=F64), dim=-1)


def test_planted_subspace_rotations_are_recovered_from_their_displacements():
    n, r = 12, 4
    basis, _, planted = _planted(n, r, 3)
    slots = SubspaceRotations(5, n, r, identity_prior=0.0, min_transitions=2 * r - 2, dtype=F64)
    y = _points(90, n)
    skill = torch.arange(90) % 3
    after = torch.einsum("nij,nj->ni", planted[skill], y)
    slots.add(skill, y, after)
    slots.fit_basis(after - y)
    # the fitted basis spans the planted one, and every rotation is recovered exactly
    torch.testing.assert_close(slots.subspace @ slots.subspace.T, basis @ basis.T)
    torch.testing.assert_close(slots.rotations[:3], planted)
    torch.testing.assert_close(
        slots.lift(slots.subspace_rotations[:3]), planted
    )  # Q_k in the fitted coordinates
    assert slots.usable.tolist() == [True, True, True, False, False]
    assert slots.rotations.shape == (5, n, n) and slots.subspace_rotations.shape == (5, r, r)


def test_the_solve_is_scipys_kabsch_solution_in_the_subspace_coordinates():
    # r = 3: the closed form on U^T B U is the rotation scipy aligns the projected pairs with
    n, r = 9, 3
    g = torch.Generator().manual_seed(3)
    slots = SubspaceRotations(1, n, r, identity_prior=0.0, dtype=F64)
    y, after = _points(40, n, seed=4), _points(40, n, seed=5)  # no rotation explains these: a real optimum
    weights = torch.rand(40, generator=g, dtype=F64)
    slots.add(torch.zeros(40, dtype=torch.long), y, after, weights)
    slots.fit_basis(torch.cat([y, after]))
    u = slots.subspace
    expected, _ = Rotation.align_vectors((after @ u).numpy(), (y @ u).numpy(), weights=weights.numpy())
    torch.testing.assert_close(slots.subspace_rotations[0], torch.from_numpy(expected.as_matrix()))
    # the whole-sphere rotation is that rotation on the subspace and the identity on its complement
    complement = torch.linalg.qr(torch.cat([u, torch.randn(n, n - r, generator=g, dtype=F64)], 1))[0][:, r:]
    torch.testing.assert_close(slots.rotations[0] @ complement, complement)


def test_the_model_predicts_in_the_subspace_what_the_whole_sphere_rotations_predict():
    # the same rotations as SubspaceRotations and as planted PrimitiveRotations: every prediction path, primitives,
    # composites and trajectories agree
    n, r = 32, 6
    library = SkillLibrary(2, max_skills=6)
    a = library.add_primitive(torch.tensor([1.0, 0.0]), step=0)
    b = library.add_primitive(torch.tensor([0.0, 1.0]), step=0)
    ab = library.add_composite(a, b, step=0)
    abb = library.add_composite(ab, b, step=0)
    basis, _, planted = _planted(n, r, 2, seed=7)
    sub = SubspaceRotations(6, n, r, dtype=F64)
    y = _points(60, n, seed=8)
    skill = torch.arange(60) % 2
    after = torch.einsum("nij,nj->ni", planted[skill], y)
    sub.add(skill, y, after)
    sub.fit_basis(after - y)
    g = torch.Generator().manual_seed(9)
    latent = SimplexSphere(n).unembed(torch.randn(40, n, generator=g, dtype=F64))
    which = torch.tensor([a, b, ab, abb]).repeat(10)
    for path in ("auto", "sparse", "padded", "buckets", "dense"):
        fast = RotationWorldModel(n, library=library, embedding=SimplexSphere(n), primitives=sub,
                                  prediction_path=path)  # fmt: skip
        full = RotationWorldModel(n, library=library, embedding=SimplexSphere(n), prediction_path=path,
                                  dtype=F64)  # fmt: skip
        for k in (a, b):
            full.set_rotation(k, sub.rotations[k])
        torch.testing.assert_close(fast.skill_rotations(), full.skill_rotations())
        torch.testing.assert_close(fast.predict(latent, which), full.predict(latent, which))
        torch.testing.assert_close(
            fast.predict_trajectory(latent, which), full.predict_trajectory(latent, which)
        )
    # a composite's rotation is the exact product of its primitives', in the subspace form
    rot = sub.rotations
    torch.testing.assert_close(fast.skill_rotations()[abb], rot[b] @ rot[b] @ rot[a])


def test_a_new_basis_re_solves_every_slot_and_keeps_planted_rotations_inside_it():
    n, r = 10, 4  # even: a generic rotation of SO(4) moves every direction of its subspace
    basis, _, planted = _planted(n, r, 2, seed=11)
    slots = SubspaceRotations(3, n, r, identity_prior=0.0, dtype=F64)
    y = _points(50, n, seed=12)
    after = y @ planted[0].T
    slots.add(torch.zeros(50, dtype=torch.long), y, after)
    slots.solve()  # under the initial basis (the first r axes): not the planted rotation
    assert not torch.allclose(slots.rotations[0], planted[0], atol=1e-3)
    slots.fit_basis(after - y)
    slots.plant(1, planted[1])  # acts within the fitted subspace: accepted and kept exactly
    slots.fit_basis(torch.cat([after - y, 0.5 * (after - y)]))  # the same subspace, another basis of it
    torch.testing.assert_close(slots.rotations[:2], planted)
    assert slots.planted.tolist() == [False, True, False]


def test_bad_input_names_the_problem_and_changes_nothing():
    n, r = 8, 3
    slots = SubspaceRotations(2, n, r, dtype=F64)
    before = {k: v.clone() for k, v in slots.state_dict().items()}
    with pytest.raises(ValueError, match=r"subspace_dim must be"):
        SubspaceRotations(2, n, n + 1)
    with pytest.raises(ValueError, match=r"vectors must have shape \(N, 8\)"):
        slots.fit_basis(torch.randn(5, n - 1, dtype=F64))
    with pytest.raises(ValueError, match=r"vectors .*finite"):
        slots.fit_basis(torch.full((5, n), float("nan"), dtype=F64))
    with pytest.raises(ValueError, match=r"at least subspace_dim \(3\) vectors"):
        slots.fit_basis(torch.randn(2, n, dtype=F64))
    whole = random_rotation(n, generator=torch.Generator().manual_seed(0), dtype=F64)
    with pytest.raises(ValueError, match=r"rotation must act within the 3-dimensional subspace"):
        slots.plant(0, whole)
    after = slots.state_dict()
    assert before.keys() == after.keys() and all(torch.equal(before[k], after[k]) for k in before)
    model = RotationWorldModel(n, 2, embedding=SimplexSphere(n), dtype=F64)
    td = TensorDict({"observation": torch.rand(4, n), "skill": torch.zeros(4, dtype=torch.long),
                     ("next", "observation"): torch.rand(4, n)}, [4])  # fmt: skip
    with pytest.raises(ValueError, match=r"fit_subspace needs primitives that share a subspace"):
        model.fit_subspace(td)


def _observed(num_slots: int, prior: float, count: int, seed: int, n: int = 10, r: int = 4):
    """Slots of ``SO(r)`` in ``R^n`` whose slot 0 observed ``count`` transitions of a planted rotation, the points
    and the rotation."""
    _, _, planted = _planted(n, r, 1, seed=seed)
    slots = SubspaceRotations(num_slots, n, r, identity_prior=prior, dtype=F64)
    y = _points(count, n, seed=seed + 1)
    slots.add(torch.zeros(count, dtype=torch.long), y, y @ planted[0].T)
    return slots, y, planted[0]


def test_a_state_dict_round_trip_restores_the_basis_and_the_rotations():
    n, r = 10, 4
    slots, y, planted = _observed(2, 0.5, 30, seed=13)
    slots.fit_basis(torch.cat([y, y @ planted.T]))
    copy = SubspaceRotations(2, n, r, identity_prior=0.5, dtype=F64)
    copy.load_state_dict(slots.state_dict())
    torch.testing.assert_close(copy.rotations, slots.rotations)
    torch.testing.assert_close(copy.subspace, slots.subspace)
    assert isinstance(slots, PrimitiveRotations) and PrimitiveRotations(2, n).subspace is None


def test_a_correction_turns_the_closed_form_outlasts_its_solves_and_a_new_basis_clears_it():
    n, r = 10, 4
    slots, y, planted = _observed(3, 0.0, 40, seed=21)
    slots.fit_basis(y @ planted.T - y)  # the displacements span the planted subspace
    solved = slots.subspace_rotations[0].clone()
    c = random_rotation(r, (2,), generator=torch.Generator().manual_seed(23), dtype=F64)
    slots.correct([0], c[:1])
    slots.correct([0], c[1:])  # corrections compose in order
    expected = solved @ c[0] @ c[1]
    torch.testing.assert_close(slots.subspace_rotations[0], expected)
    torch.testing.assert_close(slots.rotations[0], slots.lift(expected))  # the cached lift follows
    slots.add(torch.zeros(40, dtype=torch.long), y, y @ planted.T)
    slots.solve()  # the closed form of the new statistics, times the corrections
    torch.testing.assert_close(slots.subspace_rotations[0], solved @ c[0] @ c[1])
    torch.testing.assert_close(slots.subspace_rotations[1:], torch.eye(r, dtype=F64).expand(2, r, r))
    # a state dict carries the corrections; one written before they existed loads uncorrected
    copy = SubspaceRotations(3, n, r, identity_prior=0.0, dtype=F64)
    copy.load_state_dict(slots.state_dict())
    copy.solve()
    torch.testing.assert_close(copy.subspace_rotations, slots.subspace_rotations)
    old = {k: v for k, v in slots.state_dict().items() if k != "correction"}
    copy.load_state_dict(old)
    copy.solve()
    torch.testing.assert_close(copy.subspace_rotations[0], solved)
    # bad corrections name the problem and change nothing
    before = {k: v.clone() for k, v in slots.state_dict().items()}
    with pytest.raises(ValueError, match=r"rotations must have shape \(1, 4, 4\)"):
        slots.correct([0], c)
    with pytest.raises(ValueError, match=r"rotations is not a rotation"):
        slots.correct([0], 2 * c[:1])
    with pytest.raises(ValueError, match=r"slots must be in \[0, 3\)"):
        slots.correct([5], c[:1])
    assert all(torch.equal(v, before[k]) for k, v in slots.state_dict().items())
    # a new basis clears them (their coordinates are gone), and so does a planted rotation
    slots.fit_basis(y @ planted.T - y)  # the displacements span the planted subspace
    torch.testing.assert_close(slots.subspace_rotations[0], solved)
    slots.correct([0], c[:1])
    slots.plant(0, planted)
    torch.testing.assert_close(slots.rotations[0], planted)
    torch.testing.assert_close(slots.correction[0], torch.eye(r, dtype=F64))


def test_the_latent_agent_with_a_subspace_refits_it_at_each_pruning_and_plans(tmp_path):
    default = _tiny_agent(dynamics_space="latent", latent_dim=32).dynamics.primitives
    assert isinstance(default, SubspaceRotations) and default.subspace_dim == 16
    assert default.min_transitions == 30  # 2 (r - 1)
    # the whole sphere: no subspace, a subspace as large as the sphere, the generators, the observation space
    for kwargs in ({"subspace_dim": None}, {"subspace_dim": 32}, {"latent_learner": "generators"}):
        primitives = _tiny_agent(dynamics_space="latent", latent_dim=32, **kwargs).dynamics.primitives
        assert not isinstance(primitives, SubspaceRotations)
    assert not isinstance(_tiny_agent(subspace_dim=6).dynamics.primitives, SubspaceRotations)
    with pytest.raises(ValueError, match=r"subspace_dim must be"):
        _tiny_agent(dynamics_space="latent", latent_dim=32, subspace_dim=1)
    cfg = _sileo_run(tmp_path, "sileo", "walker-walk", "agent.dynamics_space=latent", "agent.skills.subspace_dim=6",
                     "agent.skills.min_transitions=2", "logger=csv", "logger.log_every=4")  # fmt: skip
    trainer = OnlineTrainer(cfg)
    prims = trainer.agent.dynamics.primitives
    assert isinstance(prims, SubspaceRotations) and prims.subspace_dim == 6
    initial = prims.subspace.clone()
    trainer.train()
    agent = trainer.agent
    assert bool(agent.policy.skills_enabled) and int(agent.policy.plans) > 0
    agent.dynamics.verify()
    u = prims.subspace
    assert not torch.equal(u, initial)  # fitted to the re-encoded buffer
    torch.testing.assert_close(u.T @ u, torch.eye(6), atol=1e-5, rtol=0)
    usable = agent.dynamics.usable_mask.nonzero().flatten()
    assert usable.numel() > 0
    rot = agent.dynamics.skill_rotations()[usable]
    torch.testing.assert_close(
        rot @ rot.mT, torch.eye(cfg.model.latent_dim).expand_as(rot), atol=1e-4, rtol=0
    )


@pytest.mark.parametrize("value", ["1", "0", "-3"])
def test_bad_subspace_settings_fail_at_start_naming_the_key(value):
    with pytest.raises(ValueError, match=r"^agent.skills.subspace_dim must be null or an integer >= 2"):
        validate(_compose("agent=sileo", "budget=tiny", "agent.skills.pretrain_steps=40",
                          "agent.dynamics_space=latent", f"agent.skills.subspace_dim={value}"))  # fmt: skip
