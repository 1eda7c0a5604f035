"""SkillPruner overhead: an ``env.rollout`` step of a DMControl task with the transform, over the bare env.

Both envs are :func:`~torchrl_sileo.envs.make_dmc_env` (walker-walk by default, ``action_repeat=2``); the
transformed one gets a :class:`~torchrl_sileo.SkillPruner` over a library of primitive skills only (each skill is
one base step, so both rollouts make the same number of physics steps). The bare rollout draws random actions
from the env's spec, the transformed one random skills from the mask; the figure is the time per step,
best-of-``repeats``, alternating the two so a load from elsewhere hits both alike, on one intra-op thread.

Usage::

    python benchmarks/bench_pruner_overhead.py
    python benchmarks/bench_pruner_overhead.py --steps 200 --repeats 9 --no-record-observations
    python benchmarks/bench_pruner_overhead.py --quick    # 10-step rollouts, 2 repeats: seconds
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from _machine import hardware
from _quick import parse_args
from torchrl.envs import TransformedEnv

from torchrl_sileo import SkillLibrary, SkillPruner
from torchrl_sileo.envs import make_dmc_env


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="walker-walk")
    parser.add_argument("--steps", type=int, default=100, help="env steps per rollout")
    parser.add_argument("--repeats", type=int, default=21)
    parser.add_argument("--primitives", type=int, default=6)
    parser.add_argument("--no-record-observations", action="store_true")
    parser.add_argument("--clock", choices=("process", "wall"), default="process")
    args = parse_args(parser, {"steps": 10, "repeats": 2})
    torch.set_num_threads(1)

    bare = make_dmc_env(args.task, episode_length=10 * args.steps)
    action_dim = bare.action_spec.shape[-1]
    generator = torch.Generator().manual_seed(0)
    library = SkillLibrary(action_dim, max_skills=args.primitives)
    for _ in range(args.primitives):
        library.add_primitive(torch.rand(action_dim, generator=generator) * 2 - 1, step=0)
    pruned = TransformedEnv(
        make_dmc_env(args.task, episode_length=10 * args.steps),
        SkillPruner(library, record_observations=not args.no_record_observations),
    )
    bare.set_seed(0)
    pruned.set_seed(0)
    for env in (bare, pruned):  # warm-up
        env.rollout(5)
    clock = time.process_time if args.clock == "process" else time.perf_counter
    times: dict[str, list[float]] = {"pruned": [], "bare": []}
    for _ in range(args.repeats):  # alternating, so that a load from elsewhere hits both alike
        for name, env in (("pruned", pruned), ("bare", bare)):
            start = clock()
            env.rollout(args.steps)
            times[name].append(clock() - start)
    ours, base = min(times["pruned"]), min(times["bare"])
    paired = statistics.median(p / b for p, b in zip(times["pruned"], times["bare"], strict=True))
    ours_ms, base_ms = 1e3 * ours / args.steps, 1e3 * base / args.steps
    print(f"machine: {hardware()}, {args.clock} time")
    print(f"{args.task}, {args.steps}-step rollouts, best of {args.repeats}, "
          f"record_observations={not args.no_record_observations}")  # fmt: skip
    print(f"bare env.rollout: {base_ms:.3f} ms/step; with SkillPruner: {ours_ms:.3f} ms/step")
    print(f"SkillPruner / bare = {ours / base:.3f} (overhead {100 * (ours / base - 1):.1f} %), best of each")
    print(f"median of the {args.repeats} paired ratios = {paired:.3f}")


if __name__ == "__main__":
    main()
