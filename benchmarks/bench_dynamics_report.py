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
  latent (``enc``: the head's own error, the floor) and at ``z_t`` (no change).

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
from _quick import parse_args, quick_dir
from bench_model_quality import machine
from tensordict import TensorDict, TensorDictBase
from torchrl.modules.models.tdmpc2 import symlog_two_hot_decode

from torchrl_sileo.agents import StateRotationDynamics, TdMpc2Agent
from torchrl_sileo.agents.checkpoints import CheckpointError
from torchrl_sileo.agents.trainer import OnlineTrainer
from torchrl_sileo.envs import evaluate_returns

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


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


@torch.no_grad()
def scores(agent: TdMpc2Agent, rollout: TensorDictBase, horizon: int) -> dict[str, list[float]]:
    """Latent error over no change's and reward errors, k = 1..horizon, of a TD-MPC2 agent on ``rollout``."""
    world_model, q = agent.loss.world_model, agent.loss.q_ensemble
    support = (q.vmin, q.vmax, q.num_bins)
    head = world_model.reward_head

    def reward(latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        td = TensorDict({head.in_keys[0]: latent, head.in_keys[1]: action}, batch_size=latent.shape[:-1])
        return symlog_two_hot_decode(head(td).get(head.out_keys[0]), *support).squeeze(-1)

    observation = torch.cat([rollout["observation"], rollout["next", "observation"][:, -1:]], dim=1)
    z = world_model.encoder.module(observation)  # (E, T + 1, L)
    action, target = rollout["action"], rollout["next", "reward"].squeeze(-1)
    steps = action.shape[1]
    starts = steps - horizon  # every window holds the k imagined steps and the one scored
    start = z[:, :starts]
    imagined = start
    out: dict[str, list[float]] = {"latent": [], "reward": [], "reward_encoded": [], "reward_no_change": []}
    for k in range(1, horizon + 1):
        imagined = world_model.dynamics.module(imagined, action[:, k - 1 : k - 1 + starts])
        truth = z[:, k : k + starts]
        base = (start - truth).pow(2).sum(-1).mean()
        out["latent"].append(float((imagined - truth).pow(2).sum(-1).mean() / base))
        scored, observed = action[:, k : k + starts], target[:, k : k + starts]
        for name, latent in (("reward", imagined), ("reward_encoded", truth), ("reward_no_change", start)):
            out[name].append(float((reward(latent, scored) - observed).abs().mean()))
    return out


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


def report(runs: list[dict], args, path: Path) -> None:
    """``path`` .md (the tables), .json (the numbers) and .png (both errors against k)."""
    ks = range(1, args.horizon + 1)
    head = " | ".join(f"k = {k}" for k in ks)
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
        "",
        "Latent MSE k steps ahead over no change's, under each agent's own encoder (below 1 beats no change):",
        "",
        f"| run | dynamics | agent step | {head} |",
        "|---|---|---|" + "---|" * len(ks),
    ]
    for r in runs:
        lines.append(
            f"| {r['run']} | {r['dynamics']} | {r['agent_step']} | "
            + " | ".join(f"{v:.3f}" for v in r["scores"]["latent"])
            + " |"
        )
    lines += [
        "",
        "Reward k steps ahead, mean absolute error: the reward head at the imagined latent / at the encoded true "
        "latent (the head's own error) / at the window's first latent (no change):",
        "",
        f"| run | dynamics | {head} |",
        "|---|---|" + "---|" * len(ks),
    ]
    for r in runs:
        cells = [
            f"{a:.3f} / {b:.3f} / {c:.3f}"
            for a, b, c in zip(*(r["scores"][n] for n in ("reward", "reward_encoded", "reward_no_change")),
                               strict=True)
        ]  # fmt: skip
        lines.append(f"| {r['run']} | {r['dynamics']} | " + " | ".join(cells) + " |")
    checked = [r for r in runs if r.get("taylor")]
    if checked:
        lines += [
            "",
            "State rotation: the spectral norm of its generator `A(z, a)` at the episodes' latents and actions, "
            f"the largest distance of its {checked[0]['taylor']['terms']}-term Taylor step from the exact "
            "`exp(A) u` on the sphere, and the median length of a step `|exp(A) u - u|`:",
            "",
            "| run | agent step | median | max | Taylor error (max) | step (median) |",
            "|---|---|---|---|---|---|",
        ]
        for r in checked:
            t = r["taylor"]
            lines.append(f"| {r['run']} | {r['agent_step']} | {t['norm_median']:.3f} | {t['norm_max']:.3f} | "
                         f"{t['taylor_error_max']:.1e} | {t['step_median']:.3f} |")  # fmt: skip
    lines += ["", f"Figure: [`{path.name}.png`]({path.name}.png).", ""]
    path.with_suffix(".md").write_text("\n".join(lines))
    path.with_suffix(".json").write_text(json.dumps(runs, indent=1))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for r in runs:
        label = f"{r['dynamics']} (step {r['agent_step']})"
        axes[0].plot(ks, r["scores"]["latent"], marker="o", label=label)
        line = axes[1].plot(ks, r["scores"]["reward"], marker="o", label=label)[0]
        axes[1].plot(ks, r["scores"]["reward_no_change"], ls=":", color=line.get_color())
    axes[0].axhline(1.0, color="grey", lw=0.8, ls="--")
    axes[0].set(xlabel="steps ahead k", ylabel="latent MSE / no change", title="latent")
    axes[1].set(xlabel="steps ahead k", ylabel="reward MAE", title="reward (dotted: no change)")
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
            runs.append({"run": name, "dynamics": dynamics, "agent_step": trainer.step,
                         "episodes": args.episodes, "scores": result, "taylor": taylor})  # fmt: skip
            latent = " ".join(f"{v:.3f}" for v in result["latent"])
            print(f"{dynamics} dynamics, agent step {trainer.step}: latent MSE / no change at k=1..{args.horizon} "
                  f"{latent}; reward error at k={args.horizon} {result['reward'][-1]:.4f} "
                  f"(encoded {result['reward_encoded'][-1]:.4f}, no change {result['reward_no_change'][-1]:.4f})")  # fmt: skip
            if taylor is not None:
                print(f"{dynamics} generator norm median {taylor['norm_median']:.3f} max {taylor['norm_max']:.3f}; "
                      f"Taylor step error max {taylor['taylor_error_max']:.1e}")  # fmt: skip
            trainer.close()
    report(runs, args, args.out)
    print(f"wrote {args.out_name}.md")


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    main()
