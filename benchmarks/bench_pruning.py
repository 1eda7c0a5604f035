"""Benchmark of :func:`torchrl_sileo.skills.prune_skills` on a dog-sized buffer.

Data: 50k synthetic transitions with 223-dimensional observations and 38-dimensional actions. The actions follow
a Markov chain over 16 action centres in ``[-1, 1]^38`` (Gaussian noise 0.3, clipped) in which two centres are
frequent and mostly followed by one continuation each, so that the composite phase has work to do. Episodes of
1000 steps.

Figures, each against a baseline measured in the same run:

* ``prune_skills`` wall time and peak RSS (fresh subprocess each) against a budget of 30 s and 4 GiB, with its
  decision fitted in a library-backed ``RotationWorldModel(223)`` (``fit``) and without one; and the share of
  its time spent in the clustering (``kmedoids`` alone, timed in the same process).
* the composite phase as the number of skills grows: with the most permissive criterion (``deviation=0``,
  ``min_continuation_fraction=0``) the library fills up to ``max_skills`` in 16 .. 512; time of the composite
  phase and its time per composite, as a ratio to the 64-slot case (16 slots leave no room for composites).

Run: ``PYTHONPATH=$PWD python benchmarks/bench_pruning.py [--threads 1]``; ``--quick``: 1000 transitions and
``max_skills`` 16 and 64, the same steps in seconds (the tests run it).
"""

from __future__ import annotations

import argparse
import json
import logging
import resource
import subprocess
import sys
import time
import warnings

import torch
from _quick import parse_args
from tensordict import TensorDict

from torchrl_sileo.skills import continuations, pruning
from torchrl_sileo.skills.clustering import kmedoids
from torchrl_sileo.skills.library import SkillLibrary
from torchrl_sileo.skills.pruning import PruningConfig, prune_skills
from torchrl_sileo.world_model import RotationWorldModel

logger = logging.getLogger("bench_pruning")


def _buffer(n: int, obs_dim: int = 223, act_dim: int = 38, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    centres = torch.rand(16, act_dim, generator=g) * 2 - 1
    trans = torch.ones(16, 16)
    trans[0, 4] = trans[1, 5] = 60.0  # the frequent centres 0 and 1 are mostly followed by 4 and 5
    probs = trans / trans.sum(1, keepdim=True)
    start = torch.ones(16)
    start[:2] = 12.0
    tokens = torch.empty(n, dtype=torch.long)
    tokens[0] = 0
    jumps = torch.rand(n, generator=g) < 0.5
    fresh = torch.multinomial(start, n, replacement=True, generator=g)
    follow = torch.multinomial(probs, n, replacement=True, generator=g)  # (16, n): a draw per state and step
    for t in range(1, n):
        tokens[t] = fresh[t] if jumps[t] else follow[tokens[t - 1], t]
    obs = torch.randn(n + 1, obs_dim, generator=g)
    actions = (centres[tokens] + 0.3 * torch.randn(n, act_dim, generator=g)).clamp(-1, 1)
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[999::1000] = True  # 1000-step episodes, as in DMControl
    return TensorDict(
        {
            "observation": obs[:-1],
            "action": actions,
            ("next", "observation"): obs[1:],
            ("next", "done"): done,
        },
        batch_size=[n],
    )


def _prune_once(seed: int, with_model: bool, transitions: int) -> dict:
    data = _buffer(transitions)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    lib = SkillLibrary(38, max_skills=512, max_length=8)
    model = RotationWorldModel(223, library=lib) if with_model else None
    t = time.perf_counter()
    summary = prune_skills(lib, data, generator=torch.Generator().manual_seed(seed))
    if model is not None:
        model.fit(summary.labelled(), summary.primitives)
    elapsed = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t = time.perf_counter()
    kmedoids(data["action"], 16, generator=torch.Generator().manual_seed(seed))
    t_cluster = time.perf_counter() - t
    return {
        "time_s": elapsed,
        "cluster_s": t_cluster,
        "peak_rss_mib": peak / 1024,
        "increase_mib": (peak - base) / 1024,
        "primitives": len(summary.primitives),
        "composites": len(summary.composites),
        "usable": 0 if model is None else int(model.usable_mask.sum()),
        "entropy": summary.occurrence_entropy,
    }


def _composite_scaling(seed: int, transitions: int, sizes: list[int]) -> list[tuple[int, float, int]]:
    data = _buffer(transitions)
    spent: list[float] = []
    original = continuations.split_overused

    def timed(*args, **kwargs):
        t = time.perf_counter()
        out = original(*args, **kwargs)
        spent.append(time.perf_counter() - t)
        return out

    pruning.split_overused = timed
    rows = []
    config = PruningConfig(deviation=0.0, min_continuation_fraction=0.0)
    try:
        for max_skills in sizes:
            lib = SkillLibrary(38, max_skills=max_skills, max_length=8)
            config.num_primitives = min(16, max_skills)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                prune_skills(lib, data, config=config, generator=torch.Generator().manual_seed(seed))
            rows.append((max_skills, spent[-1], lib.num_active))
    finally:
        pruning.split_overused = original
    return rows


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--part", default="all", choices=["all", "prune", "prune_model"])
    parser.add_argument("--transitions", type=int, default=50_000)
    parser.add_argument("--max-skills", type=int, nargs="+", default=[16, 64, 128, 256, 512],
                        help="library sizes of the composite phase (16 and 64 first: the baseline)")  # fmt: skip
    args = parse_args(parser, {"transitions": 1000, "max_skills": [16, 64], "threads": 1})
    torch.set_num_threads(args.threads)
    logging.getLogger("torchrl_sileo").setLevel(logging.WARNING)
    if args.part in ("prune", "prune_model"):
        sys.stdout.write(json.dumps(_prune_once(args.seed, args.part == "prune_model", args.transitions)))
        return
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logger.info(
        "threads=%d seed=%d; buffer %d x (223 obs, 38 act)", args.threads, args.seed, args.transitions
    )
    for part in ("prune_model", "prune"):
        cmd = [
            sys.executable,
            __file__,
            "--part",
            part,
            "--threads",
            str(args.threads),
            "--seed",
            str(args.seed),
            "--transitions",
            str(args.transitions),
        ]
        res = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
        logger.info(
            "%s: %.2f s (%.2f of the 30 s budget), of which clustering alone %.2f s (%.0f%%); peak RSS %.0f MiB "
            "(%.3f of 4 GiB, +%.0f MiB over the loaded data); %d primitives, %d composites, %d usable skills, "
            "entropy %.3f",
            "prune + RotationWorldModel(223, 512)" if part == "prune_model" else "prune, no world model",
            res["time_s"],
            res["time_s"] / 30,
            res["cluster_s"],
            100 * res["cluster_s"] / res["time_s"],
            res["peak_rss_mib"],
            res["peak_rss_mib"] / 4096,
            res["increase_mib"],
            res["primitives"],
            res["composites"],
            res["usable"],
            res["entropy"],
        )
    rows = _composite_scaling(args.seed, args.transitions, args.max_skills)
    # With 16 slots the library is full after the primitives: the per-composite baseline is the 64-slot run.
    base = rows[1][1] / (rows[1][2] - 16)
    for max_skills, spent, active in rows:
        made = active - 16
        per = spent / made if made else float("nan")
        logger.info(
            "composite phase, max_skills=%3d: %.2f s, %d composites, %.1f ms per composite (x%.2f vs 64 slots)",
            max_skills, spent, made, 1000 * per, per / base,
        )  # fmt: skip


if __name__ == "__main__":
    main()
