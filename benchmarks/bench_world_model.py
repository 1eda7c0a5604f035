"""RotationWorldModel benchmarks: each figure is a ratio against a baseline timed in the same run.

1. ``predict``: one-step prediction throughput of :class:`~torchrl_sileo.RotationWorldModel` (TensorDict in,
   TensorDict out, input checks on) against the latent dynamics MLP of TD-MPC2's 5M configuration (latent 512,
   mlp 512, built by torchrl's ``_make_tdmpc2_world_model``), both on the same batch of 512 samples, for
   walker (d = 24, 6 actions), humanoid (67, 21) and dog (223, 38). Goal: >= 100x at d = 24, >= 10x at d = 223.
2. ``observe``: amortised cost per transition of ``observe`` (accumulate plus a batched re-solve every
   ``2 (d + 1)`` transitions per skill) at d = 56, 112, 224, showing O(d^2): the time ratio per doubling of d is
   about 4 (an O(d^3) method gives 8). Baseline: the paper's implementation, which keeps a pool of the last
   ``2 d`` transitions per skill and re-solves Wahba's problem from it, here at every transition (``wahba`` on
   the pool: O(d^3) per transition).

Timings are best-of-``repeats``, ours and the baseline alternating, on one intra-op thread (the machine is
shared: extra threads only measure contention).

Usage::

    python benchmarks/bench_world_model.py
    python benchmarks/bench_world_model.py --only predict --repeats 20
    python benchmarks/bench_world_model.py --quick      # 8 skills, d = 14, 28, 56, one repeat: seconds (tests)
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

import torch
from _machine import hardware
from _quick import parse_args
from _timing import race
from tensordict import TensorDict
from torchrl.trainers.algorithms.configs.modules import _make_tdmpc2_world_model

from torchrl_sileo import RotationWorldModel
from torchrl_sileo.geometry import random_rotation, wahba

TASKS = {"walker": (24, 6), "humanoid": (67, 21), "dog": (223, 38)}


def _loop(fn: Callable[[], object], calls: int) -> Callable[[], None]:
    def run() -> None:
        for _ in range(calls):
            fn()

    return run


def bench_predict(batch: int, num_skills: int, repeats: int, calls: int) -> None:
    g = torch.Generator().manual_seed(0)
    for task, (dim, action_dim) in TASKS.items():
        _bench_predict_task(task, dim, action_dim, batch, num_skills, repeats, calls, g)


def _bench_predict_task(
    task: str,
    dim: int,
    action_dim: int,
    batch: int,
    num_skills: int,
    repeats: int,
    calls: int,
    g: torch.Generator,
) -> None:
    model = RotationWorldModel(dim, max_skills=num_skills)
    model.fit_normalization(torch.randn(1024, dim, generator=g) * 5)
    for index in range(num_skills):
        model.set_rotation(index, random_rotation(dim + 1, generator=g))
    ours_td = TensorDict(
        {
            "observation": torch.randn(batch, dim, generator=g) * 5,
            "skill": torch.randint(num_skills, (batch,), generator=g),
        },
        [batch],
    )
    dynamics = _make_tdmpc2_world_model(
        observation_dim=dim, action_dim=action_dim, latent_dim=512, mlp_dim=512
    ).dynamics.eval()
    mlp_td = TensorDict(
        {
            "latent": torch.randn(batch, 512, generator=g),
            "action": torch.rand(batch, action_dim, generator=g) * 2 - 1,
        },
        [batch],
    )
    with torch.no_grad():
        ours, mlp = race(
            _loop(lambda: model(ours_td), calls), _loop(lambda: dynamics(mlp_td), calls), repeats
        )
        model.validate_inputs = False
        unchecked, _ = race(_loop(lambda: model(ours_td), calls), lambda: None, repeats)
        model.validate_inputs = True
    goal = {"walker": ">= 100x", "dog": ">= 10x"}.get(task, "")
    print(
        f"predict  {task:8s} d={dim:3d} batch {batch}: RotationWorldModel {ours / calls * 1e6:8.1f} us "
        f"({unchecked / calls * 1e6:7.1f} us unchecked), TD-MPC2 dynamics MLP {mlp / calls * 1e6:8.1f} us, "
        f"speed-up {mlp / ours:6.1f}x ({mlp / unchecked:6.1f}x unchecked) {('goal ' + goal) if goal else ''}"
    )


def bench_observe(dims: list[int], num_skills: int, transitions: int, batch: int, repeats: int) -> None:
    g = torch.Generator().manual_seed(1)
    results = [_bench_observe_dim(dim, num_skills, transitions, batch, repeats, g) for dim in dims]
    for (d0, t0, b0), (d1, t1, b1) in zip(results[:-1], results[1:], strict=True):
        print(
            f"observe  d {d0} -> {d1}: time x{t1 / t0:.2f} (exponent {math.log(t1 / t0) / math.log(d1 / d0):.2f}; "
            f"O(d^2) gives 2), pool baseline x{b1 / b0:.2f} (exponent {math.log(b1 / b0) / math.log(d1 / d0):.2f})"
        )


def _bench_observe_dim(
    dim: int, num_skills: int, transitions: int, batch: int, repeats: int, g: torch.Generator
) -> tuple[int, float, float]:
    n = dim + 1
    pool = 2 * dim
    truth = random_rotation(n, (num_skills,), generator=g)
    skills = torch.randint(num_skills, (transitions,), generator=g)
    before = torch.randn(transitions, dim, generator=g)
    after = before + 0.1 * torch.randn(transitions, dim, generator=g)
    chunks = [
        TensorDict(
            {
                "observation": before[i : i + batch],
                "skill": skills[i : i + batch],
                ("next", "observation"): after[i : i + batch],
            },
            [len(skills[i : i + batch])],
        )
        for i in range(0, transitions, batch)
    ]

    def ours() -> None:
        model = RotationWorldModel(dim, max_skills=num_skills, normalization="fixed", resolve_every=2 * n)
        for chunk in chunks:
            model.observe(chunk)

    # the paper's pool: re-solve Wahba from the last 2d transitions of the skill, at every transition
    pool_before = torch.nn.functional.normalize(torch.randn(pool, n, generator=g), dim=-1)
    pool_after = pool_before @ truth[0].mT
    baseline_steps = 16

    def baseline() -> None:
        for _ in range(baseline_steps):
            wahba(pool_before, pool_after)

    ours_time, base_time = race(ours, baseline, repeats)
    per_ours = ours_time / transitions
    per_base = base_time / baseline_steps
    print(
        f"observe  d={dim:3d}: {per_ours * 1e6:7.2f} us/transition amortised (re-solve every {2 * n} per "
        f"skill), pool re-solve {per_base * 1e6:9.1f} us/transition, speed-up {per_base / per_ours:7.1f}x"
    )
    return dim, per_ours, per_base


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--only", nargs="*", choices=["predict", "observe"], default=["predict", "observe"])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--skills", type=int, default=64, help="skills of the predict benchmark")
    parser.add_argument(
        "--calls", type=int, default=20, help="predictions per timing of the predict benchmark"
    )
    parser.add_argument(
        "--dims", type=int, nargs="+", default=[56, 112, 224], help="d of the observe benchmark"
    )
    parser.add_argument("--transitions", type=int, default=16384, help="transitions of the observe benchmark")
    quick = {"repeats": 1, "skills": 8, "calls": 2, "dims": [14, 28, 56], "transitions": 2048}
    args = parse_args(parser, quick)
    torch.set_num_threads(args.threads)
    print(hardware())
    if "predict" in args.only:
        bench_predict(batch=512, num_skills=args.skills, repeats=args.repeats, calls=args.calls)
    if "observe" in args.only:
        bench_observe(args.dims, num_skills=16, transitions=args.transitions, batch=256,
                      repeats=max(2, args.repeats // 3))  # fmt: skip


if __name__ == "__main__":
    main()
