"""Skill transfer (torchrl_sileo.transfer) against planted bases and matchings, and recipes/transfer.py end to end."""

from __future__ import annotations

import csv
import importlib.util
import itertools
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from torchrl_sileo import RotationWorldModel, SkillLibrary
from torchrl_sileo.geometry import (
    from_sphere,
    geodesic_distance,
    match_skills,
    pairwise_geodesic_distance,
    random_rotation,
)
from torchrl_sileo.transfer import SkillSet, estimate_basis_change, match_skill_sets, substitute_skills

ROOT = Path(__file__).resolve().parents[1]
D = 6  # observation dimension: rotations in SO(7)


class _RotatedEmbedding(RotationWorldModel):
    """A world model whose sphere points are those of the base model turned by a fixed rotation ``Q``."""

    def __init__(self, q: torch.Tensor, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.q = q

    def embed(self, observation: torch.Tensor) -> torch.Tensor:
        return super().embed(observation) @ self.q.mT


def _skill_set(rotations, actions=None, model_cls=RotationWorldModel, *model_args) -> SkillSet:
    library = SkillLibrary(2, max_skills=8)
    model = model_cls(
        *model_args, D, library=library, normalization="none", dtype=torch.float64, identity_prior=0.0
    )
    for k, r in enumerate(rotations):
        action = torch.full((2,), float(k)) if actions is None else actions[k]
        model.set_rotation(library.add_primitive(action, step=0), r)
    return SkillSet(model, library)


def _generator(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_basis_change_recovers_a_planted_rotation_and_rejects_too_few_points():
    g = _generator()
    q = random_rotation(D + 1, generator=g, dtype=torch.float64)
    points = torch.nn.functional.normalize(torch.randn(40, D + 1, generator=g, dtype=torch.float64), dim=-1)
    change = estimate_basis_change(points, points @ q.T)
    torch.testing.assert_close(change.rotation, q)
    assert float(change.residual) < 1e-6
    noisy = torch.nn.functional.normalize(points @ q.T + 0.01 * torch.randn(40, D + 1, generator=g), dim=-1)
    change = estimate_basis_change(points, noisy)
    assert float(geodesic_distance(change.rotation, q)) < 0.05
    assert 0.001 < float(change.residual) < 0.05  # about the noise's angle
    with pytest.raises(ValueError, match="too few"):
        estimate_basis_change(points[: D - 2], (points @ q.T)[: D - 2])
    with pytest.raises(ValueError, match="same shape"):
        estimate_basis_change(points, points[:, :-1])
    with pytest.raises(ValueError, match="shape \\(N, n\\)"):
        estimate_basis_change(points[0], points[0])


def test_basis_change_in_o_n_recovers_a_planted_reflection_as_scipy_does():
    import scipy.linalg

    g = _generator(3)
    mirror = random_rotation(D + 1, generator=g, dtype=torch.float64)
    mirror[:, 0] = -mirror[:, 0]  # det -1: no rotation maps the points
    points = torch.nn.functional.normalize(torch.randn(40, D + 1, generator=g, dtype=torch.float64), dim=-1)
    change = estimate_basis_change(points, points @ mirror.T, group="O")
    torch.testing.assert_close(change.rotation, mirror)
    assert float(change.residual) < 1e-6
    rotation_only = estimate_basis_change(points, points @ mirror.T)  # SO(n): the best rotation is worse
    assert float(torch.linalg.det(rotation_only.rotation)) > 0 and float(rotation_only.residual) > 0.05
    # against scipy's orthogonal Procrustes (which solves points @ R ~ target) on noisy points
    noisy = torch.nn.functional.normalize(
        points @ mirror.T + 0.05 * torch.randn(40, D + 1, generator=g), dim=-1
    )
    reference, _ = scipy.linalg.orthogonal_procrustes(points.numpy(), noisy.numpy())
    change = estimate_basis_change(points, noisy, group="O")
    torch.testing.assert_close(change.rotation, torch.from_numpy(reference).T)
    # O(n) needs n points in general position, one more than SO(n)
    estimate_basis_change(points[:D], (points @ mirror.T)[:D])
    with pytest.raises(ValueError, match=rf"rank {D} of {D + 1} \(at least {D + 1} is needed in O"):
        estimate_basis_change(points[:D], (points @ mirror.T)[:D], group="O")
    with pytest.raises(ValueError, match="group must be one of"):
        estimate_basis_change(points, points, group="SE")


def test_basis_change_keeps_directions_that_the_embeddings_use_weakly():
    # float32 points that use 3 of their 7 directions 3000x more weakly, as a learned encoder may: their
    # correlation there is about 1e-7 of the largest, below float32's resolution but not float64's
    g = _generator(5)
    mirror = random_rotation(D + 1, generator=g, dtype=torch.float64)
    mirror[:, 0] = -mirror[:, 0]
    scale = torch.tensor([1.0] * (D - 2) + [3e-4] * 3, dtype=torch.float64)
    points = torch.nn.functional.normalize(
        torch.randn(400, D + 1, generator=g, dtype=torch.float64) * scale, dim=-1
    )
    values = torch.linalg.svdvals((points.float().mT @ points.float()).double())
    assert float(values[-1] / values[0]) < (D + 1) * torch.finfo(torch.float32).eps  # float32 would refuse
    change = estimate_basis_change(points.float(), (points @ mirror.T).float(), group="O")
    assert change.rotation.dtype == torch.float32
    torch.testing.assert_close(change.rotation.double(), mirror, atol=1e-3, rtol=0)


def test_matching_across_a_planted_reflection_needs_the_orthogonal_basis():
    g = _generator(4)
    rotations = random_rotation(D + 1, (5,), generator=g, dtype=torch.float64)
    mirror = torch.eye(D + 1, dtype=torch.float64)
    mirror[0, 0] = -1.0
    perm = torch.tensor([2, 4, 0, 1, 3])
    current = _skill_set(rotations)
    # the reference's embedding is the current one reflected: its rotations are I R I^T, rotations still
    reference = _skill_set(mirror @ rotations[perm] @ mirror.T, None, _RotatedEmbedding, mirror)
    assert bool((torch.linalg.det(reference.dynamics.rotations[:5]) > 0).all())
    observations = torch.randn(64, D, generator=g, dtype=torch.float64)
    transfer = match_skill_sets(current, reference, observations, basis="orthogonal")
    torch.testing.assert_close(transfer.basis.rotation, mirror.T)
    assert transfer.pairs[:, 1].tolist() == torch.argsort(perm).tolist()
    assert float(transfer.mean) < 1e-5
    # within SO(n) the same skills look apart: the best rotation leaves the reflection as residual
    rotation_only = match_skill_sets(current, reference, observations)
    assert float(rotation_only.basis.residual) > 0.05 and float(rotation_only.mean) > 0.1
    # substituting through a reflection keeps rotations: each current skill gets its own back
    current.dynamics.rotations[:5] = torch.eye(D + 1, dtype=torch.float64)
    substitute_skills(current, reference, transfer, substitute="rotations")
    torch.testing.assert_close(current.dynamics.rotations[:5], rotations)


def test_matching_across_a_planted_basis_recovers_the_permutation():
    g = _generator(1)
    rotations = random_rotation(D + 1, (5,), generator=g, dtype=torch.float64)
    q = random_rotation(D + 1, generator=g, dtype=torch.float64)
    perm = torch.tensor([3, 0, 4, 1, 2])
    # the reference embeds p_ref = Q p_cur: its skills are the current ones, permuted, seen in its own basis
    current = _skill_set(rotations)
    reference = _skill_set(q @ rotations[perm] @ q.T, None, _RotatedEmbedding, q)
    observations = torch.randn(64, D, generator=g, dtype=torch.float64)
    transfer = match_skill_sets(current, reference, observations)
    torch.testing.assert_close(transfer.basis.rotation, q.T)
    expected = torch.argsort(perm)  # current skill i is reference skill perm^-1[i]
    assert transfer.pairs[:, 0].tolist() == list(range(5))
    assert transfer.pairs[:, 1].tolist() == expected.tolist()
    assert float(transfer.mean) < 1e-5 and transfer.dimension == D
    # without the basis change the skills look far apart: the distance is a property of the common basis
    naive = geodesic_distance(rotations, (q @ rotations[perm] @ q.T)[expected])
    assert float(naive.min()) > 0.5
    # substituting planted rotations moves them into the current basis: here each skill gets its own back
    current.dynamics.rotations[:5] = torch.eye(D + 1, dtype=torch.float64)
    substitute_skills(current, reference, transfer, substitute="rotations")
    torch.testing.assert_close(current.dynamics.rotations[:5], rotations)
    # basis="identity" compares the rotations as they are, and measures how far apart the embeddings are
    as_is = match_skill_sets(current, reference, observations, basis="identity")
    torch.testing.assert_close(as_is.basis.rotation, torch.eye(D + 1, dtype=torch.float64))
    points = current.dynamics.embed(observations)
    angle = torch.arccos(((points @ q.T) * points).sum(-1).clamp(-1, 1)).mean()
    torch.testing.assert_close(as_is.basis.residual, angle)
    direct = pairwise_geodesic_distance(rotations, q @ rotations[perm] @ q.T)
    torch.testing.assert_close(as_is.distances, direct[as_is.pairs[:, 0], as_is.pairs[:, 1]])
    with pytest.raises(ValueError, match="basis must be one of"):
        match_skill_sets(current, reference, observations, basis="procrustes")
    fitted = SkillSet(RotationWorldModel(D, 8, normalization="fixed", dtype=torch.float64), SkillLibrary(2))
    fitted.dynamics.fit_normalization(observations)
    fitted.dynamics.set_rotation(fitted.library.add_primitive(torch.zeros(2), step=0), rotations[0])
    with pytest.raises(ValueError, match="observations are needed"):
        match_skill_sets(current, fitted)


def test_same_embedding_needs_no_observations_and_gale_shapley_is_stable():
    g = _generator(2)
    current = _skill_set(random_rotation(D + 1, (4,), generator=g, dtype=torch.float64))
    reference = _skill_set(random_rotation(D + 1, (6,), generator=g, dtype=torch.float64))
    transfer = match_skill_sets(current, reference)
    torch.testing.assert_close(transfer.basis.rotation, torch.eye(D + 1, dtype=torch.float64))
    cost = pairwise_geodesic_distance(current.dynamics.rotations[:4], reference.dynamics.rotations[:6])
    partner = dict(transfer.pairs.tolist())
    holder = {j: i for i, j in partner.items()}
    for i, j in itertools.product(range(4), range(6)):  # no blocking pair
        prefers_j = cost[i, j] < cost[i, partner[i]]
        j_prefers = j not in holder or cost[i, j] < cost[holder[j], j]
        assert not (prefers_j and j_prefers), (i, j)
    torch.testing.assert_close(transfer.distances, cost[transfer.pairs[:, 0], transfer.pairs[:, 1]])
    torch.testing.assert_close(transfer.std, transfer.distances.std())
    optimal = match_skill_sets(current, reference, method="optimal")
    brute = min(sum(float(cost[i, j]) for i, j in enumerate(p)) for p in itertools.permutations(range(6), 4))
    assert float(optimal.distances.sum()) == pytest.approx(brute, rel=1e-9)


def test_bad_inputs_name_the_problem():
    g = _generator(3)
    rotations = random_rotation(D + 1, (3,), generator=g, dtype=torch.float64)
    current = _skill_set(rotations)
    with pytest.raises(ValueError, match=r"observations must have shape \(N, 6\)"):
        match_skill_sets(current, _skill_set(rotations), torch.zeros(10, 4))
    with pytest.raises(ValueError, match="finite"):
        match_skill_sets(current, _skill_set(rotations), torch.full((10, D), float("nan")))
    empty = SkillSet(RotationWorldModel(D, 8, normalization="none", dtype=torch.float64), SkillLibrary(2))
    with pytest.raises(ValueError, match="reference has no primitive skill with a usable rotation"):
        match_skill_sets(current, empty)
    other = SkillSet(RotationWorldModel(D + 1, 8, normalization="none"), SkillLibrary(2))
    with pytest.raises(ValueError, match="different sizes"):
        match_skill_sets(current, other)
    transfer = match_skill_sets(current, _skill_set(rotations))
    before = current.library.primitive_action.clone()
    with pytest.raises(ValueError, match="substitute must be one of"):
        substitute_skills(current, _skill_set(rotations), transfer, substitute="all")
    assert torch.equal(current.library.primitive_action, before)  # nothing learned is lost


@pytest.mark.parametrize("substitute", ["both", "actions", "rotations"])
def test_substitution_moves_fitted_statistics_and_refreshes_composites(substitute):
    g = _generator(4)
    truth = random_rotation(D + 1, (3,), generator=g, dtype=torch.float64)
    q = random_rotation(D + 1, generator=g, dtype=torch.float64)
    current = _skill_set(random_rotation(D + 1, (3,), generator=g, dtype=torch.float64), torch.zeros(3, 2))
    composite = current.library.add_composite(0, 1, step=0)
    # the reference learns its skills from transitions, in its own basis p_ref = Q p_cur
    reference_library = SkillLibrary(2, max_skills=8)
    reference = SkillSet(
        _RotatedEmbedding(
            q, D, library=reference_library, normalization="none", dtype=torch.float64, identity_prior=0.0
        ),
        reference_library,
    )
    for k in range(3):
        reference.library.add_primitive(torch.full((2,), 1.0 + k), step=0)
    obs = torch.randn(300, D, generator=g, dtype=torch.float64)
    skill = torch.arange(300) % 3
    # next observations whose reference embedding is the reference rotation of the current truth
    y_next = (reference.dynamics.embed(obs)[:, None] @ (q @ truth[skill] @ q.T).mT).squeeze(1)
    next_obs = from_sphere(y_next @ q)  # back through p_cur^-1 (normalisation none, scale 1)
    reference.dynamics.observe(
        TensorDict({"observation": obs, "skill": skill, ("next", "observation"): next_obs}, [300])
    )
    reference.dynamics.solve()
    transfer = match_skill_sets(current, reference, obs)
    old_rotations = current.dynamics.rotations.clone()
    substitute_skills(current, reference, transfer, substitute=substitute)
    c, r = transfer.pairs[:, 0], transfer.pairs[:, 1]
    if substitute == "actions":
        torch.testing.assert_close(current.dynamics.rotations, old_rotations)
    else:
        torch.testing.assert_close(current.dynamics.rotations[c], truth[r], atol=1e-8, rtol=0)
        assert torch.equal(
            current.dynamics.primitives.accumulator.count[c],
            reference.dynamics.primitives.accumulator.count[r],
        )
        current.dynamics.solve(c)  # re-solving keeps the substituted skills: their statistics moved too
        torch.testing.assert_close(current.dynamics.rotations[c], truth[r], atol=1e-8, rtol=0)
        expected = current.dynamics.rotations[1] @ current.dynamics.rotations[0]  # 0 then 1
        torch.testing.assert_close(current.dynamics.skill_rotations()[composite], expected)
        current.dynamics.verify()
    actions = current.library.primitive_action[c]
    if substitute == "rotations":
        assert torch.equal(actions, torch.zeros_like(actions))
    else:
        assert torch.equal(actions, reference.library.primitive_action[r])


# --------------------------------------------------------------------------------------- the recipe
TINY = ["agent=sileo", "budget=tiny", "progress=false", "steps=160", "seed_steps=16", "task.episode_length=12",
        "eval_every=160", "eval_at_start=false", "checkpoint_every=0", "agent.skills.pretrain_steps=96",
        "agent.skills.prune_every=16", "agent.skills.num_primitives=2", "agent.skills.max_skills=16",
        "agent.skills.max_length=3"]  # fmt: skip


def _load_recipe():
    spec = importlib.util.spec_from_file_location("transfer_recipe", ROOT / "recipes" / "transfer.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_transfer_recipe_on_two_tiny_runs_writes_the_table(tmp_path):
    train = "train=[" + ",".join(f'"{o}"' for o in TINY) + "]"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "WANDB_MODE": "offline"}
    out = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "transfer.py"), f"hydra.run.dir={tmp_path}", "eval_episodes=2",
         "basis_observations=512", train],
        capture_output=True, text=True, timeout=400, env=env,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    with (tmp_path / "table.csv").open() as f:
        (row,) = list(csv.DictReader(f))
    assert (row["agent"], row["current_task"], row["reference_task"]) == (
        "walker",
        "walker-walk",
        "walker-run",
    )
    assert int(row["dimension"]) == 24 and int(row["matched"]) >= 1
    mean, std = float(row["action_distance_mean"]), float(row["action_distance_std"])
    assert (tmp_path / "transfer.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = (tmp_path / "table.md").read_text()
    assert "| Agent | Action distance | dimension | Reward decrease |" in table
    assert f"| {mean:.2f} ± {std:.2f} | 24 |" in table and f"| {mean:.2f} ± {std:.2f} | 24 |" in out.stdout
    # the same numbers again from the two checkpoints, with the recipe's own steps
    recipe = _load_recipe()
    from torchrl_sileo.agents.trainer import OnlineTrainer

    current, reference = (
        OnlineTrainer.from_checkpoint(tmp_path / task, progress=False)
        for task in ("walker-walk", "walker-run")
    )
    torch.manual_seed(1)
    observations = torch.cat([recipe.buffer_observations(t, 256) for t in (current, reference)])
    transfer = match_skill_sets(current.agent, reference.agent, observations)
    assert float(transfer.mean) == pytest.approx(mean, rel=1e-5)
    assert float(transfer.std) == pytest.approx(std, rel=1e-5, abs=1e-7)
    chance = recipe.chance_distance(current, reference, recipe.TransferConfig())
    assert chance == pytest.approx((float(row["chance_distance_mean"]), float(row["chance_distance_std"])))
    sizes = [int(t.agent.library.is_primitive.sum()) for t in (current, reference)]
    g = torch.Generator().manual_seed(1)
    haar = [random_rotation(25, (k,), generator=g, dtype=torch.float64) for k in sizes]
    assert chance[0] == pytest.approx(float(match_skills(*haar).distances.mean()))
    assert chance[0] > mean  # the learned skills of two walker tasks are closer than chance
    eval_env = recipe.evaluation_env(current, 2)
    uncoupled = recipe.evaluate(eval_env, current, 1)
    current_before = current.agent.library.primitive_action.clone()
    substitute_skills(current.agent, reference.agent, transfer)
    coupled = recipe.evaluate(eval_env, current, 1)
    assert float(uncoupled.mean()) == pytest.approx(float(row["uncoupled_return"]), rel=1e-6)
    assert float(coupled.mean()) == pytest.approx(float(row["coupled_return"]), rel=1e-6)
    assert float(row["reward_decrease"]) == pytest.approx(float(coupled.mean() - uncoupled.mean()), rel=1e-6)
    c, r = transfer.pairs[:, 0], transfer.pairs[:, 1]
    assert torch.equal(current.agent.library.primitive_action[c], reference.agent.library.primitive_action[r])

    # given runs, and training on after the coupling: the same distance, two continued copies
    runs = [f"pairs.walker.current_run={tmp_path / 'walker-walk'}",
            f"pairs.walker.reference_run={tmp_path / 'walker-run'}"]  # fmt: skip
    again = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "transfer.py"), f"hydra.run.dir={tmp_path / 'again'}",
         "eval_episodes=2", "basis_observations=512", "continue_steps=16", *runs],
        capture_output=True, text=True, timeout=400, env=env,
    )  # fmt: skip
    assert again.returncode == 0, again.stderr[-3000:]
    with (tmp_path / "again" / "table.csv").open() as f:
        (row2,) = list(csv.DictReader(f))
    assert float(row2["action_distance_mean"]) == pytest.approx(mean, rel=1e-5)
    assert (row2["current_steps"], row2["continue_steps"]) == ("160", "16")
    states = {
        name: torch.load(tmp_path / "again" / "walker" / name / "checkpoint" / "state.pt", weights_only=False)
        for name in ("uncoupled", "coupled")
    }
    assert states["uncoupled"]["step"] == states["coupled"]["step"] == 176
    actions = {name: state["agent"]["library"]["primitive_action"] for name, state in states.items()}
    assert torch.equal(actions["uncoupled"][c], current_before[c])
    assert not torch.equal(actions["coupled"][c], actions["uncoupled"][c])


def test_from_checkpoint_names_a_missing_checkpoint(tmp_path):
    from torchrl_sileo.agents.trainer import OnlineTrainer

    with pytest.raises(ValueError, match="run_dir must hold a checkpoint"):
        OnlineTrainer.from_checkpoint(tmp_path)
