"""What a training run writes besides its checkpoints: csv rows, the metrics logger, skill graphs, eval videos.

Examples:
    >>> import tempfile
    >>> from pathlib import Path
    >>> path = Path(tempfile.mkdtemp()) / "skills.csv"
    >>> append_csv(path, {"step": 0, "skills/primitives": 4.0})
    >>> append_csv(path, {"step": 10, "skills/primitives": 5.0})
    >>> print(path.read_text().replace("\\r", ""), end="")
    step,skills/primitives
    0,4.0
    10,5.0
    >>> append_csv(path, {"step": 20, "skills/composites": 1.0})
    Traceback (most recent call last):
    ...
    ValueError: ... has the columns ['step', 'skills/primitives'], but the row to append has ['step', 'skills/composites']: a run writes the same columns at every row.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase

from torchrl_sileo.config import TrainConfig, config_dict
from torchrl_sileo.plotting import plot_skill_graph

if TYPE_CHECKING:
    from torchrl.record.loggers import Logger

    from torchrl_sileo.skills import SkillLibrary

__all__ = [
    "EVAL_COLUMNS",
    "append_csv",
    "finish_logger",
    "make_logger",
    "save_eval_video",
    "save_skill_graph",
]

EVAL_COLUMNS = ["step", "reward", "seed", "agent_step", "reward_std", "wall_time"]


def append_csv(path: Path, row: dict[str, object]) -> None:
    """Append ``row`` to a CSV file, writing the header (its keys) first when the file is new.

    Raises:
        ValueError: when the file's header names other columns than ``row`` (a row under the wrong header would
            be read as other columns); nothing is written then.
    """
    new = not path.exists()
    if not new:
        with path.open(newline="") as f:
            header = next(csv.reader(f), [])
        if header != list(row):
            raise ValueError(
                f"{path} has the columns {header}, but the row to append has {list(row)}: a run writes the same "
                "columns at every row."
            )
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)


def make_logger(cfg: TrainConfig, run_dir: Path) -> Logger | None:
    """The metrics logger of ``cfg.logger`` (wandb or torchrl's csv logger), its config logged; ``None`` for none."""
    backend = cfg.logger.backend
    name = f"{cfg.task.name}-{cfg.agent.name}-{cfg.model.size}-seed{cfg.seed}"
    if backend == "none":
        return None
    if backend == "csv":
        from torchrl.record.loggers import CSVLogger

        logger = CSVLogger(name, log_dir=str(run_dir / "logs"))
    else:
        from torchrl.record.loggers import WandbLogger

        logger = WandbLogger(
            name, offline=cfg.logger.project is None, save_dir=str(run_dir), project=cfg.logger.project,
            entity=cfg.logger.entity, group=cfg.logger.group,
        )  # fmt: skip
    logger.log_hparams(config_dict(cfg))
    return logger


def finish_logger(logger: Logger | None) -> None:
    """End a wandb logger's run (its files are complete then); other loggers need nothing."""
    from torchrl.record.loggers import WandbLogger

    if isinstance(logger, WandbLogger):
        logger.experiment.finish()


def save_skill_graph(library: SkillLibrary, run_dir: Path, step: int) -> None:
    """A library's skill graph as ``skills/graph_<agent step>.json`` and its PNG drawing (none while empty)."""
    if not library.num_active:
        return
    graph_dir = run_dir / "skills"
    graph_dir.mkdir(parents=True, exist_ok=True)
    path = graph_dir / f"graph_{step:08d}"
    library.to_json(path.with_suffix(".json"))
    plot_skill_graph(library, path.with_suffix(".png"), title=f"skills at agent step {step}")


def save_eval_video(rollout: TensorDictBase, run_dir: Path, env_step: int, logger: Logger | None) -> None:
    """The first episode of an evaluation rollout, uint8 ``[T, C, H, W]``, as ``videos/eval_<env step>.pt``."""
    video = rollout["pixels"][0].permute(0, 3, 1, 2).contiguous()
    (run_dir / "videos").mkdir(exist_ok=True)
    torch.save(video, run_dir / "videos" / f"eval_{env_step}.pt")
    if logger is not None:
        logger.log_video("eval/video", video.unsqueeze(0), step=env_step)
