"""Does SILEO's skill planner use its model? The planner against uniformly random usable skills on walker-walk.

For each seed, a SILEO agent is trained at the CPU-small budget of ``configs/transfer.yaml``'s walker runs (3000
agent steps, the first pruning at 1500, pruning every 500, at most 64 skills; the command is in
:func:`train_command`), then evaluated on the same ``EPISODES`` episodes (the same env seeds, the trainer's
evaluation seeds ``seed + 10_000``, deterministic exploration, ``torch.manual_seed(seed)`` before each policy) by:

a. ``planner``: the agent's own policy (``DiscreteMPPIPlanner``, 64 samples x 2 iterations, 8 elites, horizon 3);
b. ``planner 256x4``: a copy of that planner with 256 samples x 4 iterations (32 elites: the same share), on the
   first ``--big-episodes`` of the same episodes (it costs about 8 planner calls per decision on a CPU);
c. ``planner, Q terminal``: a copy of the agent's planner with ``terminal="skill"``: the last skill of a sequence
   scored by its action value from the state before it (``agent.skill_action_value``, TD-MPC2's ``Q`` at its last
   primitive step) instead of its reward plus the value after it;
d. ``uniform skills``: ``agent.uniform_skill_policy()``, a usable skill drawn uniformly at each decision;
e. ``random actions``: uniformly random continuous actions.

Reported: mean return +- std per seed and pooled, the paired per-episode comparison (wins of the planner over
uniform skills, mean difference, two-sided sign test) and, at every skill decision of a, b and c, whether the
chosen skill follows the model: the fraction of decisions whose skill is the one with the best predicted
immediate reward (``SkillReward`` at the real observation: TD-MPC2's reward head, a composite scored along its
predicted steps), and the chosen skill's mean rank among the usable skills (1 = best; chance = (K+1)/2).

Diagnostics (the agent's planner, policy a), to explain the comparison:

* the immediate reward's spread across the usable skills at the decision states (std and max - min) against
  the reward head's error on the real transitions of the same episodes (``|R(enc(x_t), a_t) - r_t|``);
* the value term's share of the score: at every 5th planner call, 256 sequences of 3 usable skills drawn uniformly are
  scored as the planner does, ``sum discount^c_h r_h`` (reward part) + ``discount^c_H V(x_H)`` (value part);
  the std of each part across the sequences;
* the rotation model's k-step error in the agent's own states (the evaluation episodes, never observed by the
  rotations), ``imagination.prediction_error`` with the executed primitives, against no change, and what that
  error does to the value the planner reads: ``|V(x_hat_{t+k}) - V(x_{t+k})|`` against the value part's spread.

``--dynamics-space latent`` runs the same study with the skill rotations on TD-MPC2's encoder latent
(``agent.dynamics_space=latent`` and ``agent.skills.subspace_dim=null``, whole-sphere rotations, added to the train
overrides; the policies encode the observation once per plan and the heads read the latents): its runs,
artefacts and report are kept apart from the observation-space study's (``walker-walk-latent-seed<N>``,
``benchmarks/planner_study/latent/seed<N>/``, ``benchmarks/skill_planner_latent.md``). ``--subspace-dim 16`` adds
the agent's default subspace instead, under ``latent-subspace16``; ``--learned-sphere`` trains the agents with
``agent.skills.latent_learner=learned_sphere`` (rotations over a sphere learned from the latent), under
``latent-learned-sphere``. ``--terminal`` sets
``agent.skills.terminal`` of the training (default: the agent's, ``state`` in the observation space and ``skill``
on the latent; every study pins it in its overrides), and a study whose agents score the last skill by its action
value is named with ``-terminal-skill`` (``latent-subspace16-terminal-skill``, the latent defaults; the
state-terminal latent study needs ``--terminal state``). Each latent report sets its returns beside the
committed observation-space ones, episode by episode (the same env seeds). The diagnostics read the planner's
state (the latent there), encode the real observations with TD-MPC2's current encoder and measure the k-step
error in latent units.

Runs live in ``benchmarks/.cache/planner_study/walker-walk-seed<N>`` (gitignored): a run is started when its
folder holds no checkpoint, resumed when it holds one short of the budget, and reused once it reached the budget;
their ``eval.csv`` and ``skills.csv`` are copied to ``benchmarks/planner_study/seed<N>/`` with the per-episode
returns (``returns.csv``). ``--quick`` trains a run of seconds (``budget=tiny``'s networks, 64 agent steps on
12-step episodes, pruning from step 32) in a fresh temporary folder and evaluates seed 1 on 2 episodes (1 for the
256x4 planner): the same code, and nothing of the repository is read or written. Usage::

    PYTHONPATH=$PWD MUJOCO_GL=egl WANDB_MODE=offline python benchmarks/bench_skill_planner.py
    python benchmarks/bench_skill_planner.py --seeds 7      # one seed, trained here first
    python benchmarks/bench_skill_planner.py --quick        # smoke run, seconds (the tests run it)
    python benchmarks/bench_skill_planner.py --dynamics-space latent --big-episodes 0   # rotations on the latent
    # the committed returns of the latent defaults' study beside the observation-space study's, nothing run:
    python benchmarks/bench_skill_planner.py --dynamics-space latent --subspace-dim 16 --seeds 1 2 3 4 5 6 --compare-committed
"""

from __future__ import annotations

import argparse
import csv
import datetime
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("WANDB_MODE", "offline")

import torch  # noqa: E402
from _machine import machine  # noqa: E402
from _quick import parse_args, quick_dir  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.envs.utils import RandomPolicy  # noqa: E402

from torchrl_sileo.agents.checkpoints import has_checkpoint  # noqa: E402
from torchrl_sileo.agents.sileo import default_terminal  # noqa: E402
from torchrl_sileo.agents.skill_policy import SkillPolicy  # noqa: E402
from torchrl_sileo.agents.trainer import OnlineTrainer, evaluate_returns  # noqa: E402
from torchrl_sileo.envs import make_batched_env  # noqa: E402
from torchrl_sileo.imagination import imagine_step, prediction_error  # noqa: E402
from torchrl_sileo.planners import TERMINALS, DiscreteMPPIPlanner  # noqa: E402
from torchrl_sileo.planners.inputs import _imagining  # noqa: E402

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
CACHE = HERE / ".cache" / "planner_study"
OUT = HERE / "planner_study"
TASK = "walker-walk"
SEEDS = (1, 2, 3)
EPISODES = 10
BIG_SEARCH = {"num_samples": 256, "iterations": 4, "num_elites": 32}
DECOMPOSITION_SAMPLES = 256
DECOMPOSE_EVERY = 5  # the decomposition runs at every 5th planner call (it costs about a planner call)
# configs/transfer.yaml's train list (the CPU-small walker runs), with budget=demo under it as the brief's example
TRAIN_OVERRIDES = [
    "agent=sileo", "model=1M", "budget=demo", "logger=csv", "progress=false", "steps=3000", "seed_steps=500",
    "eval_every=1500", "eval_at_start=false", "eval_episodes=2", "checkpoint_every=1000", "num_threads=1",
    "task.episode_length=250", "agent.num_samples=64", "agent.num_elites=8", "agent.num_pi_trajs=4",
    "agent.iterations=2", "agent.batch_size=32", "agent.skills.pretrain_steps=1500", "agent.skills.prune_every=500",
    "agent.skills.prune_buffer_size=3000", "agent.skills.max_skills=64",
]  # fmt: skip
STEPS = 3000
POLICIES = ("planner", "planner 256x4", "planner, Q terminal", "uniform skills", "random actions")
SPACES = ("observation", "latent")  # agent.dynamics_space of the study's agents


def study_name(
    space: str, subspace_dim: int | None = None, terminal: str = "state", learned_sphere: bool = False
) -> str:
    """The name of a study's runs, artefacts and report: its ``space``, ``-subspace<r>`` for the latent agent
    whose skills share a subspace of size r (``agent.skills.subspace_dim``; plain ``"latent"`` is the latent agent
    with whole-sphere rotations, ``agent.skills.subspace_dim=null``), ``-learned-sphere`` for the latent agent
    whose rotations act on a sphere learned from the latent (``agent.skills.latent_learner=learned_sphere``), and
    ``-terminal-skill`` for agents trained with ``agent.skills.terminal=skill``."""
    if space not in SPACES:
        raise ValueError(f"space must be one of {SPACES}, got {space!r}.")
    if (subspace_dim is not None or learned_sphere) and space != "latent":
        raise ValueError(f"subspace_dim and learned_sphere need space='latent', got {space!r}.")
    if subspace_dim is not None and learned_sphere:
        raise ValueError("learned_sphere rotations share no subspace: leave subspace_dim out.")
    if terminal not in TERMINALS:
        raise ValueError(f"terminal must be one of {TERMINALS}, got {terminal!r}.")
    name = space if subspace_dim is None else f"{space}-subspace{subspace_dim}"
    name = f"{name}-learned-sphere" if learned_sphere else name
    return name if terminal == "state" else f"{name}-terminal-{terminal}"


def _parse(study: str) -> tuple[str, int | None, str, bool]:
    """``(space, subspace_dim, terminal, learned_sphere)`` of a study name (the inverse of :func:`study_name`)."""
    study, _, terminal = study.partition("-terminal-")
    study, learned, _ = study.partition("-learned-sphere")
    space, _, subspace = study.partition("-subspace")
    return space, int(subspace) if subspace else None, terminal or "state", bool(learned)


def study_overrides(study: str) -> list[str]:
    """The train overrides of a study (see :func:`study_name`) beyond the common budget."""
    space, subspace, terminal, learned_sphere = _parse(study)
    overrides = [] if space == "observation" else [f"agent.dynamics_space={space}"]
    # pinned, not left to the agent's default: a study's name says what its agents are
    if learned_sphere:
        overrides.append("agent.skills.latent_learner=learned_sphere")
    elif space == "latent":
        overrides.append(f"agent.skills.subspace_dim={subspace if subspace else 'null'}")
    overrides.append(f"agent.skills.terminal={terminal}")  # pinned as well (its default depends on the space)
    return overrides


# --quick: budget=tiny's networks (in place of budget=demo), a run of seconds that still prunes (at 32, every 16)
# and fits usable rotations (4 transitions suffice)
QUICK_STEPS = 64
QUICK_OVERRIDES = [
    f"steps={QUICK_STEPS}", "seed_steps=16", "task.episode_length=12", "eval_every=64", "agent.num_samples=16",
    "agent.num_elites=4", "agent.num_pi_trajs=2", "agent.iterations=1", "agent.batch_size=8",
    "agent.skills.pretrain_steps=32", "agent.skills.prune_every=16", "agent.skills.prune_buffer_size=64",
    "agent.skills.max_skills=16", "agent.skills.max_length=3", "agent.skills.num_primitives=4",
    "agent.skills.min_transitions=4",
]  # fmt: skip


def run_dir(seed: int, quick: bool = False, task: str = TASK, space: str = "observation") -> Path:
    """The run's folder: under ``benchmarks/.cache/planner_study``, or a fresh temporary folder with ``quick``;
    ``<task>-seed<N>`` for the observation-space agent, ``<task>-<study>-seed<N>`` for the others
    (:func:`study_name`)."""
    name = f"{task}-seed{seed}" if space == "observation" else f"{task}-{space}-seed{seed}"
    return (quick_dir() if quick else CACHE) / name


def train_command(seed: int, quick: bool = False, task: str = TASK, space: str = "observation") -> list[str]:
    """The train recipe's command line of a run (also the agent regime of ``bench_model_quality.py``): it resumes
    the run when its folder holds a checkpoint, and starts it otherwise (the trainer refuses ``resume=true``
    without one). ``space`` is a study (:func:`study_name`): ``"latent"`` adds ``agent.dynamics_space=latent``
    and ``agent.skills.subspace_dim=null`` (whole-sphere rotations), ``"latent-subspace16"`` the same with
    ``agent.skills.subspace_dim=16``."""
    study_name(*_parse(space))  # a clear error for an unknown study
    d = run_dir(seed, quick, task, space)
    overrides = (
        [o.replace("budget=demo", "budget=tiny") for o in TRAIN_OVERRIDES] if quick else TRAIN_OVERRIDES
    )
    overrides = [*overrides, *study_overrides(space)]
    return ["recipes/train.py", f"task={task}", *overrides, *(QUICK_OVERRIDES if quick else []), f"seed={seed}",
            f"resume={str(has_checkpoint(d)).lower()}", f"run_dir={d}", f"hydra.run.dir={d}"]  # fmt: skip


def ensure_run(seed: int, quick: bool, task: str = TASK, space: str = "observation") -> Path:
    """The trained run of ``seed``: reused when its checkpoint reached the budget, else started or resumed."""
    command = train_command(seed, quick, task, space)
    d = Path(command[-2].split("=", 1)[1])
    state = d / "checkpoint" / "state.pt"
    steps = QUICK_STEPS if quick else STEPS
    if state.exists() and torch.load(state, weights_only=False, mmap=True)["step"] >= steps:
        return d
    print("running python", " ".join(command), flush=True)
    subprocess.run([sys.executable, *command], check=True, cwd=ROOT)
    return d


# ------------------------------------------------------------------------------------------- policies
def planner_policy(agent, terminal: str | None = None, **search) -> SkillPolicy:
    """The agent's policy with a copy of its skill planner: ``terminal`` (``"state"``: the value after the last
    skill, ``agent.skill_value``; ``"skill"``: the last skill's action value, ``agent.skill_action_value``;
    ``None``: the agent's own) and the ``search`` settings (``num_samples``, ``iterations``, ``num_elites``)
    changed."""
    p = agent.skill_planner
    terminal = p.terminal if terminal is None else terminal
    value = agent.skill_action_value if terminal == "skill" else agent.skill_value
    settings = {
        "num_samples": p.num_samples,
        "iterations": p.iterations,
        "num_elites": p.num_elites,
        **search,
    }
    planner = DiscreteMPPIPlanner(
        p.dynamics, p.reward_module, value, horizon=p.horizon, discount=p.discount, temperature=p.temperature,
        uniform_weight=p.uniform_weight, terminal=terminal, **settings,
    )  # fmt: skip
    policy = SkillPolicy(
        agent.tdmpc2.planner,
        planner,
        agent.library,
        continuous_envs=agent.policy.continuous_envs,
        encoder=agent.policy.encoder,
    )
    policy.load_own_state_dict(agent.policy.own_state_dict())
    return policy


class DecisionRecorder:
    """A forward hook on a skill planner: at each decision, the chosen skill's rank by predicted immediate reward
    among the usable skills; optionally the score's decomposition over uniformly drawn sequences."""

    def __init__(self, agent, decompose: bool, seed: int) -> None:
        self.agent = agent
        self.decompose = decompose
        self.generator = torch.Generator().manual_seed(
            seed
        )  # private: the policies' random streams are untouched
        self.rows: dict[str, list[torch.Tensor]] = {}
        self.calls = 0

    def _add(self, **values: torch.Tensor) -> None:
        for key, value in values.items():
            self.rows.setdefault(key, []).append(value.detach().reshape(-1).double())

    def result(self) -> dict[str, torch.Tensor]:
        return {key: torch.cat(values) for key, values in self.rows.items()}

    @torch.no_grad()
    def __call__(self, module, args, output) -> None:
        agent, td = self.agent, output
        dynamics = agent.dynamics
        # the planner's state: the observation, or the latent the policy's encoder wrote (dynamics_space=latent)
        observation, chosen = td.get(dynamics.tensor_keys.observation), td.get("skill").reshape(-1)
        batch, d = observation.shape
        skills = dynamics.usable_mask.nonzero().squeeze(-1)
        count = skills.numel()
        with _planning_mode(agent.skill_planner):
            state = observation[:, None].expand(batch, count, d).reshape(-1, d)
            _, reward, _ = imagine_step(dynamics, agent.skill_reward, state, skills.repeat(batch))
            reward = reward.reshape(batch, count)
            column = (skills[None] == chosen[:, None]).float().argmax(-1)
            mine = reward.gather(1, column[:, None])
            better = (reward > mine).sum(-1).double()
            ties = (reward == mine).sum(-1).double() - 1
            self._add(
                rank=1 + better + ties / 2, best=(better == 0).double(), usable=torch.full((batch,), count),
                spread_std=reward.std(-1) if count > 1 else torch.zeros(batch), spread_range=reward.amax(-1) - reward.amin(-1),
                primitive=agent.library.length[chosen] == 1,
            )  # fmt: skip
            if self.decompose and self.calls % DECOMPOSE_EVERY == 0:
                self._decompose(observation, skills)
        self.calls += 1

    def _decompose(self, observation: torch.Tensor, skills: torch.Tensor) -> None:
        agent, planner = self.agent, self.agent.skill_planner
        batch, d = observation.shape
        n, horizon = DECOMPOSITION_SAMPLES, planner.horizon
        pick = torch.randint(skills.numel(), (batch, n, horizon), generator=self.generator)
        sequences = skills[pick]
        durations = agent.dynamics.duration.to(observation.dtype)[sequences].reshape(batch * n, horizon)
        state = observation[:, None].expand(batch, n, d).reshape(-1, d)
        elapsed = observation.new_zeros(batch * n)
        reward_part = observation.new_zeros(batch * n)
        for h in range(horizon):
            state, reward, _ = imagine_step(
                agent.dynamics, agent.skill_reward, state, sequences[:, :, h].reshape(-1)
            )
            reward_part += planner.discount**elapsed * reward
            elapsed += durations[:, h]
        value = value_of(agent, state)
        value_part = (planner.discount**elapsed * value).reshape(batch, n)
        reward_part = reward_part.reshape(batch, n)
        total = reward_part + value_part
        self._add(reward_part_std=reward_part.std(-1), value_part_std=value_part.std(-1), score_std=total.std(-1),
                  reward_part_mean=reward_part.mean(-1), value_part_mean=value_part.mean(-1))  # fmt: skip


def value_of(agent, state: torch.Tensor) -> torch.Tensor:
    """The planner's terminal value (``agent.skill_value``) at states ``(..., d)`` of the dynamics: observations,
    or TD-MPC2's latents with ``dynamics_space="latent"``."""
    flat = state.reshape(-1, state.shape[-1])
    key = agent.dynamics.tensor_keys.observation
    out = agent.skill_value(TensorDict({key: flat}, [flat.shape[0]])).get("state_value")
    return out.reshape(state.shape[:-1])


def _planning_mode(planner: DiscreteMPPIPlanner):
    """The modes the planner puts its modules in while it searches (eval, input checks off)."""
    return _imagining(planner.dynamics, planner.reward_module, planner.value_module)


@torch.no_grad()
def rollout_diagnostics(agent, rollout) -> dict[str, float]:
    """Reward head error, the rotation model's k-step error and the value error it induces, on ``rollout``."""
    wm = agent.tdmpc2.loss.world_model
    out: dict[str, float] = {}
    with _planning_mode(agent.skill_planner):
        obs, action = rollout.get("observation"), rollout.get("action")
        real = rollout.get(("next", "reward")).squeeze(-1)
        latent = wm.encoder(TensorDict({wm.encoder.in_keys[0]: obs}, obs.shape[:-1])).get(
            wm.encoder.out_keys[0]
        )
        predicted = agent.skill_reward.reward(latent, action)
        predicted = predicted.reshape(real.shape)
        out["reward_head_mae"] = float((predicted - real).abs().mean())
        out["reward_std"] = float(real.std())
        primitive = rollout.get("primitive")
        valid = (primitive >= 0) & ~rollout.get("continuous")
        spare = agent.dynamics.usable_mask.nonzero()[0, 0]
        usable = agent.dynamics.usable_mask[primitive.clamp_min(0)]
        valid &= usable
        # under the dynamics' keys: TD-MPC2's latents (current encoder) with dynamics_space=latent
        trajectory = agent._encoded(
            rollout.select("observation", ("next", "observation")).set(
                "skill", torch.where(valid, primitive, spare)
            )
        ).set(("next", "done"), rollout.get(("next", "done")))
        keys = agent.dynamics.tensor_keys
        for k in (1, 3):
            err = float(prediction_error(agent.dynamics, trajectory, k, valid=valid))
            base = float(prediction_error(agent.dynamics, trajectory, k, valid=valid, baseline=True))
            out[f"model_error_{k}"] = err
            out[f"model_error_{k}_vs_no_change"] = err / base
        # value at the k-step predicted state vs at the real one (open loop with the executed primitives)
        obs, nxt = trajectory.get(keys.observation), trajectory.get(keys.next_observation)
        steps = obs.shape[1]
        for k in (1, 3):
            starts = steps - k + 1
            ok = torch.ones(obs.shape[0], starts, dtype=torch.bool)
            for j in range(k):
                ok &= valid[:, j : j + starts]
            x = obs[:, :starts]
            for j in range(k):
                x = agent.dynamics.predict(x, trajectory.get(keys.skill)[:, j : j + starts])
            target = nxt[:, k - 1 : k - 1 + starts]
            gap = (value_of(agent, x) - value_of(agent, target)).abs()[ok]
            change = (value_of(agent, obs[:, :starts]) - value_of(agent, target)).abs()[ok]
            out[f"value_error_{k}"] = float(gap.mean())
            out[f"value_change_{k}"] = float(change.mean())
            out[f"value_mean_{k}"] = float(value_of(agent, target)[ok].mean())
    return out


def out_dir(seed: int, space: str = "observation") -> Path:
    """Where a seed's small artefacts are committed: ``planner_study/seed<N>`` (observation space) or
    ``planner_study/<space>/seed<N>``."""
    return OUT / f"seed{seed}" if space == "observation" else OUT / space / f"seed{seed}"


def report_path(space: str = "observation", suffix: str = "") -> Path:
    """The study's report: ``skill_planner.md`` (observation space) or ``skill_planner_<space><suffix>.md``."""
    return HERE / ("skill_planner.md" if space == "observation" else f"skill_planner_{space}{suffix}.md")


def evaluate_seed(
    seed: int, episodes: int, big_episodes: int, quick: bool, space: str = "observation"
) -> dict:
    """Train (or reuse) the run of ``seed`` and evaluate its four policies on the same episodes (cached)."""
    d = ensure_run(seed, quick, space=space)
    cached = CACHE / f"eval_{d.name}_e{episodes}_b{big_episodes}.pt"
    step = torch.load(d / "checkpoint" / "state.pt", weights_only=False, mmap=True)["step"]
    if not quick and cached.exists():
        result = torch.load(cached, weights_only=False)
        if result.get("step") == step and "planner, Q terminal" in result["returns"]:
            print(f"seed {seed}: evaluation reused from {cached}", flush=True)
            return result
    trainer = OnlineTrainer.from_checkpoint(
        d, progress=False, eval_episodes=episodes, logger={"backend": "none"}
    )
    agent, length = trainer.agent, trainer.cfg.task.episode_length
    task = trainer.cfg.task
    envs = {
        n: make_batched_env(task.name, n, parallel=False, action_repeat=task.action_repeat,
                            episode_length=length, device=trainer.cfg.device,
                            primer=agent.policy.make_tensordict_primer())
        for n in {episodes, big_episodes} - {0}
    }  # fmt: skip
    env = envs[episodes]
    policies = {
        "planner": agent.policy,
        "planner 256x4": planner_policy(agent, **BIG_SEARCH) if big_episodes else None,
        "planner, Q terminal": planner_policy(agent, terminal="skill"),
        "uniform skills": agent.uniform_skill_policy(),
        "random actions": RandomPolicy(env.action_spec),
    }
    if agent.dynamics_space != _parse(space)[0]:
        raise RuntimeError(f"{d}: its agent's dynamics_space is {agent.dynamics_space!r}, not {space!r}'s")
    result = {"returns": {}, "decisions": {}, "seconds": {}, "diagnostics": {}, "run_dir": str(d), "step": step,
              "episodes": {}, "space": space}  # fmt: skip
    first_obs = None
    for name, policy in policies.items():
        if policy is None:  # --big-episodes 0: the 256x4 planner is not evaluated
            continue
        env = envs[big_episodes if name == "planner 256x4" else episodes]
        hook = None
        if isinstance(policy, SkillPolicy):
            recorder = DecisionRecorder(agent, decompose=name == "planner", seed=seed)
            hook = policy.skill_planner.register_forward_hook(recorder)
        env.set_seed(seed + 10_000)
        torch.manual_seed(seed)
        tic = time.perf_counter()
        returns, rollout = evaluate_returns(env, policy, length)
        result["seconds"][name] = time.perf_counter() - tic
        start = rollout["observation"][:, 0]
        if first_obs is None:
            first_obs = start
        elif not torch.allclose(first_obs[: start.shape[0]], start):
            raise RuntimeError(f"{name}: the episodes do not start from the same states")
        result["returns"][name] = returns.double()
        result["episodes"][name] = returns.numel()
        if hook is not None:
            hook.remove()
            result["decisions"][name] = recorder.result()
        if name == "planner":
            result["diagnostics"] = rollout_diagnostics(agent, rollout)
            result["composite_share"] = float(
                agent.library.length[rollout["skill"].clamp_min(0)].gt(1).double().mean()
            )
        print(f"seed {seed} {name}: {returns.mean():.1f} +- {returns.std():.1f} ({result['seconds'][name]:.0f} s)",
              flush=True)  # fmt: skip
    lib = agent.library
    result["library"] = {
        "primitives": int(lib.is_primitive.sum()),
        "composites": int(lib.is_composite.sum()),
        "usable": int(agent.dynamics.usable_mask.sum()),
        "transitions": agent.dynamics.primitives.transitions[lib.is_primitive].tolist(),
        "d": agent.dynamics.observation_dim,
    }
    for e in envs.values():
        e.close()
    trainer.env.close()
    trainer.eval_env.close()
    if not quick:
        dest = out_dir(seed, space)
        dest.mkdir(parents=True, exist_ok=True)
        for name in ("eval.csv", "skills.csv"):
            if (d / name).exists():
                shutil.copy(d / name, dest / name)
        with (dest / "returns.csv").open("w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["episode", *POLICIES])
            for i in range(episodes):
                returns = result["returns"]
                writer.writerow(
                    [
                        i,
                        *(
                            f"{float(returns[p][i]):.2f}" if p in returns and i < returns[p].numel() else ""
                            for p in POLICIES
                        ),
                    ]
                )
        torch.save(result, cached)
    return result


# --------------------------------------------------------------------------------------------- report
def sign_test(wins: int, losses: int) -> float:
    """Two-sided exact sign test (ties dropped)."""
    n = wins + losses
    if n == 0:
        return math.nan
    k = min(wins, losses)
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n)


def ms(x: torch.Tensor) -> str:
    if x.numel() == 0:
        return "—"
    return f"{float(x.mean()):.1f} ± {float(x.std()):.1f}" if x.numel() > 1 else f"{float(x.mean()):.1f}"


def committed_returns(seeds, space: str = "observation") -> dict[int, dict[str, torch.Tensor]]:
    """The committed per-episode returns of a study (``planner_study/[<space>/]seed<N>/returns.csv``) of those
    ``seeds`` that have them: policy -> ``(episodes,)``, the policies it evaluated."""
    out = {}
    for seed in seeds:
        path = out_dir(seed, space) / "returns.csv"
        if not path.exists():
            continue
        with path.open() as f:
            rows = list(csv.DictReader(f))
        out[seed] = {
            p: torch.tensor([float(r[p]) for r in rows if r.get(p)], dtype=torch.float64)
            for p in POLICIES
            if any(r.get(p) for r in rows)
        }
    return out


def against_observation(results: dict[int, dict], seeds: list[int], committed: dict[int, dict]) -> list[str]:
    """The latent agent's returns beside the committed observation-space agent's on the same episodes (the same
    env seeds), with the paired comparison of the two planners and the issue's two planning goals."""
    lines = ["## Latent rotations against the observation-space agent (the same seeds and episodes)", ""]
    have = [s for s in seeds if s in committed]
    if not have:
        return lines + [
            "No committed observation-space returns (`benchmarks/planner_study/seed<N>/returns.csv`) for these "
            "seeds"
            + (" (a quick run reads nothing of the repository)" if not committed else "")
            + ": no comparison."
        ]
    lines += [
        "The observation-space numbers are the committed ones of `benchmarks/skill_planner.md` "
        "(`benchmarks/planner_study/seed<N>/returns.csv`), its agents trained with the same overrides "
        "without `agent.dynamics_space=latent`, evaluated on the same env seeds (`seed + 10000`) and the same `torch.manual_seed(seed)` "
        "before each policy: episode i is the same initial state in both studies.",
        "",
        "| seed | planner: latent | planner: observation | uniform: latent | uniform: observation | random actions: "
        "latent | random actions: observation | latent planner wins vs observation planner (sign test p) "
        "| latent − observation planner (mean ± std) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    none = torch.zeros(0)
    pooled: dict[str, list[torch.Tensor]] = {}

    def row(name, lat: dict, obs: dict) -> str:
        a, b = lat["planner"], obs.get("planner", none)
        n = min(a.numel(), b.numel())
        w, l_ = int((a[:n] > b[:n]).sum()), int((a[:n] < b[:n]).sum())
        return (f"| {name} | {ms(a)} | {ms(b)} | {ms(lat['uniform skills'])} | {ms(obs.get('uniform skills', none))} "
                f"| {ms(lat['random actions'])} | {ms(obs.get('random actions', none))} "
                f"| {w} / {n} (p = {sign_test(w, l_):.2f}) | {ms(a[:n] - b[:n])} |")  # fmt: skip

    for s in have:
        lat, obs = results[s]["returns"], committed[s]
        lines.append(row(s, lat, obs))
        for p in ("planner", "uniform skills", "random actions"):
            pooled.setdefault(f"latent {p}", []).append(lat[p])
            pooled.setdefault(f"observation {p}", []).append(obs.get(p, none))
    cat = {k: torch.cat(v) for k, v in pooled.items()}
    lat = {p: cat[f"latent {p}"] for p in ("planner", "uniform skills", "random actions")}
    obs = {p: cat[f"observation {p}"] for p in ("planner", "uniform skills", "random actions")}
    lines.append(row("pooled", lat, obs))
    a, b = lat["random actions"], obs["random actions"]
    same = a.numel() == b.numel() and bool(torch.allclose(a, b, atol=0.01))
    lines += [
        "",
        "Check of the same episodes: the random-action policy's returns, which depend on the env seed and torch's "
        "seed alone, "
        + ("agree episode by episode between the two studies (to the CSV's 0.01)" if same else
           f"do NOT agree episode by episode (max |difference| {float((a - b).abs().max()) if a.numel() == b.numel() else float('nan'):.2f})")
        + ".",
    ]  # fmt: skip
    lines += ["", "Goals (the issue's planning goal):"]
    u = torch.cat([results[s]["returns"]["uniform skills"] for s in seeds])
    for policy in ("planner", "planner, Q terminal"):
        if any(policy not in results[s]["returns"] for s in seeds):
            continue
        pl = torch.cat([results[s]["returns"][policy] for s in seeds])
        w, l_ = int((pl > u).sum()), int((pl < u).sum())
        p_uniform = sign_test(w, l_)
        # the observation-space agent's own planner (its study ran the agent's default terminal)
        b = obs["planner"]
        n = min(pl.numel(), b.numel())
        wo, lo = int((pl[:n] > b[:n]).sum()), int((pl[:n] < b[:n]).sum())
        p_obs = sign_test(wo, lo)
        need = math.ceil(0.8 * pl.numel())  # the goal's 24 of 30, as a share of the episodes played
        met = w >= need and p_uniform < 0.01
        higher = float(pl[:n].mean()) > float(b[:n].mean())
        lines += [
            "",
            f"{policy}:",
            "",
            f"* beats uniform usable skills in at least 24 of 30 paired episodes, sign test p < 0.01: "
            f"{w} / {pl.numel()} wins, {l_} losses (p = {p_uniform:.3g}): **{'met' if met else 'not met'}**"
            + ("" if pl.numel() == 30 else f" (over {pl.numel()} episodes, the goal's share of 24 in 30 is {need})")
            + ".",
            f"* beats the observation-space agent's planner on the same seeds: {float(pl[:n].mean()):.1f} "
            f"against {float(b[:n].mean()):.1f} (mean over {n} episodes), {wo} / {n} paired wins, {lo} losses "
            f"(p = {p_obs:.3g}): **{'higher in mean' if higher else 'not higher in mean'}"
            f"{', and significantly (p < 0.05)' if p_obs < 0.05 and wo > lo else ', not significantly (p >= 0.05)' if wo > lo else ''}**.",
        ]  # fmt: skip
    return lines


def comparison_report(seeds: list[int], space: str, command: str) -> str:
    """The committed returns of the latent study ``space`` set beside the observation-space study's, for those of
    ``seeds`` that both hold (``--compare-committed``: nothing is run; the two studies may have run apart);
    ``command``: the command line the report names.

    Raises:
        ValueError: for the observation-space study itself, or seeds that the latent study has not committed.
    """
    if space == "observation":
        raise ValueError("--compare-committed sets a latent study beside the observation-space one: pass "
                         "--dynamics-space latent (and its --subspace-dim / --terminal).")  # fmt: skip
    latent = committed_returns(seeds, space)
    missing = [s for s in seeds if s not in latent]
    if missing:
        raise ValueError(f"no committed returns of the study {space} for seeds {missing} "
                         f"({out_dir(missing[0], space) / 'returns.csv'} is missing): run the study first.")  # fmt: skip
    lines = [
        f"# Skill planner on TD-MPC2's latent ({space}) against the observation-space agent",
        "",
        "Both studies' committed per-episode returns (`benchmarks/planner_study/<study>/seed<N>/returns.csv`), "
        "set side by side; nothing is re-run. Command: "
        f"`{command}`. Date: {datetime.date.today().isoformat()}. The "
        "commands, commits and machines of each study are in their own reports "
        f"(`{report_path(space).name}`, `skill_planner.md` and those kept beside them).",
        "",
    ]
    results = {s: {"returns": r} for s, r in latent.items()}
    return "\n".join(lines + against_observation(results, sorted(latent), committed_returns(seeds))) + "\n"


def report(
    results: dict[int, dict],
    args,
    elapsed: float,
    machine_line: str,
    committed: dict[int, dict] | None = None,
) -> str:
    """The study's markdown report; ``committed``: the observation-space returns a latent study is set beside."""
    seeds = sorted(results)
    terminal = getattr(args, "terminal", "state")
    learned_sphere = getattr(args, "learned_sphere", False)
    space = study_name(
        getattr(args, "dynamics_space", "observation"), getattr(args, "subspace_dim", None), terminal,
        learned_sphere,
    )  # fmt: skip
    latent = space != "observation"
    big = (
        f", a copy searching 256 samples x 4 iterations (32 elites; on the first {args.big_episodes} episodes of "
        f"seeds {', '.join(map(str, getattr(args, 'big_seeds', None) or seeds))}: CPU time)"
        if args.big_episodes
        else " (the copy searching 256 samples x 4 iterations is left out: `--big-episodes 0`, for CPU time)"
    )
    lines = [
        "# Skill planner vs uniformly random skills (walker-walk, CPU-small budget"
        + (", skill rotations on TD-MPC2's latent)" if latent else ")"),
        "",
        "What: does SILEO's discrete MPPI skill planner use its model (rotations + TD-MPC2's reward head and Q "
        f"ensemble)? For {len(seeds)} seeds, a SILEO agent trained at `configs/transfer.yaml`'s walker budget"
        + (" with `agent.dynamics_space=latent` (the rotations act on TD-MPC2's encoder latent, the heads read "
           "the rotated latents)" if latent else "")
        + ((" and `agent.skills.latent_learner=learned_sphere` (the rotations act on a sphere learned from the "
            "latent, trained at each pruning)") if learned_sphere else
           (f" and `agent.skills.subspace_dim={args.subspace_dim}` (every skill turns the same subspace)"
            if getattr(args, "subspace_dim", None) else " and `agent.skills.subspace_dim=null` (whole-sphere "
            "rotations)") if latent else "")
        + (f", trained with `agent.skills.terminal={terminal}` (its own planner scores the last skill by its action "
           "value)" if terminal != "state" else "")
        + f" is evaluated on the same {args.episodes} episodes (env seeds `seed + 10000`, deterministic "
        f"exploration) by its planner{big}, uniformly random usable skills "
        "(`agent.uniform_skill_policy()`) and random continuous actions. Episodes of 250 agent steps (action "
        "repeat 2). See the docstring of `benchmarks/bench_skill_planner.py`.",
        "",
        "Commands:",
        "",
        f"* training, per seed N (reused when present): `PYTHONPATH=$PWD WANDB_MODE=offline MUJOCO_GL=egl python "
        f"{' '.join(train_command(0, space=space)).replace(str(ROOT) + '/', '').replace('seed=0', 'seed=N').replace('seed0', 'seedN')}`",
        "* evaluation and this report: `PYTHONPATH=$PWD WANDB_MODE=offline MUJOCO_GL=egl python "
        "benchmarks/bench_skill_planner.py"
        + (f" --dynamics-space {args.dynamics_space}" if latent else "")
        + (f" --subspace-dim {args.subspace_dim}" if getattr(args, "subspace_dim", None) else "")
        + (" --learned-sphere" if learned_sphere else "")
        + (f" --terminal {terminal}" if terminal != default_terminal(getattr(args, "dynamics_space", "observation")) else "")
        + (f" --seeds {' '.join(map(str, seeds))}" if list(seeds) != list(SEEDS) else "")
        + (f" --big-episodes {args.big_episodes}" if args.big_episodes != EPISODES else "")
        + (f" --big-seeds {' '.join(map(str, args.big_seeds))}" if getattr(args, "big_seeds", None) else "")
        + "` (each seed's evaluation is cached in `benchmarks/.cache/planner_study/` and reused; its seconds below)",
        "",
        f"Machine: {machine_line} (the load average says how busy the cores were). "
        f"Date: {datetime.date.today().isoformat()}.",
        "",
        "## Returns (mean ± std over the episodes)",
        "",
        "| seed | skills (primitives + composites, usable) | " + " | ".join(POLICIES)
        + " | planner wins vs uniform (sign test p) | planner − uniform (mean ± std) | 256x4 wins vs uniform "
        "| Q terminal wins vs uniform | Q terminal − uniform |",
        "|---|---|" + "---|" * len(POLICIES) + "---|---|---|---|---|",
    ]  # fmt: skip
    pooled = {p: torch.cat([results[s]["returns"].get(p, torch.zeros(0)) for s in seeds]) for p in POLICIES}
    none = torch.zeros(0)

    def paired(a: torch.Tensor, b: torch.Tensor) -> tuple[str, str]:
        n = min(a.numel(), b.numel())  # the 256x4 planner may play only the first episodes
        if n == 0:
            return "—", "—"
        a, b = a[:n], b[:n]
        w, l_ = int((a > b).sum()), int((a < b).sum())
        diff = a - b
        return f"{w} / {diff.numel()} (p = {sign_test(w, l_):.2f})", ms(diff)

    for s in seeds:
        r, lib = results[s]["returns"], results[s]["library"]
        wins, diff = paired(r["planner"], r["uniform skills"])
        big, _ = paired(r.get("planner 256x4", none), r["uniform skills"])
        q_wins, q_diff = paired(r.get("planner, Q terminal", none), r["uniform skills"])
        lines.append(f"| {s} | {lib['primitives']} + {lib['composites']} ({lib['usable']} usable) | "
                     + " | ".join(ms(r.get(p, none)) for p in POLICIES)
                     + f" | {wins} | {diff} | {big} | {q_wins} | {q_diff} |")  # fmt: skip
    wins, diff = paired(pooled["planner"], pooled["uniform skills"])
    big_n = {s: results[s]["returns"].get("planner 256x4", none).numel() for s in seeds}
    pooled_uniform_big = torch.cat([results[s]["returns"]["uniform skills"][: big_n[s]] for s in seeds])
    big, _ = paired(pooled["planner 256x4"], pooled_uniform_big)
    q_wins, q_diff = paired(pooled["planner, Q terminal"], pooled["uniform skills"])
    lines.append(
        "| pooled | — | "
        + " | ".join(ms(pooled[p]) for p in POLICIES)
        + f" | {wins} | {diff} | {big} | {q_wins} | {q_diff} |"
    )
    lines += [
        "",
        "## Does the chosen skill follow the model?",
        "",
        "At each skill decision: the share whose skill has the best predicted immediate reward (`SkillReward` at the "
        + ("real observation's latent, as the planner reads it" if latent else "real observation")
        + ") among the usable skills, and the chosen skill's mean rank by that reward (1 = best; "
        "chance = (K+1)/2, K the usable skills).",
        "",
        "| seed | policy | decisions | best immediate reward | mean rank | chance rank | primitives chosen |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in seeds + ["pooled"]:
        for p in POLICIES[:3]:
            rows = [
                results[x]["decisions"][p]
                for x in (seeds if s == "pooled" else [s])
                if p in results[x]["decisions"]
            ]
            if not rows:
                continue
            rank = torch.cat([r["rank"] for r in rows])
            best = torch.cat([r["best"] for r in rows])
            chance = (torch.cat([r["usable"] for r in rows]) + 1) / 2
            prim = torch.cat([r["primitive"] for r in rows])
            lines.append(f"| {s} | {p} | {rank.numel()} | {100 * float(best.mean()):.1f} % | {float(rank.mean()):.2f} "
                         f"| {float(chance.mean()):.2f} | {100 * float(prim.mean()):.0f} % |")  # fmt: skip
    lines += [
        "",
        "## Why: the model's signal against its error (the agent's planner, its own evaluation episodes)",
        "",
        "Immediate reward across the usable skills at the decision states (std, max − min) against the reward "
        "head's error on the real transitions; the score's two parts over 256 uniformly drawn 3-skill sequences "
        "per decision (std across the sequences, then averaged over decisions; means in parentheses); the rotation "
        "model's k-step error / no change on these episodes (executed primitives, never observed by the rotations"
        + ("; in TD-MPC2's latent under the current encoder" if latent else "")
        + ") "
        "and the error it induces in the value the planner reads, `|V(x̂_t+k) − V(x_t+k)|`, against how much the "
        "value changes over those k steps in reality, `|V(x_t) − V(x_t+k)|`.",
        "",
        "| seed | reward std / range across skills | reward head MAE (real r std) | reward part std (mean) "
        "| value part std (mean) | model 1-step / no change | 3-step / no change | value error 1 / 3 steps "
        "| real value change 1 / 3 steps |",
        "|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for s in seeds:
        dec, dg = results[s]["decisions"]["planner"], results[s]["diagnostics"]
        lines.append(
            f"| {s} | {float(dec['spread_std'].mean()):.3f} / {float(dec['spread_range'].mean()):.3f} "
            f"| {dg['reward_head_mae']:.3f} ({dg['reward_std']:.3f}) "
            f"| {float(dec['reward_part_std'].mean()):.3f} ({float(dec['reward_part_mean'].mean()):.2f}) "
            f"| {float(dec['value_part_std'].mean()):.3f} ({float(dec['value_part_mean'].mean()):.2f}) "
            f"| {dg['model_error_1_vs_no_change']:.3f} | {dg['model_error_3_vs_no_change']:.3f} "
            f"| {dg['value_error_1']:.3f} / {dg['value_error_3']:.3f} | {dg['value_change_1']:.3f} / {dg['value_change_3']:.3f} |"
        )
    lines += ["", *reading(results, seeds)]
    if latent:
        lines += ["", *against_observation(results, seeds, committed or {})]
    lines += ["", "Seconds per evaluation (the episodes as one batch of envs, this busy machine): " + "; ".join(
        f"seed {s}: " + ", ".join(f"{p} {t:.0f}" for p, t in results[s]["seconds"].items()) for s in seeds) + "."]  # fmt: skip
    lines += ["", "Agent's own held-out model error after the first pruning (`skills.csv`, agent step 3000): " + "; ".join(
        f"seed {s}: 1-step {skills_row(results[s]['run_dir'])}" for s in seeds) + "."]  # fmt: skip
    return "\n".join(lines) + "\n"


def reading(results: dict[int, dict], seeds: list[int]) -> list[str]:
    """The comparison's reading, computed from the numbers above (pooled over the seeds' decisions)."""
    dec = {k: torch.cat([results[s]["decisions"]["planner"][k] for s in seeds]) for k in
           ("spread_std", "spread_range", "reward_part_std", "value_part_std", "best", "rank", "usable")}  # fmt: skip
    uni = {
        k: torch.cat([results[s]["decisions"]["uniform skills"][k] for s in seeds]) for k in ("best", "rank")
    }
    dg = {
        k: sum(results[s]["diagnostics"][k] for s in seeds) / len(seeds)
        for k in results[seeds[0]]["diagnostics"]
    }
    r_std, v_std = float(dec["reward_part_std"].mean()), float(dec["value_part_std"].mean())
    pl, un = (torch.cat([results[s]["returns"][p] for s in seeds]) for p in ("planner", "uniform skills"))
    m1 = dg["model_error_1_vs_no_change"]
    against = "worse than" if m1 >= 1 else "barely better than" if m1 > 0.9 else "better than"
    state = "observation" if results[seeds[0]].get("space", "observation") == "observation" else "latent"
    return [
        "Reading (computed from the tables; seeds pooled):",
        "",
        f"* Returns: the planner scores {float(pl.mean()):.1f} against {float(un.mean()):.1f} for uniform skills "
        f"(paired difference {float((pl - un).mean()):+.1f} ± {float((pl - un).std()):.1f} over {pl.numel()} episodes).",
        f"* The choice against the reward head: the planner's skill is the best by predicted immediate "
        f"reward in {100 * float(dec['best'].mean()):.0f} % of decisions (uniform skills: {100 * float(uni['best'].mean()):.0f} %, "
        f"chance {100 * float((1 / dec['usable']).mean()):.0f} %), mean rank {float(dec['rank'].mean()):.2f} against "
        f"{float(uni['rank'].mean()):.2f} for uniform skills and chance {float(((dec['usable'] + 1) / 2).mean()):.2f}.",
        f"* The reward signal is {'below' if float(dec['spread_std'].mean()) < dg['reward_head_mae'] else 'above'} the "
        f"reward head's error: across the usable skills the predicted immediate reward varies by "
        f"{float(dec['spread_std'].mean()):.3f} (std; range {float(dec['spread_range'].mean()):.3f}) at a decision state, "
        f"while the reward head's error on the real transitions is {dg['reward_head_mae']:.3f} (MAE; the real "
        f"per-step reward's std is {dg['reward_std']:.3f}).",
        f"* The value term {'dominates' if v_std > r_std else 'does not dominate'} the score: over uniformly drawn 3-skill sequences its std is {v_std:.3f} against "
        f"{r_std:.3f} for the discounted rewards ({100 * v_std**2 / (v_std**2 + r_std**2):.0f} % of the variance if "
        f"independent), and it is read at the rotation model's predicted {state}.",
        f"* That prediction is {against} no change in the agent's own states ({dg['model_error_1_vs_no_change']:.3f} "
        f"of no change at one step, {dg['model_error_3_vs_no_change']:.3f} at three), and the value error it induces "
        f"({dg['value_error_1']:.3f} at one step, {dg['value_error_3']:.3f} at three) is "
        f"{'as large as or larger than' if dg['value_error_3'] >= 0.8 * dg['value_change_3'] else 'smaller than'} the "
        f"real change of the value over those steps ({dg['value_change_1']:.3f}, {dg['value_change_3']:.3f}).",
    ]  # fmt: skip


def skills_row(path: str) -> str:
    f = Path(path) / "skills.csv"
    if not f.exists():
        return "—"
    with f.open() as fh:
        rows = list(csv.DictReader(fh))
    r = rows[-1]
    return (f"{float(r['skills/model_error_1_step_vs_no_change']):.3f} of no change, 5-step "
            f"{float(r['skills/model_error_5_step_vs_no_change']):.3f}")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", nargs="*", type=int, default=list(SEEDS))
    parser.add_argument("--episodes", type=int, default=EPISODES)
    parser.add_argument("--big-episodes", type=int, default=EPISODES,
                        help="episodes (the first of the same ones) of the 256x4 planner, the costliest policy")  # fmt: skip
    parser.add_argument("--big-seeds", nargs="*", type=int, default=None,
                        help="seeds on which the 256x4 planner is evaluated (default: all)")  # fmt: skip
    parser.add_argument("--dynamics-space", choices=SPACES, default="observation",
                        help="where the agents' skill rotations act (agent.dynamics_space); latent: its own runs, "
                             "artefacts (planner_study/latent/) and report (skill_planner_latent.md)")  # fmt: skip
    parser.add_argument("--subspace-dim", type=int, default=None,
                        help="with --dynamics-space latent: agent.skills.subspace_dim of the agents (their own "
                             "runs, artefacts and report, named latent-subspace<r>); without it, the latent "
                             "agents rotate the whole sphere (subspace_dim=null)")  # fmt: skip
    parser.add_argument("--learned-sphere", action="store_true",
                        help="with --dynamics-space latent: agent.skills.latent_learner=learned_sphere (their own "
                             "runs, artefacts and report, named latent-learned-sphere)")  # fmt: skip
    parser.add_argument("--terminal", choices=TERMINALS, default=None,
                        help="agent.skills.terminal of the agents' training (default: the agent's, state in the "
                             "observation space and skill on the latent; skill: the study's name ends "
                             "-terminal-skill)")  # fmt: skip
    parser.add_argument("--report-only", action="store_true", help="rewrite the report from the last results")
    parser.add_argument("--compare-committed", action="store_true",
                        help="set the committed returns of this (latent) study beside the observation-space "
                             "study's for --seeds, without running anything; writes skill_planner_<study>"
                             "-against-observation.md")  # fmt: skip
    args = parse_args(parser, {"seeds": [1], "episodes": 2, "big_episodes": 1})
    torch.set_num_threads(1)
    args.terminal = args.terminal or default_terminal(args.dynamics_space)
    space = study_name(args.dynamics_space, args.subspace_dim, args.terminal, args.learned_sphere)
    dump = CACHE / ("results.pt" if space == "observation" else f"results_{space}.pt")
    if args.compare_committed:
        command = "python benchmarks/bench_skill_planner.py " + " ".join(sys.argv[1:])
        report_path(space, "-against-observation").write_text(comparison_report(args.seeds, space, command))
        return
    if args.report_only:
        saved = torch.load(dump, weights_only=False)
        report_path(space).write_text(
            report(saved["results"], saved["args"], saved["elapsed"], saved["machine"],
                   committed_returns(saved["results"]))
        )  # fmt: skip
        return
    started = time.perf_counter()
    big_seeds = args.seeds if args.big_seeds is None else args.big_seeds
    results = {
        seed: evaluate_seed(
            seed, args.episodes, args.big_episodes if seed in big_seeds else 0, args.quick, space=space
        )
        for seed in args.seeds
    }
    elapsed = time.perf_counter() - started
    # a quick run reads nothing of the repository: no committed observation-space returns to compare with
    committed = {} if args.quick else committed_returns(results)
    text = report(results, args, elapsed, machine(), committed)
    print(text)
    if args.quick:
        return
    CACHE.mkdir(parents=True, exist_ok=True)
    torch.save({"results": results, "args": args, "elapsed": elapsed, "machine": machine()}, dump)
    report_path(space).write_text(text)


if __name__ == "__main__":
    main()
