"""The SO(d) geometry core of SILEO: sphere maps, Wahba's problem, composition, products with points, distances
and matching.

Pure, batched functions on ``torch`` tensors (paper, sections 2, 3.1, 3.3, appendices A.1 and A.3).
"""

from __future__ import annotations

from torchrl_sileo.geometry.distances import (
    chordal_distance,
    geodesic_distance,
    pairwise_geodesic_distance,
    rotation_angles,
)
from torchrl_sileo.geometry.matching import SkillMatching, match_skills, task_distance
from torchrl_sileo.geometry.products import product_path, rotate_points
from torchrl_sileo.geometry.rotations import compose, invert, project_to_so, random_rotation
from torchrl_sileo.geometry.sphere import (
    SphereMap,
    from_sphere,
    from_sphere_geodesic,
    sphere_map,
    to_sphere,
    to_sphere_geodesic,
)
from torchrl_sileo.geometry.wahba import RotationAccumulator, solve_wahba, wahba

__all__ = [
    "RotationAccumulator",
    "SkillMatching",
    "SphereMap",
    "chordal_distance",
    "compose",
    "from_sphere",
    "from_sphere_geodesic",
    "geodesic_distance",
    "invert",
    "match_skills",
    "pairwise_geodesic_distance",
    "product_path",
    "project_to_so",
    "random_rotation",
    "rotation_angles",
    "rotate_points",
    "solve_wahba",
    "sphere_map",
    "task_distance",
    "to_sphere",
    "to_sphere_geodesic",
    "wahba",
]
