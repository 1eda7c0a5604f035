"""How prediction and planning cost grow with the observation size d and the number of skills K.

1. ``predict``: :meth:`RotationWorldModel.predict` of 512 samples (skills uniform at random) for d = 24, 67,
   223 and K = 16, 64, 256, by each product (``sparse`` CSR, ``padded``: one batched product over padded skill
   buckets, ``buckets``: one GEMM per skill, ``dense``: one GEMM against every skill) and by the ``auto`` choice, beside two measured floors: ``gemm``, one GEMM of the
   same multiply-adds (N x n by n x n: every sample with the same skill, the arithmetic at the GEMM rate), and
   ``stream``, reading the K rotations once (``K n^2`` floats: what a prediction must load when the rotations
   are not in cache), and the TD-MPC2 5M latent dynamics MLP on the same batch.
2. ``plan``: one :class:`~torchrl_sileo.DiscreteMPPIPlanner` call (horizon 3, 512 samples, 64 elites, 6
   iterations, the TD-MPC2 5M heads with zero-initialised last layers, as torchrl builds them, 1 env) against
   torchrl's ``TdMpc2Planner`` on the same heads, for d = 24, 67, 223 at K = 64 and K = 16, 64, 256 at d = 24.

Timings: best of ``--repeats``, all candidates of a configuration alternating, one intra-op thread. Writes the
table to stdout (markdown) and the plot to ``benchmarks/scaling.png``.

Usage::

    python benchmarks/bench_scaling.py
    python benchmarks/bench_scaling.py --only predict --repeats 15
    python benchmarks/bench_scaling.py --quick    # d = 24, K = 16, 64, one repeat; its plot in a temporary folder
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

import torch
from _machine import hardware
from _quick import parse_args, quick_dir
from bench_planner import random_skills
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import TdMpc2Planner
from torchrl.trainers.algorithms.configs.modules import (
    _make_tdmpc2_policy_prior,
    _make_tdmpc2_q_ensemble,
    _make_tdmpc2_world_model,
)

from torchrl_sileo import DiscreteMPPIPlanner, RotationWorldModel, SkillReward, SkillValue
from torchrl_sileo.geometry import random_rotation

DIMS = {24: 6, 67: 21, 223: 38}  # observation size: action size (walker, humanoid, dog)
SKILLS = (16, 64, 256)
PATHS = ("sparse", "padded", "buckets", "dense", "auto")
BATCH = 512


def _interleaved(fns: dict[str, Callable[[], object]], repeats: int, calls: int) -> dict[str, float]:
    """Best-of-``repeats`` seconds per call of each function, all of them alternating in every repeat."""
    best = {name: float("inf") for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            for _ in range(calls):
                fn()
            best[name] = min(best[name], (time.perf_counter() - start) / calls)
    return best


def _model(dim: int, num_skills: int, g: torch.Generator) -> RotationWorldModel:
    model = RotationWorldModel(dim, max_skills=num_skills, validate_inputs=False)
    model.fit_normalization(torch.randn(1024, dim, generator=g) * 5)
    for index in range(num_skills):
        model.set_rotation(index, random_rotation(dim + 1, generator=g))
    return model


def bench_predict(repeats: int, dims: dict[int, int], skills: tuple[int, ...]) -> list[dict]:
    g = torch.Generator().manual_seed(0)
    rows = []
    for dim, action_dim in dims.items():
        mlp = _make_tdmpc2_world_model(
            observation_dim=dim, action_dim=action_dim, latent_dim=512, mlp_dim=512
        ).dynamics.eval()
        mlp_td = TensorDict(
            {"latent": torch.randn(BATCH, 512), "action": torch.rand(BATCH, action_dim) * 2 - 1}, [BATCH]
        )
        for num_skills in skills:
            model = _model(dim, num_skills, g)
            x = torch.randn(BATCH, dim, generator=g) * 5
            skill = torch.randint(num_skills, (BATCH,), generator=g)
            n = dim + 1
            transposed = model._composites.transposed(model.skill_rotations(), "skill")
            y = torch.randn(BATCH, n, generator=g)

            def path_fn(path: str) -> Callable[[], object]:
                def run() -> None:
                    model.prediction_path = path  # noqa: B023 (called inside the loop)
                    model.predict(x, skill)  # noqa: B023 (called inside the loop)

                return run

            fns = {path: path_fn(path) for path in PATHS}
            if num_skills * n > 64 * 1024:  # the dense product is hopeless there: N K n^2 multiply-adds
                fns.pop("dense")
            fns["gemm"] = lambda y=y, t=transposed: y @ t[0]
            fns["stream"] = lambda t=transposed: t.sum()
            with torch.no_grad():
                fns["mlp"] = lambda: mlp(mlp_td)  # noqa: B023 (called inside the loop)
                times = _interleaved(fns, repeats, calls=5)
            model.prediction_path = "auto"
            times["auto_path"] = model.rotation_path(BATCH, num_skills)
            rows.append({"d": dim, "K": num_skills, **times})
            print(_predict_line(rows[-1]), flush=True)
    return rows


def _predict_line(row: dict) -> str:
    us = {k: v * 1e6 for k, v in row.items() if isinstance(v, float)}
    dense = f"{us['dense']:9.0f}" if "dense" in us else "        -"
    return (
        f"| {row['d']:3d} | {row['K']:3d} | {us['sparse']:7.0f} | {us['padded']:7.0f} | {us['buckets']:7.0f} | {dense} | "
        f"{us['auto']:7.0f} ({row['auto_path']}) | {us['gemm']:5.0f} | {us['stream']:6.0f} | {us['mlp']:6.0f} | "
        f"{us['mlp'] / us['auto']:5.1f}x |"
    )


def _planners(dim: int, action_dim: int, num_skills: int, g: torch.Generator):
    world_model = _make_tdmpc2_world_model(
        observation_dim=dim, action_dim=action_dim, latent_dim=512, mlp_dim=512
    )
    q_ensemble = _make_tdmpc2_q_ensemble(latent_dim=512, action_dim=action_dim)
    prior = _make_tdmpc2_policy_prior(latent_dim=512, action_dim=action_dim)
    tdmpc2 = TdMpc2Planner(world_model, prior, q_ensemble, horizon=3, num_samples=512, num_elites=64,
                           num_pi_trajs=0, iterations=6 - 2 * int(action_dim >= 20), temperature=0.5,
                           action_dim=action_dim)  # fmt: skip
    rotations, library = random_skills(dim, action_dim, num_skills, g)
    ours = DiscreteMPPIPlanner(rotations, SkillReward(world_model, library, q_ensemble),
                               SkillValue(world_model, prior, q_ensemble), horizon=3, num_samples=512,
                               num_elites=64, iterations=6, temperature=0.5)  # fmt: skip
    return ours, tdmpc2


def bench_plan(repeats: int, dims: dict[int, int], skills: tuple[int, ...]) -> list[dict]:
    g = torch.Generator().manual_seed(1)
    configs = [(dim, 64) for dim in dims] + [(24, k) for k in skills if k != 64]
    rows = []
    for dim, num_skills in configs:
        ours, tdmpc2 = _planners(dim, DIMS[dim], num_skills, g)
        td = TensorDict({"observation": torch.randn(1, dim, generator=g),
                         "is_init": torch.ones(1, 1, dtype=torch.bool)}, [1])  # fmt: skip
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            times = _interleaved(
                {"ours": lambda o=ours, t=td: o(t.clone()), "tdmpc2": lambda p=tdmpc2, t=td: p(t.clone())},
                repeats,
                calls=1,
            )
        rows.append({"d": dim, "K": num_skills, **times})
        print(f"| {dim:3d} | {num_skills:3d} | {times['ours'] * 1e3:7.1f} | {times['tdmpc2'] * 1e3:7.1f} | "
              f"{times['tdmpc2'] / times['ours']:5.2f}x |", flush=True)  # fmt: skip
    return rows


def plot(
    predict: list[dict], plan: list[dict], out: Path, dims: dict[int, int], skills: tuple[int, ...]
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    ax = axes[0]
    for num_skills, style in zip(skills, ("o-", "s-", "^-"), strict=False):
        rows = [r for r in predict if r["K"] == num_skills]
        ax.plot([r["d"] for r in rows], [r["auto"] * 1e3 for r in rows], style, label=f"auto, K={num_skills}")
    rows = [r for r in predict if r["K"] == 64]
    for key, style, label in (("sparse", "--", "sparse, K=64"), ("padded", "-.", "padded, K=64"),
                              ("buckets", ":", "buckets, K=64"),
                              ("gemm", "k-.", "one GEMM (floor)"), ("mlp", "r-", "TD-MPC2 5M MLP")):  # fmt: skip
        ax.plot([r["d"] for r in rows], [r[key] * 1e3 for r in rows], style, label=label)
    ax.set(xscale="log", yscale="log", xlabel="observation size d", ylabel="ms per prediction of 512",
           title="prediction vs d")  # fmt: skip
    ax.legend(fontsize=7)
    ax = axes[1]
    for dim, style in zip(dims, ("o-", "s-", "^-"), strict=False):
        rows = [r for r in predict if r["d"] == dim]
        ax.plot([r["K"] for r in rows], [r["auto"] * 1e3 for r in rows], style, label=f"auto, d={dim}")
        ax.plot([r["K"] for r in rows], [r["stream"] * 1e3 for r in rows], style[0] + ":", alpha=0.6,
                label=f"stream K rotations, d={dim}")  # fmt: skip
    ax.set(xscale="log", yscale="log", xlabel="skills K", ylabel="ms", title="prediction vs K (512 samples)")
    ax.legend(fontsize=7)
    ax = axes[2]
    if plan:
        by_d = [r for r in plan if r["K"] == 64]
        by_k = [r for r in plan if r["d"] == 24]
        ax.plot([r["d"] for r in by_d], [r["ours"] for r in by_d], "o-", label="DiscreteMPPI vs d (K=64)")
        ax.plot([r["d"] for r in by_d], [r["tdmpc2"] for r in by_d], "r--", label="TdMpc2Planner vs d")
        ax.plot([r["K"] for r in by_k], [r["ours"] for r in by_k], "s-", label="DiscreteMPPI vs K (d=24)")
        ax.plot([r["K"] for r in by_k], [r["tdmpc2"] for r in by_k], "m:", label="TdMpc2Planner vs K")
    ax.set(xscale="log", xlabel="d or K", ylabel="s per plan (1 env)", title="planning")
    ax.legend(fontsize=7)
    fig.suptitle(hardware())
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--only", nargs="*", choices=["predict", "plan"], default=["predict", "plan"])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--plan-repeats", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None, help="the plot (default: benchmarks/scaling.png)")
    parser.add_argument("--dims", type=int, nargs="+", choices=list(DIMS), default=list(DIMS))
    parser.add_argument("--skills", type=int, nargs="+", default=list(SKILLS))
    args = parse_args(parser, {"dims": [24], "skills": [16, 64], "repeats": 1, "plan_repeats": 1})
    out = args.out or (quick_dir() if args.quick else Path(__file__).parent) / "scaling.png"
    dims, skills = {d: DIMS[d] for d in args.dims}, tuple(args.skills)
    torch.set_num_threads(1)
    print(hardware())
    predict, plan = [], []
    if "predict" in args.only:
        print("\n| d | K | sparse us | padded us | buckets us | dense us | auto us (path) | one GEMM us | "
              "stream K R us | MLP us | MLP / auto |\n|---|---|---|---|---|---|---|---|---|---|---|")  # fmt: skip
        predict = bench_predict(args.repeats, dims, skills)
    if "plan" in args.only:
        print("\n| d | K | DiscreteMPPI ms | TdMpc2Planner ms | speed-up |\n|---|---|---|---|---|")
        plan = bench_plan(args.plan_repeats, dims, skills)
    if predict:
        plot(predict, plan, out, dims, skills)
        print(f"\nplot: {out}")


if __name__ == "__main__":
    main()
