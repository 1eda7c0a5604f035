"""Skills: clustering of actions into primitives, the skill library and the SkillPruner transform."""

from __future__ import annotations

from torchrl_sileo.skills.clustering import KMedoidsResult, kmedoids

__all__ = ["KMedoidsResult", "kmedoids"]
