"""
The SkillPruner transform in a torchrl collector
================================================

Skills are found while the collector runs: a first pruning (Algorithm 1 of the SILEO paper) clusters random
continuous actions into primitives, then every batch the collector gathers with those skills is pruned again,
which adds composites of the skills that follow each other often and retires the unused ones. The transform
reads the library in place, so its action mask follows each pruning without rebuilding the env.
"""

# %%
# A library, a transform, an env
# ------------------------------
# The library starts empty; ``SkillPruner`` holds it and the pruning settings.
import os

import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import TransformedEnv

from torchrl_sileo import PruningConfig, SkillLibrary, SkillPruner
from torchrl_sileo.envs import make_dmc_env

QUICK = os.environ.get("SILEO_TUTORIAL_QUICK") == "1"  # the tests run every tutorial small
SEED_FRAMES, FRAMES, BATCHES = (300, 600, 2) if QUICK else (1000, 3000, 5)
torch.manual_seed(0)
generator = torch.Generator().manual_seed(0)

library = SkillLibrary(6, max_skills=32, max_length=4)
pruner = SkillPruner(library, pruning=PruningConfig(num_primitives=8, max_continuations=2))

# %%
# The first pruning: primitives from random actions
# -------------------------------------------------
# ``prune`` reads transitions with continuous actions (a rollout or a replay buffer) and adds the medoids of
# the frequent clusters as primitives.
base = make_dmc_env("walker-walk", episode_length=250)
base.set_seed(0)
seed_data = base.rollout(SEED_FRAMES, break_when_any_done=False)
summary = pruner.prune(seed_data, step=0, generator=generator)
print(f"first pruning: {len(summary.primitives)} primitives, {library.num_active} active skills")


# %%
# Collect with skills, prune as it runs
# -------------------------------------
# The policy writes a skill at ``"skill"`` among those ``"skill_mask"`` allows: half of the time the first active
# skill, otherwise one drawn uniformly. That skill is overused, so the pruning splits it into composites with
# the skills that follow it. After each batch, the buffer of skill steps is pruned (``prune`` unrolls the
# recorded primitive steps itself).
def favour_the_first(mask: torch.Tensor) -> torch.Tensor:
    uniform = torch.multinomial(mask.float().reshape(-1, mask.shape[-1]), 1).reshape(mask.shape[:-1])
    first = mask.float().argmax(-1)
    return torch.where(torch.rand(first.shape) < 0.5, first, uniform)


policy = TensorDictModule(favour_the_first, in_keys=["skill_mask"], out_keys=["skill"])
env = TransformedEnv(make_dmc_env("walker-walk", episode_length=250), pruner)
env.set_seed(1)
collector = Collector(env, policy, frames_per_batch=FRAMES // BATCHES, total_frames=FRAMES,
                      postproc=pruner.drop_root_record)  # fmt: skip
buffer = ReplayBuffer(storage=LazyTensorStorage(FRAMES))
active = []
for i, batch in enumerate(collector):
    buffer.extend(batch)
    summary = pruner.prune(buffer, step=i + 1, generator=generator)
    active.append(library.num_active)
    print(f"batch {i}: {len(batch)} skill steps, {int(batch['next', 'skill_length'].sum())} primitive steps; "
          f"pruning: {library.num_active} active skills ({int(library.is_composite.sum())} composites)")  # fmt: skip
collector.shutdown()

# %%
# The skill graph
# ---------------
# Each composite is a sequence of primitives; the mask the collector sampled with is the library's.
for k in library.active_ids().tolist():
    sequence = [p for p in library.sequence[k].tolist() if p >= 0]
    print(f"skill {k}: primitives {sequence}")
assert torch.equal(env.full_action_spec["skill"].mask, library.active)
