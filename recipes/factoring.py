"""Factoring-based planning (paper, section 3.4): how close does a short sequence of skills get to a task's rotation?

Runs :func:`torchrl_sileo.factor_rotation` (beam search, hill climbing and random sequences) in two worlds: a
synthetic world of ``synthetic.num_skills`` rotations in SO(``synthetic.dim``), with targets fitted from matched
observations of planted sequences (exact, noisy) or Haar-random rotations; and the skills of a SILEO agent on
walker-walk (``walker.run``, or a small run trained here), with targets fitted from its replay buffer's
observations ``L`` agent steps apart (:func:`~torchrl_sileo.factoring.matched_windows`). Prints the tables
(documentation: components, "Factoring a rotation into skills") and writes them with the figure (``factoring.md``,
``factoring.png``, ``synthetic.csv``) to the hydra run directory::

    python recipes/factoring.py                                   # synthetic + a small walker run, CPU minutes
    python recipes/factoring.py walker.run=outputs/walker-walk/sileo-1M/seed1   # a trained SILEO run
    python recipes/factoring.py walker.enabled=false synthetic.dim=10           # synthetic only, seconds
    python recipes/factoring.py --config-name factoring_quick   # both worlds at tiny sizes (the tests run it)
"""

from __future__ import annotations

import csv
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import hydra
import torch
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf

os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("MUJOCO_GL", "egl")

from torchrl_sileo import RotationWorldModel  # noqa: E402
from torchrl_sileo.agents.trainer import OnlineTrainer  # noqa: E402
from torchrl_sileo.config import register_configs  # noqa: E402
from torchrl_sileo.factoring import (  # noqa: E402
    beam_evaluations,
    factor_rotation,
    fit_target_rotation,
    matched_windows,
    sequence_rotation,
)
from torchrl_sileo.geometry import geodesic_distance, project_to_so, random_rotation  # noqa: E402
from torchrl_sileo.imagination import rollout  # noqa: E402
from torchrl_sileo.plotting.factoring import plot_factoring, synthetic_tables, walker_tables  # noqa: E402

log = logging.getLogger(__name__)


@dataclass
class SyntheticConfig:
    dim: int = 25
    num_skills: int = 16
    skill_angle: float = 1.0
    max_length: int = 4
    targets_per_length: int = 16
    random_targets: int = 16
    noise_angle: float = 0.1
    points: int = 48
    observation_noise: float = 0.01
    beam_widths: list[int] = field(default_factory=lambda: [1, 4, 16, 64])
    hill_restarts: int = 4


@dataclass
class WalkerConfig:
    enabled: bool = True
    run: str | None = None
    lengths: list[int] = field(default_factory=lambda: [1, 2, 3, 4])
    window: int = 32
    max_length: int = 4
    beam_width: int = 64
    planted_per_length: int = 16
    train: list[str] = field(default_factory=list)


@dataclass
class FactoringConfig:
    seed: int = 0
    plot: bool = True
    num_threads: int = 1
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)
    walker: WalkerConfig = field(default_factory=WalkerConfig)


register_configs()
ConfigStore.instance().store(name="factoring_schema", node=FactoringConfig)
CONFIG_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "configs")
KINDS = ("planted", "noisy", "random")


def validate(cfg: FactoringConfig) -> None:
    """Raise a ``ValueError`` naming the first setting out of range, before anything runs."""
    s, w = cfg.synthetic, cfg.walker
    for name, value, minimum in (("synthetic.dim", s.dim, 3), ("synthetic.num_skills", s.num_skills, 1),
                                 ("synthetic.max_length", s.max_length, 1), ("synthetic.points", s.points, 2),
                                 ("synthetic.hill_restarts", s.hill_restarts, 1), ("walker.window", w.window, 2),
                                 ("walker.max_length", w.max_length, 1), ("walker.beam_width", w.beam_width, 1)):  # fmt: skip
        if value < minimum:
            raise ValueError(f"{name} must be >= {minimum}, got {value!r}.")
    if not s.skill_angle > 0:
        raise ValueError(f"synthetic.skill_angle must be > 0, got {s.skill_angle!r}.")
    for name, values in (("synthetic.beam_widths", s.beam_widths), ("walker.lengths", w.lengths)):
        if not values or min(values) < 1:
            raise ValueError(f"{name} must be all >= 1, got {values!r}.")


# ----------------------------------------------------------------------------------------- synthetic world
def skill_rotations(n: int, angle: float, count: int, generator: torch.Generator) -> torch.Tensor:
    """``count`` rotations ``exp(A)``, ``A`` skew with ``|A|_F = angle``: at geodesic distance ``angle``."""
    a = torch.randn(count, n, n, generator=generator, dtype=torch.float64)
    a = a - a.mT
    return torch.linalg.matrix_exp(a * (angle / a.norm(dim=(-2, -1), keepdim=True)))


def run_synthetic(cfg: SyntheticConfig, generator: torch.Generator) -> list[dict]:
    """Fit, factor and score every target of the synthetic world; one record per target."""
    n, num = cfg.dim, cfg.num_skills
    skills = skill_rotations(n, cfg.skill_angle, num, generator)
    world = RotationWorldModel(
        n - 1, num, normalization="none", sphere_scale=math.sqrt(n - 1), dtype=torch.float64
    )
    for k in range(num):
        world.set_rotation(k, skills[k])
    eye = torch.eye(n, dtype=torch.float64)
    budget = beam_evaluations(num, cfg.max_length, max(cfg.beam_widths))
    jobs = [
        (kind, length)
        for length in range(1, cfg.max_length + 1)
        for kind in KINDS[:2]
        for _ in range(cfg.targets_per_length)
    ]
    jobs += [("random", cfg.max_length)] * cfg.random_targets
    records = []
    for kind, length in jobs:
        planted = torch.randint(num, (length,), generator=generator).tolist() if kind != "random" else []
        if kind == "random":
            truth = random_rotation(n, generator=generator, dtype=torch.float64)
        else:
            truth = sequence_rotation(skills, planted)
        if kind == "noisy":
            truth = skill_rotations(n, cfg.noise_angle, 1, generator)[0] @ truth
        start = torch.randn(cfg.points, n - 1, generator=generator, dtype=torch.float64)
        goal = world.unembed(world.embed(start) @ truth.mT)
        goal = goal + cfg.observation_noise * torch.randn(
            goal.shape, generator=generator, dtype=torch.float64
        )
        target, unique = fit_target_rotation(start, goal, world)
        record = {
            "kind": kind,
            "length": length,
            "planted": planted,
            "unique": bool(unique),
            "identity": float(geodesic_distance(eye, target)),
            "fit_error": float(geodesic_distance(target, truth)),
            "truth_distance": float(geodesic_distance(sequence_rotation(skills, planted), target)),
        }
        for width in cfg.beam_widths:
            result = factor_rotation(target, skills, max_length=cfg.max_length, beam_width=width)
            record[f"beam{width}"] = result.distance
            record[f"beam{width}_recovered"] = result.sequence == planted
        hill = factor_rotation(target, skills, max_length=cfg.max_length, search="hill_climb",
                               restarts=cfg.hill_restarts, generator=generator)  # fmt: skip
        record.update(hill=hill.distance, hill_recovered=hill.sequence == planted, hill_scored=hill.scored)
        record["random_sequences"] = factor_rotation(
            target, skills, max_length=length, search="random", samples=budget, generator=generator
        ).distance
        records.append(record)
    return records


# ------------------------------------------------------------------------------------------------ walker
def load_or_train(cfg: WalkerConfig, out: Path, seed: int) -> OnlineTrainer:
    """The trainer of ``cfg.run`` restored from its checkpoint (agent and replay buffer), or a new run."""
    if cfg.run is not None:
        log.info("restoring %s", cfg.run)
        trainer = OnlineTrainer.from_checkpoint(cfg.run, device="cpu", logger={"backend": "none"})
    else:
        overrides = ["task=walker-walk", f"seed={seed}", *cfg.train, f"run_dir={out / 'walker_run'}"]
        trainer = OnlineTrainer(OmegaConf.to_object(hydra.compose("train", overrides=overrides)))
        log.info("training a SILEO agent on walker-walk for %d agent steps", trainer.cfg.steps)
        trainer.train()
    if not isinstance(getattr(trainer.agent, "dynamics", None), RotationWorldModel):
        raise ValueError(
            f"walker.run / walker.train must give a SILEO agent (agent=sileo...), got agent={trainer.cfg.agent.name}."
        )
    return trainer


def walker_target(
    model: RotationWorldModel, skills: torch.Tensor, window: dict[str, torch.Tensor], cfg: WalkerConfig
) -> dict:
    """Fit one buffer window's target, factor it, and score every way of predicting its goal observations."""
    usable = model.usable_mask
    start, goal, executed = window["start"], window["goal"], window["primitive"]
    points = (model.embed(start), model.embed(goal))
    num, length = executed.shape
    target, unique = fit_target_rotation(start, goal, model)
    target = project_to_so(target.double())
    single = geodesic_distance(skills[usable], target)
    best_single = usable.nonzero().flatten()[single.argmin()].expand(num, 1)
    result = factor_rotation(
        target, skills, max_length=cfg.max_length, beam_width=cfg.beam_width, mask=usable
    )
    sequence = torch.tensor(result.sequence, dtype=torch.long).expand(num, -1)
    on_points = factor_rotation(
        target, skills, max_length=cfg.max_length, beam_width=cfg.beam_width, mask=usable, score="points",
        points=points,
    ).sequence  # fmt: skip
    fitted = model.unembed(model.embed(start) @ target.to(model.rotations.dtype).mT)
    known = bool((executed >= 0).all()) and bool(usable[executed.clamp_min(0)].all())

    def error(prediction: torch.Tensor) -> float:
        return float(((prediction - goal) / model.scale).norm(dim=-1).mean())

    def end(skills: torch.Tensor) -> torch.Tensor:
        return rollout(model, start, skills)[:, -1]

    return {
        "length": length,
        "unique": bool(unique),
        "identity": float(geodesic_distance(torch.eye(target.shape[-1], dtype=target.dtype), target)),
        "single": float(single.min()),
        "factored": result.distance,
        "steps": float(model.duration[sequence[0]].sum()),
        "error_no_change": error(start),
        "error_target": error(fitted),
        "error_factored": error(end(sequence)) if sequence.shape[1] else error(start),
        "error_single": error(end(best_single)),
        "error_points": error(end(torch.tensor(on_points, dtype=torch.long).expand(num, -1)))
        if on_points
        else error(start),
        "error_executed": error(end(executed)) if known else math.nan,
    }


def run_walker(cfg: WalkerConfig, trainer: OnlineTrainer, generator: torch.Generator) -> dict:
    """Factor the buffer's fitted targets over the walker agent's skills, and the planted check."""
    model: RotationWorldModel = trainer.agent.dynamics
    usable = model.usable_mask
    primitives = usable & trainer.agent.library.is_primitive
    if int(primitives.sum()) == 0:
        raise ValueError("the walker agent has no usable primitive skill: train it longer (walker.train).")
    skills = project_to_so(model.skill_rotations().double())
    n = skills.shape[-1]
    eye = torch.eye(n, dtype=torch.float64)
    data = trainer.buffer[:]
    rows = [data] if data.batch_dims == 1 else list(data.transpose(0, 1).unbind(0))
    targets = [
        walker_target(model, skills, window, cfg)
        for length in cfg.lengths
        for row in rows
        for window in matched_windows(row, length, cfg.window)
    ]
    planted = []
    ids = primitives.nonzero().flatten()
    states = data["observation"].reshape(-1, n - 1)
    for length in range(1, cfg.max_length + 1):
        for _ in range(cfg.planted_per_length):
            sequence = ids[torch.randint(ids.numel(), (length,), generator=generator)].tolist()
            truth = sequence_rotation(skills, sequence)
            start = states[torch.randperm(states.shape[0], generator=generator)[: 2 * cfg.window]]
            goal = model.unembed(model.embed(start) @ truth.to(model.rotations.dtype).mT)
            fitted = project_to_so(fit_target_rotation(start, goal, model)[0].double())
            row = {"length": length, "fit_error": float(geodesic_distance(fitted, truth))}
            for name, target in (("given", truth), ("fitted", fitted)):
                result = factor_rotation(
                    target, skills, max_length=cfg.max_length, beam_width=cfg.beam_width, mask=primitives
                )
                row[name] = result.sequence == sequence
                row[f"{name}_distance"] = result.distance
            planted.append(row)
    return {
        "targets": targets,
        "planted": planted,
        "usable": int(usable.sum()),
        "primitives": int(primitives.sum()),
        "skill_identity": geodesic_distance(skills[usable], eye).tolist(),
        "steps": trainer.step,
    }


@hydra.main(config_path=CONFIG_DIR, config_name="factoring", version_base="1.3")
def main(cfg: FactoringConfig) -> None:
    cfg = OmegaConf.to_object(cfg)
    validate(cfg)
    out = Path(HydraConfig.get().runtime.output_dir)
    torch.set_num_threads(cfg.num_threads)
    generator = torch.Generator().manual_seed(cfg.seed)
    log.info("synthetic world: %d skills in SO(%d)", cfg.synthetic.num_skills, cfg.synthetic.dim)
    synthetic = run_synthetic(cfg.synthetic, generator)
    with (out / "synthetic.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(synthetic[0]))
        writer.writeheader()
        writer.writerows({**r, "planted": " ".join(map(str, r["planted"]))} for r in synthetic)
    report = [synthetic_tables(cfg.synthetic, synthetic)]
    walker = None
    if cfg.walker.enabled:
        trainer = load_or_train(cfg.walker, out, cfg.seed)
        walker = run_walker(cfg.walker, trainer, generator)
        report.append(walker_tables(cfg.walker, walker))
    text = "\n\n".join(report)
    print(text)
    (out / "factoring.md").write_text(text + "\n")
    if cfg.plot:
        plot_factoring(
            synthetic, walker, out / "factoring.png", beam_widths=cfg.synthetic.beam_widths,
            walker_lengths=cfg.walker.lengths, walker_beam_width=cfg.walker.beam_width,
        )  # fmt: skip


if __name__ == "__main__":
    main()
