"""The online training loop of the train recipe: collect, store, update, evaluate, checkpoint, resume.

The checkpoint files are :mod:`torchrl_sileo.agents.checkpoints`'s, the other outputs
:mod:`torchrl_sileo.agents.outputs`'s; both modules' public names are importable from here too.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType
from tqdm import tqdm

from torchrl_sileo.agents import checkpoints, outputs
from torchrl_sileo.agents.checkpoints import MANIFEST, CheckpointError, find_checkpoint, has_checkpoint
from torchrl_sileo.agents.outputs import EVAL_COLUMNS
from torchrl_sileo.agents.registry import make_agent, unused_settings
from torchrl_sileo.agents.replay import ReplayStore, make_replay_buffer
from torchrl_sileo.agents.tdmpc2 import tdmpc2_discount
from torchrl_sileo.config import TrainConfig, config_dict, seed_steps, validate
from torchrl_sileo.envs import TaskRandomState, evaluate_returns, make_training_envs, task_dims

__all__ = [
    "EVAL_COLUMNS",
    "MANIFEST",
    "CheckpointError",
    "OnlineTrainer",
    "TaskRandomState",
    "evaluate_returns",
    "find_checkpoint",
    "has_checkpoint",
]

log = logging.getLogger(__name__)


def _describe(machine: dict[str, str]) -> str:
    """One line of :func:`~torchrl_sileo.agents.checkpoints.machine`'s description."""
    return f"{machine['cpu']}, torch {machine['torch']} with {machine['cpu_capability']} kernels"


class OnlineTrainer:
    """TD-MPC2's online loop on torchrl's ``Collector`` and ``ReplayBuffer``.

    Each collector batch holds one agent step of every training env; the replay buffer receives each episode
    when it ends (``buffer_store="episode"``, as the official trainer) or every batch at once (``"step"``), see
    :class:`~torchrl_sileo.agents.replay.ReplayStore`. The agent makes one update per agent step, after a
    pre-training burst of ``seed_steps`` updates at the end of the random seed phase (as the official trainer;
    later if the buffer is still empty then). Evaluation runs ``eval_episodes`` episodes as one batch of envs
    with the deterministic planner and appends a row to ``eval.csv``; ``step`` there counts environment steps
    (agent steps times the action repeat), like the published curves.

    **Checkpoints** (the files: :mod:`~torchrl_sileo.agents.checkpoints`) hold the networks, optimisers, replay
    buffer, counters, random states (torch, numpy, python, and the dm_control task of every training and
    evaluation env) and the byte size of every csv output. One that is due (every ``checkpoint_every`` agent
    steps) is written at the first step where every training env's episode has just ended (DMControl episodes
    have a fixed length), so nothing of an unfinished episode needs restoring: a kill loses at most
    ``checkpoint_every`` agent steps plus one episode. The last one is written at the run's last step.

    **Resume.** ``resume=True`` requires a checkpoint (:class:`CheckpointError` otherwise, naming the directory),
    verifies every file against its manifest, checks that the config is the checkpoint's but for the settings a
    resumed run may change (:data:`~torchrl_sileo.agents.checkpoints.RUN_CONTROL`: how long it runs, where, how it
    reports) and those the agent never reads (a default that changed since is an error that gives the overrides
    continuing the run as it was), and restores everything; before the resumed trainer first writes
    (:meth:`train`, :meth:`evaluate`, :meth:`save`) it cuts ``eval.csv``, ``skills.csv`` and the csv logger's
    files back to their size at the checkpoint (rows written after it are produced again), so a trainer restored
    only to be read (:meth:`from_checkpoint`, as the factoring and transfer recipes do) leaves them as they are. The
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
            state = checkpoints.read_checkpoint(self.run_dir, cfg, ignore=unused_settings(cfg.agent))
        else:
            checkpoints.refuse_prior_outputs(self.run_dir)
            state = None
        checkpoints.seed_everything(cfg.seed)
        a = cfg.agent
        self.discount = a.discount if a.discount is not None else tdmpc2_discount(
            cfg.task.episode_length, a.discount_denom, a.discount_min, a.discount_max)  # fmt: skip
        env_kwargs = {"action_repeat": cfg.task.action_repeat, "episode_length": cfg.task.episode_length,
                      "device": cfg.device}  # fmt: skip
        self.agent = make_agent(cfg, *task_dims(cfg.task.name, **env_kwargs), self.discount)
        self.env, self.eval_env = make_training_envs(
            cfg.task.name, cfg.num_envs, cfg.eval_episodes, seed=cfg.seed, eval_seed=cfg.seed + 10_000,
            primer=self.agent.policy.make_tensordict_primer(), eval_video=cfg.eval_video, **env_kwargs,
        )  # fmt: skip
        self._set_threads()
        self.seed_steps = seed_steps(cfg)
        # The buffer keeps the capacity it was created with (a resumed run may ask for more steps).
        capacity = state["capacity"] if state else min(a.buffer_size, cfg.steps + cfg.num_envs)
        self.buffer = make_replay_buffer(
            capacity, num_envs=cfg.num_envs, horizon=a.horizon, batch_size=a.batch_size, device=cfg.device
        )
        self.replay = ReplayStore(self.buffer, cfg.buffer_store)
        self.step = 0  # agent steps, summed over envs
        self.updates = 0
        self.last_eval = math.nan
        self.eval_step = -1  # agent step of the last evaluation
        self.wall_time = 0.0
        self.capacity = capacity
        self.at_boundary = True  # every training env's episode has just ended (or none has begun)
        self.checkpoint_due = False  # a checkpoint waits for the next episode boundary
        self._saved = None  # (step, updates, eval_step) of the last checkpoint written or loaded
        self._untrimmed = None  # the csv sizes of a loaded checkpoint, until this trainer first writes
        if state:
            self._load(state)
        self.logger = outputs.make_logger(cfg, self.run_dir)

    @classmethod
    def from_checkpoint(cls, run_dir: str | Path, **overrides) -> OnlineTrainer:
        """The trainer of a finished or interrupted run, restored from ``<run_dir>/checkpoint``.

        The run's saved config is used, with ``overrides`` (top-level fields, e.g. ``eval_episodes=10``).

        Raises:
            CheckpointError: if ``run_dir`` holds no checkpoint, or a corrupt one.
        """
        return cls(checkpoints.resume_config(run_dir, **overrides))

    # --- loop -----------------------------------------------------------------------------------------------
    def train(self) -> None:
        """Run until ``cfg.steps`` agent steps, evaluating and checkpointing on the way.

        A resumed run first finishes what the kill interrupted (the pre-training burst and what followed it in
        that step, or an evaluation); a finished run only reports.
        """
        cfg = self.cfg
        self._trim_outputs()
        self._session_start, self._start_step = time.perf_counter(), self.step
        self._wall_before = self.wall_time
        self._timings = {"collect": 0.0, "update": 0.0}
        self._set_threads()
        log.info("machine: %s, %d torch threads", _describe(checkpoints.machine()), torch.get_num_threads())
        self._bar = tqdm(total=cfg.steps, initial=self.step, unit="step", disable=not cfg.progress,
                         dynamic_ncols=True)  # fmt: skip
        # Built first: building it draws random numbers (see _make_collector), before the first evaluation.
        collector = self._make_collector() if self.step < cfg.steps else None
        try:
            if self._learns() and self.updates < self.seed_steps:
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
        outputs.finish_logger(self.logger)

    def _make_collector(self) -> Collector:
        """The collector of the training envs, from the current step on (random actions until ``seed_steps``).

        It calls the policy once when it is built, which draws random numbers (and may plan: a skill policy
        counts its plans). A run builds it at step 0; a resumed run builds it again, so there it must move neither
        the random state nor the policy's own state.
        """
        cfg = self.cfg
        device = torch.device(cfg.device)
        cuda = [device.index or 0] if device.type == "cuda" else []
        policy = self.agent.policy
        own = getattr(policy, "own_state_dict", None)
        state = own() if own is not None and self.step > 0 else None
        with torch.random.fork_rng(devices=cuda, enabled=self.step > 0):
            collector = Collector(
                self.env, policy, frames_per_batch=cfg.num_envs, total_frames=-1, trust_policy=True,
                init_random_frames=max(0, self.seed_steps - self.step), exploration_type=ExplorationType.RANDOM,
            )  # fmt: skip
        if state is not None:
            policy.load_own_state_dict(state)
        return collector

    def _collect_and_learn(self, collector: Collector) -> None:
        cfg = self.cfg
        tic = time.perf_counter()
        for data in collector:
            data = self.replay.add(data)  # as stored, with its episode ids
            self.step += cfg.num_envs
            self.at_boundary = bool(data.get(("next", "done")).all())
            self._after_collect(data)
            self._timings["collect"] += time.perf_counter() - tic
            tic = time.perf_counter()
            metrics = self._update() if self._learns() else None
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

    def _learns(self) -> bool:
        """Whether the agent updates: from ``seed_steps`` on, once the buffer holds something to sample."""
        return self.step >= self.seed_steps and len(self.buffer) > 0

    def _after_collect(self, data: TensorDictBase) -> dict[str, float] | None:
        """The agent's own per-batch work, if it has any (SILEO: rotation updates and pruning)."""
        hook = getattr(self.agent, "after_collect", None)
        if hook is None:
            return None
        pruned = hook(data, self.step, self.buffer)
        if pruned:
            self._log(pruned)
            outputs.save_skill_graph(self.agent.library, self.run_dir, self.step)  # the graph after a pruning
        return pruned

    def _update(self) -> dict[str, float]:
        pretrain = self.updates < self.seed_steps
        n = self.seed_steps - self.updates if pretrain else self.cfg.num_envs
        if pretrain:
            log.info("pre-training on seed data at agent step %d (%d transitions stored): %d updates", self.step,
                     len(self.buffer), n)  # fmt: skip
        for i in range(n):
            out = self.agent.update(self.buffer.sample().to(self.cfg.device))
            self.updates += 1
            if pretrain and (i + 1) % 500 == 0:
                log.info("pre-training: %d / %d updates", i + 1, n)
            # The burst is long on a CPU: a kill in it loses at most checkpoint_every updates, when it begins at
            # an episode boundary (the default seed_steps, 5 episodes, does); else it is not checkpointed.
            every = self.cfg.checkpoint_every
            if pretrain and self.at_boundary and every and self.updates % every == 0:
                self.save()
        return {k: float(v) for k, v in out.items()}

    # --- evaluation -----------------------------------------------------------------------------------------
    @torch.no_grad()
    def evaluate(self) -> float:
        """Run ``eval_episodes`` episodes with the deterministic planner; append the mean return to eval.csv."""
        cfg = self.cfg
        self._trim_outputs()
        env_step = self.step * cfg.task.action_repeat
        returns, rollout = evaluate_returns(self.eval_env, self.agent.policy, cfg.task.episode_length)
        returns = returns.cpu().numpy()
        if cfg.eval_video:
            outputs.save_eval_video(rollout, self.run_dir, env_step, self.logger)
        self.last_eval, self.eval_step = float(returns.mean()), self.step
        row = [env_step, f"{self.last_eval:.2f}", cfg.seed, self.step, f"{returns.std():.2f}",
               f"{self.wall_time:.1f}"]  # fmt: skip
        outputs.append_csv(self.run_dir / "eval.csv", dict(zip(EVAL_COLUMNS, row, strict=True)))
        log.info("eval at %d env steps: return %.1f +- %.1f", env_step, self.last_eval, returns.std())
        self._log({"eval/episode_reward": self.last_eval, "eval/episode_reward_std": float(returns.std())})
        agent_metrics = getattr(self.agent, "metrics", None)
        if agent_metrics is not None:
            metrics = agent_metrics(self.buffer)
            self._log(metrics)
            row = {"step": env_step, "agent_step": self.step, **metrics}
            outputs.append_csv(self.run_dir / "skills.csv", row)
        return self.last_eval

    # --- checkpoints ----------------------------------------------------------------------------------------
    def save(self) -> None:
        """Write ``checkpoint/`` (:func:`~torchrl_sileo.agents.checkpoints.write_checkpoint`)."""
        self._trim_outputs()
        state = {
            "agent": self.agent.state_dict(),
            "step": self.step,
            "capacity": self.capacity,
            "transitions": len(self.buffer),
            "updates": self.updates,
            "episode_offset": self.replay.next_episode,
            "pending": self.replay.pending,  # the running episodes' transitions, held back (None at a boundary)
            "last_eval": self.last_eval,
            "eval_step": self.eval_step,
            "wall_time": self.wall_time,
            "at_boundary": self.at_boundary,
            # a checkpoint at an episode boundary is the one that was due; the last one, mid-episode, is not
            "checkpoint_due": self.checkpoint_due and not self.at_boundary,
            "rng": checkpoints.rng_state(),
            "env": self.env.state_dict(),
            "eval_env": self.eval_env.state_dict(),
            "eval_episodes": self.cfg.eval_episodes,
            "outputs": checkpoints.csv_sizes(self.run_dir),
            "config": config_dict(self.cfg),
            "machine": checkpoints.machine(),
        }
        checkpoints.write_checkpoint(self.run_dir, state, self.buffer)
        self.checkpoint_due = state["checkpoint_due"]
        self._saved = (self.step, self.updates, self.eval_step)

    def _trim_outputs(self) -> None:
        """Cut the csv outputs back to the loaded checkpoint, once, before this trainer first writes (trains,
        evaluates or saves): a trainer restored only to be read leaves the run's files as they are."""
        if self._untrimmed is not None:
            checkpoints.trim_outputs(self.run_dir, self._untrimmed)
            self._untrimmed = None

    def _load(self, state: dict) -> None:
        self.agent.load_state_dict(state["agent"])
        if state["transitions"]:
            self.buffer.loads(self.ckpt_dir / "buffer")
        self.replay.restore(state["episode_offset"], state.get("pending"))  # no "pending" before buffer_store
        self.step, self.updates = state["step"], state["updates"]
        self.last_eval, self.wall_time = state["last_eval"], state["wall_time"]
        self.eval_step = state["eval_step"]
        self.at_boundary, self.checkpoint_due = state["at_boundary"], state["checkpoint_due"]
        self._saved = (self.step, self.updates, self.eval_step)
        checkpoints.set_rng_state(state["rng"])
        here = checkpoints.machine()
        if state.get("machine", here) != here:  # checkpoints written before the machine was recorded: no news
            log.warning(
                "the checkpoint was written on %s and this machine is %s: the run continues, but its results "
                "may differ in the last digits from an uninterrupted run's, and training amplifies that",
                _describe(state["machine"]), _describe(here),
            )  # fmt: skip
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
            self.replay.flush()  # the episodes cut there end there: what was held back of them is stored
        self._untrimmed = state["outputs"]
        log.info("resumed from %s at agent step %d (%d updates)", self.ckpt_dir, self.step, self.updates)

    def _log(self, metrics: dict[str, float]) -> None:
        if self.logger is None:
            return
        for name, value in metrics.items():
            self.logger.log_scalar(name, value, step=self.step * self.cfg.task.action_repeat)
