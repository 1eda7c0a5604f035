"""Which dynamics can TD-MPC2 learn its latent with: the MLP against rotations, trained the same way on the same data.

The learning curves train each agent online, where its planner also chooses its data. Here every candidate
dynamics is trained offline, with TD-MPC2's own update (encoder, dynamics, reward head, Q ensemble and policy
prior from scratch, :class:`~torchrl_sileo.agents.TdMpc2Agent` at the 1M size, batch 256, horizon 3) on the same
fixed transitions, so that only the dynamics differs. The transitions are the replay buffers of train recipe
runs (``--run-dirs``; by default the six walker-walk SILEO agents of the planner study, cached by
``bench_skill_planner.py --dynamics-space latent --learned-sphere``), pooled, the last episode of each held out.

Candidates (each a drop-in for the dynamics MLP on SimNorm's latent):

- ``mlp``: TD-MPC2's dynamics MLP (``agent.dynamics=mlp``);
- ``rotation``: :class:`~torchrl_sileo.agents.ActionRotationDynamics`, ``R(a)`` in fixed planes of a learned
  basis, a function of the action alone (``agent.dynamics=rotation``);
- ``state_rotation``: :class:`~torchrl_sileo.agents.StateRotationDynamics`, ``exp(sum_i w_i(z, a) G_i)``
  (``agent.dynamics=state_rotation``);
- ``action_generators`` (a diagnostic): the same generators with weights ``w(a)`` of the action alone: rotations
  that do not commute, still a function of the action alone;
- ``action_linear`` (a diagnostic): ``u' = normalise((I + sum_i w_i(a) B_i) u)`` with unconstrained ``B_i``: a
  linear map of the action alone that need not be a rotation;
- ``low_rank_generators`` (a diagnostic): the state rotation with generators ``U_i V_i^T - V_i U_i^T`` of rank
  ``2 --rank``, whose products would cost ``4 L rank`` instead of ``L^2``;
- ``plane_rotation`` (a diagnostic): one rotation per step in the plane of the sphere point and a direction that
  TD-MPC2's dynamics MLP picks from latent and action. It constrains nothing (every point is one such rotation
  away), so it tells what the sphere map costs apart from the generators.

``--generators`` and ``--hidden`` set the generator families' sizes (the state rotation's are
``agent.state_rotation.generators`` and ``hidden``).

Figure: on the held-out episodes, under each model's own encoder, the latent MSE k = 1..5 steps ahead over no
change's (below 1 beats no change; a collapsing latent cannot make it small) and the reward head's mean absolute
error at the imagined latent (beside the same head at the window's first latent, no change), every
``--eval-every`` updates.

Usage::

    python benchmarks/bench_dynamics_offline.py --out benchmarks/dynamics_offline   # writes .md, .json, .png
    python benchmarks/bench_dynamics_offline.py --dynamics state_rotation --hidden 256 --out ...  # a wider weight MLP
    python benchmarks/bench_dynamics_offline.py --quick    # a tiny run trained here, 20 updates each
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch
from _machine import machine
from _quick import parse_args, quick_dir
from bench_dynamics_report import markdown_table, quick_runs, scores
from tensordict import TensorDictBase
from torch import nn

from torchrl_sileo.agents import (
    StateRotationDynamics,
    TdMpc2Agent,
    make_tdmpc2_modules,
    tdmpc2_discount,
    with_rotation_dynamics,
)
from torchrl_sileo.agents.checkpoints import seed_everything
from torchrl_sileo.agents.replay import make_replay_buffer
from torchrl_sileo.agents.sphere_dynamics import SphereDynamics
from torchrl_sileo.agents.tdmpc2 import DYNAMICS
from torchrl_sileo.config import StateRotationConfig

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
STUDY = HERE / ".cache" / "planner_study"
DEFAULT_RUNS = [STUDY / f"walker-walk-latent-learned-sphere-terminal-skill-seed{s}" for s in range(1, 7)]
SIZE = {"latent_dim": 128, "enc_dim": 256, "mlp_dim": 384, "num_q": 2}  # the 1M model
KEYS = [
    "observation",
    "action",
    "episode",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "terminated"),
]


class ActionGenerators(StateRotationDynamics):
    """:class:`StateRotationDynamics` whose generator weights read the action alone (``w(a)``)."""

    def __init__(self, latent_dim: int, action_dim: int, **kwargs) -> None:
        super().__init__(latent_dim, action_dim, **kwargs)
        first = self.weights[0]
        self.weights[0] = nn.Linear(action_dim, first.out_features)

    def _weights(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.weights(action)


class ActionLinear(ActionGenerators):
    """``u' = normalise((I + sum_i w_i(a) B_i) u)``: the generators' skew-symmetry dropped, one Taylor term."""

    def __init__(self, latent_dim: int, action_dim: int, **kwargs) -> None:
        super().__init__(latent_dim, action_dim, terms=1, **kwargs)

    def generators(self) -> torch.Tensor:
        return self.raw


class LowRankGenerators(StateRotationDynamics):
    """:class:`StateRotationDynamics` with generators of rank ``2 rank``: ``G_i = U_i V_i^T - V_i U_i^T``, ``U_i``
    and ``V_i`` ``(L, rank)``, so that ``G_i u`` costs ``4 L rank`` instead of ``L^2`` (scored here by the same
    Taylor step through the full matrices: quality, not speed)."""

    def __init__(self, latent_dim: int, action_dim: int, rank: int, **kwargs) -> None:
        super().__init__(latent_dim, action_dim, **kwargs)
        del self.raw
        scale = (0.1 / (latent_dim * rank**0.5)) ** 0.5  # U V^T's entries: 0.1 / L, as the full P_i's
        shape = (self.num_generators, latent_dim, rank)
        self.u, self.v = (nn.Parameter(torch.randn(shape) * scale) for _ in range(2))

    def generators(self) -> torch.Tensor:
        p = self.u @ self.v.mT
        return p - p.mT


class PlaneRotation(SphereDynamics):
    """One rotation per step in the plane of ``u`` and a direction an MLP of ``[z, a]`` picks:
    ``exp(d u^T - u d^T) u = cos|d| u + sin|d| d / |d|``, ``d`` the MLP's output made tangent at ``u``. Any
    point of the sphere is one such step away, so the rotation constrains nothing: beside the state rotation it
    separates what its shared generators cost from what the sphere map (SimNorm's square roots, one sphere)
    costs. The MLP is TD-MPC2's dynamics MLP without its last LayerNorm and SimNorm, its output layer scaled by
    0.1 at the start (near the identity, as the generators)."""

    def __init__(
        self, latent_dim: int, action_dim: int, body: nn.Module, simnorm_dim: int = 8, **_sizes: int
    ) -> None:
        super().__init__(latent_dim, action_dim, simnorm_dim)  # the generator sizes do not apply
        self.direction = body
        with torch.no_grad():
            body[-1].weight.mul_(0.1)
            body[-1].bias.mul_(0.1)

    def move(self, points: torch.Tensor, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        d = self.direction(torch.cat((latent, action), -1))
        d = d - (d * points).sum(-1, keepdim=True) * points
        angle = d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        out = angle.cos() * points + angle.sin() * d / angle
        return out / out.norm(dim=-1, keepdim=True)


DIAGNOSTICS = {"action_generators": ActionGenerators, "action_linear": ActionLinear,
               "low_rank_generators": LowRankGenerators, "plane_rotation": PlaneRotation}  # fmt: skip
DIAGNOSTIC_OPTIONS = {"low_rank_generators": ("rank",)}  # flags a diagnostic reads beyond the sizes
CANDIDATES = (*DYNAMICS, *DIAGNOSTICS)


def load_transitions(run_dir: Path) -> TensorDictBase:
    """The transitions of a run's checkpointed replay buffer, in storage order."""
    folder = run_dir / "checkpoint" / "buffer"
    if not folder.is_dir():
        raise SystemExit(f"error: {run_dir} has no checkpointed replay buffer ({folder} is missing)")
    capacity = json.loads((folder / "storage" / "meta.json").read_text())["episode"]["shape"][0]
    buffer = make_replay_buffer(capacity, num_envs=1, horizon=1, batch_size=1)
    buffer.loads(folder)
    return buffer.storage[: len(buffer)].select(*KEYS).clone()


def pooled(run_dirs: list[Path]) -> tuple[TensorDictBase, TensorDictBase]:
    """The training transitions and the held-out episodes ``(E, T)``: the last episode of every run held out."""
    train, held = [], []
    for i, run in enumerate(run_dirs):
        data = load_transitions(run)
        data["episode"] = data["episode"] + 1_000_000 * i  # episode ids unique across runs
        last = data["episode"] == data["episode"].max()
        train.append(data[~last])
        held.append(data[last])
    length = min(len(h) for h in held)
    return torch.cat(train), torch.stack([h[:length] for h in held])


def build(name: str, args, observation_dim: int, action_dim: int, episode_length: int) -> TdMpc2Agent:
    """The candidate ``name``; the generator families (the state rotation and the diagnostics) take
    ``args.generators`` and ``args.hidden``."""
    seed_everything(args.seed)
    dynamics = name if name in DYNAMICS else "mlp"
    generators = {"generators": args.generators, "hidden": args.hidden}
    options = generators if dynamics == "state_rotation" else None
    modules = list(make_tdmpc2_modules(observation_dim=observation_dim, action_dim=action_dim, **SIZE,
                                       dynamics=dynamics, dynamics_options=options))  # fmt: skip
    if name in DIAGNOSTICS:
        extra = {option: getattr(args, option) for option in DIAGNOSTIC_OPTIONS.get(name, ())}
        # the plane rotation's direction: the MLP built above without its last LayerNorm and SimNorm
        if name == "plane_rotation":
            extra["body"] = nn.Sequential(*list(modules[0].dynamics.module)[:-2])
        diagnostic = DIAGNOSTICS[name](SIZE["latent_dim"], action_dim, **generators, **extra)
        modules[0] = with_rotation_dynamics(modules[0], diagnostic)
    return TdMpc2Agent(*modules, discount=tdmpc2_discount(episode_length))


def train(name: str, args, data: TensorDictBase, held: TensorDictBase) -> dict:
    """One candidate trained for ``args.updates`` updates; its scores every ``args.eval_every``."""
    agent = build(name, args, data["observation"].shape[-1], data["action"].shape[-1], held.shape[1])
    buffer = make_replay_buffer(
        len(data), num_envs=1, horizon=agent.planner.horizon, batch_size=args.batch_size
    )
    buffer.extend(data)
    curve, seconds = [], 0.0
    for update in range(1, args.updates + 1):
        start = time.process_time()
        agent.update(buffer.sample())
        seconds += time.process_time() - start
        if update % args.eval_every == 0 or update == args.updates:
            curve.append({"update": update, **scores(agent, held, args.horizon)})
    latent = " ".join(f"{v:.3f}" for v in curve[-1]["latent"])
    print(f"{name}, {args.updates} updates: held-out latent MSE / no change at k=1..{args.horizon} {latent}; "
          f"reward error at k=1 {curve[-1]['reward'][0]:.4f} (no change {curve[-1]['reward_no_change'][0]:.4f})",
          flush=True)  # fmt: skip
    return {"dynamics": name, "seed": args.seed, "curve": curve, "cpu_s_per_update": seconds / args.updates}


def generator_flags(args) -> str:
    """``--generators`` and ``--hidden`` where they differ from the library's defaults, and ``--rank`` where it is
    read, for the command line."""
    flags = [f"--{n} {getattr(args, n)} " for n in ("generators", "hidden")
             if getattr(args, n) != getattr(StateRotationConfig, n)]  # fmt: skip
    if "low_rank_generators" in args.dynamics:
        flags.append(f"--rank {args.rank} ")
    return "".join(flags)


def report(results: list[dict], args, sizes: tuple[int, int, int], path: Path) -> None:
    """``path`` .md (the table at the last evaluation), .json (every evaluation) and .png (both figures)."""
    ks = range(1, args.horizon + 1)
    runs = " ".join(os.path.relpath(r, ROOT) for r in args.run_dirs) if not args.quick else "(quick)"
    lines = [
        "# Which dynamics TD-MPC2 learns its latent with, offline on the same transitions",
        "",
        f"Command: `python benchmarks/bench_dynamics_offline.py --run-dirs {runs} --dynamics "
        f"{' '.join(args.dynamics)} --updates {args.updates} --eval-every {args.eval_every} --seed {args.seed} "
        f"{generator_flags(args)}--out {args.out_name}`.",
        "",
        f"Machine: {machine()}.",
        "",
        f"Data: {sizes[0]} training transitions and {sizes[1]} held-out episodes of {sizes[2]} steps (the last "
        "episode of each run). Every candidate: TD-MPC2's full update from scratch at the 1M size, batch "
        f"{args.batch_size}, horizon 3, seed {args.seed}; scored under its own encoder at every step of a "
        "held-out episode that leaves k steps. See the script's docstring for the candidates.",
    ]
    lines += markdown_table(
        f"Held-out latent MSE k steps ahead over no change's after {args.updates} updates (below 1 beats no change), "
        "and CPU seconds per update:",
        ["dynamics", *(f"k = {k}" for k in ks), "CPU s / update"],
        [[r["dynamics"], *(f"{v:.3f}" for v in r["curve"][-1]["latent"]), f"{r['cpu_s_per_update']:.3f}"]
         for r in results],
    )  # fmt: skip
    lines += markdown_table(
        "Reward k steps ahead, mean absolute error of the reward head at the imagined latent / at the window's first "
        "latent (no change) / at the encoded true latent (the head's own error):",
        ["dynamics", *(f"k = {k}" for k in ks)],
        [[r["dynamics"], *(f"{a:.4f} / {b:.4f} / {c:.4f}" for a, b, c in
          zip(*(r["curve"][-1][n] for n in ("reward", "reward_no_change", "reward_encoded")), strict=True))]
         for r in results],
    )  # fmt: skip
    lines += ["", f"Figure: [`{path.name}.png`]({path.name}.png): the latent error at k = 1 and 5 over the updates, "
              "and against k at the end.", ""]  # fmt: skip
    path.with_suffix(".md").write_text("\n".join(lines))
    path.with_suffix(".json").write_text(json.dumps({"command": lines[2], "results": results}, indent=1))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for r in results:
        updates = [c["update"] for c in r["curve"]]
        line = axes[0].plot(updates, [c["latent"][0] for c in r["curve"]], marker="o", label=r["dynamics"])[0]
        axes[0].plot(updates, [c["latent"][-1] for c in r["curve"]], ls=":", color=line.get_color())
        axes[1].plot(ks, r["curve"][-1]["latent"], marker="o", color=line.get_color(), label=r["dynamics"])
    for ax in axes:
        ax.axhline(1.0, color="grey", lw=0.8, ls="--")
    axes[0].set(xlabel="updates", ylabel="latent MSE / no change", title="held out, k = 1 (dotted: k = 5)")
    axes[1].set(
        xlabel="steps ahead k", ylabel="latent MSE / no change", title=f"after {args.updates} updates"
    )
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path.with_suffix(".png"), dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--run-dirs", nargs="+", type=Path, default=DEFAULT_RUNS,
                        help="train recipe runs whose checkpointed replay buffers are the data")  # fmt: skip
    parser.add_argument("--dynamics", nargs="+", choices=CANDIDATES, default=list(CANDIDATES))
    parser.add_argument("--updates", type=int, default=2000)
    parser.add_argument("--eval-every", type=int, default=500)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--horizon", type=int, default=5, help="the largest k scored")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--generators", type=int, default=StateRotationConfig.generators,
                        help="the state rotation's and the diagnostics' generators")  # fmt: skip
    parser.add_argument("--hidden", type=int, default=StateRotationConfig.hidden,
                        help="the width of their weight MLP")  # fmt: skip
    parser.add_argument("--rank", type=int, default=8, help="U_i's and V_i's columns (low_rank_generators)")
    parser.add_argument("--out", type=Path, default=HERE / "dynamics_offline")
    args = parse_args(parser, {"updates": 20, "eval_every": 10, "batch_size": 16, "horizon": 3})
    for name in ("updates", "eval_every", "batch_size", "horizon", "generators", "hidden", "rank"):
        if getattr(args, name) < 1:
            raise SystemExit(
                f"error: --{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}"
            )
    torch.set_num_threads(1)
    if args.quick:
        args.run_dirs, args.out = quick_runs(quick_dir()), quick_dir() / "dynamics_offline"
    args.out_name = os.path.relpath(args.out, ROOT) if not args.quick else args.out.name
    data, held = pooled(args.run_dirs)
    if held.shape[1] <= args.horizon:
        raise SystemExit(f"error: the held-out episodes have {held.shape[1]} steps, --horizon needs more")
    results = [train(name, args, data, held) for name in args.dynamics]
    report(results, args, (len(data), held.shape[0], held.shape[1]), args.out)
    print(f"wrote {args.out_name}.md")


if __name__ == "__main__":
    main()
