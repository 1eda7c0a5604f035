"""Why the SILEO agent's rotations on TD-MPC2's latent predict no better than no change: an offline diagnosis.

On the checkpoint of a train-recipe run with ``agent.dynamics_space=latent`` (its agent and replay buffer), under
the run's final encoder (frozen), on the agent's held-out episodes (every ``holdout_every``-th, never observed by
its rotations) and on their skill-phase windows (the windows ``SileoAgent.metrics`` scores), the mean L2 error of
the latent ``k = 1..5`` steps ahead over that of predicting no change, for:

(a) the rotations as the agent trained them (``GeneratorRotations`` over a shared basis, trained by
    ``RotationConsistencyStep`` after each TD-MPC2 update);
(b) the labels: how many training transitions have an action equal (max abs difference <= ``--tolerance``) to a
    primitive's action, by phase (seed, TD-MPC2, skills), and the per-skill counts;
(c) generators retrained offline on the frozen latents from the agent's buffer (its own
    ``RotationConsistencyStep`` with an identity encoder on precomputed latents; ``--train-steps`` steps at each
    ``--lrs``), from the agent's trained parameters, each transition labelled by its nearest primitive (as the
    agent does) or only the exactly-labelled ones kept; and per-slot generators warm-started from Wahba;
(d) the closed form per skill (Wahba) on the frozen latents with the agent's identity prior (and a weaker one),
    and projected onto the agent's basis of generators (the warm start a pruning gives a new primitive); and in
    a subspace of size r shared by every skill (``--subspace``, :class:`~torchrl_sileo.SubspaceRotations` fitted
    to the training points, the agent's ``agent.skills.subspace_dim``);
(e) TD-MPC2's own dynamics MLP of that agent on the same windows, with the executed actions.

With ``--snapshot`` (earlier checkpoint folders of the same run), the encoder drift: how far the earlier encoder's
latents are from the final one's (over a 1-step change), and the earlier rotations' error under their own encoder
and under the final one.

Usage::

    python benchmarks/bench_latent_agent_model.py --run-dir <a latent agent's run dir> [--snapshot <ckpt dir> ...]
    python benchmarks/bench_latent_agent_model.py --quick   # trains a tiny latent run in a temporary folder
"""

from __future__ import annotations

import argparse
import atexit
import copy
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _quick import parse_args, quick_dir  # noqa: E402

from torchrl_sileo import RotationWorldModel, SimplexSphere, SubspaceRotations  # noqa: E402
from torchrl_sileo.agents.reward_tuning import window_starts  # noqa: E402
from torchrl_sileo.agents.rotation_step import RotationConsistencyStep  # noqa: E402
from torchrl_sileo.agents.trainer import OnlineTrainer  # noqa: E402
from torchrl_sileo.latent import GeneratorRotations  # noqa: E402
from torchrl_sileo.skills.data import recent_transitions  # noqa: E402

KS = (1, 2, 3, 4, 5)
QUICK_RUN = [
    "task=walker-walk", "agent=sileo", "budget=tiny", "progress=false", "steps=96", "seed_steps=16",
    "task.episode_length=8", "eval_every=96", "eval_at_start=false", "checkpoint_every=48", "logger=csv",
    "agent.dynamics_space=latent", "agent.skills.pretrain_steps=32", "agent.skills.prune_every=16",
    "agent.skills.num_primitives=3", "agent.skills.max_skills=16", "agent.skills.max_length=3",
    "agent.skills.min_transitions=2", "agent.skills.holdout_every=3", "seed=1",
]  # fmt: skip


# ------------------------------------------------------------------------------------------------ loading
def load_trainer(checkpoint: Path, scratch: Path) -> OnlineTrainer:
    """The trainer of ``checkpoint`` (a run's ``checkpoint/`` folder), restored from a copy in ``scratch``: a
    trainer restored in place would cut the run's csv outputs back to their size at the checkpoint."""
    run = scratch / f"run-{len(list(scratch.glob('run-*')))}"
    run.mkdir(parents=True)
    shutil.copytree(checkpoint, run / "checkpoint")
    return OnlineTrainer.from_checkpoint(run, progress=False, logger={"backend": "none"})


@dataclass
class Data:
    """The buffer's transitions in time order with the frozen encoder's latents."""

    z: torch.Tensor  # (T, L) latents of the observations
    z_next: torch.Tensor  # (T, L) latents of the next observations
    action: torch.Tensor  # (T, A)
    primitive: torch.Tensor  # (T,) the executed primitive slot, -1 outside the skill phase
    continuous: torch.Tensor  # (T,) bool
    done: torch.Tensor  # (T,) bool
    episode: torch.Tensor  # (T,)
    held_out: torch.Tensor  # (T,) bool
    observation: torch.Tensor  # (T, d)
    next_observation: torch.Tensor  # (T, d)
    reward: torch.Tensor  # (T,) the reward of each transition

    @property
    def skill_phase(self) -> torch.Tensor:
        """``(T,)`` bool: the steps that executed a primitive in the skill phase."""
        return (self.primitive >= 0) & ~self.continuous


def encode(agent, observation: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return torch.cat([agent.observation_value.encode(x) for x in observation.split(1024)])


def buffer_data(trainer: OnlineTrainer, agent=None) -> Data:
    """``trainer``'s buffer, its latents under ``agent``'s encoder (default: the trainer's own agent); the held-out
    episodes are the trainer's agent's."""
    encoder, agent = agent or trainer.agent, trainer.agent
    data = recent_transitions(trainer.buffer).reshape(-1)
    obs, nxt = data.get("observation").float(), data.get(("next", "observation")).float()
    return Data(
        encode(encoder, obs), encode(encoder, nxt), data.get("action").float(), data.get("primitive").long(),
        data.get("continuous").bool(), data.get(("next", "done")).reshape(-1).bool(), data.get("episode").long(),
        agent.held_out(data).reshape(-1), obs, nxt, data.get(("next", "reward")).float().reshape(-1),
    )  # fmt: skip


# ---------------------------------------------------------------------------------------------- windows
@torch.no_grad()
def kstep_ratios(d: Data, valid: torch.Tensor, advance, z=None, z_next=None) -> list[float]:
    """Mean L2 error of the latent ``k`` steps ahead over no change's, ``k`` in :data:`KS`; ``advance(z, t)``
    moves latents ``z`` by the transitions at indices ``t``."""
    z = d.z if z is None else z
    z_next = d.z_next if z_next is None else z_next
    out = []
    for k in KS:
        starts = window_starts(valid, d.done, k)
        if not starts.numel():
            out.append(float("nan"))
            continue
        state = z[starts]
        for j in range(k):
            state = advance(state, starts + j)
        target = z_next[starts + k - 1]
        error = (state - target).norm(dim=-1).mean()
        base = (z[starts] - target).norm(dim=-1).mean()
        out.append(float(error / base))
    return out


def rotation_advance(dynamics: RotationWorldModel, labels: torch.Tensor):
    return lambda z, t: dynamics.predict(z, labels[t])


# ----------------------------------------------------------------------------------------- offline fits
def wahba(
    agent,
    d: Data,
    fit_mask: torch.Tensor,
    labels: torch.Tensor,
    prior: float,
    subspace_dim: int | None = None,
) -> RotationWorldModel:
    """Per-skill closed form on the frozen latents of the ``fit_mask`` transitions, labelled ``labels``; with
    ``subspace_dim``, in one subspace of that size shared by every skill, fitted to the same transitions."""
    n, slots = agent.dynamics.observation_dim, agent.library.max_skills
    primitives = None
    if subspace_dim is not None:
        primitives = SubspaceRotations(slots, n, subspace_dim, identity_prior=prior, min_transitions=1)
    model = RotationWorldModel(
        n, slots, embedding=SimplexSphere(n, agent.simnorm_dim), primitives=primitives, identity_prior=prior,
        min_transitions=1,
    )  # fmt: skip
    skills = labels[fit_mask].unique()
    transitions = model.transitions_batch(d.z[fit_mask], labels[fit_mask], d.z_next[fit_mask])
    if subspace_dim is not None:
        model.fit_subspace(transitions)
    model.fit(transitions, skills)
    return model


def slices(d: Data, starts: torch.Tensor, horizon: int) -> TensorDict:
    index = starts[:, None] + torch.arange(horizon)
    return TensorDict(
        {"observation": d.z[index], ("next", "observation"): d.z_next[index], "action": d.action[index]},
        batch_size=index.shape,
    )


def train_offline(
    agent,
    dynamics: RotationWorldModel,
    d: Data,
    keep: torch.Tensor,
    *,
    lr: float,
    steps: int,
    batch: int,
    horizon: int,
    seed: int,
    valid: torch.Tensor,
    labels: torch.Tensor,
    log_at: tuple[int, ...],
) -> dict[int, list[float]]:
    """Train ``dynamics``' generators with the agent's rotation step (an identity encoder on the frozen latents)
    on slices of ``horizon`` steps inside one training episode whose first step is kept (``keep``: the steps
    outside it are masked, as the agent masks held-out steps); the held-out k-step ratios at ``log_at``."""
    step = RotationConsistencyStep(
        dynamics, dynamics.library, torch.nn.Identity(), rho=agent.tdmpc2.loss.rho, lr=lr,
        grad_clip_norm=agent.tdmpc2.grad_clip_norm,
    )  # fmt: skip
    n = d.z.shape[0] - horizon + 1
    same = d.episode[:n] == d.episode[horizon - 1 : horizon - 1 + n]
    candidates = (same & keep[:n]).nonzero().flatten()
    g = torch.Generator().manual_seed(seed)
    curve = {}
    for i in range(steps + 1):
        if i in log_at:
            curve[i] = kstep_ratios(d, valid, rotation_advance(dynamics, labels))
        if i == steps or not candidates.numel():
            break
        starts = candidates[torch.randint(len(candidates), (batch,), generator=g)]
        td = slices(d, starts, horizon)
        masked = ~keep[starts[:, None] + torch.arange(horizon)]
        step(td, masked)
    return curve


# ---------------------------------------------------------------------------------------------- report
def fmt(values: list[float]) -> str:
    return " ".join(f"{v:.3f}" for v in values)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--run-dir", type=Path, help="a train-recipe run with agent.dynamics_space=latent")
    parser.add_argument("--snapshot", type=Path, nargs="*", default=[], help="earlier checkpoint folders")
    parser.add_argument("--train-steps", type=int, default=300, help="offline rotation steps per variant")
    parser.add_argument(
        "--lrs",
        type=float,
        nargs="+",
        default=[1e-5, 1e-4, 1e-3, 3e-3, 1e-2],
        help="learning rates of the exactly-labelled variants",
    )
    parser.add_argument(
        "--nearest-lrs",
        type=float,
        nargs="+",
        default=[1e-3, 1e-2],
        help="learning rates of the nearest-labelled variants (the agent's labels)",
    )
    parser.add_argument(
        "--per-slot-lrs",
        type=float,
        nargs="+",
        default=[1e-5, 1e-3],
        help="learning rates of per-slot generators warm-started from Wahba",
    )
    parser.add_argument(
        "--subspace", type=int, nargs="*", default=[16, 32], help="sizes of a shared subspace"
    )
    parser.add_argument("--batch", type=int, default=32, help="slices per offline step (the agent's batch)")
    parser.add_argument("--tolerance", type=float, default=1e-5, help="an action equal to its primitive's")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "latent_agent" / "diagnosis.md")
    args = parse_args(
        parser,
        {"train_steps": 20, "lrs": [1e-2], "nearest_lrs": [1e-2], "per_slot_lrs": [1e-2], "subspace": [4]},
        argv,
    )
    torch.set_num_threads(1)
    scratch = Path(tempfile.mkdtemp(prefix="sileo-latent-diag-"))
    atexit.register(shutil.rmtree, scratch, ignore_errors=True)
    if args.quick:
        args.out = quick_dir() / "diagnosis.md"
        if args.run_dir is None:
            args.run_dir = quick_dir() / "run"
            command = [
                "recipes/train.py",
                *QUICK_RUN,
                f"run_dir={args.run_dir}",
                f"hydra.run.dir={args.run_dir}",
            ]
            subprocess.run([sys.executable, *command], check=True, cwd=ROOT)
    if args.run_dir is None:
        parser.error("--run-dir is required (or --quick)")
    tic = time.perf_counter()
    trainer = load_trainer(args.run_dir / "checkpoint", scratch)
    agent, cfg = trainer.agent, trainer.cfg
    if agent.dynamics_space != "latent":
        raise SystemExit(f"{args.run_dir} is not a run of agent.dynamics_space=latent")
    d = buffer_data(trainer)
    lib, dyn = agent.library, agent.dynamics
    horizon = cfg.agent.horizon
    lines = [f"# Latent rotations of the SILEO agent, diagnosed offline (run `{args.run_dir.name}`)", ""]
    lines.append(
        f"Checkpoint at agent step {trainer.step} ({trainer.updates} updates), {d.z.shape[0]} transitions, "
        f"{int(d.episode.unique().numel())} episodes of which {int(d.episode[d.held_out].unique().numel())} held "
        f"out ({int(d.held_out.sum())} transitions); {int(lib.is_primitive.sum())} primitives, "
        f"{int(lib.is_composite.sum())} composites, latent {d.z.shape[1]}, horizon {horizon}."
    )
    # the held-out windows metrics() scores: executed skill-phase steps of held-out episodes, usable primitives
    skill_phase = d.skill_phase
    labels = d.primitive.clamp_min(0)
    valid = skill_phase & d.held_out & dyn.usable_mask[labels]
    nearest, exact = lib.executed_primitive(d.action, args.tolerance)
    train = ~d.held_out
    rows: list[tuple[str, list[float], str]] = []
    fitted_windows = (
        skill_phase & train
    )  # the training episodes' executed steps: how well each model fits them

    def on_training(model: RotationWorldModel) -> str:
        values = kstep_ratios(d, fitted_windows, rotation_advance(model, labels))
        return f"{values[0]:.3f} / {values[4]:.3f}"

    # (a) the agent's rotations
    rows.append(("(a) agent's rotations, as trained", kstep_ratios(d, valid, rotation_advance(dyn, labels)),
                 on_training(dyn)))  # fmt: skip

    # (b) labels
    seed_phase = torch.arange(d.z.shape[0]) < trainer.seed_steps
    phases = {"seed (random)": seed_phase & ~skill_phase, "TD-MPC2": ~seed_phase & ~skill_phase,
              "skills": skill_phase, "continuous envs": (d.primitive >= 0) & d.continuous}  # fmt: skip
    label_rows = []
    for name, mask in phases.items():
        m = mask & train
        gap = (d.action - lib.primitive_action[nearest]).abs().amax(-1)[m]
        label_rows.append(
            f"| {name} | {int(m.sum())} | {int((m & exact).sum())} | "
            f"{float(gap.median()) if gap.numel() else float('nan'):.3f} |"
        )
    live = lib.is_primitive.nonzero().flatten()
    spacing = torch.cdist(lib.primitive_action[live], lib.primitive_action[live])
    spacing = spacing.masked_fill(torch.eye(len(live), dtype=torch.bool), float("inf")).amin(-1)
    per_skill = [
        (int(k), int((train & exact & (nearest == k)).sum()), int((train & (nearest == k)).sum()),
         int((valid & (labels == k)).sum()))
        for k in live
    ]  # fmt: skip
    exact_fraction = float((train & exact).sum()) / max(int(train.sum()), 1)
    print(
        f"labels: {exact_fraction:.3f} of the training transitions are exactly a primitive's action",
        flush=True,
    )

    # (d) Wahba and its projection onto the agent's basis
    exact_train = train & exact
    for prior in (agent.dynamics.primitives.identity_prior, 0.1, 0.0):
        w = wahba(agent, d, exact_train, nearest, prior)
        rows.append((f"(d) Wahba per skill, exact labels, identity prior {prior:g}",
                     kstep_ratios(d, valid, rotation_advance(w, labels)), on_training(w)))  # fmt: skip
    w_nearest = wahba(agent, d, train, nearest, agent.dynamics.primitives.identity_prior)
    rows.append(("(d) Wahba per skill, all nearest labels, agent's prior",
                 kstep_ratios(d, valid, rotation_advance(w_nearest, labels)), on_training(w_nearest)))  # fmt: skip
    for r in args.subspace:
        w_sub = wahba(
            agent, d, exact_train, nearest, agent.dynamics.primitives.identity_prior, subspace_dim=r
        )
        rows.append((f"(d) Wahba in a subspace of {r} shared by every skill, exact labels, agent's prior",
                     kstep_ratios(d, valid, rotation_advance(w_sub, labels)), on_training(w_sub)))  # fmt: skip
    w_agent = wahba(agent, d, exact_train, nearest, agent.dynamics.primitives.identity_prior)
    projected = copy.deepcopy(dyn)
    slots = w_agent.primitives.fitted.nonzero().flatten()
    if isinstance(projected.primitives, GeneratorRotations):
        projected.primitives._write_rotations(slots, w_agent.primitives.rotations[slots])
        rows.append(("(d) that Wahba projected onto the agent's 32-generator basis (a pruning's warm start)",
                     kstep_ratios(d, valid, rotation_advance(projected, labels)), on_training(projected)))  # fmt: skip

    # (e) TD-MPC2's dynamics MLP with the executed actions
    mlp = agent.tdmpc2.loss.world_model.dynamics.module
    trained = kstep_ratios(d, fitted_windows, lambda z, t: mlp(z, d.action[t]))
    rows.append(("(e) TD-MPC2's dynamics MLP, executed actions",
                 kstep_ratios(d, valid, lambda z, t: mlp(z, d.action[t])), f"{trained[0]:.3f} / {trained[4]:.3f}"))  # fmt: skip
    print(f"(a), (b), (d), (e) done in {time.perf_counter() - tic:.0f} s", flush=True)

    # (c) offline retraining of the generators on the frozen latents
    log_at = tuple(sorted({0, args.train_steps // 10, args.train_steps // 3, args.train_steps}))
    curves = {}
    if isinstance(dyn.primitives, GeneratorRotations):
        for which, keep, lrs in (
            ("nearest labels", train, args.nearest_lrs),
            ("exact labels only", exact_train, args.lrs),
        ):
            for lr in lrs:
                model = copy.deepcopy(dyn)
                t0 = time.perf_counter()
                curve = train_offline(
                    agent, model, d, keep, lr=lr, steps=args.train_steps, batch=args.batch, horizon=horizon,
                    seed=args.seed, valid=valid, labels=labels, log_at=log_at,
                )  # fmt: skip
                name = f"(c) agent's generators + {args.train_steps} offline steps, lr {lr:g}, {which}"
                curves[name] = curve
                rows.append((name, curve[max(curve)], on_training(model)))
                print(f"{name}: {time.perf_counter() - t0:.0f} s", flush=True)
                print(f"{name}: {fmt(curve[max(curve)])}", flush=True)
        # per-slot generators warm-started from Wahba (the form without the shared basis)
        sphere = dyn.embedding
        full = RotationWorldModel(
            sphere.sphere_dim, library=copy.deepcopy(lib), embedding=SimplexSphere(sphere.sphere_dim, sphere.simnorm_dim),
            primitives=GeneratorRotations(lib.max_skills, sphere.sphere_dim,
                                          identity_prior=dyn.primitives.identity_prior, min_transitions=1),
        )  # fmt: skip
        skills = nearest[exact_train].unique()
        full.fit(
            full.transitions_batch(d.z[exact_train], nearest[exact_train], d.z_next[exact_train]), skills
        )
        full.primitives.mark_learned(skills)
        for lr in args.per_slot_lrs:
            model = copy.deepcopy(full)
            curve = train_offline(
                agent, model, d, exact_train, lr=lr, steps=args.train_steps, batch=args.batch, horizon=horizon,
                seed=args.seed, valid=valid, labels=labels, log_at=log_at,
            )  # fmt: skip
            name = f"(c) per-slot generators from Wahba + {args.train_steps} steps, lr {lr:g}, exact labels"
            curves[name] = curve
            rows.append((name, curve[max(curve)], on_training(model)))

    # encoder drift against earlier snapshots of the same run
    drift_rows = []
    for snap in args.snapshot:
        old = load_trainer(snap, scratch)
        oa = old.agent
        z_old, zn_old = encode(oa, d.observation), encode(oa, d.next_observation)
        m = valid
        step_size = (d.z[m] - d.z_next[m]).norm(dim=-1).mean()
        drift = float((z_old[m] - d.z[m]).norm(dim=-1).mean() / step_size)
        # the snapshot's rotations on the windows whose executed slot meant the same primitive then
        same = oa.library.is_primitive[labels] & oa.dynamics.usable_mask[labels]
        same &= (oa.library.primitive_action[labels] - lib.primitive_action[labels]).abs().amax(-1) <= 1e-6
        v = valid & same
        own = kstep_ratios(d, v, rotation_advance(oa.dynamics, labels), z=z_old, z_next=zn_old)
        under_final = kstep_ratios(d, v, rotation_advance(oa.dynamics, labels))
        final_same = kstep_ratios(d, v, rotation_advance(dyn, labels))
        drift_rows.append(
            f"| step {old.step} | {drift:.3f} | {int(v.sum())} | {fmt(own)} | {fmt(under_final)} | {fmt(final_same)} |"
        )
        old.close()

    # report
    lines += ["", "## Held-out latent error over no change's (k = 1..5 steps)", "",
              f"{int(valid.sum())} held-out skill-phase transitions; mean L2 error of the latent k steps ahead under "
              "the final encoder, over that of predicting no change on the same windows; the last column scores the "
              f"{int(fitted_windows.sum())} executed steps of the training episodes (what the fits saw).", "",
              "| model | k=1 | k=2 | k=3 | k=4 | k=5 | training windows k=1 / k=5 |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, values, note in rows:
        lines.append(f"| {name} | " + " | ".join(f"{v:.3f}" for v in values) + f" | {note} |")
    lines += ["", f"## Labels of the training transitions (not held out; exact: max |a - primitive| <= "
              f"{args.tolerance:g})", "", "| phase | transitions | exactly a primitive's action | median gap to the "
              "nearest primitive |", "|---|---|---|---|", *label_rows, "",
              f"Nearest other primitive (L2, median over the {len(live)} primitives): "
              f"{float(spacing.median()) if len(live) > 1 else float('nan'):.3f}; exactly labelled: "
              f"{exact_fraction:.3f} of the training transitions (what a TD-MPC2 batch samples, uniformly).", "",
              "| slot | exact training transitions | nearest-labelled training transitions | held-out windows |",
              "|---|---|---|---|", *[f"| {k} | {e} | {n} | {h} |" for k, e, n, h in per_skill]]  # fmt: skip
    if curves:
        lines += ["", "## Offline training curves (held-out k = 1 / k = 5 ratio at each step)", "",
                  "| variant | " + " | ".join(f"step {s}" for s in log_at) + " |",
                  "|---|" + "---|" * len(log_at)]  # fmt: skip
        for name, curve in curves.items():
            lines.append(
                f"| {name} | " + " | ".join(f"{c[0]:.3f} / {c[4]:.3f}" for c in curve.values()) + " |"
            )
    if drift_rows:
        lines += ["", "## Encoder drift", "",
                  "drift: mean L2 between the snapshot's and the final encoder's latents of the held-out "
                  "observations, over the mean 1-step change under the final encoder. Then k = 1..5 ratios on the "
                  "held-out windows whose slots held the same primitive at the snapshot.", "",
                  "| snapshot | drift | windows' steps | its rotations, its encoder | its rotations, final encoder "
                  "| final rotations, final encoder |", "|---|---|---|---|---|---|", *drift_rows]  # fmt: skip
    text = "\n".join(lines) + "\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)
    for name, values, _ in rows:
        print(
            f"{name.split(' ', 1)[0]} {name.split(' ', 1)[1]}: held-out latent error / no change at k=1..5 {fmt(values)}"
        )
    print(f"wrote {args.out} in {time.perf_counter() - tic:.0f} s")
    trainer.close()


if __name__ == "__main__":
    main()
