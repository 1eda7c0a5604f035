"""Skills: clustering of actions into primitives, the skill library and the SkillPruner transform."""

from __future__ import annotations

from torchrl_sileo.skills.clustering import KMedoidsResult, kmedoids
from torchrl_sileo.skills.library import SkillLibrary
from torchrl_sileo.skills.pruner import SkillPruner
from torchrl_sileo.skills.pruning import PruningConfig, PruningSummary, SkillPruningHook, prune_skills

__all__ = [
    "KMedoidsResult",
    "PruningConfig",
    "PruningSummary",
    "SkillLibrary",
    "SkillPruner",
    "SkillPruningHook",
    "kmedoids",
    "prune_skills",
]
