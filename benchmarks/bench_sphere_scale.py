"""The sphere scale chosen from the training data (issue 19, item 4): held-out open-loop error against no change.

Data, per task (walker-walk d = 24, humanoid-walk d = 67, dog-run d = 223) and seed: 8 fixed random primitives (uniform in
[-1, 1]^A, seeded); 12 episodes of 250 agent steps at action repeat 2, the first 10 train and the last 2 are held
out. Two regimes: ``spread`` draws a fresh primitive every step, ``confined`` holds each one for 25 steps.

Models, each ``RotationWorldModel(d, 8, normalization="fixed")`` with the library's defaults otherwise
(``identity_prior=2``, usable from ``2 d`` transitions, an unusable skill predicts no change), its normalisation
fitted to the training observations and its rotations fitted (``fit``) on the training transitions only:

* ``defaults``: the sphere scale ``sqrt(d)``;
* ``chosen from data``: :func:`~torchrl_sileo.world_model.choose_sphere_scale` on the training transitions (its
  default grid ``sqrt(d) * {1/4, 1/2, 1, 2}`` plus 1, 3 folds by episode, 1-step validation error);
* ``best fixed in hindsight``: of the same grid, the scale with the lowest held-out 1-step error (an oracle).

Errors: open-loop MSE ``k`` = 1, 3, 5 steps ahead on the held-out episodes (windows inside one episode, with the
executed primitives), in units of the training observations' std, divided by the MSE of "no change" on the same
windows in the same run. Means over seeds, with the min-max range.

Usage::

    python benchmarks/bench_sphere_scale.py            # 3 seeds, writes benchmarks/sphere_scale.md
    python benchmarks/bench_sphere_scale.py --quick    # seconds: a tiny planted world, writes nothing
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _machine import machine  # noqa: E402
from _primitive_runs import NUM_PRIMITIVES, collect_primitive_runs  # noqa: E402
from bench_model_quality import CACHE, Normaliser, Split, library_predictor  # noqa: E402

from torchrl_sileo import RotationWorldModel  # noqa: E402
from torchrl_sileo.world_model import choose_sphere_scale, default_sphere_scales  # noqa: E402

TASKS = ("walker-walk", "humanoid-walk", "dog-run")
REGIMES = {"spread": 1, "confined": 25}  # steps each primitive is held
EPISODES, TRAIN_EPISODES, STEPS = 12, 10, 250
HORIZONS = (1, 3, 5)


def collect(task: str, hold: int, seed: int, episodes: int = EPISODES, steps: int = STEPS) -> dict:
    """Roll out the fixed random primitives, each held for ``hold`` steps (cached under ``benchmarks/.cache``)."""
    return collect_primitive_runs(
        task, hold, episodes=episodes, steps=steps, primitive_seed=seed, env_seed=seed + 100 * hold,
        schedule_seed=None, path=CACHE / f"sphere_scale_{task}_h{hold}_e{episodes}_t{steps}_s{seed}.pt",
    )  # fmt: skip


def planted(seed: int, episodes: int = 4, steps: int = 40, d: int = 5) -> dict:
    """The quick mode's data: random walks of observations under 3 small random linear flows (no simulator)."""
    g = torch.Generator().manual_seed(seed)
    flows = [torch.eye(d) + 0.05 * torch.randn(d, d, generator=g) for _ in range(3)]
    skill = torch.randint(3, (episodes, steps), generator=g)
    obs, nxt = torch.zeros(episodes, steps, d), torch.zeros(episodes, steps, d)
    for e in range(episodes):
        x = torch.randn(d, generator=g)
        for t in range(steps):
            obs[e, t], x = x, flows[skill[e, t]] @ x + 0.01 * torch.randn(d, generator=g)
            nxt[e, t] = x
    return {"obs": obs, "nxt": nxt, "skill": skill}


def splits(data: dict, train_episodes: int) -> tuple[Split, Split]:
    episodes, steps = data["skill"].shape
    episode = torch.arange(episodes)[:, None].expand(-1, steps)

    def split(sl: slice) -> Split:
        return Split(
            *(t[sl].reshape(-1, *t.shape[2:]) for t in (data["obs"], data["nxt"], data["skill"], episode))
        )

    return split(slice(0, train_episodes)), split(slice(train_episodes, None))


def fitted_model(train: Split, num_skills: int, sphere_scale: float | None = None) -> RotationWorldModel:
    """The library's defaults, normalisation fixed to the training observations, rotations fitted on them."""
    model = RotationWorldModel(
        train.obs.shape[-1], num_skills, normalization="fixed", sphere_scale=sphere_scale
    )
    model.fit_normalization(torch.cat([train.obs, train.nxt]))
    model.fit(model.transitions_batch(train.obs, train.skill, train.nxt))
    return model


def mse(predict, test: Split, norm: Normaliser, horizon: int) -> float:
    """Open-loop MSE (training-std units) ``horizon`` steps ahead on the held-out windows."""
    starts = test.windows(horizon)
    x = test.obs[starts]
    with torch.no_grad():
        for j in range(horizon):
            x = predict(x, test.skill[starts + j])
    return float((norm(x) - norm(test.nxt[starts + horizon - 1])).pow(2).mean())


def ratios(model: RotationWorldModel, test: Split, norm: Normaliser) -> list[float]:
    predict = library_predictor(model)
    return [mse(predict, test, norm, k) / mse(lambda x, _: x, test, norm, k) for k in HORIZONS]


def evaluate(data: dict, train_episodes: int, num_skills: int) -> dict:
    """Ratios to no change at each horizon of the three models; the chosen and the hindsight scales."""
    train, test = splits(data, train_episodes)
    norm = Normaliser(train.obs)
    d = train.obs.shape[-1]
    out = {"defaults": ratios(fitted_model(train, num_skills), test, norm)}
    model = fitted_model(train, num_skills)
    choice = choose_sphere_scale(model, model.transitions_batch(train.obs, train.skill, train.nxt),
                                 episode=train.episode)  # fmt: skip
    out["chosen"] = ratios(model, test, norm)
    out["chosen_scale"] = choice.sphere_scale / math.sqrt(d)
    fixed = {s: ratios(fitted_model(train, num_skills, s), test, norm) for s in default_sphere_scales(d)}
    best = min(fixed, key=lambda s: fixed[s][0])
    out["hindsight"], out["hindsight_scale"] = fixed[best], best / math.sqrt(d)
    return out


def scale_name(ratio: float, d: int) -> str:
    """A scale as a multiple of ``sqrt(d)``, or 1."""
    return "1" if abs(ratio * math.sqrt(d) - 1) < 1e-9 else f"sqrt(d)*{ratio:g}"


def table(results: dict) -> list[str]:
    lines = [
        "| task, regime | model | k = 1 | k = 3 | k = 5 | scale (per seed) |",
        "|---|---|---|---|---|---|",
    ]
    for (task, regime, d), per_seed in results.items():
        for name, key in (("defaults, sqrt(d)", "defaults"), ("**scale chosen from data**", "chosen"),
                          ("best fixed scale in hindsight (oracle)", "hindsight")):  # fmt: skip
            cells = []
            for i in range(len(HORIZONS)):
                v = [r[key][i] for r in per_seed]
                spread = f" ({min(v):.2f}-{max(v):.2f})" if len(v) > 1 else ""
                cells.append(f"{sum(v) / len(v):.2f}{spread}")
            scales = (
                ", ".join(scale_name(r[f"{key}_scale"], d) for r in per_seed)
                if key != "defaults"
                else "sqrt(d)"
            )
            lines.append(f"| {task}, {regime} | {name} | {' | '.join(cells)} | {scales} |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="seconds: a planted world, writes nothing")
    parser.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2])
    parser.add_argument("--tasks", nargs="*", choices=TASKS, default=list(TASKS))
    parser.add_argument("--out", type=Path, default=HERE / "sphere_scale.md")
    args = parser.parse_args()
    torch.set_num_threads(1)
    started = time.perf_counter()
    results: dict = {}
    if args.quick:
        results[("planted linear flows", "quick", 5)] = [evaluate(planted(0), 3, 3)]
    else:
        for task in args.tasks:
            for regime, hold in REGIMES.items():
                for seed in args.seeds:
                    tic = time.perf_counter()
                    data = collect(task, hold, seed)
                    d = data["obs"].shape[-1]
                    results.setdefault((task, regime, d), []).append(
                        evaluate(data, TRAIN_EPISODES, NUM_PRIMITIVES)
                    )
                    print(f"{task} {regime} seed {seed}: {time.perf_counter() - tic:.0f} s", flush=True)
    elapsed = time.perf_counter() - started
    lines = table(results)
    print("\n".join(lines) + f"\n\ntotal {elapsed:.0f} s")
    if args.quick:
        return
    command = "PYTHONPATH=$PWD python benchmarks/bench_sphere_scale.py " + " ".join(
        [f"--seeds {' '.join(map(str, args.seeds))}", f"--tasks {' '.join(args.tasks)}"]
    )
    header = [
        "# Sphere scale chosen from data",
        "",
        f"`{command}` ({elapsed / 60:.1f} min; {machine()}).",
        "",
        "Held-out open-loop MSE k steps ahead divided by no change's on the same windows (mean over seeds "
        f"{', '.join(map(str, args.seeds))}, min-max in parentheses); {TRAIN_EPISODES} training and "
        f"{EPISODES - TRAIN_EPISODES} held-out episodes of {STEPS} agent steps, 8 fixed random primitives. See the "
        "script's docstring for the models. Where every scale ties (no primitive usable: on dog-run spread each "
        "has about 310 training transitions, below the usability rule's 2d = 446) the oracle lists the grid's "
        "first scale, 1, and the chooser keeps sqrt(d).",
        "",
    ]
    args.out.write_text("\n".join(header + lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
