"""Transitions of fixed random primitives on a DMControl task, shared by the benchmark scripts (imported as
``from _primitive_runs import collect_primitive_runs``: scripts run from here)."""

from __future__ import annotations

from pathlib import Path

import torch
from tqdm.auto import tqdm

NUM_PRIMITIVES = 8


def roll_out(env, primitives: torch.Tensor, skill: torch.Tensor, desc: str) -> tuple[torch.Tensor, ...]:
    """Episodes of ``env`` executing ``primitives[skill[e, t]]`` at step ``t`` of episode ``e``: observations and
    next observations ``(E, T, d)`` and rewards ``(E, T)``."""
    episodes, steps = skill.shape
    d = env.observation_spec["observation"].shape[-1]
    obs, nxt = torch.zeros(episodes, steps, d), torch.zeros(episodes, steps, d)
    reward = torch.zeros(episodes, steps)
    for e in tqdm(range(episodes), desc=desc, leave=False):
        td = env.reset()
        for t in range(steps):
            td["action"] = primitives[skill[e, t]].to(env.action_spec.dtype)
            obs[e, t] = td["observation"]
            td = env.step(td)
            nxt[e, t] = td["next", "observation"]
            reward[e, t] = td["next", "reward"].reshape(())
            td = env.step_mdp(td)
    return obs, nxt, reward


def collect_primitive_runs(
    task: str,
    hold: int,
    *,
    episodes: int,
    steps: int,
    primitive_seed: int,
    env_seed: int,
    schedule_seed: int | None,
    path: Path,
) -> dict[str, torch.Tensor]:
    """Roll out ``NUM_PRIMITIVES`` fixed random primitives (uniform in ``[-1, 1]^A``, drawn with
    ``primitive_seed``), each drawn primitive held for ``hold`` agent steps, for ``episodes`` episodes of
    ``steps`` steps; cached at ``path``.

    The schedule of primitives is drawn with ``schedule_seed``, or by the primitives' own generator after them
    when it is ``None``. Returns ``obs`` and ``nxt`` ``(E, T, d)``, ``skill`` and ``reward`` ``(E, T)`` and the
    primitives' actions ``(NUM_PRIMITIVES, A)``.
    """
    if path.exists():
        return torch.load(path)
    from torchrl_sileo.envs import make_dmc_env

    env = make_dmc_env(task, episode_length=steps)
    env.set_seed(env_seed)
    g = torch.Generator().manual_seed(primitive_seed)
    primitives = torch.rand(NUM_PRIMITIVES, env.action_spec.shape[-1], generator=g) * 2 - 1
    if schedule_seed is not None:
        g = torch.Generator().manual_seed(schedule_seed)
    draws = torch.randint(NUM_PRIMITIVES, (episodes, -(-steps // hold)), generator=g)
    skill = draws.repeat_interleave(hold, dim=1)[:, :steps]
    obs, nxt, reward = roll_out(env, primitives, skill, f"collect {task}, hold {hold}, seed {primitive_seed}")
    env.close()
    data = {"obs": obs, "nxt": nxt, "skill": skill, "reward": reward, "primitives": primitives}
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(data, path)
    return data
