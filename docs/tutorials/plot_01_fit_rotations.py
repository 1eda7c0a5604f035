"""
Fit rotations from a replay buffer and predict
==============================================

The whole pipeline with its default keys: a DMControl env, 6 k-medoids primitives in a ``SkillLibrary``, the
``SkillPruner`` transform, a torchrl ``Collector`` into a ``ReplayBuffer``, and ``RotationWorldModel.fit`` from
the buffer. The fitted model predicts one primitive step ahead on held-out transitions, against predicting no
change (SILEO paper, sections 3.1 and 3.2).
"""

# %%
# Primitives from random actions
# ------------------------------
# A SILEO primitive is a cluster of actions. Here the actions are uniform random actions of walker-walk, and
# k-medoids picks 6 of them as the primitives; a library of primitives only needs no room for composites
# (``max_length=1``).
import os

import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import TransformedEnv

from torchrl_sileo import RotationWorldModel, SkillLibrary, SkillPruner, kmedoids
from torchrl_sileo.envs import make_dmc_env
from torchrl_sileo.skills import primitive_transitions

QUICK = os.environ.get("SILEO_TUTORIAL_QUICK") == "1"  # the tests run every tutorial small
FRAMES = 600 if QUICK else 3000
torch.manual_seed(0)
generator = torch.Generator().manual_seed(0)

actions = torch.rand(500, 6, generator=generator) * 2 - 1
medoids = kmedoids(actions, 6, generator=generator).medoids
library = SkillLibrary(6, max_skills=6, max_length=1)
for medoid in medoids:
    library.add_primitive(medoid, step=0)

# %%
# An env that acts on skills
# --------------------------
# ``SkillPruner`` turns the env's continuous action into a skill index at ``"skill"`` (masked by the active
# skills, ``"skill_mask"``) and records the primitive steps it executed under ``("next", "primitives")``.
pruner = SkillPruner(library)
env = TransformedEnv(make_dmc_env("walker-walk", episode_length=250), pruner)
env.set_seed(0)

# %%
# Collect into a replay buffer
# ----------------------------
# The collector draws random skills (no policy). Like every observation, the record of a step is copied to the
# root of the next one by torchrl; ``drop_root_record`` as the collector's ``postproc`` keeps one copy.
collector = Collector(env, None, frames_per_batch=FRAMES // 3, total_frames=FRAMES,
                      postproc=pruner.drop_root_record)  # fmt: skip
buffer = ReplayBuffer(storage=LazyTensorStorage(FRAMES))
for batch in collector:
    buffer.extend(batch)
collector.shutdown()
print(f"{len(buffer)} skill steps in the buffer")

# %%
# Fit the rotations
# -----------------
# ``primitive_transitions`` unrolls the skill steps into the primitive transitions they ran, each labelled at
# ``"skill"`` with the primitive it executed: exactly what ``RotationWorldModel.fit`` reads. The first 80 % of
# them (in time) are fitted. Two models: one on walker's raw coordinates (``normalization="none"``), and the
# default one, which standardises every coordinate first (``fit`` fits the standardisation, never fitted yet).
data = primitive_transitions(buffer[:])
split = int(0.8 * data.shape[0])
train, held_out = data[:split], data[split:]
raw = RotationWorldModel(24, library=library, normalization="none")
raw.fit(train)
standardised = RotationWorldModel(24, library=library)
standardised.fit(train)
print(f"usable primitives: {raw.usable_mask.nonzero().flatten().tolist()}")

# %%
# Predict held-out transitions
# ----------------------------
# One primitive step ahead, the mean L2 error of each model against that of predicting no change. The error is
# measured on the raw scale, where walker's velocities dominate: the raw model spends its few transitions on
# them and beats no change; the standardised one weighs positions and velocities alike and, on this little data,
# does not (the library's defaults were chosen on more transitions, ``benchmarks/bench_model_quality.py``).
x, skill, x_next = held_out["observation"], held_out["skill"], held_out["next", "observation"]
no_change_error = float((x - x_next).norm(dim=-1).mean())
ratios = {}
for name, model in (("raw", raw), ("standardised", standardised)):
    error = float((model.predict(x, skill) - x_next).norm(dim=-1).mean())
    ratios[name] = error / no_change_error
    print(f"held-out 1-step error, {name} rotations: {error:.3f} vs no change {no_change_error:.3f} "
          f"({ratios[name]:.2f} of no change)")  # fmt: skip
