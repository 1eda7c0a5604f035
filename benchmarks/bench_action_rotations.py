"""Rotation dynamics for TD-MPC2's latent: the cost and the fit of five parameterisations of ``R(a)`` in SO(L).

Each candidate is a drop-in for TD-MPC2's dynamics MLP, ``(latent, action) -> next latent``, acting as
``unembed(R(a) embed(z))`` on :class:`~torchrl_sileo.latent.simplex.SimplexSphere`'s sphere:

- ``mlp``: the world model's own dynamics MLP (:func:`~torchrl_sileo.agents.make_tdmpc2_modules`), the baseline;
- ``exp``: ``exp(sum_i phi_i(a) G_i)`` with ``k`` learned skew generators ``G_i`` and a small MLP ``phi``, one
  ``torch.linalg.matrix_exp`` per sample;
- ``cayley``: ``(I - A(a))^-1 (I + A(a)) u`` with the same ``A(a)``, one solve per sample;
- ``taylor``: ``exp(A(a)) u`` by ``K`` Taylor terms ``A^n u / n!`` (no matrix formed), renormalised;
- ``householder``: a product of an even number of reflections with action-linear vectors (in SO(L));
- ``block``: :class:`~torchrl_sileo.agents.ActionRotationDynamics`, fixed planes of a learned basis ``Q``
  turned by action-linear angles, ``Q^T B(theta(a)) Q`` (``Q`` computed once per parameter value without
  gradients); ``block, Q per call`` recomputes ``Q`` at every call, and ``givens (Q = I)`` freezes ``Q`` at the
  identity (rotations in fixed coordinate planes, O(L) per sample).

Cost: a plan's dynamics calls, forward only without gradients, at the planner's shape (batch 512, 6 iterations x
horizon 3 = 18 chained calls), one thread, best of ``--repeats`` rounds that alternate the candidates so that a
load from elsewhere hits all alike; ratios are against the MLP measured in the same run. The per-sample
``exp`` and ``cayley`` are timed on a sub-batch (``--sub-batch``) and scaled to 512 (their cost is linear in the
batch). Sizes: 1M (latent 128, MLP 384) and 5M (latent 512, MLP 512), 6-dimensional actions (walker).

Fit: every candidate and the MLP get the same synthetic transitions on SimNorm latents and ``--steps`` Adam steps
(batch 256, learning rate ``--lr``) of TD-MPC2's consistency loss (latent MSE); the figure is the held-out MSE
over no change's (1: no better than predicting ``z' = z``). Two teachers: a random non-commuting rotation field
``exp(sum_i phi*_i(a) G*_i)`` (the rotation hypothesis, which no commuting family can represent) and a random
residual MLP field ``simnorm(log z + f(z, a))`` (not a rotation). ``exp`` and ``cayley`` are fitted only at
latents of at most 64 (their backward pass costs seconds per step at 128).

Usage::

    PYTHONPATH=$PWD python benchmarks/bench_action_rotations.py            # writes action_rotations.md / .json
    PYTHONPATH=$PWD python benchmarks/bench_action_rotations.py --quick    # tiny sizes, seconds, writes nothing
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch
from _machine import machine
from _quick import parse_args
from torch import nn

from torchrl_sileo.agents import ActionRotationDynamics, make_tdmpc2_modules
from torchrl_sileo.latent.simplex import SimplexSphere

HERE = Path(__file__).resolve().parent
SIZES = {"1M": (128, 384), "5M": (512, 512)}  # latent, MLP width
PER_SAMPLE = (
    "exp",
    "cayley",
)  # one matrix exponential or solve per sample: timed on a sub-batch, fitted small


class _Generated(nn.Module):
    """``A(a) = sum_i phi_i(a) G_i``: ``k`` skew generators and a small MLP ``phi`` (the ``exp``, ``cayley`` and
    ``taylor`` candidates differ only in how they apply ``exp``-like maps of ``A(a)`` to ``u``)."""

    def __init__(
        self, latent_dim: int, action_dim: int, kind: str, generators: int = 8, terms: int = 4
    ) -> None:
        super().__init__()
        self.kind, self.terms, self.latent_dim = kind, terms, latent_dim
        self.sphere = SimplexSphere(latent_dim)
        self.raw = nn.Parameter(torch.randn(generators, latent_dim, latent_dim) * (0.1 / latent_dim))
        self.phi = nn.Sequential(nn.Linear(action_dim, 64), nn.Mish(), nn.Linear(64, generators))

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        z, a = inputs[..., : self.latent_dim], inputs[..., self.latent_dim :]
        u, w, g = self.sphere.embed(z), self.phi(a), self.raw - self.raw.mT
        if self.kind == "taylor":  # A^n u as sum_i w_i G_i (A^(n-1) u): no (L, L) matrix per sample
            term, out, stacked = u, u, g.flatten(0, 1).mT  # (L, k L): all G_i v in one product
            for n in range(1, self.terms + 1):
                term = ((term @ stacked).unflatten(-1, (-1, self.latent_dim)) * w.unsqueeze(-1)).sum(-2) / n
                out = out + term
            out = out / out.norm(dim=-1, keepdim=True)
        else:
            gen = torch.einsum("bk,kij->bij", w, g)
            if self.kind == "exp":
                out = (torch.linalg.matrix_exp(gen) @ u.unsqueeze(-1)).squeeze(-1)
            else:
                eye = torch.eye(self.latent_dim, dtype=u.dtype)
                out = torch.linalg.solve(eye - gen, (u + (gen @ u.unsqueeze(-1)).squeeze(-1)))
        return self.sphere.unembed(out)


class _Householder(nn.Module):
    """A product of ``reflections`` (even) reflections ``I - 2 v v^T / |v|^2`` with ``v_i(a)`` linear in ``a``."""

    def __init__(self, latent_dim: int, action_dim: int, reflections: int = 8) -> None:
        super().__init__()
        self.latent_dim, self.reflections = latent_dim, reflections
        self.sphere = SimplexSphere(latent_dim)
        self.vectors = nn.Linear(action_dim, reflections * latent_dim)
        with torch.no_grad():  # pairs of equal reflections at a = 0: the product starts near the identity
            self.vectors.weight.mul_(0.1)
            pairs = self.vectors.bias.view(reflections // 2, 2, latent_dim)
            pairs[:, 1] = pairs[:, 0]

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        z, a = inputs[..., : self.latent_dim], inputs[..., self.latent_dim :]
        u = self.sphere.embed(z)
        vs = self.vectors(a).unflatten(-1, (self.reflections, self.latent_dim))
        for v in vs.unbind(-2):
            u = u - 2 * v * ((v * u).sum(-1, keepdim=True) / (v * v).sum(-1, keepdim=True))
        return self.sphere.unembed(u)


class _BlockPerCall(ActionRotationDynamics):
    """:class:`ActionRotationDynamics` recomputing ``Q`` at every call (the cost its cache removes)."""

    def basis(self) -> torch.Tensor:
        return self._cayley()


def _givens(latent_dim: int, action_dim: int) -> nn.Module:
    module = ActionRotationDynamics(latent_dim, action_dim)
    module.skew.requires_grad_(False)  # Q = I: the planes are the coordinate pairs
    return module


def _mlp(latent_dim: int, action_dim: int, mlp_dim: int) -> nn.Module:
    world_model, _, _ = make_tdmpc2_modules(observation_dim=8, action_dim=action_dim, latent_dim=latent_dim,
                                            mlp_dim=mlp_dim, num_q=2)  # fmt: skip
    return world_model.dynamics.module


def candidates(latent_dim: int, action_dim: int, mlp_dim: int) -> dict[str, Callable[[], nn.Module]]:
    return {
        "mlp": lambda: _mlp(latent_dim, action_dim, mlp_dim),
        "exp": lambda: _Generated(latent_dim, action_dim, "exp"),
        "cayley": lambda: _Generated(latent_dim, action_dim, "cayley"),
        "taylor": lambda: _Generated(latent_dim, action_dim, "taylor"),
        "householder": lambda: _Householder(latent_dim, action_dim),
        "block": lambda: ActionRotationDynamics(latent_dim, action_dim),
        "block, Q per call": lambda: _BlockPerCall(latent_dim, action_dim),
        "givens (Q = I)": lambda: _givens(latent_dim, action_dim),
    }


def simnorm_latents(n: int, latent_dim: int, generator: torch.Generator) -> torch.Tensor:
    return (2 * torch.randn(n, latent_dim // 8, 8, generator=generator)).softmax(-1).flatten(-2)


@torch.no_grad()
def time_plans(latent_dim: int, action_dim: int, mlp_dim: int, batch: int, calls: int, repeats: int,
               sub_batch: int) -> dict[str, float]:  # fmt: skip
    """Seconds per plan (``calls`` chained dynamics calls on ``batch`` samples), best of ``repeats``."""
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    modules = {name: make() for name, make in candidates(latent_dim, action_dim, mlp_dim).items()}
    for module in modules.values():
        module.eval()
    actions = torch.rand(calls, batch, action_dim, generator=g) * 2 - 1
    start = simnorm_latents(batch, latent_dim, g)

    def plan(module: nn.Module, n: int, steps: int) -> None:
        z = start[:n]
        for t in range(steps):
            z = module(torch.cat((z, actions[t, :n]), -1))

    times: dict[str, list[float]] = {name: [] for name in modules}
    for _ in range(repeats + 1):  # the first round warms up
        for name, module in modules.items():
            n, steps = (sub_batch, 1) if name in PER_SAMPLE else (batch, calls)
            tic = time.perf_counter()
            plan(module, n, steps)
            times[name].append((time.perf_counter() - tic) * (batch / n) * (calls / steps))
    return {name: min(t[1:]) for name, t in times.items()}


def teacher(
    kind: str, latent_dim: int, action_dim: int, seed: int
) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    g = torch.Generator().manual_seed(1000 + seed)
    sphere = SimplexSphere(latent_dim)
    w1 = torch.randn(32, action_dim, generator=g) / math.sqrt(action_dim)
    if kind == "rotation field":
        raw = torch.randn(4, latent_dim, latent_dim, generator=g)
        gens = (raw - raw.mT) * (
            0.3 / math.sqrt(2 * latent_dim)
        )  # angles of about 0.3 rad per unit coefficient
        w2 = torch.randn(4, 32, generator=g) / math.sqrt(32)

        def step(z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
            coef = torch.tanh(torch.tanh(a @ w1.T) @ w2.T) * 2
            rot = torch.linalg.matrix_exp(torch.einsum("bk,kij->bij", coef, gens))
            return sphere.unembed((rot @ sphere.embed(z).unsqueeze(-1)).squeeze(-1))

        return step
    wz = torch.randn(32, latent_dim, generator=g) / math.sqrt(latent_dim)
    w2 = torch.randn(latent_dim, 32, generator=g) / math.sqrt(32)

    def residual(z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        logits = z.clamp_min(1e-6).log() + 0.5 * torch.tanh(a @ w1.T + 8 * z @ wz.T) @ w2.T
        return logits.unflatten(-1, (-1, 8)).softmax(-1).flatten(-2)

    return residual


def fit(name: str, make: Callable[[], nn.Module], data: dict, steps: int, lr: float, seed: int) -> float:
    """Held-out MSE over no change's after ``steps`` Adam steps on the training transitions."""
    torch.manual_seed(seed)
    module = make()
    params = [p for p in module.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=lr)
    g = torch.Generator().manual_seed(seed)
    x, y = data["train"]
    for _ in range(steps):
        idx = torch.randint(0, x.shape[0], (256,), generator=g)
        loss = (module(x[idx]) - y[idx]).pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    module.eval()
    x, y = data["test"]
    with torch.no_grad():
        pred = module(x)
    latent_dim = y.shape[-1]
    return float((pred - y).pow(2).mean() / (x[..., :latent_dim] - y).pow(2).mean())


def quality(latent_dim: int, action_dim: int, mlp_dim: int, seeds: list[int], steps: int, lr: float,
            train: int, test: int) -> dict[str, dict[str, list[float]]]:  # fmt: skip
    out: dict[str, dict[str, list[float]]] = {}
    for kind in ("rotation field", "residual MLP field"):
        out[kind] = {}
        for seed in seeds:
            g = torch.Generator().manual_seed(seed)
            z = simnorm_latents(train + test, latent_dim, g)
            a = torch.rand(train + test, action_dim, generator=g) * 2 - 1
            y = teacher(kind, latent_dim, action_dim, seed)(z, a)
            x = torch.cat((z, a), -1)
            data = {"train": (x[:train], y[:train]), "test": (x[train:], y[train:])}
            for name, make in candidates(latent_dim, action_dim, mlp_dim).items():
                if name == "block, Q per call" or (name in PER_SAMPLE and latent_dim > 64):
                    continue  # the same fit as block / too slow to fit at this size
                out[kind].setdefault(name, []).append(fit(name, make, data, steps, lr, seed))
    return out


def _cell(values: list[float]) -> str:
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{statistics.mean(values):.3f} ({min(values):.3f}-{max(values):.3f})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="*", choices=SIZES, default=list(SIZES))
    parser.add_argument("--batch", type=int, default=512)
    parser.add_argument(
        "--calls", type=int, default=18, help="dynamics calls per plan (6 iterations x horizon 3)"
    )
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--sub-batch", type=int, default=16)
    parser.add_argument("--action-dim", type=int, default=6)
    parser.add_argument("--quality-latents", nargs="*", type=int, default=[32, 128])
    parser.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--train", type=int, default=4096)
    parser.add_argument("--test", type=int, default=1024)
    parser.add_argument("--out", type=Path, default=HERE / "action_rotations.md")
    quick = {"sizes": ["1M"], "batch": 32, "calls": 2, "repeats": 1, "sub_batch": 4, "quality_latents": [16],
             "seeds": [0], "steps": 5, "train": 64, "test": 32}  # fmt: skip
    args = parse_args(parser, quick)
    torch.set_num_threads(1)
    started = time.perf_counter()
    lines = ["## Cost: a plan's dynamics calls (forward, no gradients), ratio to TD-MPC2's dynamics MLP", "",
             f"Batch {args.batch}, {args.calls} chained calls, action dim {args.action_dim}, best of {args.repeats}.",
             "", "| size | candidate | ms per plan | / MLP |", "|---|---|---|---|"]  # fmt: skip
    results: dict = {"cost": {}, "quality": {}}
    for size in args.sizes:
        latent, width = SIZES[size]
        times = time_plans(
            latent, args.action_dim, width, args.batch, args.calls, args.repeats, args.sub_batch
        )
        results["cost"][size] = times
        for name, seconds in times.items():
            note = f" (from a batch of {args.sub_batch})" if name in PER_SAMPLE else ""
            lines.append(f"| {size} | {name}{note} | {1e3 * seconds:.2f} | {seconds / times['mlp']:.2f} |")
            print(f"cost {size} {name}: {1e3 * seconds:.2f} ms per plan, {seconds / times['mlp']:.2f}x the MLP",
                  flush=True)  # fmt: skip
    lines += ["", f"## Fit: held-out MSE / no change, {args.steps} Adam steps (lr {args.lr}, batch 256), "
              f"{args.train} training and {args.test} held-out transitions, seeds {args.seeds} "
              "(mean, min-max)", "", "| latent | teacher | candidate | MSE / no change |", "|---|---|---|---|"]  # fmt: skip
    for latent in args.quality_latents:
        mlp_dim = SIZES["1M"][1]
        fits = quality(
            latent, args.action_dim, mlp_dim, args.seeds, args.steps, args.lr, args.train, args.test
        )
        results["quality"][latent] = fits
        for kind, by_name in fits.items():
            for name, values in by_name.items():
                lines.append(f"| {latent} | {kind} | {name} | {_cell(values)} |")
                print(
                    f"fit latent {latent} {kind} {name}: held-out MSE / no change {_cell(values)}", flush=True
                )
    elapsed = time.perf_counter() - started
    print("\n".join(lines) + f"\n\ntotal {elapsed:.0f} s")
    if args.quick:
        return
    command = (
        "PYTHONPATH=$PWD python benchmarks/bench_action_rotations.py"
        + f" --sizes {' '.join(args.sizes)} --quality-latents {' '.join(map(str, args.quality_latents))}"
        + f" --seeds {' '.join(map(str, args.seeds))} --steps {args.steps} --repeats {args.repeats}"
    )
    header = ["# Rotation dynamics for TD-MPC2's latent: cost and fit", "",
              f"`{command}` ({elapsed / 60:.1f} min; {machine()}).", "",
              "See the script's docstring for the candidates, the teachers and the protocol. The MLP is the world "
              f"model's dynamics MLP at the size's width (fit: MLP width {SIZES['1M'][1]} at every latent). "
              "`givens (Q = I)` runs `block`'s code with `Q` frozen at the identity, so their costs differ only "
              "by the shared machine's noise. The fit is a short budget: the rotation families start at no change "
              "(zero or near-zero angles), the MLP at a random map, so it favours the rotations; the MLP's figures "
              "at latent 128 are undertrained, not its limit.", ""]  # fmt: skip
    args.out.write_text("\n".join(header + lines) + "\n")
    args.out.with_suffix(".json").write_text(
        json.dumps({"command": command, "machine": machine(), **results}, indent=1)
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
