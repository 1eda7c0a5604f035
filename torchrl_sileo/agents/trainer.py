"""The online training loop of the train recipe: collect, store, update, evaluate, checkpoint, resume."""

from __future__ import annotations

import csv
import logging
import math
import random
import shutil
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, SliceSampler
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm import tqdm

from torchrl_sileo.agents.registry import make_agent
from torchrl_sileo.agents.tdmpc2 import tdmpc2_discount
from torchrl_sileo.config import TrainConfig, seed_steps, validate
from torchrl_sileo.envs import make_batched_env, make_dmc_env
from torchrl_sileo.plotting import plot_skill_graph

log = logging.getLogger(__name__)

EVAL_COLUMNS = ["step", "reward", "seed", "agent_step", "reward_std", "wall_time"]


class OnlineTrainer:
    """TD-MPC2's online loop on torchrl's ``Collector`` and ``ReplayBuffer``.

    Each collector batch holds one agent step of every training env; the agent then makes one update per agent
    step, after a pre-training burst of ``seed_steps`` updates at the end of the random seed phase (as the
    official trainer). Evaluation runs ``eval_episodes`` episodes as one batch of envs with the deterministic
    planner and appends a row to ``eval.csv``; ``step`` there counts environment steps (agent steps times the
    action repeat), like the published curves. ``checkpoint/`` holds the networks, optimisers, replay buffer,
    counters and random states; with ``resume=True`` a run continues from it.

    Args:
        cfg: the composed :class:`~torchrl_sileo.config.TrainConfig` (validated here).
    """

    def __init__(self, cfg: TrainConfig) -> None:
        validate(cfg)
        self.cfg = cfg
        self.run_dir = Path(cfg.run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.ckpt_dir = self.run_dir / "checkpoint"
        if cfg.num_threads:
            torch.set_num_threads(cfg.num_threads)
        _seed_everything(cfg.seed)
        task = cfg.task
        env_kwargs = {
            "action_repeat": task.action_repeat,
            "episode_length": task.episode_length,
            "device": cfg.device,
        }
        probe = make_dmc_env(task.name, **env_kwargs)
        observation_dim = probe.observation_spec["observation"].shape[-1]
        action_dim = probe.action_spec.shape[-1]
        probe.close()
        a = cfg.agent
        self.discount = (
            a.discount
            if a.discount is not None
            else tdmpc2_discount(task.episode_length, a.discount_denom, a.discount_min, a.discount_max)
        )
        self.agent = make_agent(cfg, observation_dim, action_dim, self.discount)
        # The primer goes inside each env (and each ParallelEnv worker), so the planners' warm-start keys are
        # part of the workers' shared data.
        env_kwargs["primer"] = self.agent.policy.make_tensordict_primer()
        self.env = (
            make_dmc_env(task.name, **env_kwargs)
            if cfg.num_envs == 1
            else make_batched_env(task.name, cfg.num_envs, parallel=True, **env_kwargs)
        )
        self.env.set_seed(cfg.seed)
        self.eval_env = make_batched_env(
            task.name, cfg.eval_episodes, parallel=False, from_pixels=cfg.eval_video, **env_kwargs
        )
        self.eval_env.set_seed(cfg.seed + 10_000)
        self.seed_steps = seed_steps(cfg)
        state = (
            torch.load(self.ckpt_dir / "state.pt", weights_only=False)
            if cfg.resume and (self.ckpt_dir / "state.pt").exists()
            else None
        )
        # The buffer keeps the capacity it was created with (a resumed run may ask for more steps).
        capacity = state["capacity"] if state else min(a.buffer_size, cfg.steps + cfg.num_envs)
        self.buffer = ReplayBuffer(
            storage=LazyTensorStorage(capacity, ndim=1 if cfg.num_envs == 1 else 2, device=cfg.device),
            sampler=SliceSampler(
                slice_len=a.horizon, traj_key="episode", strict_length=True, output_layout="batch_time"
            ),
            batch_size=a.batch_size * a.horizon,
        )
        self.step = 0  # agent steps, summed over envs
        self.updates = 0
        self.episode_offset = 0  # makes episode ids unique across resumed collectors
        self.max_episode = -1  # largest episode id stored
        self.last_eval = math.nan
        self.eval_step = -1  # agent step of the last evaluation
        self.wall_time = 0.0
        self.capacity = capacity
        if state:
            self._load(state)
        self.logger = _make_logger(cfg, self.run_dir)

    @classmethod
    def from_checkpoint(cls, run_dir: str | Path, **overrides) -> OnlineTrainer:
        """The trainer of a finished or interrupted run, restored from ``<run_dir>/checkpoint``.

        The run's saved config is used, with ``overrides`` (top-level fields, e.g. ``eval_episodes=10``).

        Raises:
            ValueError: if ``run_dir`` holds no checkpoint.
        """
        path = Path(run_dir) / "checkpoint" / "state.pt"
        if not path.exists():
            raise ValueError(f"run_dir must hold a checkpoint of the train recipe, found no {path}.")
        saved = torch.load(path, weights_only=False, mmap=True)[
            "config"
        ]  # the weights are read once, in __init__
        cfg = OmegaConf.merge(
            OmegaConf.structured(TrainConfig), saved, {**overrides, "run_dir": str(run_dir), "resume": True}
        )
        return cls(OmegaConf.to_object(cfg))

    # --- loop -----------------------------------------------------------------------------------------------
    def train(self) -> None:
        """Run until ``cfg.steps`` agent steps, evaluating and checkpointing on the way."""
        cfg = self.cfg
        collector = Collector(
            self.env,
            self.agent.policy,
            frames_per_batch=cfg.num_envs,
            total_frames=-1,
            init_random_frames=max(0, self.seed_steps - self.step),
            exploration_type=ExplorationType.RANDOM,
            trust_policy=True,
        )
        bar = tqdm(
            total=cfg.steps, initial=self.step, unit="step", disable=not cfg.progress, dynamic_ncols=True
        )
        session_start, start_step, wall_before = time.perf_counter(), self.step, self.wall_time
        timings = {"collect": 0.0, "update": 0.0}
        if self.seed_steps <= self.step and self.updates < self.seed_steps:
            self._update()  # finish a pre-training burst that a kill interrupted
        due = self.step % cfg.eval_every < cfg.num_envs if cfg.eval_every else False
        if due and self.eval_step != self.step and (self.step > 0 or cfg.eval_at_start):
            self.evaluate()  # at start, or an evaluation that a kill interrupted
        try:
            tic = time.perf_counter()
            for data in collector:
                data = self._store(data)
                self.step += cfg.num_envs
                self._after_collect(data)
                timings["collect"] += time.perf_counter() - tic
                tic = time.perf_counter()
                metrics = self._update() if self.step >= self.seed_steps else None
                timings["update"] += time.perf_counter() - tic
                session = time.perf_counter() - session_start
                self.wall_time = wall_before + session
                sps = cfg.task.action_repeat * (self.step - start_step) / max(session, 1e-9)
                bar.update(cfg.num_envs)
                bar.set_postfix(env_sps=f"{sps:.1f}", eval=f"{self.last_eval:.1f}", refresh=False)
                if (
                    metrics is not None
                    and self.logger is not None
                    and self.step % cfg.logger.log_every < cfg.num_envs
                ):
                    self._log({**{f"train/{k}": v for k, v in metrics.items()}, "time/env_sps": sps,
                               **{f"time/{k}_s": v for k, v in timings.items()}})  # fmt: skip
                if cfg.checkpoint_every and self.step % cfg.checkpoint_every < cfg.num_envs:
                    self.save()  # before evaluating: a kill during a long evaluation loses no training
                if cfg.eval_every and self.step % cfg.eval_every < cfg.num_envs:
                    self.evaluate()
                if self.step >= cfg.steps:
                    break
                tic = time.perf_counter()
        finally:
            collector.shutdown()
            bar.close()
        self.save()
        if self.logger is not None and hasattr(self.logger, "experiment") and cfg.logger.backend == "wandb":
            self.logger.experiment.finish()

    def _store(self, data: TensorDictBase) -> TensorDictBase:
        """Add a collected batch to the replay buffer, with its episode ids; returns it as stored."""
        episode = self.episode_offset + data.get(("collector", "traj_ids"))
        data = data.exclude("collector", ("next", "collector"))
        data.set("episode", episode)
        self.buffer.extend(data)
        self.max_episode = data["episode"].max()  # a tensor: no device sync per step
        return data

    def _after_collect(self, data: TensorDictBase) -> dict[str, float] | None:
        """The agent's own per-batch work, if it has any (SILEO: rotation updates and pruning)."""
        hook = getattr(self.agent, "after_collect", None)
        if hook is None:
            return None
        pruned = hook(data, self.step, self.buffer)
        if pruned:
            self._log(pruned)
            self._save_skill_graph()
        return pruned

    def _save_skill_graph(self) -> None:
        """The skill graph after a pruning, as ``skills/graph_<agent step>.json`` and its PNG drawing."""
        library = self.agent.library
        if not library.num_active:
            return
        graph_dir = self.run_dir / "skills"
        graph_dir.mkdir(parents=True, exist_ok=True)
        path = graph_dir / f"graph_{self.step:08d}"
        library.to_json(path.with_suffix(".json"))
        plot_skill_graph(library, path.with_suffix(".png"), title=f"skills at agent step {self.step}")

    def _update(self) -> dict[str, float]:
        pretrain = self.updates < self.seed_steps
        n = self.seed_steps - self.updates if pretrain else self.cfg.num_envs
        if pretrain:
            log.info("pre-training on seed data: %d updates", n)
        for i in range(n):
            out = self.agent.update(self.buffer.sample().to(self.cfg.device))
            self.updates += 1
            if pretrain and (i + 1) % 500 == 0:
                log.info("pre-training: %d / %d updates", i + 1, n)
            if pretrain and self.cfg.checkpoint_every and self.updates % self.cfg.checkpoint_every == 0:
                self.save()  # the burst is long on a CPU: a kill in it loses at most checkpoint_every updates
        return {k: float(v) for k, v in out.items()}

    # --- evaluation -----------------------------------------------------------------------------------------
    @torch.no_grad()
    def evaluate(self) -> float:
        """Run ``eval_episodes`` episodes with the deterministic planner; append the mean return to eval.csv."""
        cfg = self.cfg
        env_step = self.step * cfg.task.action_repeat
        path = self.run_dir / "eval.csv"
        returns, rollout = evaluate_returns(self.eval_env, self.agent.policy, cfg.task.episode_length)
        returns = returns.cpu().numpy()
        if cfg.eval_video:  # the first eval episode, uint8 [T, C, H, W]
            video = rollout["pixels"][0].permute(0, 3, 1, 2).contiguous()
            (self.run_dir / "videos").mkdir(exist_ok=True)
            torch.save(video, self.run_dir / "videos" / f"eval_{env_step}.pt")
            if self.logger is not None:
                self.logger.log_video("eval/video", video.unsqueeze(0), step=env_step)
        self.last_eval, self.eval_step = float(returns.mean()), self.step
        new = not path.exists()
        with path.open("a", newline="") as f:
            writer = csv.writer(f)
            if new:
                writer.writerow(EVAL_COLUMNS)
            writer.writerow([env_step, f"{self.last_eval:.2f}", cfg.seed, self.step,
                             f"{returns.std():.2f}", f"{self.wall_time:.1f}"])  # fmt: skip
        log.info("eval at %d env steps: return %.1f +- %.1f", env_step, self.last_eval, returns.std())
        self._log({"eval/episode_reward": self.last_eval, "eval/episode_reward_std": float(returns.std())})
        agent_metrics = getattr(self.agent, "metrics", None)
        if agent_metrics is not None:
            metrics = agent_metrics(self.buffer)
            self._log(metrics)
            _append_csv(self.run_dir / "skills.csv", {"step": env_step, "agent_step": self.step, **metrics})
        return self.last_eval

    # --- checkpoints ----------------------------------------------------------------------------------------
    def save(self) -> None:
        """Write ``checkpoint/`` (atomically: a new folder replaces the old one)."""
        tmp = self.run_dir / "checkpoint.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        self.buffer.dumps(tmp / "buffer")
        state = {
            "agent": self.agent.state_dict(),
            "step": self.step,
            "capacity": self.capacity,
            "updates": self.updates,
            "episode_offset": int(self.max_episode) + 1,
            "last_eval": self.last_eval,
            "eval_step": self.eval_step,
            "wall_time": self.wall_time,
            "rng": _rng_state(),
            "config": OmegaConf.to_container(OmegaConf.structured(self.cfg)),
        }
        torch.save(state, tmp / "state.pt")
        old = self.run_dir / "checkpoint.old"
        if self.ckpt_dir.exists():
            self.ckpt_dir.rename(old)
        tmp.rename(self.ckpt_dir)
        shutil.rmtree(old, ignore_errors=True)

    def _load(self, state: dict) -> None:
        self.agent.load_state_dict(state["agent"])
        self.buffer.loads(self.ckpt_dir / "buffer")
        self.step, self.updates = state["step"], state["updates"]
        self.episode_offset, self.last_eval, self.wall_time = (
            state["episode_offset"], state["last_eval"], state["wall_time"],
        )  # fmt: skip
        self.eval_step = state.get("eval_step", -1)
        self.max_episode = self.episode_offset - 1
        _set_rng_state(state["rng"])
        log.info("resumed from %s at agent step %d (%d updates)", self.ckpt_dir, self.step, self.updates)

    def _log(self, metrics: dict[str, float]) -> None:
        if self.logger is None:
            return
        for name, value in metrics.items():
            self.logger.log_scalar(name, value, step=self.step * self.cfg.task.action_repeat)


def evaluate_returns(env, policy, episode_length: int) -> tuple[torch.Tensor, TensorDictBase]:
    """One episode in each env of the batched ``env`` with the deterministic ``policy``.

    Returns:
        The ``(num_envs,)`` episode returns and the rollout (batch ``(num_envs, episode_length)``).
    """
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(episode_length, policy, break_when_any_done=False, auto_reset=True)
    return rollout["next", "reward"].sum(dim=(1, 2)), rollout


def _append_csv(path: Path, row: dict[str, float]) -> None:
    """Append ``row`` to a CSV file, writing the header first when the file is new."""
    new = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)


def _make_logger(cfg: TrainConfig, run_dir: Path):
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
    logger.log_hparams(OmegaConf.to_container(OmegaConf.structured(cfg)))
    return logger


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
