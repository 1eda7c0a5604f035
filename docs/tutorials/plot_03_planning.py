"""
Planning over skills with DiscreteMPPIPlanner
=============================================

The rotations of a world model and a reward model fitted from the same transitions drive a
``DiscreteMPPIPlanner`` in the real env: at each step it searches sequences of skills in imagination (the
rotations) and executes the first skill of the best one. Its return is compared, on the same env seeds, with the
baseline a planner must beat: ``UniformSkillPlanner``, a usable skill drawn at random (SILEO paper, section 4).
"""

# %%
# Skills, transitions, models
# ---------------------------
# 6 random primitives, random-skill episodes, then the rotations (``RotationWorldModel.fit``) and the reward
# (``QuadraticRewardModel.fit``: ridge regression on the next observation) from their primitive transitions.
import os

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_sileo import (
    DiscreteMPPIPlanner,
    QuadraticRewardModel,
    RotationWorldModel,
    SkillLibrary,
    SkillPruner,
    UniformSkillPlanner,
)
from torchrl_sileo.envs import make_batched_env
from torchrl_sileo.skills import primitive_transitions

QUICK = os.environ.get("SILEO_TUTORIAL_QUICK") == "1"  # the tests run every tutorial small
EPISODES, LENGTH, EVAL_EPISODES = (3, 100, 2) if QUICK else (8, 250, 4)
torch.manual_seed(0)
generator = torch.Generator().manual_seed(0)

library = SkillLibrary(6, max_skills=6, max_length=1)
for _ in range(6):
    library.add_primitive(torch.rand(6, generator=generator) * 2 - 1, step=0)


def skill_env(episodes: int, primer=None) -> TransformedEnv:
    """``episodes`` walker envs stepped together, acting on the library's skills."""
    envs = make_batched_env("walker-walk", episodes, parallel=False, episode_length=LENGTH, primer=primer)
    return TransformedEnv(envs, SkillPruner(library))


env = skill_env(EPISODES)
env.set_seed(0)
data = primitive_transitions(env.rollout(LENGTH, break_when_any_done=True))
env.close()
model = RotationWorldModel(24, library=library, normalization="none")
model.fit(data)
reward = QuadraticRewardModel(24).fit(data)
print(f"{data.shape[0]} transitions; reward model R^2 on them: {float(reward.r_squared(data)):.2f}")

# %%
# Plan in the real env
# --------------------
# The planner keeps a warm start between steps; ``make_tensordict_primer`` gives the env the keys that carry
# it. Both policies write ``"skill"`` and respect ``"skill_mask"``, the keys the transform reads and writes.
planner = DiscreteMPPIPlanner(model, reward, horizon=3, num_samples=64, num_elites=8, iterations=3)
uniform = UniformSkillPlanner(model)
returns = {}
for name, policy in (("planner", planner), ("uniform skills", uniform)):
    env = skill_env(EVAL_EPISODES, primer=planner.make_tensordict_primer())
    env.set_seed(1000)  # the same episodes for both
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(LENGTH, policy, break_when_any_done=True)
    env.close()
    returns[name] = rollout["next", "reward"].sum((1, 2))
    print(f"{name}: return {float(returns[name].mean()):.1f} +- {float(returns[name].std()):.1f} "
          f"over {EVAL_EPISODES} episodes of {LENGTH} steps")  # fmt: skip
