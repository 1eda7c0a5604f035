"""The online training loop of the train recipe: collect, store, update, evaluate, checkpoint, resume."""

from __future__ import annotations

import csv
import hashlib
import json
import logging
import math
import os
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
from torchrl.envs import Compose, Transform
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm import tqdm

from torchrl_sileo.agents.registry import make_agent
from torchrl_sileo.agents.tdmpc2 import tdmpc2_discount
from torchrl_sileo.config import TrainConfig, seed_steps, validate
from torchrl_sileo.envs import make_batched_env, make_dmc_env
from torchrl_sileo.plotting import plot_skill_graph

log = logging.getLogger(__name__)

EVAL_COLUMNS = ["step", "reward", "seed", "agent_step", "reward_std", "wall_time"]
MANIFEST = "manifest.json"  # written last into a checkpoint: the size and sha1 of every other file


class CheckpointError(ValueError):
    """A run directory's checkpoint is missing, incomplete, corrupt or does not fit the config."""


class OnlineTrainer:
    """TD-MPC2's online loop on torchrl's ``Collector`` and ``ReplayBuffer``.

    Each collector batch holds one agent step of every training env; the agent then makes one update per agent
    step, after a pre-training burst of ``seed_steps`` updates at the end of the random seed phase (as the
    official trainer). Evaluation runs ``eval_episodes`` episodes as one batch of envs with the deterministic
    planner and appends a row to ``eval.csv``; ``step`` there counts environment steps (agent steps times the
    action repeat), like the published curves.

    **Checkpoints.** ``checkpoint/`` holds the networks, optimisers, replay buffer, counters, the random states
    (torch, numpy, python, and the dm_control task of every training and evaluation env) and the byte size of
    every csv output, plus ``manifest.json`` (size and sha1 of each of those files, written last). A checkpoint
    that is due (every ``checkpoint_every`` agent steps) is written at the first step where every training
    env's episode has just ended (DMControl episodes have a fixed length), so nothing of an unfinished episode
    needs restoring: a kill loses at most ``checkpoint_every`` agent steps plus one episode. The last checkpoint
    of a run is written at its last step, mid-episode or not. It is written as ``checkpoint.tmp``, then renamed
    into place, so a kill at any moment leaves a complete checkpoint (``checkpoint``, or after a kill between
    the two renames ``checkpoint.tmp``/``checkpoint.old``).

    **Resume.** ``resume=True`` requires a checkpoint (:class:`CheckpointError` otherwise, naming the directory),
    verifies every file against the manifest, truncates ``eval.csv``, ``skills.csv`` and the csv logger's files
    to their size at the checkpoint (rows written after it are produced again), and restores everything. The
    continued run then equals an uninterrupted one (same rows, same agent), a finished run resumed does nothing.
    ``resume=False`` refuses a ``run_dir`` that already holds a run's outputs.

    Args:
        cfg: the composed :class:`~torchrl_sileo.config.TrainConfig` (validated here).

    Raises:
        ValueError: a bad setting (:func:`~torchrl_sileo.config.validate`).
        CheckpointError: see above.
    """

    def __init__(self, cfg: TrainConfig) -> None:
        validate(cfg)
        self.cfg = cfg
        self.run_dir = Path(cfg.run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.ckpt_dir = self.run_dir / "checkpoint"
        if cfg.resume:
            state = self._read_checkpoint()
        else:
            _refuse_prior_outputs(self.run_dir)
            state = None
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
        # part of the workers' shared data; so does the keeper of the env's dm_control random state.
        primer = self.agent.policy.make_tensordict_primer()
        train_kwargs = {**env_kwargs, "primer": Compose(primer, TaskRandomState(replay_last_reset=True))}
        self.env = (
            make_dmc_env(task.name, **train_kwargs)
            if cfg.num_envs == 1
            else make_batched_env(task.name, cfg.num_envs, parallel=True, **train_kwargs)
        )
        self.env.set_seed(cfg.seed)
        eval_kwargs = {**env_kwargs, "primer": Compose(primer, TaskRandomState(replay_last_reset=False))}
        self.eval_env = make_batched_env(
            task.name, cfg.eval_episodes, parallel=False, from_pixels=cfg.eval_video, **eval_kwargs
        )
        self.eval_env.set_seed(cfg.seed + 10_000)
        self._set_threads()
        self.seed_steps = seed_steps(cfg)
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
        self.at_boundary = True  # every training env's episode has just ended (or none has begun)
        self.checkpoint_due = False  # a checkpoint waits for the next episode boundary
        self._saved = None  # (step, updates, eval_step) of the last checkpoint written or loaded
        if state:
            self._load(state)
        self.logger = _make_logger(cfg, self.run_dir)

    @classmethod
    def from_checkpoint(cls, run_dir: str | Path, **overrides) -> OnlineTrainer:
        """The trainer of a finished or interrupted run, restored from ``<run_dir>/checkpoint``.

        The run's saved config is used, with ``overrides`` (top-level fields, e.g. ``eval_episodes=10``).

        Raises:
            CheckpointError: if ``run_dir`` holds no checkpoint, or a corrupt one.
        """
        path = find_checkpoint(run_dir)
        if path is None:
            raise CheckpointError(
                f"run_dir must hold a checkpoint of the train recipe, found none in {run_dir}"
            )
        # the weights are read once, in __init__
        saved = torch.load(path / "state.pt", weights_only=False, mmap=True)["config"]
        cfg = OmegaConf.merge(
            OmegaConf.structured(TrainConfig), saved, {**overrides, "run_dir": str(run_dir), "resume": True}
        )
        return cls(OmegaConf.to_object(cfg))

    # --- loop -----------------------------------------------------------------------------------------------
    def train(self) -> None:
        """Run until ``cfg.steps`` agent steps, evaluating and checkpointing on the way.

        A resumed run first finishes what the kill interrupted (the pre-training burst and what followed it in
        that step, or an evaluation); a finished run only reports.
        """
        cfg = self.cfg
        self._session_start, self._start_step = time.perf_counter(), self.step
        self._wall_before = self.wall_time
        self._timings = {"collect": 0.0, "update": 0.0}
        self._set_threads()
        self._bar = tqdm(
            total=cfg.steps, initial=self.step, unit="step", disable=not cfg.progress, dynamic_ncols=True
        )
        # Built first: building it draws random numbers (see _make_collector), before the first evaluation.
        collector = self._make_collector() if self.step < cfg.steps else None
        try:
            if self.seed_steps <= self.step and self.updates < self.seed_steps:
                # a pre-training burst that a kill interrupted, then the rest of its step
                self._end_step(self._update())
            elif self._eval_due() and self.eval_step != self.step and (self.step > 0 or cfg.eval_at_start):
                self.evaluate()  # at start, or an evaluation that a kill interrupted
            if collector is not None and self.step < cfg.steps:
                self._collect_and_learn(collector)
        finally:
            self._bar.close()
            if collector is not None:
                collector.shutdown(close_env=False)  # the checkpoints still read the envs' random states
        if self._saved != (self.step, self.updates, self.eval_step):
            self.save()
        else:
            log.info("the run in %s is complete at agent step %d (steps=%d): nothing to do; last eval return "
                     "%.2f", self.run_dir, self.step, cfg.steps, self.last_eval)  # fmt: skip
        self.env.close(raise_if_closed=False)
        if self.logger is not None and hasattr(self.logger, "experiment") and cfg.logger.backend == "wandb":
            self.logger.experiment.finish()

    def _make_collector(self) -> Collector:
        """The collector of the training envs, from the current step on (random actions until ``seed_steps``).

        It calls the policy once when it is built, which draws random numbers. A run builds it at step 0; a
        resumed run builds it again, so there it must not move the random state.
        """
        cfg = self.cfg
        device = torch.device(cfg.device)
        cuda = [device.index or 0] if device.type == "cuda" else []
        with torch.random.fork_rng(devices=cuda, enabled=self.step > 0):
            return Collector(
                self.env,
                self.agent.policy,
                frames_per_batch=cfg.num_envs,
                total_frames=-1,
                init_random_frames=max(0, self.seed_steps - self.step),
                exploration_type=ExplorationType.RANDOM,
                trust_policy=True,
            )

    def _collect_and_learn(self, collector: Collector) -> None:
        cfg = self.cfg
        tic = time.perf_counter()
        for data in collector:
            data = self._store(data)
            self.step += cfg.num_envs
            self.at_boundary = bool(data.get(("next", "done")).all())
            self._after_collect(data)
            self._timings["collect"] += time.perf_counter() - tic
            tic = time.perf_counter()
            metrics = self._update() if self.step >= self.seed_steps else None
            self._timings["update"] += time.perf_counter() - tic
            self._end_step(metrics)
            if self.step >= cfg.steps:
                break
            tic = time.perf_counter()

    def _end_step(self, metrics: dict[str, float] | None) -> None:
        """After a step's update: log, checkpoint (at an episode boundary, when due), evaluate."""
        cfg = self.cfg
        session = time.perf_counter() - self._session_start
        self.wall_time = self._wall_before + session
        sps = cfg.task.action_repeat * (self.step - self._start_step) / max(session, 1e-9)
        self._bar.update(cfg.num_envs)
        self._bar.set_postfix(env_sps=f"{sps:.1f}", eval=f"{self.last_eval:.1f}", refresh=False)
        logging_due = self.step % cfg.logger.log_every < cfg.num_envs
        if metrics is not None and self.logger is not None and logging_due:
            self._log({**{f"train/{k}": v for k, v in metrics.items()}, "time/env_sps": sps,
                       **{f"time/{k}_s": v for k, v in self._timings.items()}})  # fmt: skip
        if cfg.checkpoint_every and self.step % cfg.checkpoint_every < cfg.num_envs:
            self.checkpoint_due = True
        if self.checkpoint_due and self.at_boundary:
            self.save()  # before evaluating: a kill during a long evaluation loses no training
        if self._eval_due():
            self.evaluate()

    def _set_threads(self) -> None:
        """Apply ``num_threads``: torchrl's batched envs change this process's thread count when they start
        and close, and the thread count changes the float round-off of the updates."""
        if self.cfg.num_threads:
            torch.set_num_threads(self.cfg.num_threads)

    def close(self) -> None:
        """Close the training and evaluation envs (``train`` closes the training envs when it returns)."""
        self.env.close(raise_if_closed=False)
        self.eval_env.close(raise_if_closed=False)

    def _eval_due(self) -> bool:
        return bool(self.cfg.eval_every) and self.step % self.cfg.eval_every < self.cfg.num_envs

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
            # The burst is long on a CPU: a kill in it loses at most checkpoint_every updates, when it begins at
            # an episode boundary (the default seed_steps, 5 episodes, does); else it is not checkpointed.
            if (
                pretrain
                and self.at_boundary
                and self.cfg.checkpoint_every
                and self.updates % self.cfg.checkpoint_every == 0
            ):
                self.save()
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
        """Write ``checkpoint/``: a new folder, ``checkpoint.tmp``, completed by its manifest, replaces the old."""
        tmp = self.run_dir / "checkpoint.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        if len(self.buffer):  # torchrl cannot dump a buffer that holds nothing yet (steps=0)
            self.buffer.dumps(tmp / "buffer")
        state = {
            "agent": self.agent.state_dict(),
            "step": self.step,
            "capacity": self.capacity,
            "transitions": len(self.buffer),
            "updates": self.updates,
            "episode_offset": int(self.max_episode) + 1,
            "last_eval": self.last_eval,
            "eval_step": self.eval_step,
            "wall_time": self.wall_time,
            "at_boundary": self.at_boundary,
            # a checkpoint at an episode boundary is the one that was due; the last one, mid-episode, is not
            "checkpoint_due": self.checkpoint_due and not self.at_boundary,
            "rng": _rng_state(),
            "env": self.env.state_dict(),
            "eval_env": self.eval_env.state_dict(),
            "eval_episodes": self.cfg.eval_episodes,
            "outputs": {name: (self.run_dir / name).stat().st_size for name in _csv_outputs(self.run_dir)},
            "config": OmegaConf.to_container(OmegaConf.structured(self.cfg)),
        }
        torch.save(state, tmp / "state.pt")
        _write_manifest(tmp)
        old = self.run_dir / "checkpoint.old"
        if self.ckpt_dir.exists():
            shutil.rmtree(old, ignore_errors=True)  # left by a kill before the last clean-up
            self.ckpt_dir.rename(old)
        tmp.rename(self.ckpt_dir)
        shutil.rmtree(old, ignore_errors=True)
        self.checkpoint_due = state["checkpoint_due"]
        self._saved = (self.step, self.updates, self.eval_step)

    def _read_checkpoint(self) -> dict:
        """The verified state of the run's checkpoint; raises :class:`CheckpointError` if there is none."""
        path = find_checkpoint(self.run_dir)
        if path is None:
            raise CheckpointError(
                f"resume=true, but run_dir {self.run_dir} holds no checkpoint (no checkpoint/ folder): check the "
                "path, or pass resume=false to start a new run there."
            )
        state = torch.load(path / "state.pt", weights_only=False)
        saved = state["config"]["num_envs"]
        if saved != self.cfg.num_envs:
            raise CheckpointError(
                f"num_envs must be the checkpoint's ({saved}) to resume, got {self.cfg.num_envs}"
            )
        return state

    def _load(self, state: dict) -> None:
        self.agent.load_state_dict(state["agent"])
        if state["transitions"]:
            self.buffer.loads(self.ckpt_dir / "buffer")
        self.step, self.updates = state["step"], state["updates"]
        self.episode_offset, self.last_eval, self.wall_time = (
            state["episode_offset"], state["last_eval"], state["wall_time"],
        )  # fmt: skip
        self.eval_step = state["eval_step"]
        self.max_episode = self.episode_offset - 1
        self.at_boundary, self.checkpoint_due = state["at_boundary"], state["checkpoint_due"]
        self._saved = (self.step, self.updates, self.eval_step)
        _set_rng_state(state["rng"])
        self.env.load_state_dict(state["env"])
        if state["eval_episodes"] == self.cfg.eval_episodes:
            self.eval_env.load_state_dict(state["eval_env"])
        else:
            log.warning("eval_episodes changed (%d -> %d): the evaluation envs start from their seed",
                        state["eval_episodes"], self.cfg.eval_episodes)  # fmt: skip
        if not self.at_boundary and self.step < self.cfg.steps:
            log.warning(
                "the checkpoint at agent step %d was written mid-episode (the end of a run of steps=%d): the "
                "continued run starts new episodes there, unlike one run of steps=%d",
                self.step, state["config"]["steps"], self.cfg.steps,
            )  # fmt: skip
        _trim_outputs(self.run_dir, state["outputs"])
        log.info("resumed from %s at agent step %d (%d updates)", self.ckpt_dir, self.step, self.updates)

    def _log(self, metrics: dict[str, float]) -> None:
        if self.logger is None:
            return
        for name, value in metrics.items():
            self.logger.log_scalar(name, value, step=self.step * self.cfg.task.action_repeat)


class TaskRandomState(Transform):
    """Keeps the random state of a DMControl env's task (its episode initialisations) for checkpoints.

    The state is the env's ``state_dict`` (its ``_extra_state``), so that a :class:`~torchrl.envs.ParallelEnv`
    fetches it from, and restores it into, its worker processes. With ``replay_last_reset`` (training envs, whose
    collector resets an env in the step that ends its episode) the state kept is the one before the env's last
    reset: restored into a new env, the first reset there initialises the episode that the last reset began.
    Otherwise (evaluation envs, reset at the start of each evaluation) it is the current state.
    """

    def __init__(self, replay_last_reset: bool) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.replay_last_reset = replay_last_reset
        self._before_reset = None

    def _random(self) -> np.random.RandomState:
        return self.parent.base_env._env.task.random  # dm_control's task; a pixels wrapper forwards .task

    def _reset_env_preprocess(self, tensordict):
        self._before_reset = self._random().get_state()
        return super()._reset_env_preprocess(tensordict)

    def get_extra_state(self) -> tuple:
        """The random state to restore (see the class doc)."""
        if self.replay_last_reset and self._before_reset is not None:
            return self._before_reset
        return self._random().get_state()

    def set_extra_state(self, state: tuple) -> None:
        """Set the task's random state to ``state``."""
        self._random().set_state(state)
        self._before_reset = state


def has_checkpoint(run_dir: str | Path) -> bool:
    """Whether ``run_dir`` holds a checkpoint of the train recipe, complete or not (then ``resume=true``)."""
    return any((Path(run_dir) / name).is_dir() for name in ("checkpoint", "checkpoint.tmp", "checkpoint.old"))


def find_checkpoint(run_dir: str | Path) -> Path | None:
    """The run's checkpoint folder, verified against its manifest; ``None`` if ``run_dir`` holds none.

    ``checkpoint/`` is used when it exists (a ``checkpoint.tmp`` beside it is an interrupted write). Without it,
    a kill came between the two renames of :meth:`OnlineTrainer.save`: the complete ``checkpoint.tmp`` (the
    newer), else ``checkpoint.old``, is verified and renamed ``checkpoint/``.

    Raises:
        CheckpointError: if the checkpoint used is incomplete or corrupt (naming the file).
    """
    run_dir = Path(run_dir)
    current, tmp, old = (run_dir / name for name in ("checkpoint", "checkpoint.tmp", "checkpoint.old"))
    if current.is_dir():
        _verify(current)
        return current
    for candidate in (tmp, old):
        if candidate.is_dir() and (candidate / MANIFEST).exists():
            _verify(candidate)
            log.warning(
                "%s is missing (a kill interrupted a checkpoint's renames): using %s", current, candidate
            )
            candidate.rename(current)
            return current
    if old.is_dir() or tmp.is_dir():
        raise CheckpointError(
            f"{run_dir} holds only incomplete checkpoints (no {MANIFEST} in {tmp} or {old})."
        )
    return None


def _write_manifest(folder: Path) -> None:
    files = {
        path.relative_to(folder).as_posix(): {"bytes": path.stat().st_size, "sha1": _sha1(path)}
        for path in sorted(folder.rglob("*"))
        if path.is_file()
    }
    tmp = folder / f"{MANIFEST}.part"
    tmp.write_text(json.dumps({"files": files}, indent=1))
    os.replace(tmp, folder / MANIFEST)


def _verify(folder: Path) -> None:
    """Check every file of a checkpoint against its manifest (size, then sha1); raise naming the first bad one."""
    manifest = folder / MANIFEST
    if not manifest.exists():
        raise CheckpointError(
            f"{folder} has no {MANIFEST}: it was not completely written (or comes from an older version of the "
            "trainer), so it cannot be verified."
        )
    try:
        files = json.loads(manifest.read_text())["files"]
    except (json.JSONDecodeError, KeyError) as err:
        raise CheckpointError(f"{manifest} is corrupt: {err}.") from err
    present = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()} - {MANIFEST}
    extra = sorted(present - set(files))
    if extra:
        raise CheckpointError(
            f"{folder / extra[0]} is not listed in {manifest}: the checkpoint was modified."
        )
    for name, expected in files.items():
        path = folder / name
        if not path.is_file():
            raise CheckpointError(f"checkpoint file {path} is missing.")
        size = path.stat().st_size
        if size != expected["bytes"]:
            raise CheckpointError(
                f"checkpoint file {path} has {size} bytes, its manifest says {expected['bytes']}: it is truncated "
                "or was modified."
            )
        if _sha1(path) != expected["sha1"]:
            raise CheckpointError(f"checkpoint file {path} fails its sha1 check: it is corrupt.")


def _sha1(path: Path) -> str:
    digest = hashlib.sha1()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _csv_outputs(run_dir: Path) -> list[str]:
    """The csv files the trainer writes under ``run_dir`` (relative paths): eval, skills and csv-logger files."""
    names = [name for name in ("eval.csv", "skills.csv") if (run_dir / name).is_file()]
    return names + sorted(p.relative_to(run_dir).as_posix() for p in (run_dir / "logs").rglob("*.csv"))


def _trim_outputs(run_dir: Path, sizes: dict[str, int]) -> None:
    """Cut each csv output back to its size at the checkpoint; remove those created after it."""
    for name in _csv_outputs(run_dir):
        path, size = run_dir / name, sizes.get(name)
        if size is None:
            path.unlink()
            log.info("removed %s: written after the checkpoint", path)
        elif path.stat().st_size > size:
            os.truncate(path, size)
            log.info("cut %s to its %d bytes at the checkpoint", path, size)
        elif path.stat().st_size < size:
            log.warning("%s is shorter than at the checkpoint (%d bytes): rows are missing", path, size)
    for name in sorted(set(sizes) - set(_csv_outputs(run_dir))):
        log.warning("%s is missing (%d bytes at the checkpoint): new rows start a new file", run_dir / name,
                    sizes[name])  # fmt: skip


def _refuse_prior_outputs(run_dir: Path) -> None:
    """Raise :class:`CheckpointError` if ``run_dir`` already holds a run's checkpoint or csv outputs."""
    names = [n for n in ("checkpoint", "checkpoint.tmp", "checkpoint.old") if (run_dir / n).exists()]
    names += _csv_outputs(run_dir)
    if names:
        raise CheckpointError(
            f"run_dir {run_dir} already holds the outputs of a run ({', '.join(names[:4])}): pass resume=true to "
            "continue it, or choose an empty run_dir."
        )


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
    cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else None
    return {
        "torch": torch.get_rng_state(),
        "cuda": cuda,
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    if state["cuda"] is not None:
        torch.cuda.set_rng_state_all(state["cuda"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
