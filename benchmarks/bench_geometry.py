"""Geometry-core benchmarks: each figure is a ratio against a baseline timed in the same run.

1. ``solve``: 512 rotations at n = 224 from their accumulated B, over a bare batched ``torch.linalg.svd`` of the
   same matrices (goal <= 1.3).
2. ``accumulate``: 100k transitions into 512 actions at n = 224; its FLOP rate as a fraction of one equivalent
   batched matmul (goal >= 0.5).
3. ``det``: the determinant sign of batches of rotations by Householder QR (``orthogonal_det``, which cannot
   livelock after ``torch.set_num_threads``) against the batched LU of ``torch.linalg.det``, at n = 25, 68, 224.
   Run it in a fresh process: once the thread count has changed, the baseline itself may never return.
4. ``pairwise``: exact pairwise geodesic distances between two sets of 512 rotations at n = 224, against the
   naive per-pair ``torch.linalg.eigvals`` baseline timed on a sample and extrapolated (goal >= 50x), and the
   full Gale–Shapley task distance.

Usage::

    python benchmarks/bench_geometry.py                 # all four, full size (pairwise takes minutes)
    python benchmarks/bench_geometry.py --only solve accumulate
    python benchmarks/bench_geometry.py --only det
    python benchmarks/bench_geometry.py --pairwise-sets 128   # a quicker pairwise run on 128 x 128
    python benchmarks/bench_geometry.py --quick               # all four at tiny sizes, seconds (the tests run it)
"""

from __future__ import annotations

import argparse
import time

import torch
from _machine import hardware
from _quick import parse_args
from _timing import race

from torchrl_sileo.geometry import (
    RotationAccumulator,
    pairwise_geodesic_distance,
    random_rotation,
    solve_wahba,
    task_distance,
)
from torchrl_sileo.geometry._checks import orthogonal_det


def bench_solve(num: int, n: int, repeats: int) -> None:
    g = torch.Generator().manual_seed(0)
    b = torch.randn(num, n, n, generator=g)
    ours, svd = race(lambda: solve_wahba(b), lambda: torch.linalg.svd(b), repeats)
    print(
        f"solve      {num} x SO({n}) from B: solve_wahba {ours:.3f} s, bare torch.linalg.svd {svd:.3f} s, "
        f"ratio {ours / svd:.2f} (goal <= 1.3)"
    )


def bench_accumulate(num_actions: int, n: int, transitions: int, repeats: int) -> None:
    g = torch.Generator().manual_seed(1)
    actions = torch.randint(0, num_actions, (transitions,), generator=g)
    before = torch.randn(transitions, n, generator=g)
    after = torch.randn(transitions, n, generator=g)
    acc = RotationAccumulator(num_actions, n)
    per = transitions // num_actions
    x = torch.randn(num_actions, per, n, generator=g)
    y = torch.randn(num_actions, per, n, generator=g)
    ours, mm = race(lambda: acc.add(actions, before, after), lambda: y.mT @ x, repeats)
    flops = 2 * transitions * n * n
    mm_flops = 2 * num_actions * per * n * n
    ours_rate, mm_rate = flops / ours / 1e9, mm_flops / mm / 1e9
    print(
        f"accumulate {transitions} transitions into {num_actions} actions, n = {n}: {ours:.3f} s "
        f"({ours_rate:.1f} GFLOP/s); equivalent bmm {mm:.3f} s ({mm_rate:.1f} GFLOP/s); "
        f"fraction {ours_rate / mm_rate:.2f} (goal >= 0.5)"
    )


def bench_det(num: int, repeats: int) -> None:
    g = torch.Generator().manual_seed(3)
    for n in (25, 68, 224):
        q = random_rotation(n, (num,), generator=g)
        if not torch.equal(orthogonal_det(q), torch.linalg.det(q).round()):
            raise AssertionError(f"orthogonal_det disagrees with torch.linalg.det at n = {n}")
        ours, lu = race(lambda q=q: orthogonal_det(q), lambda q=q: torch.linalg.det(q), repeats)
        print(
            f"det        {num} rotations in SO({n}): orthogonal_det (QR) {ours * 1e3:.2f} ms, "
            f"torch.linalg.det (LU) {lu * 1e3:.2f} ms, cost ratio {ours / lu:.2f}"
        )


def bench_pairwise(num: int, n: int, sample: int) -> None:
    g = torch.Generator().manual_seed(2)
    a = random_rotation(n, (num,), generator=g)
    b = random_rotation(n, (num,), generator=g)
    start = time.perf_counter()
    for i in range(sample):
        eig = torch.linalg.eigvals(a[i].mT @ b[i])
        eig.angle().square().sum().sqrt()
    naive_per_pair = (time.perf_counter() - start) / sample
    pairs = num * num
    start = time.perf_counter()
    pairwise_geodesic_distance(a, b)
    ours = time.perf_counter() - start
    naive = naive_per_pair * pairs
    print(
        f"pairwise   {num} x {num} = {pairs} pairs, n = {n}: ours {ours:.1f} s ({ours / pairs * 1e3:.2f} ms/pair); "
        f"naive per-pair eigvals {naive_per_pair * 1e3:.2f} ms/pair (on {sample} pairs) -> {naive:.0f} s "
        f"extrapolated; speed-up {naive / ours:.1f}x (goal >= 50x)"
    )
    start = time.perf_counter()
    mean, std = task_distance(a, b)
    print(
        f"task       Gale-Shapley task distance {num} vs {num} skills, n = {n}: {time.perf_counter() - start:.1f} s "
        f"(distance {float(mean):.2f} +- {float(std):.2f})"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--only", nargs="*", default=["solve", "accumulate", "det", "pairwise"])
    parser.add_argument("--n", type=int, default=224)
    parser.add_argument("--actions", type=int, default=512)
    parser.add_argument("--transitions", type=int, default=100_000)
    parser.add_argument("--pairwise-sets", type=int, default=512)
    parser.add_argument("--naive-sample", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    quick = {"n": 25, "actions": 16, "transitions": 2048, "pairwise_sets": 8, "naive_sample": 4, "repeats": 1,
             "threads": 1}  # fmt: skip
    args = parse_args(parser, quick)
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"machine: {hardware()}")
    if "solve" in args.only:
        bench_solve(args.actions, args.n, args.repeats)
    if "accumulate" in args.only:
        bench_accumulate(args.actions, args.n, args.transitions, args.repeats)
    if "det" in args.only:
        bench_det(64, 10 * args.repeats)
    if "pairwise" in args.only:
        bench_pairwise(args.pairwise_sets, args.n, args.naive_sample)


if __name__ == "__main__":
    main()
