"""SILEO's dynamics model: one rotation of the observation sphere per primitive skill (paper, 3.1-3.2, A.3, A.4).

- :class:`RotationWorldModel` (``model.py``) predicts: it embeds observations on the sphere, rotates them by the
  skill's rotation (a composite's is the product of its primitives' rotations, derived from the
  :class:`~torchrl_sileo.skills.SkillLibrary` it reads) and maps them back.
- :class:`PrimitiveRotations` (``primitives.py``) learns: one rotation per primitive slot, solved from its Wahba
  statistics under an identity prior, and the rule that makes it usable.
- :class:`SubspaceRotations` (``subspace.py``) is that learner with every rotation turning one shared
  subspace, ``I + U (Q_k - I) U^T``: fewer parameters per skill and a cheaper prediction.
- ``composites.py`` derives every skill's primitive sequence, duration, usability and rotation from the library
  and the primitives (a composite's rotation is the product of its primitives').
- ``inputs.py`` validates what the model is given, so that a bad batch raises before anything changes.
- ``sphere_scale.py`` chooses the embedding's sphere scale from training transitions
  (:func:`choose_sphere_scale`, held-out-within-training error) and refits the rotations under it.
- ``compat.py`` keeps old checkpoints loading and the attributes that moved to ``primitives`` as deprecated aliases.
"""

from __future__ import annotations

from torchrl_sileo.world_model.model import RotationWorldModel
from torchrl_sileo.world_model.primitives import PrimitiveRotations
from torchrl_sileo.world_model.sphere_scale import (
    SphereScaleChoice,
    choose_sphere_scale,
    default_sphere_scales,
)
from torchrl_sileo.world_model.subspace import SubspaceRotations

__all__ = [
    "PrimitiveRotations",
    "RotationWorldModel",
    "SphereScaleChoice",
    "SubspaceRotations",
    "choose_sphere_scale",
    "default_sphere_scales",
]
