"""Transfer benchmarks: each figure is a ratio against a scipy baseline timed in the same run.

1. ``basis``: the basis change between two embeddings of ``N`` observations at dog size (S^223, n = 224),
   ``estimate_basis_change`` against ``scipy.linalg.orthogonal_procrustes`` on the same points, and the error
   of both to the planted rotation.
2. ``match``: the task distance of two skill sets of ``K`` rotations in SO(224) across a basis change,
   ``match_skill_sets`` (basis change, conjugation, exact pairwise geodesic distances, Gale–Shapley) against the
   scipy pipeline (orthogonal_procrustes, per-pair ``scipy.linalg.logm`` distances timed on a sample of pairs
   and extrapolated, ``linear_sum_assignment``).

Usage::

    python benchmarks/bench_transfer.py                     # N = 4096 observations, K = 64 skills per task
    python benchmarks/bench_transfer.py --skills 16 --points 1024
    python benchmarks/bench_transfer.py --quick             # S^23, 256 points, 4 skills: seconds (the tests run it)
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import scipy.linalg
import torch
from _machine import hardware
from _quick import parse_args
from _timing import race
from scipy.optimize import linear_sum_assignment

from torchrl_sileo import RotationWorldModel, SkillLibrary, SkillSet, match_skill_sets
from torchrl_sileo.geometry import geodesic_distance, random_rotation
from torchrl_sileo.transfer import estimate_basis_change


class _TurnedEmbedding(RotationWorldModel):
    """Sphere points of the base model turned by a fixed rotation: a second agent's embedding."""

    def __init__(self, turn: torch.Tensor, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.turn = turn

    def embed(self, observation: torch.Tensor) -> torch.Tensor:
        return super().embed(observation) @ self.turn.mT


def bench_basis(points: int, n: int, repeats: int) -> None:
    g = torch.Generator().manual_seed(0)
    q = random_rotation(n, generator=g, dtype=torch.float64)
    a = torch.nn.functional.normalize(torch.randn(points, n, generator=g, dtype=torch.float64), dim=-1)
    b = torch.nn.functional.normalize(a @ q.T + 1e-3 * torch.randn(points, n, generator=g), dim=-1)
    a_np, b_np = a.numpy(), b.numpy()
    ours, scipy_time = race(
        lambda: estimate_basis_change(a, b), lambda: scipy.linalg.orthogonal_procrustes(a_np, b_np), repeats
    )
    ours_q = estimate_basis_change(a, b).rotation
    ref_q = torch.from_numpy(scipy.linalg.orthogonal_procrustes(a_np, b_np)[0]).T
    print(
        f"basis      {points} points on S^{n - 1}: estimate_basis_change {ours * 1e3:.1f} ms, scipy "
        f"orthogonal_procrustes {scipy_time * 1e3:.1f} ms, speed-up {scipy_time / ours:.2f}x; distance to the "
        f"planted rotation: ours {float(geodesic_distance(ours_q, q)):.2e}, scipy "
        f"{float(geodesic_distance(ref_q, q)):.2e}"
    )


def _skill_set(model: RotationWorldModel, rotations: torch.Tensor) -> SkillSet:
    library = SkillLibrary(1, max_skills=model.max_skills)
    for r in rotations:
        model.set_rotation(library.add_primitive(torch.zeros(1), step=0), r)
    return SkillSet(model, library)


def _scipy_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Geodesic distance ``|log(A^T B)|_F`` with scipy's logm."""
    return float(np.linalg.norm(scipy.linalg.logm(a.T @ b).real))


def bench_match(skills: int, points: int, d: int, sample_pairs: int) -> None:
    g = torch.Generator().manual_seed(1)
    n = d + 1
    turn = random_rotation(n, generator=g, dtype=torch.float64)
    cur_rot = random_rotation(n, (skills,), generator=g, dtype=torch.float64)
    ref_rot = turn @ cur_rot[torch.randperm(skills, generator=g)] @ turn.T
    current = _skill_set(RotationWorldModel(d, skills, normalization="none", dtype=torch.float64), cur_rot)
    reference = _skill_set(
        _TurnedEmbedding(turn, d, skills, normalization="none", dtype=torch.float64), ref_rot
    )
    obs = torch.randn(points, d, generator=g, dtype=torch.float64)
    start = time.perf_counter()
    transfer = match_skill_sets(current, reference, obs, method="optimal")
    ours = time.perf_counter() - start
    # scipy: the same pipeline, the distances timed on a sample of pairs and extrapolated
    start = time.perf_counter()
    ref_points, cur_points = reference.dynamics.embed(obs).numpy(), current.dynamics.embed(obs).numpy()
    basis = scipy.linalg.orthogonal_procrustes(ref_points, cur_points)[0].T
    moved = basis @ ref_rot.numpy() @ basis.T
    setup = time.perf_counter() - start
    cur_np = cur_rot.numpy()
    pairs = [(i % skills, (7 * i + 3) % skills) for i in range(sample_pairs)]
    start = time.perf_counter()
    sample = {p: _scipy_distance(cur_np[p[0]], moved[p[1]]) for p in pairs}
    per_pair = (time.perf_counter() - start) / sample_pairs
    ours_pairs = transfer.distances.new_tensor([sample[p] for p in pairs])
    cost = np.random.default_rng(0).random((skills, skills))
    start = time.perf_counter()
    linear_sum_assignment(cost)
    assignment = time.perf_counter() - start
    scipy_time = setup + per_pair * skills**2 + assignment
    check = geodesic_distance(
        current.dynamics.rotations[[p[0] for p in pairs]],
        (transfer.basis.rotation @ ref_rot @ transfer.basis.rotation.T)[[p[1] for p in pairs]],
    )
    print(
        f"match      {skills} vs {skills} skills in SO({n}) across a basis change: match_skill_sets {ours:.2f} s, "
        f"scipy pipeline {scipy_time:.1f} s ({per_pair * 1e3:.1f} ms per logm pair x {skills**2}, "
        f"extrapolated from {sample_pairs}), speed-up {scipy_time / ours:.1f}x; task distance of the planted "
        f"permutation {float(transfer.mean):.2e}; max |ours - scipy| over the sampled pairs "
        f"{float((check - ours_pairs).abs().max()):.1e}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--only", nargs="+", choices=["basis", "match"], default=["basis", "match"])
    parser.add_argument("--points", type=int, default=4096)
    parser.add_argument("--skills", type=int, default=64)
    parser.add_argument("--dim", type=int, default=223, help="observation dimension d (dog: 223)")
    parser.add_argument("--sample-pairs", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=None)
    quick = {"points": 256, "skills": 4, "dim": 23, "sample_pairs": 4, "repeats": 1, "threads": 1}
    args = parse_args(parser, quick)
    if args.threads:
        torch.set_num_threads(args.threads)
    print(hardware())
    if "basis" in args.only:
        bench_basis(args.points, args.dim + 1, args.repeats)
    if "match" in args.only:
        bench_match(args.skills, args.points, args.dim, args.sample_pairs)


if __name__ == "__main__":
    main()
