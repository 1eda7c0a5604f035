"""torchrl-sileo: SILEO skills as rotations in SO(d), as TorchRL components."""

from __future__ import annotations

from torchrl_sileo.agents import (
    ActionRotationDynamics,
    BatchedTdMpc2Planner,
    SileoAgent,
    SkillActionValue,
    SkillPolicy,
    SkillReward,
    SkillValue,
    StateRotationDynamics,
    TdMpc2Agent,
    make_tdmpc2_modules,
    with_rotation_dynamics,
)
from torchrl_sileo.embedding import SphereEmbedding
from torchrl_sileo.envs import ImaginedSkillEnv
from torchrl_sileo.factoring import FactoringResult, factor_rotation, fit_target_rotation, sequence_rotation
from torchrl_sileo.geometry import (
    RotationAccumulator,
    chordal_distance,
    compose,
    from_sphere,
    geodesic_distance,
    invert,
    match_skills,
    pairwise_geodesic_distance,
    project_to_so,
    random_rotation,
    rotation_angles,
    sphere_map,
    task_distance,
    to_sphere,
    wahba,
)
from torchrl_sileo.imagination import SkillDynamics, SkillModule, imagine_step, prediction_error, rollout
from torchrl_sileo.latent import (
    GeneratorRotations,
    LatentModelTrainer,
    LatentRotationLoss,
    LearnedSphereEmbedding,
    SimplexSphere,
)
from torchrl_sileo.objectives import GeodesicLoss
from torchrl_sileo.planners import DiscreteMPPIPlanner, UniformSkillPlanner
from torchrl_sileo.reward_model import QuadraticRewardModel
from torchrl_sileo.skills import (
    KMedoidsResult,
    PruningConfig,
    PruningSummary,
    SkillLibrary,
    SkillPruner,
    SkillPruningHook,
    kmedoids,
    prune_skills,
)
from torchrl_sileo.transfer import (
    BasisChange,
    SkillSet,
    SkillTransfer,
    estimate_basis_change,
    match_skill_sets,
    substitute_skills,
)
from torchrl_sileo.world_model import (
    RotationWorldModel,
    SphereScaleChoice,
    SubspaceRotations,
    choose_sphere_scale,
)

__version__ = "0.1.0"

__all__ = [
    "ActionRotationDynamics",
    "BasisChange",
    "BatchedTdMpc2Planner",
    "DiscreteMPPIPlanner",
    "FactoringResult",
    "GeneratorRotations",
    "GeodesicLoss",
    "ImaginedSkillEnv",
    "KMedoidsResult",
    "LatentModelTrainer",
    "LatentRotationLoss",
    "LearnedSphereEmbedding",
    "PruningConfig",
    "QuadraticRewardModel",
    "PruningSummary",
    "RotationAccumulator",
    "RotationWorldModel",
    "SileoAgent",
    "SimplexSphere",
    "SkillActionValue",
    "SkillLibrary",
    "SkillPolicy",
    "SkillPruner",
    "SkillPruningHook",
    "SkillReward",
    "SkillDynamics",
    "SkillModule",
    "SkillSet",
    "SkillTransfer",
    "SkillValue",
    "SphereEmbedding",
    "SphereScaleChoice",
    "StateRotationDynamics",
    "SubspaceRotations",
    "TdMpc2Agent",
    "UniformSkillPlanner",
    "choose_sphere_scale",
    "chordal_distance",
    "compose",
    "estimate_basis_change",
    "factor_rotation",
    "fit_target_rotation",
    "from_sphere",
    "geodesic_distance",
    "imagine_step",
    "invert",
    "kmedoids",
    "make_tdmpc2_modules",
    "match_skill_sets",
    "match_skills",
    "pairwise_geodesic_distance",
    "prediction_error",
    "project_to_so",
    "prune_skills",
    "random_rotation",
    "rollout",
    "rotation_angles",
    "sequence_rotation",
    "sphere_map",
    "substitute_skills",
    "task_distance",
    "to_sphere",
    "wahba",
    "with_rotation_dynamics",
]
