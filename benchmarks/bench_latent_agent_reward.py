"""What bounds the reward error of the SILEO agent's rotations on TD-MPC2's latent: an offline comparison.

On the checkpoints of train-recipe runs with ``agent.dynamics_space=latent``, under each run's final encoder
(frozen), on the held-out windows that ``SileoAgent.metrics`` scores (executed skill-phase steps of the
held-out episodes), the reward ``k = 1, 2, 3`` steps ahead through TD-MPC2's reward head, scored against the
reward the env gave, for latents predicted from the window's first observation by:

* the observed state itself, encoded (what a perfect prediction of the state scores; the column
  ``skills/reward_error_{k}_step_observed`` of the agent's ``skills.csv``);
* the agent's rotations, as trained;
* rotations solved afresh per skill (Wahba with the agent's identity prior, in the agent's shared subspace when
  it has one) from the run's executed skill-phase transitions, not held out; with ``--fresh-subspaces r ...``, in
  a shared subspace of each size ``r`` fitted to the same transitions (0: the whole sphere) instead;
* a per-skill affine map of the latent, ``z' = z + W_k [z, 1]``, ridge least squares on the same transitions,
  put back onto SimNorm's simplices (each group clamped at 0 and renormalised); and the same map without its
  bias, a linear map as a rotation is;
* with ``--learned-steps N``, rotations over a learned sphere of the latent: ``LearnedSphereEmbedding`` of the
  latent onto S^63 (2x512 and a linear path) with ``GeneratorRotations``, trained for ``N`` steps on slices of 5
  of the same transitions in the regularised setting of ``bench_latent_model.py`` (re-encoded chain, cosine
  learning rate, input noise 0.2, consistency weighted 0.1), chained step by step and put back onto SimNorm;
* with ``--reward-steps N`` (default 500), the agent's rotations tuned on the reward by
  :class:`~torchrl_sileo.agents.RewardTuning` (what ``agent.skills.reward_tune_steps=N`` runs after each
  pruning): each skill's rotation turned further in the agent's subspace, ``Q_k exp(G_k)``, the ``G_k`` trained
  for ``N`` Adam steps on windows of 3 of the same transitions by the rho^t-weighted squared error of the reward
  through TD-MPC2's frozen reward head (as TD-MPC2 trains its own dynamics) plus 0.1 of the sphere's
  consistency, each ``G_k`` held near 0 by a squared penalty (agents whose rotations share a subspace; the row
  is left out for the others);
* TD-MPC2's own dynamics MLP with the executed actions (the goal's reference), and no change.

Run ``SileoAgent(holdout_world_model=True)`` agents (``agent.skills.holdout_world_model=true``) to score TD-MPC2's
MLP and reward head out of sample on the held-out episodes too; by default TD-MPC2 trains on them.

With ``--test-run-dirs``, one per run, each run is scored on the held-out episodes of the other run instead of its
own (its encoder, heads and models; the windows' skills are the test episodes' actions labelled by the run's own
primitives, where they equal one of them): a test set that every agent compared on it shares and none has
chosen. A run whose reward tuning changes which episodes it plays is then scored on the episodes of its untuned
twin, which neither its rotations nor its TD-MPC2 trained on. ``--merge REPORT.json ...`` writes one report of
several such runs of the script (each run and test episodes a column, the mean over all of them), without
scoring anything again.

Each row reports the mean absolute reward error over the MLP's (the goal: at most 1.25) and the mean L2 error of
the latent over no change's. A model that predicts the latent as well as the MLP but scores a worse reward says
that the reward head reads its own dynamics' latents.

Usage::

    python benchmarks/bench_latent_agent_reward.py --run-dirs <latent agent run dirs ...>
    python benchmarks/bench_latent_agent_reward.py --quick   # trains a tiny latent run in a temporary folder
"""

from __future__ import annotations

import argparse
import copy
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _quick import parse_args, quick_dir  # noqa: E402
from bench_latent_agent_model import (  # noqa: E402
    QUICK_RUN,
    Data,
    buffer_data,
    load_trainer,
    rotation_advance,
    wahba,
    window_starts,
)
from tensordict import TensorDict  # noqa: E402

from torchrl_sileo import RotationWorldModel, SimplexSphere  # noqa: E402
from torchrl_sileo.agents import RewardTuning  # noqa: E402
from torchrl_sileo.latent import (  # noqa: E402
    GeneratorRotations,
    LatentModelTrainer,
    LatentRotationLoss,
    LearnedSphereEmbedding,
)

KS = (1, 2, 3)
# the learned sphere's slices, sphere, encoder and decoder width, and batch (as in bench_latent_model.py)
HORIZON, SPHERE_DIM, HIDDEN, BATCH = 5, 64, 512, 256
TUNED = "the agent's rotations tuned on the reward through TD-MPC2's head"
DEFAULT_OUT = ROOT / "benchmarks" / "latent_agent" / "reward_limit.md"
OBSERVED, MLP, NO_CHANGE = "observed state, encoded", "TD-MPC2's dynamics MLP, executed actions", "no change"


def per_skill_maps(d: Data, fit: torch.Tensor, labels: torch.Tensor, ridge: float, bias: bool) -> dict:
    """Per skill, ``W_k`` of ``z' - z = W_k [z, 1]`` (or ``W_k z`` without ``bias``) by ridge least squares."""
    maps = {}
    for k in labels[fit].unique().tolist():
        sel = fit & (labels == k)
        x = d.z[sel].double()
        if bias:
            x = torch.cat([x, torch.ones_like(x[:, :1])], 1)
        gram = x.T @ x + ridge * torch.eye(x.shape[1], dtype=x.dtype)
        maps[k] = torch.linalg.solve(gram, x.T @ (d.z_next[sel] - d.z[sel]).double()).float()
    return maps


def onto_simnorm(sphere: SimplexSphere, z: torch.Tensor) -> torch.Tensor:
    """``z`` back onto SimNorm's simplices through ``sphere``'s own maps: each group clamped at 0 and
    renormalised."""
    return sphere.unembed(sphere.embed(z))


def map_advance(maps: dict, labels: torch.Tensor, sphere: SimplexSphere, bias: bool):
    def advance(z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        out = z.clone()
        x = torch.cat([z, torch.ones_like(z[:, :1])], 1) if bias else z
        for k, w in maps.items():
            sel = labels[t] == k
            out[sel] = z[sel] + x[sel] @ w
        return onto_simnorm(sphere, out)

    return advance


def learned_sphere(d: Data, fit: torch.Tensor, labels: torch.Tensor, slots: int, steps: int, hidden: int):
    """Rotations over a learned sphere of the latent, trained on the ``fit`` transitions' slices of
    :data:`HORIZON` steps in one episode (the regularised setting); returns the model and its seconds."""
    with torch.random.fork_rng():
        torch.manual_seed(0)
        n = d.z.shape[1]
        model = RotationWorldModel(
            n, slots, embedding=LearnedSphereEmbedding(n, SPHERE_DIM, hidden=hidden, linear_path=True),
            primitives=GeneratorRotations(slots, SPHERE_DIM), min_transitions=0,
        )  # fmt: skip
        model.embedding.fit(torch.cat([d.z[~d.held_out], d.z_next[~d.held_out]]))
        starts = window_starts(fit, d.done, HORIZON)
        if not starts.numel():
            raise SystemExit(
                f"no {HORIZON} consecutive executed skill-phase steps to train the learned sphere on"
            )
        index = starts[:, None] + torch.arange(HORIZON)
        data = TensorDict(
            {"observation": d.z[index], "skill": labels[index], ("next", "observation"): d.z_next[index]},
            batch_size=index.shape,
        )
        loss = LatentRotationLoss(model, reencode=True, input_noise=0.2, consistency_coef=0.1)
        g = torch.Generator().manual_seed(0)
        tic = time.perf_counter()
        LatentModelTrainer(loss, lr_schedule="cosine").train(
            lambda: data[torch.randint(len(data), (BATCH,), generator=g)], steps
        )
    return model, time.perf_counter() - tic


def reward_tuned(agent, d: Data, fit: torch.Tensor, labels: torch.Tensor, steps: int):
    """A copy of the agent's rotations tuned on the reward (``RewardTuning``, as ``agent.skills.reward_tune_steps``
    does after each pruning) on the ``fit`` transitions; returns the copy and its seconds."""
    dynamics = copy.deepcopy(agent.dynamics)
    tic = time.perf_counter()
    windows = RewardTuning(steps, rho=agent.tdmpc2.loss.rho)(
        dynamics, agent.skill_reward.reward, d.z, d.action, d.reward, labels, fit, d.done, next_latent=d.z_next,
        generator=torch.Generator().manual_seed(0),
    )  # fmt: skip
    if not windows:
        raise SystemExit("no 4 consecutive executed skill-phase steps to tune the rotations on")
    return dynamics, time.perf_counter() - tic


def other_windows(agent, test_dir: Path, scratch: Path, d: Data) -> tuple[Data, torch.Tensor, torch.Tensor]:
    """The held-out episodes of the run ``test_dir`` as ``agent`` sees them: their latents under its encoder, their
    skill-phase actions labelled by its own primitives, and the steps it may be scored on (held out in that run,
    executing one of its primitives exactly); ``d`` is ``agent``'s own data. A test step that ``agent`` trained on
    (the same observation at the same place of a buffer in which it is not held out) is refused."""
    test = load_trainer(test_dir / "checkpoint", scratch)
    e = buffer_data(test, agent)
    test.close()
    n = min(len(e.observation), len(d.observation))
    seen = e.held_out[:n] & ~d.held_out[:n] & (e.observation[:n] == d.observation[:n]).all(-1)
    if bool(seen.any()):
        raise SystemExit(
            f"{int(seen.sum())} held-out steps of the test run are training steps of the scored run: pick a test run"
            " whose held-out episodes the scored run did not train on"
        )
    e_labels, exact = agent.library.executed_primitive(e.action, 1e-5)
    return e, e_labels, e.skill_phase & e.held_out & exact


@torch.no_grad()
def score(
    run_dir: Path,
    scratch: Path,
    ridge: float,
    learned_steps: int = 0,
    hidden: int = HIDDEN,
    reward_steps: int = 0,
    fresh_subspaces: list[int] | None = None,
    test_dir: Path | None = None,
) -> dict:
    """Every row's reward error and latent error on one run's held-out windows, ``k`` in :data:`KS` (those of the
    run ``test_dir`` instead, when given)."""
    trainer = load_trainer(run_dir / "checkpoint", scratch)
    agent = trainer.agent
    if agent.dynamics_space != "latent":
        raise SystemExit(f"{run_dir} is not a run of agent.dynamics_space=latent")
    d = buffer_data(trainer)
    skill_phase = d.skill_phase
    fit, labels = skill_phase & ~d.held_out, d.primitive.clamp_min(0)
    dyn = agent.dynamics
    sphere = SimplexSphere(dyn.observation_dim, agent.simnorm_dim)  # TD-MPC2's latent as a sphere
    if not agent.learns_by_gradient:
        dyn.solve()
    fitted = torch.zeros(agent.library.max_skills, dtype=torch.bool)
    fitted[labels[fit].unique()] = True
    e, e_labels, valid = d, labels, skill_phase & d.held_out & dyn.usable_mask[labels] & fitted[labels]
    if test_dir is not None:
        e, e_labels, valid = other_windows(agent, test_dir, scratch, d)
        valid &= dyn.usable_mask[e_labels] & fitted[e_labels]
    subspace = getattr(dyn.primitives, "subspace_dim", None)
    fresh = {
        r or None: wahba(agent, d, fit, labels, dyn.primitives.identity_prior, subspace_dim=r or None)
        for r in ([subspace or 0] if fresh_subspaces is None else fresh_subspaces)
    }
    mlp = agent.tdmpc2.loss.world_model.dynamics.module
    out: dict = {"run": run_dir.name, "step": trainer.step, "fit_transitions": int(fit.sum()), "rows": {}}
    if test_dir is not None:
        out["test_run"] = test_dir.name
    learned = {}
    if learned_steps:
        with torch.enable_grad():
            model, out["learned_s"] = learned_sphere(
                d, fit, labels, agent.library.max_skills, learned_steps, hidden
            )
        learned[f"rotations over a learned sphere of the latent ({learned_steps} steps), onto SimNorm"] = (
            lambda z, t: onto_simnorm(sphere, model.predict(z, e_labels[t]))
        )
    tuned = {}
    if reward_steps and subspace is None:
        print(f"{run_dir.name}: its rotations share no subspace, so the reward-tuned row is left out")
    elif reward_steps:
        tuned_dynamics, out["reward_tuned_s"] = reward_tuned(
            agent, d, fit & dyn.usable_mask[labels], labels, reward_steps
        )
        tuned[f"{TUNED} ({reward_steps} steps)"] = lambda z, t: tuned_dynamics.predict(z, e_labels[t])
    advances = {
        "the agent's rotations": lambda z, t: dyn.predict(z, e_labels[t]),
        **tuned,
        **{
            f"rotations solved afresh per skill (Wahba{f', subspace of {r}' if r else ''})":
                rotation_advance(model, e_labels)
            for r, model in fresh.items()
        },
        f"affine map per skill (ridge {ridge:g}), onto SimNorm":
            map_advance(per_skill_maps(d, fit, labels, ridge, True), e_labels, sphere, True),
        f"linear map per skill, no bias (ridge {ridge:g}), onto SimNorm":
            map_advance(per_skill_maps(d, fit, labels, ridge, False), e_labels, sphere, False),
        **learned,
        MLP: lambda z, t: mlp(z, e.action[t]),
        NO_CHANGE: lambda z, t: z,
    }  # fmt: skip
    head = agent.skill_reward.reward
    for k in KS:
        starts = window_starts(valid, e.done, k + 1)  # k imagined steps and the scored one, in one episode
        out.setdefault("windows", []).append(int(starts.numel()))
        action, target = e.action[starts + k], e.reward[starts + k].reshape(-1, 1)
        still = (e.z[starts] - e.z[starts + k]).norm(dim=-1).mean()
        latents = {OBSERVED: e.z[starts + k]}
        for name, advance in advances.items():
            z = e.z[starts]
            for j in range(k):
                z = advance(z, starts + j)
            latents[name] = z
        for name, z in latents.items():
            row = out["rows"].setdefault(name, {"reward": [], "latent": []})
            row["reward"].append(float((head(z, action) - target).abs().mean()))
            row["latent"].append(float((z - e.z[starts + k]).norm(dim=-1).mean() / still))
    trainer.close()
    return out


def _shown(path: Path) -> str:
    """``path`` as a command given from the repository root would name it."""
    path = path.resolve()
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def _column(result: dict) -> str:
    return result["run"] + (f" on {result['test_run']}'s episodes" if "test_run" in result else "")


def report(results: list[dict], commands: list[str], path: Path) -> None:
    names = [name for name in results[0]["rows"] if all(name in r["rows"] for r in results)]
    ks = " / ".join(str(k) for k in KS)
    lines = [
        "# What bounds the latent agent's reward error", "",
        "Command: " + "; ".join(f"`{c}`" for c in commands), "",
        f"Runs: {', '.join(_column(r) for r in results)} (agent step {', '.join(str(r['step']) for r in results)}; "
        f"{', '.join(str(r['fit_transitions']) for r in results)} executed skill-phase training transitions; "
        f"held-out windows at k = 1: {', '.join(str(r['windows'][0]) for r in results)}).", "",
        f"Reward error k = {ks} steps ahead through TD-MPC2's reward head, over that of TD-MPC2's MLP on the same "
        "windows (the goal: at most 1.25), per run, then the mean over runs and the runs within 1.25x at every k; "
        "and the latent's mean L2 error over no change's, mean over runs:", "",
        "| model | " + " | ".join(_column(r) for r in results) + " | mean | within 1.25x | latent / no change |",
        "|---|" + "---|" * (len(results) + 3),
    ]  # fmt: skip
    for name in names:
        ratios = [[row / ref for row, ref in zip(r["rows"][name]["reward"], r["rows"][MLP]["reward"], strict=True)]
                  for r in results]  # fmt: skip
        mean = [sum(col) / len(col) for col in zip(*ratios, strict=True)]
        latent = [
            sum(col) / len(col) for col in zip(*(r["rows"][name]["latent"] for r in results), strict=True)
        ]
        cells = [" / ".join(f"{v:.2f}" for v in ratio) for ratio in ratios]
        within = sum(all(v <= 1.25 for v in ratio) for ratio in ratios)
        lines.append(f"| {name} | " + " | ".join(cells) + " | " + " / ".join(f"{v:.2f}" for v in mean)
                     + f" | {within} of {len(ratios)} | "
                     + ("—" if name == OBSERVED else " / ".join(f"{v:.2f}" for v in latent)) + " |")  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--run-dirs", type=Path, nargs="*", default=[], help="runs of agent.dynamics_space=latent"
    )
    parser.add_argument("--ridge", type=float, default=1.0, help="ridge of the per-skill maps")
    parser.add_argument(
        "--learned-steps", type=int, default=0, help="train the learned sphere row (0: left out)"
    )
    parser.add_argument(
        "--hidden", type=int, default=HIDDEN, help="the learned sphere's encoder and decoder width"
    )
    parser.add_argument(
        "--reward-steps", type=int, default=500, help="tune the agent's rotations on the reward (0: left out)"
    )
    parser.add_argument(
        "--fresh-subspaces", type=int, nargs="*", default=None,
        help="sizes of the shared subspace of the rotations solved afresh (0: the whole sphere; default: the agent's)",
    )  # fmt: skip
    parser.add_argument(
        "--test-run-dirs", type=Path, nargs="*", default=None,
        help="score each run on the held-out episodes of the run at the same place here instead of its own",
    )  # fmt: skip
    parser.add_argument(
        "--merge",
        type=Path,
        nargs="*",
        default=None,
        help="reports' results (.json) to merge into one report",
    )
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parse_args(parser, {"learned_steps": 3, "hidden": 16, "reward_steps": 3}, argv)
    torch.set_num_threads(1)
    if args.quick:
        args.out = quick_dir() / "reward_limit.md"
        if not args.run_dirs:
            run = quick_dir() / "run"
            # a subspace smaller than the tiny latent, for the reward-tuned row
            command = ["recipes/train.py", *QUICK_RUN, "agent.skills.subspace_dim=4", f"run_dir={run}",
                       f"hydra.run.dir={run}"]  # fmt: skip
            subprocess.run([sys.executable, *command], check=True, cwd=ROOT)
            args.run_dirs = [run]
    if args.merge:
        results = [r for path in args.merge for r in json.loads(path.read_text())]
        commands = [r["command"] for r in results if "command" in r]
        merge = "python benchmarks/bench_latent_agent_reward.py --merge " + " ".join(map(_shown, args.merge))
        merge += "" if args.out == DEFAULT_OUT else f" --out {_shown(args.out)}"
        report(results, [*dict.fromkeys(commands), merge], args.out)
        args.out.with_suffix(".json").write_text(json.dumps(results, indent=1))
        return
    if not args.run_dirs:
        parser.error("--run-dirs is required (or --quick, or --merge)")
    if args.test_run_dirs is not None and len(args.test_run_dirs) != len(args.run_dirs):
        parser.error(f"--test-run-dirs needs one run per run of --run-dirs ({len(args.run_dirs)}), got "
                     f"{len(args.test_run_dirs)}")  # fmt: skip
    tic = time.perf_counter()
    scratch = Path(tempfile.mkdtemp(prefix="sileo-reward-limit-"))
    try:
        tests = args.test_run_dirs or [None] * len(args.run_dirs)
        results = [
            score(
                run,
                scratch,
                args.ridge,
                args.learned_steps,
                args.hidden,
                args.reward_steps,
                args.fresh_subspaces,
                test,
            )  # fmt: skip
            for run, test in zip(args.run_dirs, tests, strict=True)
        ]
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    command = (
        "python benchmarks/bench_latent_agent_reward.py --run-dirs "
        + " ".join(str(p) for p in args.run_dirs)
        + ("" if args.ridge == 1.0 else f" --ridge {args.ridge:g}")
        + (f" --learned-steps {args.learned_steps}" if args.learned_steps else "")
        + ("" if args.hidden == HIDDEN else f" --hidden {args.hidden}")
        + ("" if args.reward_steps == 500 else f" --reward-steps {args.reward_steps}")
        + (
            ""
            if args.fresh_subspaces is None
            else " --fresh-subspaces " + " ".join(map(str, args.fresh_subspaces))
        )
        + ("" if args.test_run_dirs is None else " --test-run-dirs " + " ".join(map(str, args.test_run_dirs)))
        + ("" if args.quick or args.out == DEFAULT_OUT else f" --out {_shown(args.out)}")
    )
    for r in results:
        r["command"] = command
    report(results, [command], args.out)
    args.out.with_suffix(".json").write_text(json.dumps(results, indent=1))
    for r in results:
        for name in (OBSERVED, "the agent's rotations", *(n for n in r["rows"] if n.startswith(TUNED))):
            ratio = [a / b for a, b in zip(r["rows"][name]["reward"], r["rows"][MLP]["reward"], strict=True)]
            print(
                f"{r['run']} | {name}: reward error / MLP's at k=1..3 " + " ".join(f"{v:.3f}" for v in ratio)
            )
    print(f"wrote {args.out} in {time.perf_counter() - tic:.0f} s")


if __name__ == "__main__":
    main()
