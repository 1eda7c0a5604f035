"""Golden outputs of the agents and the skill pipeline, to check that a refactor keeps behaviour.

``python tests/golden_outputs.py record OUT.pt`` writes, for fixed seeds:

- ``tdmpc2``: a tiny ``agent=tdmpc2`` train-recipe run (its ``eval.csv`` and a digest of every parameter);
- ``sileo``: a tiny ``agent=sileo`` run through two prunings (``eval.csv``, ``skills.csv``, the skill graph,
  the primitive rotations, their Wahba statistics and the normalisation);
- ``planner``: one ``DiscreteMPPIPlanner`` decision on a fixed input (skill and warm-start logits);
- ``pruning``: one ``prune_skills`` call on a fixed buffer (the skill graph and the new rotations).

``python tests/golden_outputs.py record OUT.pt OVERRIDE...`` adds train-recipe overrides to both runs (for
example ``buffer_store=step``, to compare with a recording made before whole-episode replay storage).

``python tests/golden_outputs.py compare A.pt B.pt`` prints, entry by entry, whether two recordings agree.
Not part of the test suite: a deliberate change of behaviour changes the recording.
"""

from __future__ import annotations

import csv
import os
import sys
import tempfile
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def _rows(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with path.open() as f:
        return [
            {k: v for k, v in row.items() if k != "wall_time" and "time" not in k}
            for row in csv.DictReader(f)
        ]


def _train(overrides: list[str], run_dir: Path):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from torchrl_sileo.agents.trainer import OnlineTrainer
    from torchrl_sileo.config import register_configs

    register_configs()
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = OmegaConf.to_object(compose("train", overrides=[*overrides, f"run_dir={run_dir}"]))
    trainer = OnlineTrainer(cfg)
    trainer.train()
    return trainer


def _skill_graph(library) -> dict[str, torch.Tensor]:
    keys = ("primitive_action", "sequence", "length", "parent", "continuation", "occurrences", "active")
    return {k: getattr(library, k).clone() for k in keys}


def _skill_rotations(model) -> torch.Tensor:
    return model.skill_rotations() if hasattr(model, "skill_rotations") else model.rotations


def record(overrides: list[str]) -> dict:
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_sileo import (
        DiscreteMPPIPlanner,
        PruningConfig,
        RotationWorldModel,
        SkillLibrary,
        prune_skills,
    )
    from torchrl_sileo.geometry import random_rotation

    out: dict = {}
    common = ["task=walker-walk", "budget=tiny", "progress=false", "seed=3", *overrides]
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "tdmpc2"
        trainer = _train([*common, "agent=tdmpc2"], run)
        params = trainer.agent.loss.state_dict()
        out["tdmpc2"] = {"eval": _rows(run / "eval.csv"), "params": {k: v.clone() for k, v in params.items()}}
        run = Path(tmp) / "sileo"
        trainer = _train(
            [*common, "agent=sileo", "steps=200", "eval_every=100", "agent.skills.pretrain_steps=120",
             "agent.skills.prune_every=60", "agent.skills.num_primitives=3", "agent.skills.max_skills=32",
             "agent.skills.deviation=0.5", "agent.skills.resolve_every=16"],
            run,
        )  # fmt: skip
        agent = trainer.agent
        model = agent.dynamics if hasattr(agent, "dynamics") else agent.rotations
        out["sileo"] = {
            "eval": _rows(run / "eval.csv"),
            "skills": _rows(run / "skills.csv"),
            "library": _skill_graph(agent.library),
            "primitive_rotations": model.rotations[agent.library.is_primitive].clone(),
            "skill_rotations": _skill_rotations(model)[agent.library.active].clone(),
            "B": getattr(model, "primitives", model).accumulator.B.clone(),
            "count": getattr(model, "primitives", model).accumulator.count.clone(),
            "loc": model.loc.clone(),
            "scale": model.scale.clone(),
        }

    # one planner decision on a fixed input
    g = torch.Generator().manual_seed(0)
    model = RotationWorldModel(4, max_skills=6, normalization="none")
    for k in range(5):
        model.set_rotation(k, random_rotation(5, generator=g))
    goal = torch.tensor([1.0, -1.0, 0.5, 0.0])
    reward = TensorDictModule(
        lambda x: -(x - goal).norm(dim=-1, keepdim=True), in_keys=[("next", "observation")],
        out_keys=[("next", "reward")],
    )  # fmt: skip
    planner = DiscreteMPPIPlanner(model, reward, num_samples=64, num_elites=8, iterations=3)
    td = TensorDict({"observation": torch.randn(3, 4, generator=g)}, [3])
    torch.manual_seed(1)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = planner(td)
    torch.manual_seed(2)
    with set_exploration_type(ExplorationType.RANDOM):
        explored = planner(td.clone())["skill"]
    out["planner"] = {"skill": td["skill"].clone(), "logits": td["next", "_sileo_prev_logits"].clone(),
                      "explored": explored.clone()}  # fmt: skip

    # one pruning on a fixed buffer
    g = torch.Generator().manual_seed(4)
    centres = torch.randn(10, 2, generator=g) * 3
    which = torch.randint(10, (600,), generator=g)
    which[100:400] = 0  # an overused primitive, mostly followed by 1, so that composites are made
    which[101:400:3] = 1
    obs = torch.randn(600, 4, generator=g)
    data = TensorDict(
        {"observation": obs, "action": centres[which] + 0.01 * torch.randn(600, 2, generator=g),
         ("next", "observation"): obs.roll(-1, 0) * 0.5 + obs * 0.5}, batch_size=[600],
    )  # fmt: skip
    lib = SkillLibrary(2, max_skills=32, max_length=4)
    try:  # the library-backed model
        model = RotationWorldModel(4, library=lib, normalization="fixed")
    except TypeError:  # the model that stored composites itself
        model = RotationWorldModel(4, max_skills=32, normalization="fixed", max_composite_length=4)
    model.fit_normalization(obs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        summary = prune_skills(
            lib, data, world_model=model, config=PruningConfig(num_primitives=10), generator=g
        )
    out["pruning"] = {
        "summary": (summary.primitives, summary.composites, summary.retired, summary.threshold),
        "library": _skill_graph(lib),
        "rotations": _skill_rotations(model)[lib.active].clone(),
    }
    return out


def compare(a: dict, b: dict, prefix: str = "") -> bool:
    same = True
    for key in sorted(set(a) | set(b)):
        name = f"{prefix}{key}"
        if key not in a or key not in b:
            print(f"{name}: only in one recording")
            same = False
        elif isinstance(a[key], dict):
            same &= compare(a[key], b[key], name + ".")
        elif isinstance(a[key], torch.Tensor):
            x, y = a[key], b[key]
            equal = x.shape == y.shape and torch.equal(x, y)
            close = x.shape == y.shape and (not x.is_floating_point() or torch.allclose(x, y, atol=1e-6))
            print(f"{name}: {'identical' if equal else ('close (1e-6)' if close else 'DIFFERENT')}")
            same &= equal
        else:
            equal = a[key] == b[key]
            print(f"{name}: {'identical' if equal else 'DIFFERENT'}")
            if not equal:
                print(f"  {a[key]}\n  {b[key]}")
            same &= equal
    return same


if __name__ == "__main__":
    os.environ.setdefault("WANDB_MODE", "offline")
    os.environ.setdefault("MUJOCO_GL", "egl")
    torch.set_num_threads(1)
    if sys.argv[1] == "record":
        torch.save(record(sys.argv[3:]), sys.argv[2])
    else:
        sys.exit(0 if compare(torch.load(sys.argv[2]), torch.load(sys.argv[3])) else 1)
