"""Discrete MPPI planning over sequences of skills (SILEO paper, section 3.2 and section 4).

One component per module, as torchrl's ``torchrl.modules.planners``: :mod:`~torchrl_sileo.planners.mppi` holds
:class:`DiscreteMPPIPlanner` and its search, :mod:`~torchrl_sileo.planners.prefix_tree` the deduplicating
prefix tree it scores with, :mod:`~torchrl_sileo.planners.inputs` its argument, key and input checks (and
:class:`TakesLatent`), :mod:`~torchrl_sileo.planners.uniform` the :class:`UniformSkillPlanner` baseline.
"""

from __future__ import annotations

from torchrl_sileo.planners.inputs import TakesLatent
from torchrl_sileo.planners.mppi import TERMINALS, DiscreteMPPIPlanner
from torchrl_sileo.planners.uniform import UniformSkillPlanner

__all__ = ["TERMINALS", "DiscreteMPPIPlanner", "TakesLatent", "UniformSkillPlanner"]
