"""Demo of SILEO's core claim on DMControl walker-walk: one rotation per primitive action predicts the next
observation (paper, sections 3.1 and A.3).

The agent executes ``num_primitives`` fixed random action vectors, one picked uniformly at each step. Observations
are normalised (mean and standard deviation of the training episodes) and mapped onto the sphere; one rotation per
primitive is fitted by Wahba's problem from a streaming accumulator. On held-out episodes the one-step prediction
error, in normalised observation space, is compared with two baselines: no change, and a per-primitive
least-squares affine map. Run with ``make demo`` or ``python recipes/demo_rotations.py episodes=20``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import hydra
import torch
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.envs import CatTensors, DMControlEnv, DoubleToFloat, TransformedEnv
from tqdm import tqdm

from torchrl_sileo.geometry import RotationAccumulator, sphere_map

log = logging.getLogger(__name__)


@dataclass
class DemoConfig:
    domain: str = "walker"
    task: str = "walk"
    frame_skip: int = 2
    num_primitives: int = 8
    episodes: int = 10
    episode_steps: int = 500
    held_out_episodes: int = 2
    sphere_map: str = "stereographic"
    sphere_scale: float | None = None
    seed: int = 0
    plot: bool = True


ConfigStore.instance().store(name="demo_rotations_schema", node=DemoConfig)


def collect(cfg: DemoConfig, primitives: torch.Tensor, generator: torch.Generator) -> TensorDict:
    """Roll out ``cfg.episodes`` episodes, executing a uniformly drawn primitive at every step."""
    env = DMControlEnv(cfg.domain, cfg.task, frame_skip=cfg.frame_skip)
    obs_keys = [k for k in env.observation_spec.keys() if k != "pixels"]
    env = TransformedEnv(env, DoubleToFloat())
    env.append_transform(CatTensors(in_keys=obs_keys, out_key="observation", del_keys=False))
    env.set_seed(cfg.seed)
    episodes = []
    for _ in tqdm(range(cfg.episodes), desc="collecting episodes"):
        skills = torch.randint(0, len(primitives), (cfg.episode_steps,), generator=generator)
        td = env.reset()
        steps = []
        for skill in skills:
            td["action"] = primitives[skill].to(env.action_spec.dtype)
            td["skill"] = skill
            td = env.step(td)
            steps.append(td.select("observation", "skill", ("next", "observation")).clone())
            td = env.step_mdp(td)
        episodes.append(torch.stack(steps))
    return torch.stack(episodes)  # (episodes, steps)


def fit_affine(x: torch.Tensor, y: torch.Tensor, skill: torch.Tensor, k: int) -> torch.Tensor:
    """Per-skill least-squares affine maps ``y ~ [x, 1] W_a``: ``(k, d + 1, d)``."""
    ones = torch.ones_like(x[:, :1])
    return torch.stack(
        [torch.linalg.lstsq(torch.cat([x, ones], 1)[skill == a], y[skill == a]).solution for a in range(k)]
    )


@hydra.main(config_path="../configs", config_name="demo_rotations", version_base=None)
def main(cfg: DemoConfig) -> None:
    if not 0 < cfg.held_out_episodes < cfg.episodes:
        raise ValueError(
            f"held_out_episodes must lie in (0, episodes = {cfg.episodes}), got {cfg.held_out_episodes}."
        )
    smap = sphere_map(cfg.sphere_map)
    generator = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    primitives = torch.rand(cfg.num_primitives, 6, generator=generator) * 2 - 1
    data = collect(cfg, primitives, generator).apply(lambda t: t.double() if t.is_floating_point() else t)
    train = data[: -cfg.held_out_episodes].reshape(-1)
    test = data[-cfg.held_out_episodes :].reshape(-1)

    mean = train["observation"].mean(0)
    std = train["observation"].std(0).clamp_min(1e-6)
    d = mean.numel()
    scale = cfg.sphere_scale or math.sqrt(d)

    def normalise(x: torch.Tensor) -> torch.Tensor:
        return (x - mean) / std

    x, y, skill = normalise(train["observation"]), normalise(train["next", "observation"]), train["skill"]
    acc = RotationAccumulator(cfg.num_primitives, d + 1, dtype=torch.float64)
    acc.add(skill, smap.to_sphere(x, scale), smap.to_sphere(y, scale))
    rotations, unique = acc.solve()
    affine = fit_affine(x, y, skill, cfg.num_primitives)

    tx, ty, tskill = normalise(test["observation"]), normalise(test["next", "observation"]), test["skill"]
    predictions = {
        "rotation (SILEO)": smap.from_sphere(
            (rotations[tskill] @ smap.to_sphere(tx, scale)[..., None]).squeeze(-1), scale
        ),
        "no change": tx,
        "least-squares affine": (
            torch.cat([tx, torch.ones_like(tx[:, :1])], 1)[:, None] @ affine[tskill]
        ).squeeze(1),
    }
    errors = {name: ((pred - ty) ** 2).mean(-1) for name, pred in predictions.items()}
    base = float(errors["no change"].mean())
    lines = [
        f"walker-walk, {cfg.num_primitives} fixed primitives, {len(train)} training / {len(test)} held-out "
        f"transitions, d = {d}, sphere map {smap.name}, scale {scale:.2f}, unique rotations "
        f"{int(unique.sum())}/{cfg.num_primitives}",
        f"{'model':<24}{'one-step MSE (normalised obs)':>32}{'vs no change':>16}",
    ]
    for name, err in errors.items():
        lines.append(f"{name:<24}{float(err.mean()):>32.4f}{float(err.mean()) / base:>16.3f}")
    print("\n".join(lines))
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    (out_dir / "demo_rotations.txt").write_text("\n".join(lines) + "\n" + OmegaConf.to_yaml(cfg))
    if cfg.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 3.5))
        width = 0.8 / len(errors)
        for i, (name, err) in enumerate(errors.items()):
            per_skill = torch.stack([err[tskill == a].mean() for a in range(cfg.num_primitives)])
            offset = (i - (len(errors) - 1) / 2) * width
            ax.bar(torch.arange(cfg.num_primitives) + offset, per_skill, width, label=name)
        ax.set_xticks(range(cfg.num_primitives))
        ax.set_xlabel("primitive")
        ax.set_ylabel("held-out one-step MSE")
        ax.set_title("walker-walk: one rotation per primitive vs baselines")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out_dir / "demo_rotations.png", dpi=120)
        log.info("wrote %s", out_dir / "demo_rotations.png")


if __name__ == "__main__":
    main()
