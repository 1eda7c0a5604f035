"""Planner benchmark: planning latency per environment step, DiscreteMPPIPlanner over TdMpc2Planner.

Both planners search with the same horizon (3), samples (512, ``--samples``), elites (64: an eighth), effective
iterations (6; torchrl's planner adds 2 when ``action_dim >= 20``, so it is given 4 on dog), temperature (0.5) and
the same TD-MPC2 5M heads
(latent 512, mlp 512, torchrl's factories): the reward head and the Q ensemble (average of two random
heads) at the terminal state with the policy prior's action. ``TdMpc2Planner`` imagines with its latent
dynamics MLP and evaluates 24 policy-prior trajectories by default; here it gets none (``num_pi_trajs=0``), which
only makes it cheaper. ``DiscreteMPPIPlanner`` imagines with a :class:`~torchrl_sileo.RotationWorldModel` of 64
skills and scores a step with the SILEO agent's own heads (:class:`~torchrl_sileo.SkillReward`: the reward head on
the encoded observation and the skill's primitive action; :class:`~torchrl_sileo.SkillValue`). Tasks: walker (d = 24, 6 actions) and dog (223, 38), for 1 and 4 environments
(torchrl's planner loops over environments; ours plans them in one batch).

``--heads zero`` (default) keeps torchrl's initialisation, whose reward head and Q-functions end in zero layers:
every imagined return is 0, the elites are weighted uniformly and the categoricals never concentrate (the worst
case for :class:`~torchrl_sileo.DiscreteMPPIPlanner`'s reuse of distinct prefixes); ``--heads informative``
re-draws those zero layers from N(0, 0.02^2), so returns differ and the search concentrates as it does with
trained heads. The time of ``TdMpc2Planner`` does not depend on the values. The line also gives the distinct
sequences our planner evaluated per iteration (of the samples).

Timings are best-of-``repeats``, alternating the planners, on one intra-op thread (the machine is shared).

Usage::

    python benchmarks/bench_planner.py
    python benchmarks/bench_planner.py --repeats 5 --envs 1 4 16
    python benchmarks/bench_planner.py --quick     # walker, 1 env, 8 skills, 64 samples, one repeat: seconds (the tests run it)
"""

from __future__ import annotations

import argparse

import torch
from _machine import hardware
from _quick import parse_args
from _timing import race
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import TdMpc2Planner
from torchrl.trainers.algorithms.configs.modules import (
    _make_tdmpc2_policy_prior,
    _make_tdmpc2_q_ensemble,
    _make_tdmpc2_world_model,
)

from torchrl_sileo import DiscreteMPPIPlanner, RotationWorldModel, SkillLibrary, SkillReward, SkillValue

TASKS = {"walker": (24, 6), "dog": (223, 38)}


def random_skills(dim: int, action_dim: int, num_skills: int, g: torch.Generator):
    """``num_skills`` primitives with random actions and random rotations 0.05 of a skew step from the identity
    (normalisation fitted to standard-normal observations): a ``RotationWorldModel`` and its ``SkillLibrary``."""
    rotations = RotationWorldModel(dim, max_skills=num_skills)
    rotations.fit_normalization(torch.randn(1024, dim, generator=g))
    for index in range(num_skills):
        skew = torch.randn(dim + 1, dim + 1, generator=g)
        rotations.set_rotation(index, torch.linalg.matrix_exp(0.05 * (skew - skew.T)))
    library = SkillLibrary(action_dim, max_skills=num_skills)
    for action in torch.rand(num_skills, action_dim, generator=g) * 2 - 1:
        library.add_primitive(action, step=0)
    return rotations, library


def _informative(*modules: torch.nn.Module, std: float = 0.02, generator=None) -> None:
    """Re-draw the all-zero parameters (TD-MPC2's zero-initialised last layers) from N(0, std^2)."""
    for module in modules:
        for p in module.parameters():
            if p.numel() > 1 and not bool(p.any()):
                p.data.normal_(0.0, std, generator=generator)


def bench_task(
    task: str, envs: list[int], num_skills: int, repeats: int, heads: str = "zero", samples: int = 512
) -> None:
    dim, action_dim = TASKS[task]
    g = torch.Generator().manual_seed(0)
    world_model = _make_tdmpc2_world_model(
        observation_dim=dim, action_dim=action_dim, latent_dim=512, mlp_dim=512
    )
    q_ensemble = _make_tdmpc2_q_ensemble(latent_dim=512, action_dim=action_dim)
    policy_prior = _make_tdmpc2_policy_prior(latent_dim=512, action_dim=action_dim)
    if heads == "informative":
        _informative(world_model.reward_head, q_ensemble, generator=g)
    tdmpc2 = TdMpc2Planner(
        world_model,
        policy_prior,
        q_ensemble,
        horizon=3,
        num_samples=samples,
        num_elites=samples // 8,
        num_pi_trajs=0,
        iterations=6 - 2 * int(action_dim >= 20),
        temperature=0.5,
        action_dim=action_dim,
    )
    rotations, library = random_skills(dim, action_dim, num_skills, g)
    ours = DiscreteMPPIPlanner(
        rotations,
        SkillReward(world_model, library, q_ensemble),
        SkillValue(world_model, policy_prior, q_ensemble),
        horizon=3,
        num_samples=samples,
        num_elites=samples // 8,
        iterations=6,
        temperature=0.5,
    )
    assert tdmpc2.iterations == ours.iterations == 6
    distinct: list[int] = []
    value_call = ours._value

    def counted_value(state, inputs=None):
        distinct.append(state.shape[0])
        return value_call(state, inputs)

    ours._value = counted_value
    for count in envs:
        td = TensorDict(
            {
                "observation": torch.randn(count, dim, generator=g),
                "is_init": torch.ones(count, 1, dtype=torch.bool),
            },
            [count],
        )
        distinct.clear()
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            ours_time, base_time = race(
                lambda td=td: ours(td.clone()), lambda td=td: tdmpc2(td.clone()), repeats
            )
        per_iteration = sum(distinct) / len(distinct) / count
        print(
            f"plan  {task:6s} d={dim:3d} {count:2d} env(s) heads {heads}: DiscreteMPPIPlanner "
            f"{ours_time * 1e3:8.1f} ms, TdMpc2Planner {base_time * 1e3:8.1f} ms, speed-up "
            f"{base_time / ours_time:5.2f}x ({per_iteration:5.1f} distinct sequences / iteration / env, of {samples})"
        )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--envs", type=int, nargs="*", default=[1, 4])
    parser.add_argument("--skills", type=int, default=64)
    parser.add_argument(
        "--samples", type=int, default=512, help="samples per iteration (elites: 1/8 of them)"
    )
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--tasks", nargs="*", choices=list(TASKS), default=list(TASKS))
    parser.add_argument(
        "--heads", nargs="*", choices=["zero", "informative"], default=["zero", "informative"]
    )
    args = parse_args(parser, {"repeats": 1, "envs": [1], "skills": 8, "tasks": ["walker"], "samples": 64})
    torch.set_num_threads(args.threads)
    print(hardware())
    for heads in args.heads:
        for task in args.tasks:
            bench_task(task, args.envs, args.skills, args.repeats, heads, args.samples)


if __name__ == "__main__":
    main()
