"""Skills: clustering of actions into primitives, the skill library, pruning (Algorithm 1) and the SkillPruner."""

from __future__ import annotations

from torchrl_sileo.skills.clustering import KMedoidsResult, kmedoids
from torchrl_sileo.skills.data import primitive_transitions, recent_transitions
from torchrl_sileo.skills.hook import SkillPruningHook
from torchrl_sileo.skills.library import SkillLibrary
from torchrl_sileo.skills.pruner import SkillPruner
from torchrl_sileo.skills.pruning import PruningConfig, PruningSummary, prune_skills

__all__ = [
    "KMedoidsResult",
    "PruningConfig",
    "PruningSummary",
    "SkillLibrary",
    "SkillPruner",
    "SkillPruningHook",
    "kmedoids",
    "primitive_transitions",
    "prune_skills",
    "recent_transitions",
]
