"""Seconds per TD-MPC2 plan, per update and per training-loop step: ours vs torchrl 0.15's own, in one run.

Both sides build the same networks from the same seed. "torchrl" is ``TdMpc2Planner`` + ``TdMpc2Loss`` +
``TdMpc2OptimizationStepper`` with torchrl's modules as they are (``nn.Mish``), and for the loop its
``TdMpc2Trainer``; "ours" is the recipe's agent (``BatchedTdMpc2Planner``, ``SampledPairTdMpc2Loss``,
``FastMish``) and its ``OnlineTrainer``. Settings are the published ones (512 samples, 6 iterations, batch 256,
horizon 3). Measurements alternate between the two sides; medians of CPU seconds are reported, with the ratio
torchrl / ours (loop: env steps per CPU second).

    python benchmarks/bench_tdmpc2_loop.py                    # walker and dog, 1M and 5M, short
    python benchmarks/bench_tdmpc2_loop.py --reps 5 --loop-steps 40 --envs 1 4
    python benchmarks/bench_tdmpc2_loop.py --tasks walker-walk --sizes 1M --loop-steps 0 --sileo --compile
    python benchmarks/bench_tdmpc2_loop.py --tasks walker-walk --sizes 1M 5M --loop-steps 0 --rotation --reps 5
    python benchmarks/bench_tdmpc2_loop.py --quick     # walker 1M, 64 samples, batch 32, one rep, --sileo

``--sileo`` adds the SILEO agent against our TD-MPC2 agent at the same settings (same networks, 512 samples, 6
iterations, 1 env), from their components: one agent step is a plan plus an update (the update is TD-MPC2's in
both), so env steps per CPU second = action repeat (2) / (plan + update), environment stepping left out (the same
for both). The skill planner plans over 64 primitive skills (a plan per agent step: composites would plan less
often) with the agent's own heads, zero-initialised as built and "informative" (their zero layers re-drawn,
``bench_planner.py``), with the rotations on the observation sphere (``sileo``) and on TD-MPC2's latent
(``sileo-latent``: generators over the shared basis, the plan's one encoding included; the heads read the rotated
latents; ``--subspace r``: the closed form in a shared subspace; ``--learned-sphere``: over a learned sphere of the
latent, ``sileo-latent-learned-sphere``), against our TD-MPC2 planner and torchrl's ``TdMpc2Planner``. ``--rotation`` times one plan of our TD-MPC2 planner with ``ActionRotationDynamics``
(``agent.dynamics=rotation``) and with ``StateRotationDynamics`` (``state_rotation``) against the same planner with
the dynamics MLP, and with a free dynamics
(``z' = z``, a slice: the fastest plan that any dynamics allows, so the ceiling of the ratio). ``--compile`` times ``TdMpc2Agent(compile=True)``: its first plan (the compilation, wall
and CPU seconds of this process; inductor compiles in worker processes) and its plans after that.
"""

from __future__ import annotations

import argparse
import logging
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
from _quick import parse_args  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402

from torchrl_sileo.agents import TdMpc2Agent, make_tdmpc2_modules  # noqa: E402

SIZES = {
    "1M": {"latent_dim": 128, "mlp_dim": 384, "num_q": 2},
    "5M": {"latent_dim": 512, "mlp_dim": 512, "num_q": 5},
}
TASKS = {"walker-walk": (24, 6), "dog-run": (223, 38)}
# The published search and batch; --samples and --batch-size (the quick mode) set them for the whole run.
SEARCH = {"num_samples": 512, "num_elites": 64, "num_pi_trajs": 24, "batch_size": 256}
log = logging.getLogger("bench")


def _agent(
    task: str, size: str, optimized: bool, compile: bool = False, dynamics: str = "mlp"
) -> TdMpc2Agent:
    obs_dim, act_dim = TASKS[task]
    torch.manual_seed(0)
    modules = make_tdmpc2_modules(
        observation_dim=obs_dim, action_dim=act_dim, fast_mish=optimized, dynamics=dynamics, **SIZES[size]
    )
    search = {k: v for k, v in SEARCH.items() if k != "batch_size"}
    return TdMpc2Agent(*modules, optimized=optimized, compile=compile, **search)


def _plan_input(task: str, envs: int) -> TensorDict:
    obs_dim, act_dim = TASKS[task]
    return TensorDict(
        {"observation": torch.randn(envs, obs_dim), "is_init": torch.zeros(envs, 1, dtype=torch.bool),
         "_tdmpc2_prev_mean": torch.zeros(envs, 3, act_dim)},
        batch_size=[envs],
    )  # fmt: skip


def _update_batch(task: str) -> TensorDict:
    obs_dim, act_dim = TASKS[task]
    n = SEARCH["batch_size"]
    return TensorDict(
        {"observation": torch.randn(n, 3, obs_dim), "action": torch.rand(n, 3, act_dim) * 2 - 1,
         "next": {"observation": torch.randn(n, 3, obs_dim), "reward": torch.rand(n, 3, 1),
                  "terminated": torch.zeros(n, 3, 1, dtype=torch.bool)}},
        batch_size=[n, 3],
    )  # fmt: skip


def _timed(fn) -> float:
    """CPU seconds of this process: on a shared machine, unlike wall time, they do not count the time others
    hold the cores (use --threads 1, so that CPU time is compute time)."""
    start = time.process_time()
    fn()
    return time.process_time() - start


def bench_components(task: str, size: str, envs: int, reps: int) -> dict[str, float]:
    """Median seconds per plan (``envs`` envs) and per update for torchrl and ours."""
    agents = {"torchrl": _agent(task, size, False), "ours": _agent(task, size, True)}
    td, batch = _plan_input(task, envs), _update_batch(task)
    times: dict[str, list[float]] = {f"{k}_{side}": [] for k in ("plan", "update") for side in agents}
    with set_exploration_type(ExplorationType.RANDOM):
        for rep in range(reps + 1):  # the first round warms up
            for side, agent in agents.items():
                plan = _timed(lambda agent=agent: agent.planner(td.clone()))
                update = _timed(lambda agent=agent: agent.update(batch))
                if rep:
                    times[f"plan_{side}"].append(plan)
                    times[f"update_{side}"].append(update)
    return {k: statistics.median(v) for k, v in times.items()}


def bench_sileo(
    task: str, size: str, reps: int, subspace: tuple[int, ...] = (), learned_sphere: bool = False
) -> list[dict[str, float]]:
    """CPU seconds per plan of the SILEO agent's skill planner (rotations on the observation sphere, then on
    TD-MPC2's latent: one encoding per plan included; then in shared subspaces of the sizes ``subspace`` of the
    latent; with ``learned_sphere``, over a learned sphere of the latent), of our TD-MPC2 planner and of torchrl's
    ``TdMpc2Planner``, and per update."""
    from bench_planner import _informative

    from torchrl_sileo.agents.sileo import SileoAgent
    from torchrl_sileo.skills import PruningConfig

    obs_dim, act_dim = TASKS[task]
    latent_dim = SIZES[size]["latent_dim"]
    torchrl_planner = _agent(task, size, False).planner
    rows = []
    # (the row's name, agent.dynamics_space, agent.skills.latent_learner, agent.skills.subspace_dim)
    agents = [("observation", "observation", "generators", None), ("latent", "latent", "generators", None),
              *((f"latent-subspace{r}", "latent", "wahba", r) for r in subspace),
              *([("latent-learned-sphere", "latent", "learned_sphere", None)] if learned_sphere else [])]  # fmt: skip
    for name, space, learner, r in agents:
        for heads in ("zero", "informative"):
            tdmpc2 = _agent(task, size, True)
            agent = SileoAgent(tdmpc2, obs_dim, act_dim, pretrain_steps=1, max_skills=64,
                               pruning=PruningConfig(num_primitives=16), dynamics_space=space,
                               latent_dim=latent_dim, latent_learner=learner, subspace_dim=r)  # fmt: skip
            g = torch.Generator().manual_seed(0)
            for action in torch.rand(64, act_dim, generator=g) * 2 - 1:
                agent.library.add_primitive(action, step=0)
            if space == "observation":
                agent.dynamics.fit_normalization(torch.randn(1024, obs_dim, generator=g))
                for k in range(64):
                    skew = torch.randn(obs_dim + 1, obs_dim + 1, generator=g)
                    agent.dynamics.set_rotation(k, torch.linalg.matrix_exp(0.05 * (skew - skew.T)))
            elif learner == "learned_sphere":  # random networks and small rotations: the cost is the same
                with torch.no_grad():
                    agent.dynamics.primitives.generators.normal_(0, 0.05, generator=g)
                agent.dynamics.primitives.mark_learned(list(range(64)))
            elif learner == "wahba":  # small rotations of one random subspace
                primitives = agent.dynamics.primitives
                primitives.fit_basis(torch.randn(4 * r, latent_dim, generator=g))
                for k in range(64):
                    skew = torch.randn(r, r, generator=g)
                    agent.dynamics.set_rotation(
                        k, primitives.lift(torch.linalg.matrix_exp(0.05 * (skew - skew.T)))
                    )
            else:  # generators over the shared basis, as the agent learns them
                with torch.no_grad():
                    agent.dynamics.primitives.coefficients.normal_(0, 0.5, generator=g)
                agent.dynamics.primitives.mark_learned(list(range(64)))
            if heads == "informative":
                _informative(tdmpc2.loss.world_model.reward_head, tdmpc2.loss.q_ensemble, generator=g)
            encoder = agent.policy.encoder  # TD-MPC2's encoder with the latent dynamics, else None

            def skill_plan(td: TensorDict, agent=agent, encoder=encoder) -> TensorDict:
                if encoder is not None:
                    with torch.no_grad():
                        encoder(td)
                return agent.skill_planner(td)

            td, batch = _plan_input(task, 1), _update_batch(task)
            times: dict[str, list[float]] = {"sileo": [], "tdmpc2": [], "torchrl": [], "update": []}
            with set_exploration_type(ExplorationType.RANDOM):
                for rep in range(reps + 1):
                    plans = {"sileo": lambda: skill_plan(td.clone()), "tdmpc2": lambda: tdmpc2.planner(td.clone()),  # noqa: B023 (called inside the loop)
                             "torchrl": lambda: torchrl_planner(td.clone()),  # noqa: B023 (called inside the loop)
                             "update": lambda: tdmpc2.update(batch)}  # fmt: skip  # noqa: B023 (called inside the loop)
                    for key, fn in plans.items():
                        elapsed = _timed(fn)
                        if rep:
                            times[key].append(elapsed)
            row: dict = {k: statistics.median(v) for k, v in times.items()}
            row["heads"], row["space"] = heads, name
            rows.append(row)
    return rows


class FreeDynamics(torch.nn.Module):
    """``z' = z``: the planner's ``(latent, action)`` input cut back to its latent, a dynamics that costs a slice.
    A plan with it is the fastest that any dynamics can make TD-MPC2's search (the ceiling of the speed goal)."""

    def __init__(self, latent_dim: int) -> None:
        super().__init__()
        self.latent_dim = latent_dim

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        return inputs[..., : self.latent_dim]


def bench_rotation(task: str, size: str, reps: int) -> dict[str, float]:
    """CPU seconds per plan of our TD-MPC2 planner with its dynamics MLP, with ``ActionRotationDynamics``
    (``agent.dynamics=rotation``), with ``StateRotationDynamics`` (``state_rotation``) and with
    :class:`FreeDynamics` (the ceiling), the same heads otherwise, alternating."""
    agents = {side: _agent(task, size, True, dynamics=side) for side in ("mlp", "rotation", "state_rotation")}
    agents["free"] = _agent(task, size, True)
    agents["free"].planner.world_model.dynamics.module = FreeDynamics(SIZES[size]["latent_dim"])
    td = _plan_input(task, 1)
    times: dict[str, list[float]] = {side: [] for side in agents}
    with set_exploration_type(ExplorationType.RANDOM):
        for rep in range(reps + 1):
            for side, agent in agents.items():
                elapsed = _timed(lambda agent=agent: agent.planner(td.clone()))
                if rep:
                    times[side].append(elapsed)
    return {k: statistics.median(v) for k, v in times.items()}


def bench_compile(task: str, size: str, reps: int) -> dict[str, float]:
    """The first plan of a compiled agent (wall and CPU s), then median CPU s per plan, eager and compiled."""
    eager, compiled = _agent(task, size, True), _agent(task, size, True, compile=True)
    td = _plan_input(task, 1)
    with set_exploration_type(ExplorationType.RANDOM):
        wall = time.perf_counter()
        first_cpu = _timed(lambda: compiled.planner(td.clone()))
        first_wall = time.perf_counter() - wall
        compiled.planner(td.clone())
        times: dict[str, list[float]] = {"eager": [], "compiled": []}
        for _ in range(reps):
            times["eager"].append(_timed(lambda: eager.planner(td.clone())))
            times["compiled"].append(_timed(lambda: compiled.planner(td.clone())))
    return {"first_wall": first_wall, "first_cpu": first_cpu,
            **{k: statistics.median(v) for k, v in times.items()}}  # fmt: skip


def _torchrl_trainer(task: str, size: str, seed_steps: int, steps: int):
    """torchrl's own TdMpc2Trainer on the same env, networks and settings."""
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer, SliceSampler
    from torchrl.trainers.algorithms.tdmpc2 import TdMpc2Trainer

    from torchrl_sileo.envs import make_dmc_env

    agent = _agent(task, size, False)
    env = make_dmc_env(task)
    env.append_transform(agent.planner.make_tensordict_primer())
    env.set_seed(0)
    collector = Collector(env, agent.planner, frames_per_batch=1, total_frames=seed_steps + steps,
                          init_random_frames=seed_steps)  # fmt: skip
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(seed_steps + steps + 1),
        sampler=SliceSampler(
            slice_len=3, traj_key=("collector", "traj_ids"), strict_length=True, output_layout="batch_time"
        ),  # fmt: skip
    )
    return TdMpc2Trainer(
        collector=collector, total_frames=seed_steps + steps, loss_module=agent.loss, planner=agent.planner,
        optimization_stepper=agent.stepper, replay_buffer=buffer, batch_size=SEARCH["batch_size"], frame_skip=1,
        seed_pretrain_steps=seed_steps, progress_bar=False, clip_norm=20.0, save_trainer_interval=10**9,
        log_interval=10**9,
    )  # fmt: skip


def _our_trainer(task: str, size: str, seed_steps: int, steps: int, envs: int, run_dir: str):
    from torchrl_sileo.agents.trainer import OnlineTrainer
    from torchrl_sileo.config import AgentConfig, LoggerConfig, ModelConfig, TaskConfig, TrainConfig

    # buffer_store="step", as torchrl's trainer: a run this short ends no 500-step episode, so a buffer that
    # receives whole episodes would stay empty and the loop would make no update
    cfg = TrainConfig(
        task=TaskConfig(name=task), agent=AgentConfig(**SEARCH), model=ModelConfig(size=size, **SIZES[size]),
        logger=LoggerConfig(backend="none"), steps=seed_steps + steps, seed_steps=seed_steps, num_envs=envs,
        buffer_store="step", eval_every=0, checkpoint_every=0, run_dir=run_dir, progress=False, seed=0,
    )  # fmt: skip
    return OnlineTrainer(cfg)


def bench_loop(task: str, size: str, seed_steps: int, steps: int, envs: int) -> dict[str, float]:
    """Env steps per second of the whole loop (seed phase, pre-training burst, then plan + update per step)."""
    with tempfile.TemporaryDirectory() as run_dir:
        theirs = _torchrl_trainer(task, size, seed_steps, steps)
        ours = _our_trainer(task, size, seed_steps, steps, envs, run_dir)
        t_theirs = _timed(theirs.train)
        t_ours = _timed(ours.train)
    frames = 2 * (seed_steps + steps)  # env steps (action repeat 2)
    return {"loop_torchrl": frames / t_theirs, "loop_ours": frames / t_ours}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--sizes", nargs="+", default=list(SIZES))
    parser.add_argument("--envs", nargs="+", type=int, default=[1], help="envs planned per call")
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument(
        "--loop-steps", type=int, default=20, help="agent steps after the seed phase (0: skip)"
    )
    parser.add_argument("--loop-seed-steps", type=int, default=10)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--sileo", action="store_true", help="the SILEO agent's step against TD-MPC2's")
    parser.add_argument(
        "--subspace",
        nargs="*",
        type=int,
        default=[16],
        help="with --sileo: also the latent rotations in a shared subspace of these sizes",
    )
    parser.add_argument("--learned-sphere", action="store_true",
                        help="with --sileo: also the rotations over a learned sphere of the latent")  # fmt: skip
    parser.add_argument("--compile", action="store_true", help="time TdMpc2Agent(compile=True)")
    parser.add_argument(
        "--rotation", action="store_true", help="a plan with rotation dynamics against the dynamics MLP"
    )
    parser.add_argument("--samples", type=int, default=512, help="planner samples (elites 1/8, policy 3/64)")
    parser.add_argument("--batch-size", type=int, default=256, help="update batch")
    quick = {"tasks": ["walker-walk"], "sizes": ["1M"], "reps": 1, "loop_steps": 2, "loop_seed_steps": 4,
             "sileo": True, "learned_sphere": True, "rotation": True, "samples": 64, "batch_size": 32,
             "threads": 1}  # fmt: skip
    args = parse_args(parser, quick)
    SEARCH.update(num_samples=args.samples, num_elites=args.samples // 8, num_pi_trajs=3 * args.samples // 64,
                  batch_size=args.batch_size)  # fmt: skip
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    torch.set_num_threads(args.threads)
    log.info("torch %s, %d threads", torch.__version__, torch.get_num_threads())
    log.info(
        "%-12s %-3s %4s | %20s | %20s", "task", "sz", "envs", "plan s torchrl/ours", "update s torchrl/ours"
    )
    for task in args.tasks:
        for size in args.sizes:
            for envs in args.envs:
                r = bench_components(task, size, envs, args.reps)
                log.info("%-12s %-3s %4d | %6.3f %6.3f %5.2fx | %6.3f %6.3f %5.2fx", task, size, envs,
                         r["plan_torchrl"], r["plan_ours"], r["plan_torchrl"] / r["plan_ours"],
                         r["update_torchrl"], r["update_ours"], r["update_torchrl"] / r["update_ours"])  # fmt: skip
    if args.sileo:
        for task in args.tasks:
            for size in args.sizes:
                for r in bench_sileo(task, size, args.reps, tuple(args.subspace), args.learned_sphere):
                    sileo, tdmpc2 = 2 / (r["sileo"] + r["update"]), 2 / (r["tdmpc2"] + r["update"])
                    name = "sileo" if r["space"] == "observation" else f"sileo-{r['space']}"
                    log.info("%s %s %s heads %-11s: plan s SILEO %.3f TD-MPC2 %.3f (%.2fx), torchrl TdMpc2Planner "
                             "%.3f (%.2fx), update %.3f; env steps/CPU-s SILEO %.2f TD-MPC2 %.2f: %.2fx", name, task,
                             size, r["heads"], r["sileo"], r["tdmpc2"], r["tdmpc2"] / r["sileo"], r["torchrl"],
                             r["torchrl"] / r["sileo"], r["update"], sileo, tdmpc2, sileo / tdmpc2)  # fmt: skip
    if args.rotation:
        for task in args.tasks:
            for size in args.sizes:
                r = bench_rotation(task, size, args.reps)
                log.info("rotation dynamics %s %s: plan CPU s MLP %.3f rotation %.3f: %.2fx; state rotation %.3f: "
                         "%.2fx; free dynamics (z' = z, the ceiling of any dynamics) %.3f: %.2fx", task, size,
                         r["mlp"], r["rotation"], r["mlp"] / r["rotation"], r["state_rotation"],
                         r["mlp"] / r["state_rotation"], r["free"], r["mlp"] / r["free"])  # fmt: skip
    if args.compile:
        for task in args.tasks:
            for size in args.sizes:
                r = bench_compile(task, size, args.reps)
                log.info("compile %s %s: first plan %.1f s wall (%.1f CPU s of this process), then plan CPU s "
                         "eager %.3f compiled %.3f: %.2fx", task, size, r["first_wall"], r["first_cpu"],
                         r["eager"], r["compiled"], r["eager"] / r["compiled"])  # fmt: skip
    if args.loop_steps:
        for size in args.sizes:
            r = bench_loop("walker-walk", size, args.loop_seed_steps, args.loop_steps, 1)
            log.info("loop walker-walk %s, 1 env, %d+%d agent steps: env steps/CPU-s torchrl %.2f, ours %.2f: %.2fx",
                     size, args.loop_seed_steps, args.loop_steps, r["loop_torchrl"], r["loop_ours"],
                     r["loop_ours"] / r["loop_torchrl"])  # fmt: skip


if __name__ == "__main__":
    main()
