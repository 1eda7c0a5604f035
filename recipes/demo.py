"""`make demo`: SILEO against TD-MPC2 and random actions on walker-walk, at a CPU budget of minutes.

Trains each run of ``configs/demo.yaml`` with the train recipe's :class:`OnlineTrainer` (same task, seed and
budget), evaluates uniformly random actions, prints a summary table (skills, composites, rotation model error,
returns at equal env steps) and writes ``learning_curves.png`` and the last skill graph. Expect, as in the
paper's section 4.1, SILEO below TD-MPC2 on walker (gravity is no rotation); at this budget neither is near
convergence. ``python recipes/demo.py common='[model=1M,budget=demo,steps=4000]'`` runs longer.
"""

from __future__ import annotations

import csv
import logging
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import hydra
import torch
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf

os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("MUJOCO_GL", "egl")

from torchrl_sileo.agents.trainer import OnlineTrainer  # noqa: E402
from torchrl_sileo.config import TrainConfig, register_configs  # noqa: E402
from torchrl_sileo.envs import make_batched_env  # noqa: E402
from torchrl_sileo.plotting import plot_learning_curves  # noqa: E402

log = logging.getLogger(__name__)


@dataclass
class DemoConfig:
    task: str = "walker-walk"
    seed: int = 1
    random_episodes: int = 5
    common: list[str] = field(default_factory=list)
    runs: dict[str, list[str]] = field(default_factory=dict)


register_configs()
ConfigStore.instance().store(name="demo_schema", node=DemoConfig)
CONFIG_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "configs")


def random_return(task: str, episodes: int, seed: int, episode_length: int) -> float:
    """Mean return of uniformly random actions (the paper's 'random actions' baseline)."""
    env = make_batched_env(task, episodes, parallel=False, episode_length=episode_length)
    env.set_seed(seed)
    torch.manual_seed(seed)
    rollout = env.rollout(episode_length, break_when_any_done=False)
    return float(rollout["next", "reward"].sum(dim=(1, 2)).mean())


def _fmt(value: str | None) -> str:
    return "-" if value is None else f"{float(value):.2f}"


def _last(path: Path) -> dict[str, str]:
    with path.open() as f:
        rows = list(csv.DictReader(f))
    return rows[-1] if rows else {}


@hydra.main(config_path=CONFIG_DIR, config_name="demo", version_base="1.3")
def main(cfg: DemoConfig) -> None:
    out = Path(HydraConfig.get().runtime.output_dir)
    results = {}
    for name, overrides in cfg.runs.items():
        run_cfg = hydra.compose(
            "train",
            overrides=[
                f"task={cfg.task}",
                f"seed={cfg.seed}",
                *cfg.common,
                *overrides,
                f"run_dir={out / name}",
            ],
        )
        train_cfg: TrainConfig = OmegaConf.to_object(run_cfg)
        log.info("training %s for %d agent steps", name, train_cfg.steps)
        trainer = OnlineTrainer(train_cfg)
        trainer.train()
        results[name] = (trainer, _last(out / name / "eval.csv"))
    episode_length = next(iter(results.values()))[0].cfg.task.episode_length
    random = random_return(cfg.task, cfg.random_episodes, cfg.seed, episode_length)
    lines = [f"{cfg.task}, seed {cfg.seed}: returns at equal env steps ({cfg.random_episodes} random episodes)",
             f"{'agent':<10}{'env steps':>10}{'return':>10}{'primitives':>12}{'composites':>12}"
             f"{'model error / no change':>26}"]  # fmt: skip
    for name, (trainer, row) in results.items():
        skills = _last(trainer.run_dir / "skills.csv") if (trainer.run_dir / "skills.csv").exists() else {}
        lines.append(
            f"{name:<10}{row.get('step', '-'):>10}{float(row.get('reward', 'nan')):>10.1f}"
            f"{_fmt(skills.get('skills/primitives')):>12}{_fmt(skills.get('skills/composites')):>12}"
            f"{_fmt(skills.get('skills/model_error_vs_no_change')):>26}"
        )
    lines.append(f"{'random':<10}{'-':>10}{random:>10.1f}")
    print("\n".join(lines))
    (out / "summary.txt").write_text("\n".join(lines) + "\n")
    plot_learning_curves(
        cfg.task, {name: str(out / name) for name in results}, out / "learning_curves.png", random=random
    )
    graphs = sorted((out / "sileo" / "skills").glob("graph_*.png")) if "sileo" in results else []
    if graphs:
        shutil.copy(graphs[-1], out / "skill_graph.png")
    log.info("wrote %s and %s", out / "learning_curves.png", out / "skill_graph.png")


if __name__ == "__main__":
    main()
