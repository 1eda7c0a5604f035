"""Rotations over a learned latent against no change, the observation rotation, an affine map and an MLP.

The data, per task and seed: 8 fixed random primitives (uniform in [-1, 1]^A), 12 episodes of 250 agent steps
at action repeat 2, the first 10 for training and the last 2 held out (``--train-episodes n`` collects n + 2 and
trains on the first n: how the models scale with data). Two regimes: ``spread`` draws a fresh primitive every
step, ``confined`` holds each primitive for 25 steps.

Models, each fitted on the training episodes only:

* ``no change``;
* ``rotation, observation sphere``: ``RotationWorldModel(d, 8)`` with the library's defaults (a skill that is
  not usable predicts no change);
* ``affine``: per-primitive ridge least squares (``bench_model_quality.AffinePredictor``);
* ``MLP``: one shared MLP of TD-MPC2's width, ``[z, onehot(k)] -> z' - z`` (``bench_model_quality.MLPPredictor``),
  trained for the same number of Adam steps of the same batch size as the latent models;
* ``latent, generators``: ``LearnedSphereEmbedding(d, n)`` with ``GeneratorRotations`` trained together by
  ``LatentRotationLoss`` (slices of ``--horizon`` 5 steps, the longest horizon evaluated; ``--rho`` 0.5) through
  ``LatentModelTrainer``; with ``--reencode`` the loss rolls out the chain re-encoded each step (below) instead of
  staying in the latent, with ``--lr-schedule cosine`` the learning rate decays to 0 over the steps, with
  ``--linear-path`` the encoder and decoder each have a linear map beside their MLP (``LinearPath``), with
  ``--input-noise s`` each slice's start is encoded from a noisy copy (std ``s``, standardised units) and
  ``--consistency-coef c`` weighs the latent consistency;
* ``latent, Wahba``: the same embedding with the closed-form ``PrimitiveRotations``, refitted by Wahba under the
  current encoder every 100 steps, the last 20 % of the steps aligning encoder and decoder to the final fit.

The metric is the open-loop MSE k = 1..5 steps ahead on held-out windows of 5 steps inside one episode, in units
of the training observations' std, divided by the same error of no change (the issue's metric; below 1 is
better than no change). Latent models roll out in their latent and decode once at the end (decoded errors: a
collapsing latent cannot game them); their latent error relative to no change under the same frozen encoder,
and their decoded error on the training episodes (the overfit), are reported beside. Each latent model has a
second row, ``re-encoded each step``: the same model chained through ``RotationWorldModel.predict``, every step's
prediction decoded and encoded again, which is how the observation-space imagination (``imagination.rollout``,
the skill planner) chains skills; a composite's own steps stay one product of rotations.

Usage::

    python benchmarks/bench_latent_model.py                            # writes latent_model.{md,png,json}
    python benchmarks/bench_latent_model.py --quick                    # smoke run, tiny sizes, writes nothing
    python benchmarks/bench_latent_model.py --tasks walker-walk --regimes spread --seeds 1 --steps 500
    python benchmarks/bench_latent_model.py --learners generators    # the closed-form learner left out
    python benchmarks/bench_latent_model.py --learners generators --reencode   # trained on the re-encoded chain
    python benchmarks/bench_latent_model.py --tasks humanoid-walk --regimes spread --train-episodes 20  # twice the data
    python benchmarks/bench_latent_model.py --learners generators --reencode --lr-schedule cosine
    python benchmarks/bench_latent_model.py --tasks humanoid-walk --regimes spread --hidden 512 --learners generators \
        --reencode --lr-schedule cosine --linear-path --input-noise 0.2 --consistency-coef 0.1   # regularised

Transitions are cached under ``benchmarks/.cache/latent/`` (gitignored; ``--quick`` uses a temporary folder),
and each finished (task, regime, seed) is kept in ``latent_model.json`` so that a rerun continues.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch
from _machine import busy, hardware, machine
from _primitive_runs import NUM_PRIMITIVES, collect_primitive_runs
from bench_model_quality import (
    AffinePredictor,
    MLPPredictor,
    Normaliser,
    Split,
    no_change,
    seeded,
)
from tensordict import TensorDict

from torchrl_sileo import RotationWorldModel
from torchrl_sileo.latent import (
    GeneratorRotations,
    LatentModelTrainer,
    LatentRotationLoss,
    LearnedSphereEmbedding,
)

HERE = Path(__file__).resolve().parent
TASKS = ("walker-walk", "humanoid-walk", "dog-run")
REGIMES = {"spread": 1, "confined": 25}  # agent steps each primitive is held
RHO = 0.5  # the weight decay over a slice's steps by default (TD-MPC2's); the results stored before --rho ran at it
TRAIN_EPISODES, HELD_OUT_EPISODES, STEPS = 10, 2, 250  # --train-episodes changes the first
K_MAX, BATCH = 5, 256
LEARNERS = {"generators": "generators", "wahba": "Wahba"}  # --learners value -> the name in the rows
REENCODED = ", each step's prediction decoded and encoded again before the next (`--reencode`)"
COSINE = " decaying to 0 on a cosine over the steps (`--lr-schedule cosine`)"
# the training options that a report's settings and command name only where they differ from these defaults
# (so that the results stored before an option existed still merge); a default of False is a flag
TRAINING_DEFAULTS = {"reencode": False, "lr_schedule": "constant", "linear_path": False, "input_noise": 0.0,
                     "consistency_coef": 1.0}  # fmt: skip


# ------------------------------------------------------------------------------------------------ data
def collect(
    task: str, regime: str, seed: int, cache: Path, episodes: int, steps: int, variant: int = 0
) -> dict:
    """The fixed random primitives of ``seed`` rolled out in ``regime`` (cached); ``variant`` draws other episodes
    with the same primitives."""
    return collect_primitive_runs(
        task, REGIMES[regime], episodes=episodes, steps=steps, primitive_seed=seed, env_seed=seed + 1000 * variant,
        schedule_seed=seed + 1000 * variant + 1, path=cache / f"{task}_{regime}_e{episodes}_t{steps}_s{seed}_v{variant}.pt",
    )  # fmt: skip


def splits(data: dict, train_episodes: int) -> tuple[Split, Split, torch.Tensor, torch.Tensor]:
    """Training and held-out transitions, and the rewards of each (flat, in the same order)."""
    episodes, steps = data["skill"].shape
    episode = torch.arange(episodes)[:, None].expand(-1, steps)

    def split(sl: slice) -> Split:
        return Split(
            *(t[sl].reshape(-1, *t.shape[2:]) for t in (data["obs"], data["nxt"], data["skill"], episode))
        )

    train, test = slice(0, train_episodes), slice(train_episodes, None)
    return split(train), split(test), data["reward"][train].reshape(-1), data["reward"][test].reshape(-1)


class RewardRegressor(torch.nn.Module):
    """A reward head ``r(x')`` fitted on the training transitions, shared by every model: the reward error of a
    prediction is that of the reward this head reads off the predicted observation."""

    def __init__(self, norm: Normaliser, d: int, seed: int, hidden: int = 256) -> None:
        super().__init__()
        self.norm = norm
        with seeded(seed):
            self.net = torch.nn.Sequential(
                torch.nn.Linear(d, hidden),
                torch.nn.LayerNorm(hidden),
                torch.nn.Mish(),
                torch.nn.Linear(hidden, 1),
            )

    def fit(self, x: torch.Tensor, reward: torch.Tensor, steps: int, seed: int) -> None:
        g = torch.Generator().manual_seed(seed)
        opt = torch.optim.Adam(self.parameters(), lr=1e-3)
        z = self.norm(x)
        for _ in range(steps):
            idx = torch.randint(len(z), (BATCH,), generator=g)
            loss = (self.net(z[idx]).squeeze(-1) - reward[idx]).pow(2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

    @torch.no_grad()
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(self.norm(x)).squeeze(-1)


def slices(split: Split, horizon: int) -> TensorDict:
    """Every window of ``horizon`` chained transitions of one episode, as ``[N, horizon]`` slices."""
    starts = split.windows(horizon)
    index = starts[:, None] + torch.arange(horizon)
    return TensorDict(
        {
            "observation": split.obs[index],
            "skill": split.skill[index],
            ("next", "observation"): split.nxt[index],
        },
        batch_size=index.shape,
    )


# ---------------------------------------------------------------------------------------------- models
def latent_model(d: int, args, learner: str, seed: int, library=None) -> RotationWorldModel:
    """A latent model of ``learner`` (``generators`` or ``wahba``), its weights drawn from ``seed`` alone."""
    with seeded(seed):
        embedding = LearnedSphereEmbedding(
            d, args.sphere_dim, hidden=args.hidden, linear_path=args.linear_path
        )
        primitives = GeneratorRotations(NUM_PRIMITIVES, args.sphere_dim) if learner == "generators" else None
    slots = None if library is not None else NUM_PRIMITIVES
    return RotationWorldModel(
        d, slots, library=library, embedding=embedding, primitives=primitives, min_transitions=0
    )


def train_latent(model: RotationWorldModel, train: Split, args, seed: int) -> float:
    """Train on slices of the training episodes; returns the seconds it took."""
    torch.manual_seed(seed)
    model.embedding.fit(torch.cat([train.obs, train.nxt]))
    data = slices(train, args.horizon)
    flat = model.transitions_batch(train.obs, train.skill, train.nxt)
    g = torch.Generator().manual_seed(seed)
    loss = LatentRotationLoss(
        model, rho=args.rho, reencode=args.reencode, input_noise=args.input_noise,
        consistency_coef=args.consistency_coef,
    )  # fmt: skip
    trainer = LatentModelTrainer(loss, lr=args.lr, lr_schedule=args.lr_schedule)
    closed_form = not trainer.learns_generators
    start = time.perf_counter()
    trainer.train(
        lambda: data[torch.randint(len(data), (BATCH,), generator=g)], args.steps,
        refit=flat if closed_form else None, refit_every=100, align_steps=args.steps // 5 if closed_form else 0,
    )  # fmt: skip
    return time.perf_counter() - start


def latent_errors(model: RotationWorldModel, split: Split, norm: Normaliser, starts: torch.Tensor):
    """Decoded MSE (std units), the decoded predictions, latent MSE at k = 1..K_MAX and no change's latent MSE."""
    emb = model.embedding
    with torch.no_grad():
        z = emb.embed(split.obs[starts])
        z0 = z
        rotations = model.rotations
        decoded, predictions, latent, latent_still = [], [], [], []
        for j in range(K_MAX):
            z = (rotations[split.skill[starts + j]] @ z.unsqueeze(-1)).squeeze(-1)
            target = split.nxt[starts + j]
            predictions.append(emb.unembed(z))
            decoded.append(float((norm(predictions[-1]) - norm(target)).pow(2).mean()))
            target_z = emb.embed(target)
            latent.append(float((z - target_z).pow(2).sum(-1).mean()))
            latent_still.append(float((z0 - target_z).pow(2).sum(-1).mean()))
    return decoded, predictions, latent, latent_still


def step_errors(predict, split: Split, norm: Normaliser, starts: torch.Tensor):
    """Open-loop MSE (std units) of an observation-space predictor at k = 1..K_MAX, and its predictions."""
    out, predictions, x = [], [], split.obs[starts]
    with torch.no_grad():
        for j in range(K_MAX):
            x = predict(x, split.skill[starts + j])
            predictions.append(x)
            out.append(float((norm(x) - norm(split.nxt[starts + j])).pow(2).mean()))
    return out, predictions


def reward_errors(reward_head: RewardRegressor, predictions, rewards: torch.Tensor, starts) -> list[float]:
    """MSE of the reward read off each k-step prediction against the reward the env gave at that step."""
    return [float((reward_head(x) - rewards[starts + j]).pow(2).mean()) for j, x in enumerate(predictions)]


def observation_rotation(train: Split, d: int):
    model = RotationWorldModel(d, NUM_PRIMITIVES)
    model.observe(model.transitions_batch(train.obs, train.skill, train.nxt))
    model.solve()
    usable = model.usable_mask

    def predict(x: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
        return torch.where(usable[skill][:, None], model.predict(x, skill), x)

    return predict


def evaluate(task: str, regime: str, seed: int, args, cache: Path) -> dict:
    data = collect(task, regime, seed, cache, args.episodes, args.episode_steps)
    train, test, train_reward, test_reward = splits(data, args.train_episodes)
    d = train.obs.shape[-1]
    norm = Normaliser(train.obs)
    starts, train_starts = test.windows(K_MAX), train.windows(K_MAX)
    reward_head = RewardRegressor(norm, d, seed)
    reward_head.fit(train.nxt, train_reward, args.steps, seed)
    still, still_predictions = step_errors(no_change, test, norm, starts)
    still_reward = reward_errors(reward_head, still_predictions, test_reward, starts)
    still_train, _ = step_errors(no_change, train, norm, train_starts)
    rows: dict[str, dict] = {}

    def ratio(errors: list[float], base: list[float]) -> list[float]:
        return [e / b for e, b in zip(errors, base, strict=True)]

    def observation_row(predict, **extra) -> dict:
        held, predictions = step_errors(predict, test, norm, starts)
        reward = reward_errors(reward_head, predictions, test_reward, starts)
        return {"held_out": ratio(held, still), "reward": ratio(reward, still_reward), **extra}

    rows["rotation, observation sphere (defaults)"] = observation_row(observation_rotation(train, d))
    rows["affine (least squares)"] = observation_row(AffinePredictor(norm, train, NUM_PRIMITIVES))
    mlp = MLPPredictor(norm, d, NUM_PRIMITIVES, seed)
    seconds = mlp.fit(train, args.steps, BATCH, seed)
    fit = ratio(step_errors(mlp, train, norm, train_starts)[0], still_train)
    rows["MLP 2x512, one-hot skill"] = observation_row(mlp, train=fit, seconds=seconds)
    for name in args.learners:
        learner = LEARNERS[name]
        model = latent_model(d, args, name, seed)
        seconds = train_latent(model, train, args, seed)
        held, predictions, latent, latent_still = latent_errors(model, test, norm, starts)
        fit = latent_errors(model, train, norm, train_starts)[0]
        rows[f"latent, {learner}"] = {
            "held_out": ratio(held, still), "train": ratio(fit, still_train), "latent": ratio(latent, latent_still),
            "reward": ratio(reward_errors(reward_head, predictions, test_reward, starts), still_reward),
            "seconds": seconds,
        }  # fmt: skip
        # the imagination's chain in observation space: each step's prediction decoded, then encoded again
        fit = ratio(step_errors(model.predict, train, norm, train_starts)[0], still_train)
        rows[f"latent, {learner}, re-encoded each step"] = observation_row(model.predict, train=fit)
    return {"task": task, "regime": regime, "seed": seed, "d": d, "windows": len(starts), "rows": rows,
            "load": os.getloadavg()[0]}  # fmt: skip


TRANSFER_SETS = (
    ("walk", "walker-walk", 0),
    ("walk, other episodes", "walker-walk", 1),
    ("run", "walker-run", 2),
)


# Two independently trained encoders may differ by a reflection: section 3.3's basis change in O(n) between the
# latents. The observation-space models embed observations alike (the identity, or a rotation between fits).
BASIS = {"latent": "orthogonal", "observation sphere": "estimate"}


def transfer(seed: int, args, cache: Path) -> dict:
    """Section 3.3 between learned latents: walk vs run against the walk vs walk control (other episodes).

    The three sets share the primitives' actions (the same seed) but not their episodes, and each latent model
    starts from its own initialisation: the right matching pairs each primitive with itself. walker-walk and
    walker-run share the body and differ only in the reward, so under fixed primitives their skills are the same
    and walk vs run must come out as close as the control. The basis change is estimated from the held-out
    observations of all three sets, in O(n) between latents."""
    from torchrl_sileo import SkillLibrary
    from torchrl_sileo.transfer import SkillSet, match_skill_sets

    sets, observations = {}, []
    for index, (name, task, variant) in enumerate(TRANSFER_SETS):
        data = collect(task, "spread", seed, cache, args.episodes, args.episode_steps, variant)
        train, test, _, _ = splits(data, args.train_episodes)
        d = train.obs.shape[-1]
        library = SkillLibrary(data["primitives"].shape[-1], max_skills=NUM_PRIMITIVES)
        for action in data["primitives"]:
            library.add_primitive(action, step=0)
        latent = latent_model(d, args, "generators", 100 * seed + index, library)
        train_latent(latent, train, args, 100 * seed + index)
        observed = RotationWorldModel(d, library=library, min_transitions=0)  # every primitive takes part
        observed.observe(observed.transitions_batch(train.obs, train.skill, train.nxt))
        observed.solve()
        sets[name] = {"latent": SkillSet(latent, library), "observation sphere": SkillSet(observed, library)}
        observations.append(test.obs)
    shared = torch.cat(observations)
    out = {"seed": seed}
    for other in ("run", "walk, other episodes"):
        for space in ("latent", "observation sphere"):
            row = {"rank": [span_rank(sets[name][space].dynamics, shared) for name in (other, "walk")]}
            try:
                with torch.no_grad():
                    result = match_skill_sets(
                        sets[other][space], sets["walk"][space], shared, basis=BASIS[space]
                    )
            except ValueError as error:  # a basis change that the shared observations do not determine
                row["error"] = str(error)
            else:
                row.update(
                    mean=float(result.mean),
                    std=float(result.std),
                    residual=float(result.basis.residual),
                    self_pairs=float((result.pairs[:, 0] == result.pairs[:, 1]).double().mean()),
                )
            out[f"walk vs {other}, {space}"] = row
    return out


def span_rank(model: RotationWorldModel, observations: torch.Tensor, tol: float = 1e-3) -> int:
    """How many dimensions the embedded observations span: singular values above ``tol`` times the largest."""
    with torch.no_grad():
        values = torch.linalg.svdvals(model.embed(observations).double())
    return int((values > tol * values[0]).sum())


# ---------------------------------------------------------------------------------------------- report
def mean_std(values: list[float]) -> str:
    if not values:
        return "-"
    m = sum(values) / len(values)
    if len(values) == 1:
        return f"{m:.2f}"
    s = math.sqrt(sum((v - m) ** 2 for v in values) / (len(values) - 1))
    return f"{m:.2f}±{s:.2f}"


def table(results: list[dict], field: str, ks=(1, 3, 5)) -> list[str]:
    groups = sorted(
        {(r["task"], r["regime"]) for r in results}, key=lambda g: (TASKS.index(g[0]), g[1] != "spread")
    )
    names = list(dict.fromkeys(name for r in results for name in r["rows"] if field in r["rows"][name]))
    head = "| model | " + " | ".join(f"{t} {g} (seeds)" for t, g in groups) + " |"
    lines = [head, "|---" * (len(groups) + 1) + "|"]
    for name in names:
        cells = []
        for task, regime in groups:
            runs = [r for r in results if (r["task"], r["regime"]) == (task, regime) and name in r["rows"]]
            per_k = [mean_std([r["rows"][name][field][k - 1] for r in runs]) for k in ks]
            cells.append(" / ".join(per_k) + f" ({len(runs)})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = sorted(
        {(r["task"], r["regime"]) for r in results}, key=lambda g: (TASKS.index(g[0]), g[1] != "spread")
    )
    fig, axes = plt.subplots(1, len(groups), figsize=(4.2 * len(groups), 3.4), squeeze=False)
    names = list(dict.fromkeys(name for r in results for name in r["rows"]))
    for ax, (task, regime) in zip(axes[0], groups, strict=True):
        runs = [r for r in results if (r["task"], r["regime"]) == (task, regime)]
        for name in names:
            curves = torch.tensor([r["rows"][name]["held_out"] for r in runs if name in r["rows"]])
            ks = range(1, curves.shape[1] + 1)
            ax.errorbar(
                ks,
                curves.mean(0),
                yerr=curves.std(0) if len(curves) > 1 else None,
                label=name,
                capsize=2,
                marker="o",
                ms=3,
            )
        ax.axhline(1.0, color="grey", lw=0.8, ls="--")
        ax.set_title(f"{task}, {regime} ({len(runs)} seeds)")
        ax.set_xlabel("steps ahead k")
        ax.set_ylim(0, 1.6)
    axes[0][0].set_ylabel("held-out MSE / no change")
    axes[0][-1].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def transfer_table(transfers: list[dict]) -> list[str]:
    names = [name for name in transfers[0] if name != "seed"] if transfers else []
    lines = ["| pair, space | points of the sphere spanned (of n), per seed | task distance (mean of matched geodesic distances) | basis residual (rad) | primitives matched to themselves |",
             "|---|---|---|---|---|"]  # fmt: skip
    for name in names:
        rows = [t[name] for t in transfers]
        ranks = "; ".join(" / ".join(map(str, r["rank"])) for r in rows)
        done = [r for r in rows if "error" not in r]
        if not done:
            lines.append(f"| {name} | {ranks} | not determined: the basis change is not unique | - | - |")
            continue
        lines.append(
            f"| {name} | {ranks} | {mean_std([r['mean'] for r in done])} | {mean_std([r['residual'] for r in done])} | "
            f"{mean_std([r['self_pairs'] for r in done])} |"
        )
    return lines


def command_line(args) -> str:
    """The command of this run, repository-relative, with every setting that changes a result."""
    return "python benchmarks/bench_latent_model.py " + " ".join(
        f"--{k.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, list) else v}".rstrip()
        for k, v in (("tasks", args.tasks), ("regimes", args.regimes), ("seeds", args.seeds),
                     ("transfer_seeds", args.transfer_seeds), ("steps", args.steps), ("horizon", args.horizon),
                     ("sphere_dim", args.sphere_dim), ("hidden", args.hidden),
                     *((("rho", args.rho),) if args.rho != RHO else ()),
                     *((("train_episodes", args.train_episodes),) if args.train_episodes != TRAIN_EPISODES else ()),
                     *((("learners", args.learners),) if args.learners != list(LEARNERS) else ()),
                     *((name, "" if value is True else value) for name, value in changed_training(args).items()))
    ) + ("" if args.out == HERE / "latent_model" else f" --out {_shown(args.out)}")  # fmt: skip


def changed_training(args) -> dict:
    """The training options of ``args`` that differ from :data:`TRAINING_DEFAULTS`, in its order."""
    return {
        name: getattr(args, name)
        for name, default in TRAINING_DEFAULTS.items()
        if getattr(args, name) != default
    }


def _shown(path: Path) -> Path:
    """``path`` relative to the repository when it lies inside it (a folder outside is shown as given)."""
    resolved = path.resolve()
    return resolved.relative_to(HERE.parent) if resolved.is_relative_to(HERE.parent) else path


def run_machine(results: list[dict]) -> str:
    """The machine line of a report: the load averages recorded at the end of its prediction runs (a report that
    merges stored runs was not written under their load), or the load now where it has none."""
    if not results:
        return machine()
    loads = [r["load"] for r in results if "load" in r]
    line = hardware()
    if loads:
        line += (
            f", load average {min(loads):.2f}-{max(loads):.2f} at the end of the runs ({busy(max(loads))})"
        )
    if len(loads) < len(results):
        line += f"; the load of {len(results) - len(loads)} of the {len(results)} runs was not recorded"
    return line


def report(results: list[dict], transfers: list[dict], args, commands: list[str], path: Path) -> None:
    seconds = [
        r["rows"][n]["seconds"]
        for r in results
        for n in r["rows"]
        if "seconds" in r["rows"][n] and n.startswith("latent")
    ]
    mlp_seconds = [r["rows"][n]["seconds"] for r in results for n in r["rows"] if n.startswith("MLP")]
    figure = path.with_suffix(".png").name
    schedule = COSINE if args.lr_schedule == "cosine" else ""
    regularised = "".join(
        (
            " and a linear map beside each (`--linear-path`)" if args.linear_path else "",
            f", each slice's start encoded from a copy with Gaussian noise of std {args.input_noise} (`--input-noise`)"
            if args.input_noise
            else "",
            f", the latent consistency weighted {args.consistency_coef} (`--consistency-coef`)"
            if args.consistency_coef != 1
            else "",
        )
    )
    lines = [
        "# Rotations over a learned latent space: held-out prediction",
        "",
        "Commands (runs made one after another or side by side, each keeping its results; the report merges "
        "them with `--merge`):",
        "",
        *[f"- `{command}`" for command in commands],
        "",
        f"Machine: {run_machine(results)}.",
        "",
        f"Data: 8 fixed random primitives, {args.episodes} episodes of {args.episode_steps} agent steps (action "
        f"repeat 2), {args.train_episodes} for training and {args.episodes - args.train_episodes} held out; "
        "`spread`: a fresh primitive "
        "every step, `confined`: each held for 25 steps. Budget: every learned model (the MLP and the latent "
        f"models) takes {args.steps} Adam steps of {BATCH} samples (the latent ones slices of {args.horizon} steps, "
        f"weighted rho^t with rho {args.rho}{REENCODED if args.reencode else ''}), lr {args.lr}{schedule}; latent models: sphere S^{args.sphere_dim - 1}, encoder and decoder 2x{args.hidden}{regularised}. "
        f"Training took {mean_std(seconds)} s per latent model and {mean_std(mlp_seconds)} s per MLP.",
        "",
        "Held-out open-loop MSE (training std units) divided by no change's, at k = 1 / 3 / 5 steps, mean±std "
        "over seeds (count in brackets); below 1 beats no change. A latent model rolls out in its latent and "
        "decodes once; its row `re-encoded each step` chains `RotationWorldModel.predict` instead (each step "
        "decoded and encoded again, as the observation-space imagination chains skills):",
        "",
        *table(results, "held_out"),
        "",
        "The same ratio on the training episodes (how much the learned models overfit):",
        "",
        *table(results, "train"),
        "",
        "Reward along the held-out windows: MSE of the reward that one reward head (an MLP fitted on the training "
        "transitions) reads off each k-step prediction, against the reward the env gave, divided by the same error "
        "of no change:",
        "",
        *table(results, "reward"),
        "",
        "Latent models: latent MSE of the rotated point against the encoded target, divided by no change's in the "
        "same frozen encoder (a collapsing latent cannot make this small):",
        "",
        *table(results, "latent"),
        "",
        f"Figure: [`{figure}`]({figure}), k = 1..{K_MAX}.",
        "",
    ]
    if transfers:  # none when the run measured only prediction
        lines += [
            "## Transfer across learned latents (section 3.3)",
            "",
            "walker-walk against walker-run, and against walker-walk on other episodes (the control), with the same 8 "
            "primitives (spread regime) and other episodes each, each set with its own latent model (generators, its "
            "own initialisation) and its own observation-space rotations. The basis change between two latents is "
            "estimated in O(n) (orthogonal Procrustes, `match_skill_sets(basis='orthogonal')`: two independently "
            "trained encoders may differ by a reflection, and section 3.3 allows any I in O(n), I R I^T staying a "
            "rotation) from the held-out observations of the three sets, between the observation spheres by Wahba "
            "in SO(n); the skills are matched by "
            "Gale-Shapley on the geodesic distance, and the right matching pairs each primitive with itself. walker-walk "
            "and walker-run share the body and differ only in the reward, so under fixed primitives their skills are "
            "the same: walk vs run must come out as close as the control. "
            f"Mean±std over {len(transfers)} seeds ({', '.join(str(t['seed']) for t in transfers)}):",
            "",
            *transfer_table(transfers),
            "",
            "A task distance is *not determined* where the shared observations do not fix the basis change (they "
            "span fewer than the n dimensions that O(n) needs).",
            "",
        ]
    path.write_text("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tasks", nargs="*", choices=TASKS, default=list(TASKS))
    parser.add_argument("--regimes", nargs="*", choices=list(REGIMES), default=list(REGIMES))
    parser.add_argument("--seeds", nargs="*", type=int, default=[1, 2, 3])
    parser.add_argument("--steps", type=int, default=800, help="Adam steps of every learned model")
    parser.add_argument(
        "--horizon", type=int, default=5, help="steps per training slice of the latent models"
    )
    parser.add_argument(
        "--rho", type=float, default=RHO, help=f"weight decay over a slice's steps (TD-MPC2's {RHO})"
    )
    parser.add_argument(
        "--train-episodes",
        type=int,
        default=TRAIN_EPISODES,
        help=f"episodes to train on, before the {HELD_OUT_EPISODES} held out (how the models scale with data)",
    )
    parser.add_argument("--sphere-dim", type=int, default=64)
    parser.add_argument("--hidden", type=int, default=256)
    parser.add_argument("--learners", nargs="+", choices=list(LEARNERS), default=list(LEARNERS),
                        help="the latent models' learners to run (both by default)")  # fmt: skip
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument(
        "--reencode",
        action="store_true",
        help="train the latent models on the chain re-encoded each step (LatentRotationLoss(reencode=True))",
    )
    parser.add_argument(
        "--lr-schedule",
        choices=["constant", "cosine"],
        default=TRAINING_DEFAULTS["lr_schedule"],
        help="the latent models' learning rate over the steps (LatentModelTrainer(lr_schedule=...))",
    )
    parser.add_argument(
        "--linear-path",
        action="store_true",
        help="a linear map beside the encoder's and decoder's MLPs (LearnedSphereEmbedding(linear_path=True))",
    )
    parser.add_argument(
        "--input-noise",
        type=float,
        default=TRAINING_DEFAULTS["input_noise"],
        help="std of the noise on each training slice's start, standardised units (LatentRotationLoss(input_noise))",
    )
    parser.add_argument(
        "--consistency-coef",
        type=float,
        default=TRAINING_DEFAULTS["consistency_coef"],
        help="weight of the latent consistency term",
    )
    parser.add_argument(
        "--quick", action="store_true", help="tiny sizes in a temporary folder; writes nothing"
    )
    parser.add_argument("--transfer-seeds", nargs="*", type=int, default=[1, 2, 3])
    parser.add_argument(
        "--merge",
        nargs="*",
        type=Path,
        default=[],
        help="also take the results stored in these .json files (runs made in parallel)",
    )
    parser.add_argument("--out", type=Path, default=HERE / "latent_model")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.train_episodes < 1:
        parser.error(f"--train-episodes must be at least 1, got {args.train_episodes}")
    args.episode_steps = STEPS
    if args.quick:
        args.tasks, args.regimes, args.seeds = args.tasks[:1], args.regimes[:1], args.seeds[:1]
        args.transfer_seeds = args.transfer_seeds[:1]
        args.steps, args.sphere_dim, args.hidden, args.train_episodes, args.episode_steps = 4, 8, 16, 1, 20
    args.episodes = args.train_episodes + HELD_OUT_EPISODES
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp) if args.quick else HERE / ".cache" / "latent"
        store = args.out.with_suffix(".json")
        settings = {"steps": args.steps, "horizon": args.horizon, "sphere_dim": args.sphere_dim,
                    "hidden": args.hidden, "lr": args.lr}  # fmt: skip
        if args.rho != RHO:  # a setting only where it differs, so that the results stored before --rho merge
            settings["rho"] = args.rho
        if args.train_episodes != TRAIN_EPISODES:  # the same for --train-episodes
            settings["train_episodes"] = args.train_episodes
        settings.update(changed_training(args))
        saved = {} if args.quick or not store.exists() else json.loads(store.read_text())
        if saved.get("settings") != settings:
            saved = {"settings": settings, "prediction": [], "transfer": []}
        for other in args.merge:
            more = json.loads(other.read_text())
            if more.get("settings") != settings:
                raise SystemExit(f"error: {other} holds results of other settings ({more.get('settings')})")
            for key in ("prediction", "transfer", "commands"):
                saved.setdefault(key, [])
                saved[key] += [r for r in more.get(key, []) if r not in saved[key]]
        results, transfers = saved["prediction"], saved["transfer"]
        commands = saved.setdefault("commands", [])
        computed = len(results) + len(transfers)
        for task in args.tasks:
            for regime in args.regimes:
                for seed in args.seeds:
                    if any((r["task"], r["regime"], r["seed"]) == (task, regime, seed) for r in results):
                        continue
                    result = evaluate(task, regime, seed, args, cache)
                    results.append(result)
                    for name, row in result["rows"].items():
                        errors = " ".join(f"{v:.3f}" for v in row["held_out"])
                        print(
                            f"{task} {regime} seed {seed} | {name}: held-out MSE / no change at k=1..5 {errors}"
                        )
                    if not args.quick:
                        store.write_text(json.dumps(saved, indent=1))
        for seed in args.transfer_seeds:
            if any(t["seed"] == seed for t in transfers):
                continue
            transfers.append(transfer(seed, args, cache))
            for name, row in transfers[-1].items():
                if name == "seed":
                    continue
                if "error" in row:
                    print(
                        f"transfer seed {seed} | {name}: points spanning {row['rank']} dimensions, {row['error']}"
                    )
                else:
                    print(f"transfer seed {seed} | {name}: distance {row['mean']:.3f} +- {row['std']:.3f}, "
                          f"{row['self_pairs']:.0%} of primitives matched to themselves")  # fmt: skip

            if not args.quick:
                store.write_text(json.dumps(saved, indent=1))
        if len(results) + len(transfers) > computed and command_line(args) not in commands:
            commands.append(command_line(args))
        if not args.quick:
            store.write_text(json.dumps(saved, indent=1))
            report(results, transfers, args, saved["commands"], args.out.with_suffix(".md"))
            plot(results, args.out.with_suffix(".png"))


if __name__ == "__main__":
    main()
