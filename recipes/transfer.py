"""Skill transfer and task distance between two SILEO agents (paper, section 4.4 and Table 1).

For each pair of ``configs/transfer.yaml`` (a current task and a reference task):

1. take the two trained SILEO agents: the run folders given as ``current_run`` / ``reference_run``, or runs of
   the train recipe trained here with the ``train`` overrides (resumed, or skipped, when their checkpoint
   already holds the budget);
2. estimate the basis change between their embeddings of observations (both replay buffers), match the current
   agent's primitive skills to the reference agent's by Gale–Shapley on the geodesic distance (or the optimal
   assignment) and take the task distance, mean ± std of the matched distances (and, as a chance level, that
   of two sets of Haar-random rotations of the same sizes);
3. evaluate the current agent as trained ("uncoupled"), substitute the matched reference skills into it
   ("coupled") and evaluate it again on the same episodes (same env and planner seeds); with
   ``continue_steps > 0`` both go on training first, as copies of the current run in ``<output>/<pair>/
   uncoupled`` and ``.../coupled`` (the same checkpoint and random state), and are evaluated after it: the
   impact of the coupling on training;
4. print the table in the paper's format, Agent | Action distance | dimension | Reward decrease, and write it
   as ``table.md`` and ``table.csv`` (with the returns, the basis-change residual and the budgets), and draw
   ``transfer.png`` (per pair: the matched distances against the chance level, the returns before and after).

    python recipes/transfer.py                                   # walker-walk vs walker-run, CPU-small budget
    python recipes/transfer.py pairs.walker.current_run=A pairs.walker.reference_run=B   # two trained runs
    python recipes/transfer.py --config-name transfer_paper      # dog and humanoid pairs, GPU budgets
    python recipes/transfer.py --config-name transfer_quick      # tiny runs, every step (the tests run it)
"""

from __future__ import annotations

import csv
import logging
import math
import os
import shutil
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import hydra
import torch
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import MISSING, OmegaConf

os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("MUJOCO_GL", "egl")

from torchrl_sileo.agents import SileoAgent  # noqa: E402
from torchrl_sileo.agents.trainer import OnlineTrainer, evaluate_returns, has_checkpoint  # noqa: E402
from torchrl_sileo.config import TrainConfig, register_configs  # noqa: E402
from torchrl_sileo.envs import make_batched_env  # noqa: E402
from torchrl_sileo.geometry import random_rotation, task_distance  # noqa: E402
from torchrl_sileo.geometry.matching import METHODS  # noqa: E402
from torchrl_sileo.plotting import TransferPanel, plot_transfer  # noqa: E402
from torchrl_sileo.transfer import BASES, SUBSTITUTES, match_skill_sets, substitute_skills  # noqa: E402

log = logging.getLogger(__name__)

COLUMNS = [
    "agent", "current_task", "reference_task", "action_distance_mean", "action_distance_std", "matched",
    "dimension", "chance_distance_mean", "chance_distance_std", "reward_decrease", "reward_decrease_pct",
    "uncoupled_return", "uncoupled_std", "coupled_return", "coupled_std", "episodes", "basis", "basis_residual",
    "method", "substitute", "current_steps", "continue_steps", "reference_steps",
]  # fmt: skip


@dataclass
class PairConfig:
    """One row of the table: the current task, the reference task and, optionally, their trained runs."""

    current: str = MISSING
    reference: str = MISSING
    current_run: str | None = None  # a run folder of the train recipe with a checkpoint; None: train here
    reference_run: str | None = None
    train: list[str] = field(default_factory=list)  # extra train overrides for this pair's runs


@dataclass
class TransferConfig:
    """Root config of ``recipes/transfer.py``."""

    seed: int = 1  # seed of the runs trained here and of the evaluation episodes
    method: str = "gale_shapley"  # gale_shapley (the paper's) | optimal
    substitute: str = "both"  # both | actions | rotations (see torchrl_sileo.transfer.substitute_skills)
    basis: str = "estimate"  # estimate (Wahba on both embeddings) | orthogonal (the same in O(n)) | identity
    eval_episodes: int = 10  # episodes of each evaluation, uncoupled and coupled
    basis_observations: int = 4096  # observations (half from each buffer) for the basis change
    continue_steps: int = (
        0  # > 0: train copies of the current run, coupled and not, this many more agent steps
    )
    train: list[str] = field(default_factory=list)  # train overrides of the runs trained here
    # {agent label: PairConfig fields}; typed Any so that `+pairs.NAME={...}` can add a pair from the command line
    pairs: dict[str, Any] = field(default_factory=dict)


register_configs()
ConfigStore.instance().store(name="transfer_schema", node=TransferConfig)
CONFIG_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "configs")


def trained_agent(task: str, run: str | None, overrides: list[str], out: Path, cfg: TransferConfig):
    """The trainer of a finished SILEO run on ``task``: loaded from ``run``, or trained (or resumed) in ``out``."""
    if run is not None:
        trainer = OnlineTrainer.from_checkpoint(run, progress=False)
    else:
        composed = hydra.compose(
            "train",
            overrides=[f"task={task}", f"seed={cfg.seed}", *overrides, f"run_dir={out / task}",
                       f"resume={str(has_checkpoint(out / task)).lower()}"],
        )  # fmt: skip
        train_cfg: TrainConfig = OmegaConf.to_object(composed)
        trainer = OnlineTrainer(train_cfg)
        if trainer.step < train_cfg.steps:
            log.info("training %s for %d agent steps in %s", task, train_cfg.steps, out / task)
            trainer.train()
    if not isinstance(trainer.agent, SileoAgent) or not bool(trainer.agent.policy.skills_enabled):
        raise ValueError(
            f"the {task} run in {trainer.run_dir} must be a SILEO agent past its first pruning (agent=sileo*, "
            f"steps > agent.skills.pretrain_steps)."
        )
    return trainer


def buffer_observations(trainer: OnlineTrainer, count: int) -> torch.Tensor:
    """About ``count`` observations sampled from the run's replay buffer, as ``(N, d)``."""
    horizon = trainer.cfg.agent.horizon
    with warnings.catch_warnings():  # a batch size other than the buffer's own is intended here
        warnings.filterwarnings("ignore", message="Got conflicting batch_sizes")
        batch = trainer.buffer.sample(batch_size=horizon * max(1, math.ceil(count / horizon)))
    observation = batch.get("observation")
    return observation.reshape(-1, observation.shape[-1])


def chance_distance(
    current: OnlineTrainer, reference: OnlineTrainer, cfg: TransferConfig
) -> tuple[float, float]:
    """The task distance between two sets of Haar-random rotations of the same sizes: the chance level."""
    sizes = [int(t.agent.library.is_primitive.sum()) for t in (current, reference)]
    g = torch.Generator().manual_seed(cfg.seed)
    n = current.agent.dynamics.sphere_dim
    a, b = (random_rotation(n, (k,), generator=g, dtype=torch.float64) for k in sizes)
    mean, std = task_distance(a, b, cfg.method)
    return float(mean), float(std)


def continued(trainer: OnlineTrainer, run_dir: Path, steps: int) -> OnlineTrainer:
    """A copy of the run in ``run_dir`` (its checkpoint), set to train ``steps`` more agent steps."""
    shutil.rmtree(run_dir, ignore_errors=True)
    shutil.copytree(trainer.ckpt_dir, run_dir / "checkpoint")
    return OnlineTrainer.from_checkpoint(run_dir, steps=trainer.step + steps, progress=False)


def evaluation_env(trainer: OnlineTrainer, episodes: int):
    """A batch of ``episodes`` envs of the run's task, for the evaluations before and after the coupling."""
    task = trainer.cfg.task
    return make_batched_env(
        task.name, episodes, parallel=False, action_repeat=task.action_repeat,
        episode_length=task.episode_length, device=trainer.cfg.device,
        primer=trainer.agent.policy.make_tensordict_primer(),
    )  # fmt: skip


def evaluate(env, trainer: OnlineTrainer, seed: int) -> torch.Tensor:
    """Returns of one deterministic episode per env of ``env``, with the env and planner seeds fixed by
    ``seed`` (so two calls play the same episodes)."""
    env.set_seed(seed + 10_000)
    torch.manual_seed(seed)
    returns, _ = evaluate_returns(env, trainer.agent.policy, trainer.cfg.task.episode_length)
    return returns.double()


def transfer_row(
    label: str, pair: PairConfig, cfg: TransferConfig, out: Path
) -> tuple[dict[str, object], TransferPanel]:
    """Train or load both agents of ``pair``, match and substitute; the table's row and the figure's panel."""
    overrides = [*cfg.train, *pair.train]
    current = trained_agent(pair.current, pair.current_run, overrides, out, cfg)
    reference = trained_agent(pair.reference, pair.reference_run, overrides, out, cfg)
    torch.manual_seed(cfg.seed)  # the observations of the basis change
    observations = torch.cat(
        [buffer_observations(t, cfg.basis_observations // 2) for t in (current, reference)]
    )
    transfer = match_skill_sets(
        current.agent, reference.agent, observations, method=cfg.method, basis=cfg.basis
    )
    chance, chance_std = chance_distance(current, reference, cfg)
    log.info(
        "%s: %d skills matched, action distance %.3f +- %.3f (random rotations: %.3f), basis residual %.4f rad",
        label, transfer.pairs.shape[0], transfer.mean, transfer.std, chance, transfer.basis.residual,
    )  # fmt: skip
    env = evaluation_env(current, cfg.eval_episodes)
    if cfg.continue_steps:
        # one after the other: each copy restores the checkpoint's random state when it is built
        baseline = continued(current, out / label / "uncoupled", cfg.continue_steps)
        baseline.train()
        uncoupled = evaluate(env, baseline, cfg.seed)
        coupled_run = continued(current, out / label / "coupled", cfg.continue_steps)
        substitute_skills(coupled_run.agent, reference.agent, transfer, substitute=cfg.substitute)
        coupled_run.train()
    else:
        uncoupled = evaluate(env, current, cfg.seed)
        substitute_skills(current.agent, reference.agent, transfer, substitute=cfg.substitute)
        coupled_run = current
    coupled = evaluate(env, coupled_run, cfg.seed)
    env.close()
    decrease = float(coupled.mean() - uncoupled.mean())
    panel = TransferPanel(label, transfer.distances.tolist(), chance, uncoupled.tolist(), coupled.tolist())
    row = {
        "agent": label,
        "current_task": pair.current,
        "reference_task": pair.reference,
        "action_distance_mean": float(transfer.mean),
        "action_distance_std": float(transfer.std),
        "matched": transfer.pairs.shape[0],
        "dimension": transfer.dimension,
        "chance_distance_mean": chance,
        "chance_distance_std": chance_std,
        "reward_decrease": decrease,
        "reward_decrease_pct": 100.0 * decrease / abs(float(uncoupled.mean()))
        if uncoupled.mean()
        else math.nan,
        "uncoupled_return": float(uncoupled.mean()),
        "uncoupled_std": float(uncoupled.std()),
        "coupled_return": float(coupled.mean()),
        "coupled_std": float(coupled.std()),
        "episodes": uncoupled.numel(),
        "basis": cfg.basis,
        "basis_residual": float(transfer.basis.residual),
        "method": cfg.method,
        "substitute": cfg.substitute,
        "current_steps": current.step,
        "continue_steps": cfg.continue_steps,
        "reference_steps": reference.step,
    }
    return row, panel


def markdown_table(rows: list[dict[str, object]]) -> str:
    """The paper's Table 1 layout: Agent | Action distance | dimension | Reward decrease."""
    lines = ["| Agent | Action distance | dimension | Reward decrease |", "|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['agent']} ({r['current_task']} vs {r['reference_task']}) | {r['action_distance_mean']:.2f} ± "
            f"{r['action_distance_std']:.2f} | {r['dimension']} | {r['reward_decrease']:.1f} "
            f"({r['reward_decrease_pct']:.1f}%) |"
        )
    return "\n".join(lines)


@hydra.main(config_path=CONFIG_DIR, config_name="transfer", version_base="1.3")
def main(cfg: TransferConfig) -> None:
    cfg = OmegaConf.to_object(cfg)
    for name, value, allowed in (("method", cfg.method, METHODS), ("substitute", cfg.substitute, SUBSTITUTES),
                                 ("basis", cfg.basis, BASES)):  # fmt: skip
        if value not in allowed:
            raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}.")
    if not cfg.pairs:
        raise ValueError("pairs must name at least one (current, reference) task pair.")
    if cfg.continue_steps < 0:
        raise ValueError(f"continue_steps must be >= 0, got {cfg.continue_steps}.")
    if cfg.eval_episodes < 2:
        raise ValueError(f"eval_episodes must be >= 2 (a spread is reported), got {cfg.eval_episodes}.")
    out = Path(HydraConfig.get().runtime.output_dir)
    pairs = {
        label: OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(PairConfig), pair))
        for label, pair in cfg.pairs.items()
    }
    rows, panels = zip(*(transfer_row(label, pair, cfg, out) for label, pair in pairs.items()), strict=True)
    table = markdown_table(rows)
    print(table)
    (out / "table.md").write_text(table + "\n")
    with (out / "table.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    plot_transfer(panels, out / "transfer.png")
    log.info("wrote %s, %s and %s", out / "table.md", out / "table.csv", out / "transfer.png")


if __name__ == "__main__":
    main()
