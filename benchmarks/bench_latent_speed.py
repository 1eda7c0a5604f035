"""One latent dynamics step: a skill rotation of TD-MPC2-sized latents against TD-MPC2's dynamics MLP.

TD-MPC2 predicts the next latent with an MLP of ``[z, a]`` (two hidden layers of ``mlp_dim``, LayerNorm, Mish,
then SimNorm); a skill whose dynamics is a rotation predicts it with one mat-vec, ``R_k z``, by the product
:class:`~torchrl_sileo.RotationWorldModel` picks for the shape (``rotate_points``, ``"auto"``). Both are timed on
one batch of 512 latents (the planner's sample count) on one thread, at the 1M model's latent size (128) and the
5M model's (512), with K skills, best of ``--repeats`` alternated runs; the figure is the MLP's time divided by
the rotation's, measured in the same run. The last columns time the SILEO agent's whole step on TD-MPC2's latent
(``agent.dynamics_space=latent``): the SimNorm groups to the sphere (square roots), the rotation, and back
(squares, each group renormalised), :class:`~torchrl_sileo.latent.SimplexSphere`. The last pairs of columns
time the same whole step when every skill turns one shared subspace of size r (``--subspace``, the SILEO
agent's ``agent.skills.subspace_dim``): :meth:`~torchrl_sileo.RotationWorldModel.predict` of a model whose
primitives are a :class:`~torchrl_sileo.SubspaceRotations`, ``y + U (Q_k - I) U^T y`` (``2 n r + r^2``
multiply-adds per sample instead of ``n^2``). The last pair times the whole step over a sphere learned from the
latent (``agent.skills.latent_learner=learned_sphere``, ``--learned-sphere m hidden``, default S^63 and 512):
:meth:`~torchrl_sileo.RotationWorldModel.predict` of a :class:`~torchrl_sileo.latent.LearnedSphereEmbedding`
(an encoder of two hidden layers and a linear path onto S^(m-1), a rotation ``exp(G_k)``, a decoder back, the
SimNorm read-out), with random networks and generators: the cost does not depend on what they learned.

Usage::

    python benchmarks/bench_latent_speed.py              # prints the table
    python benchmarks/bench_latent_speed.py --quick      # tiny sizes, seconds
"""

from __future__ import annotations

import argparse
import os
from functools import partial

import torch
from _machine import machine
from _timing import race

from torchrl_sileo import RotationWorldModel, SubspaceRotations
from torchrl_sileo.agents.tdmpc2 import make_tdmpc2_modules
from torchrl_sileo.geometry import random_rotation
from torchrl_sileo.geometry.products import product_path, rotate_points
from torchrl_sileo.latent import GeneratorRotations, LearnedSphereEmbedding, SimNormProjection, SimplexSphere

SIZES = {"1M": {"latent_dim": 128, "mlp_dim": 384}, "5M": {"latent_dim": 512, "mlp_dim": 512}}
ACTION_DIM = 6  # walker


def time_step(net, z, action, skill, transposed, repeats: int) -> tuple[float, float]:
    """Best-of-``repeats`` seconds of one MLP step and of one rotation step on the same batch."""
    return race(lambda: net(z, action), lambda: rotate_points(z, skill, transposed), repeats)


def time_simnorm_step(net, latent, action, skill, transposed, sphere, repeats: int) -> float:
    """Best-of-``repeats`` seconds of the agent's whole step on TD-MPC2's latent: the SimNorm sphere map, the
    rotation and back (:class:`~torchrl_sileo.latent.SimplexSphere`), raced against the MLP again."""
    _, seconds = race(
        lambda: net(latent, action),
        lambda: sphere.unembed(rotate_points(sphere.embed(latent), skill, transposed)),
        repeats,
    )
    return seconds


def subspace_model(n: int, k: int, r: int, generator: torch.Generator) -> RotationWorldModel:
    """A model of ``k`` random rotations of one random ``r``-dimensional subspace of TD-MPC2's latent sphere."""
    primitives = SubspaceRotations(k, n, r)
    primitives.fit_basis(torch.randn(4 * r, n, generator=generator))
    model = RotationWorldModel(n, k, embedding=SimplexSphere(n), primitives=primitives, validate_inputs=False)
    for slot, q in enumerate(random_rotation(r, (k,), generator=generator)):
        model.set_rotation(slot, primitives.lift(q))
    return model


def learned_sphere_model(
    n: int, k: int, m: int, hidden: int, generator: torch.Generator
) -> RotationWorldModel:
    """A model of ``k`` random rotations over a random learned sphere S^(m-1) of TD-MPC2's latent, as the SILEO
    agent builds it (``latent_learner="learned_sphere"``)."""
    embedding = LearnedSphereEmbedding(n, m, hidden=hidden, linear_path=True, readout=SimNormProjection(n))
    primitives = GeneratorRotations(k, m, min_transitions=0)
    with torch.no_grad():
        primitives.generators.copy_(0.1 * torch.randn(k, m, m, generator=generator))
    primitives.mark_learned(list(range(k)))
    return RotationWorldModel(n, k, embedding=embedding, primitives=primitives, validate_inputs=False)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--batch", type=int, default=512)
    parser.add_argument("--skills", nargs="*", type=int, default=[24, 64])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument(
        "--subspace", nargs="*", type=int, default=[16, 32], help="sizes r of a shared subspace"
    )
    parser.add_argument(
        "--learned-sphere", nargs=2, type=int, default=[64, 512], metavar=("M", "HIDDEN"),
        help="the learned sphere's size and its networks' width",
    )  # fmt: skip
    parser.add_argument("--quick", action="store_true", help="tiny sizes, a smoke run")
    args = parser.parse_args()
    torch.set_num_threads(1)
    sizes = SIZES
    if args.quick:
        sizes = {"tiny": {"latent_dim": 16, "mlp_dim": 16}}
        args.batch, args.skills, args.repeats, args.subspace, args.learned_sphere = 32, [4], 2, [4], [6, 8]
    g = torch.Generator().manual_seed(0)
    print(f"machine: {machine()}")
    subspace = "".join(f" subspace r = {r}, with the maps (ms) | MLP / that |" for r in args.subspace)
    m, hidden = args.learned_sphere
    print(
        "| model | latent | skills K | rotation path | dynamics MLP (ms) | rotation (ms) | MLP / rotation "
        f"| with the SimNorm sphere maps (ms) | MLP / that |{subspace} learned sphere S^{m - 1}, {hidden} wide (ms) "
        "| MLP / that |"
    )
    print("|---|---|---|---|---|---|---|---|---|" + "---|---|" * (len(args.subspace) + 1))
    for size, dims in sizes.items():
        world_model, _, _ = make_tdmpc2_modules(observation_dim=24, action_dim=ACTION_DIM, num_q=2, **dims)
        net = world_model.dynamics.module  # MLP([z, a]) with SimNorm, as TdMpc2Planner calls it
        n = dims["latent_dim"]
        z = torch.nn.functional.normalize(torch.randn(args.batch, n, generator=g), dim=-1)
        sphere = SimplexSphere(n)
        latent = sphere.unembed(z)  # a batch of SimNorm latents
        action = torch.rand(args.batch, ACTION_DIM, generator=g) * 2 - 1
        for k in args.skills:
            transposed = random_rotation(n, (k,), generator=g).mT.contiguous()
            skill = torch.randint(k, (args.batch,), generator=g)
            with torch.no_grad():
                mlp, rotation = time_step(net, z, action, skill, transposed, args.repeats)
                simnorm = time_simnorm_step(net, latent, action, skill, transposed, sphere, args.repeats)
                cells = ""
                for r in args.subspace:
                    model = subspace_model(n, k, r, g)
                    mlp_again, seconds = race(
                        partial(net, latent, action), partial(model.predict, latent, skill), args.repeats
                    )
                    cells += f" {seconds * 1e3:.3f} | {mlp_again / seconds:.2f} |"
                model = learned_sphere_model(n, k, m, hidden, g)
                mlp_again, seconds = race(
                    partial(net, latent, action), partial(model.predict, latent, skill), args.repeats
                )
                cells += f" {seconds * 1e3:.3f} | {mlp_again / seconds:.2f} |"
            path = product_path(args.batch, k, n)
            print(
                f"| {size} | {n} | {k} | {path} | {mlp * 1e3:.3f} | {rotation * 1e3:.3f} | {mlp / rotation:.2f} "
                f"| {simnorm * 1e3:.3f} | {mlp / simnorm:.2f} |{cells}"
            )


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    main()
