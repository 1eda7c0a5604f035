"""What TD-MPC2's dynamics predicts k = 1..5 steps ahead: rotation dynamics against the MLP, from trained runs.

Each run is a train recipe run of ``agent=tdmpc2`` (any ``agent.dynamics``), read from its
``checkpoint/`` (copied first, so a run still training is left alone). Every agent plays ``--episodes``
deterministic episodes of its task with its own planner; these episodes, never in any replay buffer, are pooled,
and every agent's model is scored on all of them, so the models meet the same windows. From each step ``t`` of
an episode, the latent ``z_t = enc(o_t)`` is rolled out by the agent's dynamics with the executed actions, and
compared k steps on:

* **latent**: ``|z_hat_{t+k} - enc(o_{t+k})|^2`` under the agent's own encoder with no gradient (TD-MPC2's
  consistency target), divided by the same error of no change, ``|z_t - enc(o_{t+k})|^2``: below 1 beats no
  change, and a collapsing latent cannot make it small;
* **reward**: the mean absolute error of the reward head read at the imagined latent with the action executed
  there, ``R(z_hat_{t+k}, a_{t+k})``, against the reward the env gave, beside the same head at the encoded true
  latent (``enc``: the head's own error, the floor) and at ``z_t`` (no change);
* **probe** (from two pooled episodes): what each latent keeps of the observation, the error of a linear read-out
  ``P(z) ~ o`` (ridge, each episode predicted from the others) over the observation's variance, and the dynamics
  in observation units, ``|P(z_hat_{t+k}) - o_{t+k}|^2`` over no change's ``|o_t - o_{t+k}|^2``: the same units
  for every agent, whatever its latent.

For a state-rotation run (``agent.dynamics=state_rotation``) the report adds the spectral norm of its generator
``A(z, a)`` at the episodes' latents and actions and the largest distance of its Taylor step from the exact
``exp(A) u``: whether the truncated series the agent plans with is the rotation it stands for.

Usage::

    python benchmarks/bench_dynamics_report.py --runs benchmarks/curves/walker-walk-1M-tdmpc2-seed1 \\
        benchmarks/curves/walker-walk-1M-tdmpc2-rotation-seed1 --out benchmarks/curves/dynamics_report
    python benchmarks/bench_dynamics_report.py --quick    # two tiny runs trained here, in a temporary folder

The report (``<out>.md``, ``<out>.json``, figure ``<out>.png``) names each checkpoint's agent step: compare runs
at equal steps.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import torch
from _machine import machine
from _quick import parse_args, quick_dir
from tensordict import TensorDict, TensorDictBase
from torchrl.modules.models.tdmpc2 import symlog_two_hot_decode

from torchrl_sileo.agents import StateRotationDynamics, TdMpc2Agent
from torchrl_sileo.agents.checkpoints import CheckpointError
from torchrl_sileo.agents.trainer import OnlineTrainer
from torchrl_sileo.envs import evaluate_returns

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
PROBE_RIDGES = (1e-5, 1e-4, 1e-3, 1e-2, 1e-1)  # the linear probe's ridge strengths, per transition


def load(run_dir: Path, episodes: int, scratch: Path) -> OnlineTrainer:
    """The run's trainer, restored from a copy of its checkpoint in ``scratch`` (the run itself is not touched)."""
    copy = Path(tempfile.mkdtemp(dir=scratch))
    for _ in range(3):  # a run still training may replace its checkpoint while it is copied
        shutil.rmtree(copy, ignore_errors=True)
        try:
            shutil.copytree(run_dir / "checkpoint", copy / "checkpoint")
            return OnlineTrainer.from_checkpoint(copy, eval_episodes=episodes, progress=False)
        except (FileNotFoundError, CheckpointError):
            continue
    raise SystemExit(f"error: could not read a complete checkpoint in {run_dir}")


def episodes_of(trainer: OnlineTrainer) -> TensorDictBase:
    """``eval_episodes`` deterministic episodes of the run's task played by its planner, ``(E, T)``."""
    torch.manual_seed(trainer.cfg.seed + 20_000)
    trainer.eval_env.set_seed(trainer.cfg.seed + 20_000)
    _, rollout = evaluate_returns(trainer.eval_env, trainer.agent.policy, trainer.cfg.task.episode_length)
    return rollout.select("observation", "action", ("next", "observation"), ("next", "reward"))


def observations(rollout: TensorDictBase) -> torch.Tensor:
    """Every observation of each episode of ``rollout``, the last next one included: ``(E, T + 1, D)``."""
    return torch.cat([rollout["observation"], rollout["next", "observation"][:, -1:]], dim=1)


@torch.no_grad()
def imagine(
    agent: TdMpc2Agent, rollout: TensorDictBase, horizon: int
) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """The encoded latents of ``rollout``, ``(E, T + 1, L)``, and the latents its dynamics imagines k = 1..horizon
    steps on from every step that leaves ``horizon`` steps, with the executed actions: k's entry is
    ``(E, T - horizon, L)``, its window ``i`` started at step ``i`` and scored against the latent at ``i + k``."""
    world_model = agent.loss.world_model
    z = world_model.encoder.module(observations(rollout))
    action = rollout["action"]
    starts = action.shape[1] - horizon  # every window holds the k imagined steps and the one scored
    imagined, chain = z[:, :starts], []
    for k in range(1, horizon + 1):
        imagined = world_model.dynamics.module(imagined, action[:, k - 1 : k - 1 + starts])
        chain.append(imagined)
    return z, chain


@torch.no_grad()
def scores(agent: TdMpc2Agent, rollout: TensorDictBase, horizon: int) -> dict[str, list[float]]:
    """Latent error over no change's and reward errors, k = 1..horizon, of a TD-MPC2 agent on ``rollout``."""
    world_model, q = agent.loss.world_model, agent.loss.q_ensemble
    support = (q.vmin, q.vmax, q.num_bins)
    head = world_model.reward_head

    def reward(latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        td = TensorDict({head.in_keys[0]: latent, head.in_keys[1]: action}, batch_size=latent.shape[:-1])
        return symlog_two_hot_decode(head(td).get(head.out_keys[0]), *support).squeeze(-1)

    z, chain = imagine(agent, rollout, horizon)
    action, target = rollout["action"], rollout["next", "reward"].squeeze(-1)
    starts = chain[0].shape[1]
    start = z[:, :starts]
    out: dict[str, list[float]] = {"latent": [], "reward": [], "reward_encoded": [], "reward_no_change": []}
    for k, imagined in enumerate(chain, start=1):
        truth = z[:, k : k + starts]
        base = (start - truth).pow(2).sum(-1).mean()
        out["latent"].append(float((imagined - truth).pow(2).sum(-1).mean() / base))
        scored, observed = action[:, k : k + starts], target[:, k : k + starts]
        for name, latent in (("reward", imagined), ("reward_encoded", truth), ("reward_no_change", start)):
            out[name].append(float((reward(latent, scored) - observed).abs().mean()))
    return out


def _ridge_fit(latent: torch.Tensor, target: torch.Tensor, ridge: float) -> torch.Tensor:
    """Ridge least squares ``target ~ [latent, 1] W`` (``min |X W - Y|^2 + ridge * N * |W|^2``), float64."""
    x = torch.cat([latent, torch.ones_like(latent[:, :1])], 1)
    gram = x.mT @ x + ridge * len(x) * torch.eye(x.shape[1], dtype=x.dtype)
    return torch.linalg.solve(gram, x.mT @ target)


def _ridge_apply(latent: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    return torch.cat([latent, torch.ones_like(latent[..., :1])], -1) @ weight


def fit_probe(latents: list[torch.Tensor], targets: list[torch.Tensor]) -> tuple[torch.Tensor, float]:
    """A linear probe from latents to observations over episodes (lists of ``(T, L)`` and ``(T, D)``, float64),
    and its ridge strength: the one of :data:`PROBE_RIDGES` that predicts each episode best from the others
    (leave one episode out), or the middle one where a single episode leaves nothing to hold out.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> latents = [torch.randn(100, 6, generator=g, dtype=torch.float64) for _ in range(3)]
        >>> weight, ridge = fit_probe(latents, [z @ torch.ones(6, 2, dtype=torch.float64) for z in latents])
        >>> ridge, round(float(_ridge_apply(torch.ones(1, 6, dtype=torch.float64), weight)[0, 0]), 3)
        (1e-05, 6.0)
    """
    ridge = PROBE_RIDGES[len(PROBE_RIDGES) // 2]
    if len(latents) > 1:

        def held_out_error(strength: float) -> float:
            total = 0.0
            for e in range(len(latents)):
                rest = [i for i in range(len(latents)) if i != e]
                weight = _ridge_fit(torch.cat([latents[i] for i in rest]), torch.cat([targets[i] for i in rest]),
                                    strength)  # fmt: skip
                total += float((_ridge_apply(latents[e], weight) - targets[e]).pow(2).sum())
            return total

        ridge = min(PROBE_RIDGES, key=held_out_error)
    return _ridge_fit(torch.cat(latents), torch.cat(targets), ridge), ridge


@torch.no_grad()
def probe(agent: TdMpc2Agent, rollout: TensorDictBase, horizon: int) -> dict[str, float | list[float]] | None:
    """What the agent's latent keeps of the observation, and its dynamics read in observation units.

    A linear probe ``P`` from the encoded latent to the observation (standardised by the pooled episodes' mean and
    std per dimension: the same units for every agent) is fitted on all episodes but one and scored on that one,
    each episode in turn (:func:`fit_probe`). ``missed``: the probe's squared error over the held-out observations'
    variance about the fitted episodes' mean (1 - R^2: what a linear read-out of the latent misses). Then for
    k = 1..horizon, over no change in the observation ``|o_t - o_{t+k}|^2``: ``imagined``, the probe read at the
    latent the dynamics imagines, ``|P(z_hat_{t+k}) - o_{t+k}|^2``; ``encoded``, the probe at the true latent
    (its floor). ``None`` for fewer than two episodes."""
    episodes = rollout.shape[0]
    if episodes < 2:
        return None
    z, chain = imagine(agent, rollout, horizon)
    observation = observations(rollout).double()
    flat = observation.flatten(0, 1)
    observation = (observation - flat.mean(0)) / flat.std(0).clamp_min(1e-6)
    z, chain = z.double(), [c.double() for c in chain]
    starts = chain[0].shape[1]
    missed = variance = 0.0
    imagined = [0.0] * horizon
    encoded = [0.0] * horizon
    no_change = [0.0] * horizon
    for e in range(episodes):
        rest = [i for i in range(episodes) if i != e]
        weight, _ = fit_probe([z[i] for i in rest], [observation[i] for i in rest])
        mean = torch.cat([observation[i] for i in rest]).mean(0)
        missed += float((_ridge_apply(z[e], weight) - observation[e]).pow(2).sum())
        variance += float((observation[e] - mean).pow(2).sum())
        for k in range(1, horizon + 1):
            truth = observation[e, k : k + starts]
            imagined[k - 1] += float((_ridge_apply(chain[k - 1][e], weight) - truth).pow(2).sum())
            encoded[k - 1] += float((_ridge_apply(z[e, k : k + starts], weight) - truth).pow(2).sum())
            no_change[k - 1] += float((observation[e, :starts] - truth).pow(2).sum())
    return {"missed": missed / variance, "imagined": [a / b for a, b in zip(imagined, no_change, strict=True)],
            "encoded": [a / b for a, b in zip(encoded, no_change, strict=True)]}  # fmt: skip


@torch.no_grad()
def taylor_check(agent: TdMpc2Agent, rollout: TensorDictBase) -> dict[str, float] | None:
    """For a :class:`~torchrl_sileo.agents.StateRotationDynamics`, the spectral norm of its generators ``A(z, a)``
    at the episodes' latents and actions (median and max) and the largest distance of its Taylor step from the
    exact ``exp(A) u``, with its number of Taylor terms; ``None`` for any other dynamics."""
    world_model = agent.loss.world_model
    dynamics = world_model.dynamics.module
    if not isinstance(dynamics, StateRotationDynamics):
        return None
    z = world_model.encoder.module(rollout["observation"]).flatten(0, -2)
    action = rollout["action"].flatten(0, -2)
    generator = dynamics.generator(z, action)
    norm = torch.linalg.matrix_norm(generator, ord=2)
    u = dynamics.sphere.embed(z)
    exact = (torch.linalg.matrix_exp(generator) @ u.unsqueeze(-1)).squeeze(-1)
    error = (dynamics.rotate(u, z, action) - exact).norm(dim=-1)
    return {"norm_median": float(norm.median()), "norm_max": float(norm.max()), "taylor_error_max": float(error.max()),
            "step_median": float((exact - u).norm(dim=-1).median()), "terms": dynamics.terms}  # fmt: skip


def markdown_table(intro: str, columns: list[str], rows: list[list[str]]) -> list[str]:
    """A Markdown table after its introducing sentence, as lines."""
    return [
        "",
        intro,
        "",
        "| " + " | ".join(columns) + " |",
        "|" + "---|" * len(columns),
        *("| " + " | ".join(row) + " |" for row in rows),
    ]


def report(runs: list[dict], args, path: Path) -> None:
    """``path`` .md (the tables), .json (the numbers) and .png (both errors against k)."""
    ks = range(1, args.horizon + 1)
    head = [f"k = {k}" for k in ks]
    lines = [
        "# TD-MPC2's dynamics k steps ahead: rotation against the MLP",
        "",
        f"Command: `python benchmarks/bench_dynamics_report.py --runs {' '.join(r['run'] for r in runs)} "
        f"--episodes {args.episodes} --horizon {args.horizon} --out {args.out_name}`.",
        "",
        f"Machine: {machine()}.",
        "",
        f"Data: {args.episodes} deterministic episode{'s' * (args.episodes > 1)} played by each agent's own planner, "
        "pooled "
        f"({sum(r['episodes'] for r in runs)} episodes, none in any replay buffer); every model scored on all of "
        "them, from every step of an episode that leaves k steps.",
    ]
    lines += markdown_table(
        "Latent MSE k steps ahead over no change's, under each agent's own encoder (below 1 beats no change):",
        ["run", "dynamics", "agent step", *head],
        [[r["run"], r["dynamics"], str(r["agent_step"]), *(f"{v:.3f}" for v in r["scores"]["latent"])]
         for r in runs],
    )  # fmt: skip
    lines += markdown_table(
        "Reward k steps ahead, mean absolute error: the reward head at the imagined latent / at the encoded true "
        "latent (the head's own error) / at the window's first latent (no change):",
        ["run", "dynamics", *head],
        [[r["run"], r["dynamics"],
          *(f"{a:.3f} / {b:.3f} / {c:.3f}"
            for a, b, c in zip(*(r["scores"][n] for n in ("reward", "reward_encoded", "reward_no_change")),
                               strict=True))]
         for r in runs],
    )  # fmt: skip
    checked = [r for r in runs if r.get("taylor")]
    if checked:
        lines += markdown_table(
            "State rotation: the spectral norm of its generator `A(z, a)` at the episodes' latents and actions, "
            f"the largest distance of its {checked[0]['taylor']['terms']}-term Taylor step from the exact "
            "`exp(A) u` on the sphere, and the median length of a step `|exp(A) u - u|`:",
            ["run", "agent step", "median", "max", "Taylor error (max)", "step (median)"],
            [[r["run"], str(r["agent_step"]), f"{t['norm_median']:.3f}", f"{t['norm_max']:.3f}",
              f"{t['taylor_error_max']:.1e}", f"{t['step_median']:.3f}"]
             for r in checked for t in [r["taylor"]]],
        )  # fmt: skip
    probed = [r for r in runs if r.get("probe")]
    if probed:
        lines += markdown_table(
            "What each latent keeps of the observation: a linear probe from the encoded latent to the observation "
            "(ridge, each episode predicted from the others; the observations standardised over the pooled "
            "episodes, the same units for every agent). `missed`: the probe's error over the observation's variance "
            "(1 - R^2). Then the probe read at the imagined latent k steps ahead, over no change in the observation "
            "`|o_t - o_{t+k}|^2`, with the probe at the true latent (its floor) after the slash:",
            ["run", "dynamics", "missed", *head],
            [[r["run"], r["dynamics"], f"{r['probe']['missed']:.3f}",
              *(f"{a:.3f} / {b:.3f}" for a, b in zip(r["probe"]["imagined"], r["probe"]["encoded"], strict=True))]
             for r in probed],
        )  # fmt: skip
    lines += ["", f"Figure: [`{path.name}.png`]({path.name}.png).", ""]
    path.with_suffix(".md").write_text("\n".join(lines))
    path.with_suffix(".json").write_text(json.dumps(runs, indent=1))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3 if probed else 2, figsize=(13.5 if probed else 9, 3.4))
    for r in runs:
        label = f"{r['dynamics']} (step {r['agent_step']})"
        axes[0].plot(ks, r["scores"]["latent"], marker="o", label=label)
        line = axes[1].plot(ks, r["scores"]["reward"], marker="o", label=label)[0]
        axes[1].plot(ks, r["scores"]["reward_no_change"], ls=":", color=line.get_color())
        if r.get("probe"):
            line = axes[2].plot(ks, r["probe"]["imagined"], marker="o", label=label)[0]
            axes[2].plot(ks, r["probe"]["encoded"], ls=":", color=line.get_color())
    axes[0].axhline(1.0, color="grey", lw=0.8, ls="--")
    axes[0].set(xlabel="steps ahead k", ylabel="latent MSE / no change", title="latent")
    axes[1].set(xlabel="steps ahead k", ylabel="reward MAE", title="reward (dotted: no change)")
    if probed:
        axes[2].axhline(1.0, color="grey", lw=0.8, ls="--")
        axes[2].set(xlabel="steps ahead k", ylabel="observation MSE / no change",
                    title="through the linear probe (dotted: true latent)")  # fmt: skip
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path.with_suffix(".png"), dpi=120)
    plt.close(fig)


def quick_runs(folder: Path) -> list[Path]:
    """Two tiny runs, MLP and state-rotation dynamics, trained here by the train recipe."""
    runs = []
    for dynamics in ("mlp", "state_rotation"):
        run = folder / f"tiny-{dynamics}"
        command = [sys.executable, str(ROOT / "recipes" / "train.py"), "budget=tiny", "progress=false",
                   "logger=csv", f"agent.dynamics={dynamics}", f"run_dir={run}", f"hydra.run.dir={run}"]  # fmt: skip
        subprocess.run(command, cwd=ROOT, check=True, capture_output=True, timeout=240)
        runs.append(run)
    return runs


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--runs", nargs="*", type=Path, default=[], help="train recipe run folders")
    parser.add_argument("--episodes", type=int, default=2, help="episodes played by each agent")
    parser.add_argument("--horizon", type=int, default=5, help="the largest k")
    parser.add_argument("--out", type=Path, default=HERE / "curves" / "dynamics_report")
    args = parse_args(parser, {"episodes": 1, "horizon": 3})
    torch.set_num_threads(1)
    # a copied checkpoint comes without the run's csv files, which the trainer would report missing: no news here
    logging.getLogger("torchrl_sileo.agents.checkpoints").setLevel(logging.ERROR)
    if args.quick:
        args.runs, args.out = quick_runs(quick_dir()), quick_dir() / "dynamics_report"
    if not args.runs:
        raise SystemExit(
            "error: name the runs to compare with --runs DIR [DIR ...] (train recipe run folders)"
        )
    args.out_name = os.path.relpath(args.out, ROOT) if not args.quick else args.out.name
    runs, rollouts = [], []
    with tempfile.TemporaryDirectory() as scratch:
        trainers = [load(run, args.episodes, Path(scratch)) for run in args.runs]
        for trainer in trainers:
            rollouts.append(episodes_of(trainer))
        pooled = torch.cat(rollouts)
        for run, trainer in zip(args.runs, trainers, strict=True):
            result = scores(trainer.agent, pooled, args.horizon)
            dynamics = trainer.cfg.agent.dynamics
            name = run.name if args.quick else os.path.relpath(run, ROOT)
            taylor = taylor_check(trainer.agent, pooled)
            probed = probe(trainer.agent, pooled, args.horizon)
            runs.append({"run": name, "dynamics": dynamics, "agent_step": trainer.step,
                         "episodes": args.episodes, "scores": result, "taylor": taylor, "probe": probed})  # fmt: skip
            latent = " ".join(f"{v:.3f}" for v in result["latent"])
            print(f"{dynamics} dynamics, agent step {trainer.step}: latent MSE / no change at k=1..{args.horizon} "
                  f"{latent}; reward error at k={args.horizon} {result['reward'][-1]:.4f} "
                  f"(encoded {result['reward_encoded'][-1]:.4f}, no change {result['reward_no_change'][-1]:.4f})")  # fmt: skip
            if probed is not None:
                imagined = " ".join(f"{v:.3f}" for v in probed["imagined"])
                print(f"{dynamics} probe: observation variance missed {probed['missed']:.3f}; imagined latent read "
                      f"as observation / no change at k=1..{args.horizon} {imagined}")  # fmt: skip
            if taylor is not None:
                print(f"{dynamics} generator norm median {taylor['norm_median']:.3f} max {taylor['norm_max']:.3f}; "
                      f"Taylor step error max {taylor['taylor_error_max']:.1e}")  # fmt: skip
            trainer.close()
    report(runs, args, args.out)
    print(f"wrote {args.out_name}.md")


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    main()
