"""Which sphere for TD-MPC2's SimNorm latent: whole-vector rotations renormalised, or one rotation per group.

TD-MPC2's latent is ``G`` SimNorm groups of 8 probabilities. Their square roots lie on a product of ``G``
unit spheres S^7, and, scaled by ``1 / sqrt(G)``, on the unit sphere S^(L-1). A skill's rotation can then act on
the whole vector (``SimplexSphere``, the agent's choice: one rotation in SO(L) mixing the groups, the groups
renormalised after it) or on each group alone (block rotations: ``G`` rotations in SO(8), which keep every group
on its sphere, so nothing needs renormalising, but never mix groups). Both are fitted here in closed form
(Wahba per skill, the same identity prior of 2 pseudo "no change" transitions per dimension) on the latents of a
trained TD-MPC2 encoder, frozen, and compared on held-out transitions with TD-MPC2's own dynamics MLP of the same
checkpoint (given the primitives' actions) and with no change.

Data: the transitions of ``bench_latent_model.py`` (8 fixed random primitives on walker-walk, 12 episodes of 250
agent steps, 10 to fit and 2 held out; ``spread``: a fresh primitive every step, ``confined``: each held 25
steps), cached under ``benchmarks/.cache/latent/`` and shared with it. The encoder, the dynamics MLP: the TD-MPC2 checkpoint given with
``--checkpoint`` (default: the baseline learning curve's, ``benchmarks/curves/walker-walk-1M-tdmpc2-seed1``, which
stays on the machine that trains it). The figure: held-out latent MSE over no change's, 1 and 3 steps ahead.

Usage::

    python benchmarks/bench_simnorm_sphere.py                    # walker-walk, seeds 1 2 3, both regimes
    python benchmarks/bench_simnorm_sphere.py --quick            # an untrained TD-MPC2, 3 short episodes
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import torch
from _machine import machine
from _quick import parse_args, quick_dir
from bench_latent_model import REGIMES, collect

from torchrl_sileo import RotationWorldModel, SimplexSphere
from torchrl_sileo.agents.tdmpc2 import TdMpc2Agent, make_tdmpc2_modules
from torchrl_sileo.geometry import wahba

HERE = Path(__file__).resolve().parent
SIZES = {"1M": {"latent_dim": 128, "enc_dim": 256, "mlp_dim": 384, "num_q": 2}}
PRIOR = 2.0  # pseudo "no change" transitions per dimension, both fits


def load_tdmpc2(checkpoint: Path | None, observation_dim: int, action_dim: int) -> TdMpc2Agent:
    """TD-MPC2 at the 1M size, restored from a train recipe's ``checkpoint/state.pt`` (untrained without one)."""
    torch.manual_seed(0)
    agent = TdMpc2Agent(
        *make_tdmpc2_modules(observation_dim=observation_dim, action_dim=action_dim, **SIZES["1M"])
    )
    if checkpoint is not None:
        state = torch.load(checkpoint, weights_only=False, map_location="cpu")["agent"]
        agent.load_state_dict(state.get("tdmpc2", state))  # a TD-MPC2 run, or a SILEO run's TD-MPC2
    return agent


def block_rotations(
    u: torch.Tensor, u_next: torch.Tensor, skill: torch.Tensor, k: int, groups: int
) -> torch.Tensor:
    """``(K, G, 8, 8)``: Wahba per skill and group on the groups' unit-norm points, with the identity prior."""
    size = u.shape[-1] // groups
    a = torch.nn.functional.normalize(u.unflatten(-1, (groups, size)), dim=-1)
    b = torch.nn.functional.normalize(u_next.unflatten(-1, (groups, size)), dim=-1)
    eye = torch.eye(size, dtype=u.dtype).expand(groups, size, size)
    out = []
    for s in range(k):
        mine = skill == s
        before = torch.cat([a[mine].transpose(0, 1), eye], 1)  # (G, N + 8, 8): the prior as pseudo-pairs
        after = torch.cat([b[mine].transpose(0, 1), eye], 1)
        weights = torch.cat([torch.ones(groups, int(mine.sum())), torch.full((groups, size), PRIOR)], 1)
        out.append(wahba(before, after, weights.to(u.dtype)))
    return torch.stack(out)


def rotate_blocks(u: torch.Tensor, rotations: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
    """Each group of ``u`` ``(N, L)`` turned by its skill's block rotation."""
    r = rotations[skill]  # (N, G, 8, 8)
    return torch.einsum("ngij,ngj->ngi", r, u.unflatten(-1, r.shape[1:3])).flatten(-2)


def evaluate(data: dict, agent: TdMpc2Agent, train: int) -> dict[str, list[float]]:
    """Held-out latent MSE over no change's, 1 and 3 steps ahead, for each model."""
    world_model = agent.loss.world_model
    encoder, dynamics = world_model.encoder.module, world_model.dynamics.module
    with torch.no_grad():
        z, z_next = encoder(data["obs"]), encoder(data["nxt"])
    latent_dim, (episodes, steps) = z.shape[-1], data["skill"].shape
    sphere = SimplexSphere(latent_dim)
    k = data["primitives"].shape[0]
    skill = data["skill"]
    fit = slice(0, train)
    whole = RotationWorldModel(latent_dim, k, embedding=sphere, identity_prior=PRIOR, allow_non_unique=True)
    whole.fit(whole.transitions_batch(z[fit].reshape(-1, latent_dim), skill[fit].reshape(-1),
                                      z_next[fit].reshape(-1, latent_dim)))  # fmt: skip
    u, u_next = (
        sphere.embed(z[fit].reshape(-1, latent_dim)),
        sphere.embed(z_next[fit].reshape(-1, latent_dim)),
    )
    blocks = block_rotations(u, u_next, skill[fit].reshape(-1), k, sphere.groups)
    held = slice(train, episodes)
    starts = steps - 2  # windows of 3 steps
    out: dict[str, list[float]] = {}
    with torch.no_grad():
        for horizon in (1, 3):
            start = z[held, :starts].reshape(-1, latent_dim)
            target = z_next[held, horizon - 1 : horizon - 1 + starts].reshape(-1, latent_dim)
            steps_skill = [skill[held, j : j + starts].reshape(-1) for j in range(horizon)]
            predictions = {
                "whole vector (SimplexSphere)": start,
                "blocks SO(8)^G": start,
                "TD-MPC2's MLP": start,
            }
            for s in steps_skill:
                action = data["primitives"][s]
                predictions["whole vector (SimplexSphere)"] = whole.predict(
                    predictions["whole vector (SimplexSphere)"], s
                )
                predictions["blocks SO(8)^G"] = sphere.unembed(
                    rotate_blocks(sphere.embed(predictions["blocks SO(8)^G"]), blocks, s)
                )
                predictions["TD-MPC2's MLP"] = dynamics(predictions["TD-MPC2's MLP"], action)
            base = (start - target).pow(2).sum(-1).mean()
            for name, value in predictions.items():
                out.setdefault(name, []).append(float((value - target).pow(2).sum(-1).mean() / base))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--checkpoint", type=Path,
                        default=HERE / "curves" / "walker-walk-1M-tdmpc2-seed1" / "checkpoint" / "state.pt")  # fmt: skip
    parser.add_argument("--task", default="walker-walk")
    parser.add_argument("--regimes", nargs="+", default=["spread", "confined"], choices=sorted(REGIMES))
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    parser.add_argument("--episodes", type=int, default=12)
    parser.add_argument("--steps", type=int, default=250)
    quick = {"regimes": ["spread"], "seeds": [1], "episodes": 3, "steps": 20}
    args = parse_args(parser, quick)
    torch.set_num_threads(1)
    cache = quick_dir() if args.quick else HERE / ".cache" / "latent"
    checkpoint = None if args.quick else args.checkpoint
    if checkpoint is not None and not checkpoint.exists():
        raise SystemExit(f"no TD-MPC2 checkpoint at {checkpoint}: train one (RESULTS.md, the learning curve) or "
                         "pass --checkpoint PATH (a train recipe run's checkpoint/state.pt).")  # fmt: skip
    print(f"machine: {machine()}")
    print(f"encoder and dynamics MLP: {checkpoint or 'an untrained TD-MPC2 (quick)'}")
    if checkpoint is not None:
        step = torch.load(checkpoint, weights_only=False, map_location="cpu")["step"]
        print(f"checkpoint at agent step {step}")
    results: dict[tuple[str, str], list[list[float]]] = {}
    agent = None
    for regime in args.regimes:
        for seed in args.seeds:
            data = collect(args.task, regime, seed, cache, args.episodes, args.steps)
            if agent is None:
                agent = load_tdmpc2(checkpoint, data["obs"].shape[-1], data["primitives"].shape[-1])
            for name, value in evaluate(data, agent, train=max(args.episodes - 2, 1)).items():
                results.setdefault((regime, name), []).append(value)
    print("| regime | model in the frozen latent | held-out MSE / no change, k = 1 | k = 3 |")
    print("|---|---|---|---|")
    for (regime, name), values in results.items():
        mean = torch.tensor(values).mean(0).tolist()
        print(f"| {args.task} {regime} | {name} | {mean[0]:.3f} | {mean[1]:.3f} |")


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    main()
