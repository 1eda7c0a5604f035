"""Train an agent on a DMControl task: ``python recipes/train.py task=walker-walk agent=tdmpc2 seed=1``.

Config groups live in ``configs/`` (task, agent, model, logger, budget, hydra/launcher); the typed defaults in
``torchrl_sileo/config.py``. Examples::

    python recipes/train.py task=walker-walk model=1M budget=demo            # CPU demo, minutes
    python recipes/train.py budget=tiny run_dir=$(mktemp -d)                 # tiny networks, seconds (tests)
    python recipes/train.py -m task=dog-run seed=1,2,3 hydra/launcher=joblib  # sweep
    python recipes/train.py -m +sweep=pruning hydra/launcher=submitit_slurm  # seeds x the pruning knobs
    python recipes/train.py task=walker-walk resume=true                      # continue a killed run
"""

from __future__ import annotations

import os
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("MUJOCO_GL", "egl")

from torchrl_sileo.agents.trainer import OnlineTrainer  # noqa: E402
from torchrl_sileo.config import TrainConfig, register_configs  # noqa: E402

register_configs()
CONFIG_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "configs")


@hydra.main(config_path=CONFIG_DIR, config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> float:
    """Compose, validate and run; returns the last evaluation return (for sweepers).

    A bad setting, or a ``resume=true`` without a usable checkpoint, prints one line (``error: ...``) and exits
    with status 1.

    The runs of one multirun share a wandb group, the sweep dir's name, unless ``logger.group`` is set.
    """
    hydra_cfg = HydraConfig.get()
    if cfg.run_dir == ".":
        cfg.run_dir = hydra_cfg.runtime.output_dir
    if cfg.logger.group is None and hydra_cfg.mode == RunMode.MULTIRUN:
        cfg.logger.group = Path(hydra_cfg.sweep.dir).name
    train_cfg: TrainConfig = OmegaConf.to_object(cfg)
    try:
        trainer = OnlineTrainer(train_cfg)
    except ValueError as err:  # a bad setting or checkpoint: one line that names it, exit status 1
        raise SystemExit(f"error: {err}") from None
    trainer.train()
    return trainer.last_eval


if __name__ == "__main__":
    main()
