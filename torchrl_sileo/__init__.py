"""torchrl-sileo: SILEO skills as rotations in SO(d), as TorchRL components."""

from __future__ import annotations

__version__ = "0.1.0"

from torchrl_sileo.skills.clustering import KMedoidsResult, kmedoids  # noqa: F401
from torchrl_sileo.skills.library import SkillLibrary  # noqa: F401
from torchrl_sileo.skills.pruner import SkillPruner  # noqa: F401
from torchrl_sileo.skills.pruning import PruningConfig, PruningSummary, SkillPruningHook, prune_skills  # noqa: F401
