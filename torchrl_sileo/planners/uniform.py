"""The uniform baseline of :class:`~torchrl_sileo.DiscreteMPPIPlanner`: a usable skill drawn at random."""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModuleBase

from torchrl_sileo.imagination import SkillDynamics
from torchrl_sileo.planners.inputs import _Inputs
from torchrl_sileo.planners.mppi import DiscreteMPPIPlanner

__all__ = ["UniformSkillPlanner"]


class UniformSkillPlanner(DiscreteMPPIPlanner):
    """Choose a skill uniformly at random among the usable (and unmasked) ones: the baseline a planner must beat.

    Same keys and warm-start state as :class:`DiscreteMPPIPlanner` (the logits it writes are uniform), so it
    replaces one wherever one is used, and is compared with one on the same env seeds (``recipes/demo.py``,
    ``benchmarks/bench_skill_planner.py``); it imagines nothing and needs no reward model. A skill is drawn among
    those the dynamics reports usable (:attr:`~torchrl_sileo.RotationWorldModel.usable_mask`) and that the input's
    ``mask`` entry (``"skill_mask"``, written by :class:`~torchrl_sileo.SkillPruner`) allows, so in an env with
    the pruner it draws from the active skills whose rotations are fitted.

    Reference: the "random skills" baseline of the SILEO paper, section 4.

    Args:
        dynamics: a :class:`~torchrl_sileo.imagination.SkillDynamics` (:class:`~torchrl_sileo.RotationWorldModel`),
            or a plain TensorDict module reading the observation and the skill (then ``num_skills`` is required).

    Keyword Args:
        num_skills: number of skills, for a plain TensorDict module.
        horizon: length of the (uniform) warm-start logits it writes, as a :class:`DiscreteMPPIPlanner`'s.
            Defaults to 3.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_sileo import RotationWorldModel
        >>> model = RotationWorldModel(2, max_skills=3, normalization="none")
        >>> model.set_rotation(1, torch.eye(3))
        >>> UniformSkillPlanner(model)(TensorDict({"observation": torch.zeros(4, 2)}, [4]))["skill"]
        tensor([1, 1, 1, 1])
        >>> model.set_rotation(2, torch.eye(3))  # two usable skills; the env's mask allows only skill 2
        >>> mask = torch.tensor([True, False, True]).expand(4, 3)
        >>> UniformSkillPlanner(model)(TensorDict({"observation": torch.zeros(4, 2), "skill_mask": mask}, [4]))["skill"]
        tensor([2, 2, 2, 2])
    """

    def __init__(self, dynamics: SkillDynamics | TensorDictModuleBase, *, num_skills: int | None = None,
                 horizon: int = 3) -> None:  # fmt: skip
        super().__init__(dynamics, None, num_skills=num_skills, horizon=horizon, num_samples=1, num_elites=1)

    def _plan(self, inputs: _Inputs, explore: bool) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.multinomial(inputs.usable.to(inputs.observation.dtype), 1).squeeze(1), torch.zeros_like(
            inputs.logits
        )
