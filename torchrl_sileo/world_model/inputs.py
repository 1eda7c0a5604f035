"""The input checks of :class:`~torchrl_sileo.RotationWorldModel`: each raises a ``ValueError`` that names the
key and the offending value before any state changes."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase

from torchrl_sileo._validation import check_finite_tensor, check_one_of

if TYPE_CHECKING:
    from torchrl_sileo.world_model.model import RotationWorldModel


def read(tensordict: TensorDictBase, key) -> torch.Tensor:
    """``tensordict[key]``, or a ``ValueError`` saying that the key is missing (and which keys there are)."""
    value = tensordict.get(key, None)
    if value is None:
        keys = sorted(str(k) for k in tensordict.keys(True, True))
        raise ValueError(f"{key!r} is missing from the input tensordict (its keys: {keys}).")
    return value


def unusable_reasons(model: RotationWorldModel, skills: torch.Tensor) -> str:
    """Why each of ``skills`` may not be predicted with: for each primitive it executes, whether it was never
    fitted, its fit was not unique, or it had too few transitions (how many of how many needed)."""
    prims, lib = model.primitives, model.library
    fitted, unique, counts = prims.fitted.tolist(), prims.unique.tolist(), prims.transitions.tolist()
    planted, needed = prims.planted.tolist(), prims.min_transitions

    def primitive(p: int) -> str | None:
        if not fitted[p]:
            return "never fitted"
        reasons = []
        if not (unique[p] or prims.allow_non_unique):
            reasons.append("its rotation is not unique")
        if not planted[p] and counts[p] < needed:
            reasons.append(f"too few transitions ({int(counts[p])} of the {needed} needed)")
        return " and ".join(reasons) or None

    out = []
    for k in skills.tolist():
        if lib is not None and not bool(lib.active[k]):
            out.append(f"{k}: not an active skill of the library")
            continue
        steps = [k] if lib is None else [p for p in lib.sequence[k].tolist() if p >= 0]
        why = [(p, primitive(p)) for p in dict.fromkeys(steps)]
        why = [(p, w) for p, w in why if w is not None]
        if steps == [k]:
            out.append(f"{k}: {why[0][1] if why else 'not usable'}")
        else:
            out.append(f"{k}: composite whose " + "; ".join(f"primitive {p} was {w}" if w == "never fitted"
                                                            else f"primitive {p}: {w}" for p, w in why))  # fmt: skip
    return "; ".join(out)


def check_prediction(
    model: RotationWorldModel, observation: torch.Tensor, skill: torch.Tensor
) -> torch.Tensor:
    """Validate an observation ``(..., d)`` and usable skill indices of its batch shape; return the skills (long).

    One host synchronisation when the inputs are valid (the checks are reduced together).
    """
    key, dim, count = model.tensor_keys, model.observation_dim, model.max_skills
    if not torch.is_floating_point(observation) or observation.ndim == 0:
        raise ValueError(
            f"{key.observation!r} must be a floating tensor of shape (..., {dim}), got "
            f"{observation.dtype} of shape {tuple(observation.shape)}."
        )
    if observation.shape[-1] != dim:
        raise ValueError(f"{key.observation!r} must have shape (..., {dim}), got {tuple(observation.shape)}.")
    skill = check_skill(model, skill, observation.shape[:-1])
    valid = torch.isfinite(observation).all()
    if skill.numel():
        usable = model._composites.cached_usable()
        valid &= ((skill >= 0) & (skill < count)).all() & usable[skill.clamp(0, count - 1)].all()
    if bool(valid):
        return skill
    check_finite_tensor(repr(key.observation), observation)
    if int(skill.min()) < 0 or int(skill.max()) >= count:
        raise ValueError(f"{key.skill!r} must be in [0, {count}), got {skill.unique().tolist()}.")
    bad = skill[~usable[skill]].unique()
    raise ValueError(
        f"{key.skill!r} holds skills that are not usable: {bad.tolist()} ({unusable_reasons(model, bad)})."
    )


def check_skill(model: RotationWorldModel, skill: torch.Tensor, batch_shape: torch.Size) -> torch.Tensor:
    """Integer skill indices of ``batch_shape`` (a trailing singleton dimension squeezed), as long tensors."""
    name = repr(model.tensor_keys.skill)
    if not isinstance(skill, torch.Tensor) or skill.dtype.is_floating_point or skill.dtype == torch.bool:
        got = skill.dtype if isinstance(skill, torch.Tensor) else type(skill).__name__
        raise ValueError(f"{name} must hold integer skill indices, got {got}.")
    if skill.shape == (*batch_shape, 1) and skill.shape != batch_shape:
        skill = skill.squeeze(-1)
    if skill.shape != batch_shape:
        raise ValueError(
            f"{name} must have the observation's batch shape {tuple(batch_shape)}, got {tuple(skill.shape)}."
        )
    return skill.to(device=model.primitives.fitted.device, dtype=torch.long)


def check_primitives(model: RotationWorldModel, skill: torch.Tensor, name: str) -> None:
    """Check that ``skill`` names slots in range that are primitives of the model's library (if any)."""
    if skill.numel() and (int(skill.min()) < 0 or int(skill.max()) >= model.max_skills):
        raise ValueError(f"{name} must be in [0, {model.max_skills}), got {skill.unique().tolist()}.")
    lib = model.library
    if lib is not None and skill.numel():
        primitive = (lib.length == 1) & (lib.parent < 0) & (lib.active | lib.referenced())
        bad = ~primitive.to(skill.device)[skill]
        if bool(bad.any()):
            raise ValueError(
                f"{name} must name primitive skills of the library, got {skill[bad].unique().tolist()}."
            )


def check_transitions(
    model: RotationWorldModel, tensordict: TensorDictBase, weights: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """The validated ``(skill, before, after, weights)`` of a batch of primitive transitions, flattened, in the
    model's dtype."""
    key, dim = model.tensor_keys, model.observation_dim
    before, after = read(tensordict, key.observation), read(tensordict, key.next_observation)
    for name, value in ((key.observation, before), (key.next_observation, after)):
        check_finite_tensor(repr(name), value)
        if value.ndim == 0 or value.shape[-1] != dim:
            raise ValueError(f"{name!r} must have shape (..., {dim}), got {tuple(value.shape)}.")
    if after.shape != before.shape:
        raise ValueError(
            f"{key.next_observation!r} must have the shape of {key.observation!r} {tuple(before.shape)}, "
            f"got {tuple(after.shape)}."
        )
    skill = check_skill(model, read(tensordict, key.skill), before.shape[:-1]).reshape(-1)
    check_primitives(model, skill, repr(key.skill))
    reference = model.rotations
    if weights is not None:
        if weights.shape != before.shape[:-1]:
            raise ValueError(
                f"weights must have shape {tuple(before.shape[:-1])}, got {tuple(weights.shape)}."
            )
        check_finite_tensor("weights", weights)
        if bool((weights < 0).any()):
            raise ValueError("weights must be non-negative, got negative values.")
        weights = weights.reshape(-1).to(reference)
    flat = (before.reshape(-1, dim).to(reference.dtype), after.reshape(-1, dim).to(reference.dtype))
    return skill, *flat, weights


def check_fit(
    model: RotationWorldModel,
    tensordict: TensorDictBase,
    skills: torch.Tensor | Sequence[int] | None,
    sphere_map: str | None,
    weights: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """The validated ``(skill, before, after, weights)`` of :meth:`~torchrl_sileo.RotationWorldModel.fit`'s
    transitions (:func:`check_transitions`) and the primitive slots ``skills`` it restarts (default: those the
    transitions are labelled with), which must hold every transition's skill."""
    skill, before, after, weights = check_transitions(model, tensordict, weights)
    if sphere_map is not None:
        check_one_of("sphere_map", sphere_map, ("stereographic", "geodesic"))
    skills = skill.unique() if skills is None else model.primitives.indices(skills, "skills")
    check_primitives(model, skills, "skills")
    if not bool(torch.isin(skill, skills).all()):
        raise ValueError(f"the transitions' skills must be among skills {skills.tolist()}.")
    return skill, before, after, weights, skills


def check_embedding(embedding, observation_dim: int, **sphere_options) -> None:
    """Validate an embedding given to the model: one of the two kinds, of the model's observation size, and no
    sphere option beside it (the embedding owns its map)."""
    from torchrl_sileo.embedding import SphereEmbedding
    from torchrl_sileo.latent.embedding import LearnedSphereEmbedding
    from torchrl_sileo.latent.simplex import SimplexSphere

    if not isinstance(embedding, SphereEmbedding | LearnedSphereEmbedding | SimplexSphere):
        raise ValueError(
            "embedding must be a SphereEmbedding, a LearnedSphereEmbedding or a SimplexSphere, got "
            f"{type(embedding).__name__}."
        )
    if embedding.observation_dim != observation_dim:
        raise ValueError(
            f"embedding must embed observations of size observation_dim={observation_dim}, got an embedding of "
            f"observation_dim={embedding.observation_dim}."
        )
    defaults = {"sphere_map": "stereographic", "sphere_scale": None, "normalization": "running"}
    given = sorted(name for name, value in sphere_options.items() if value != defaults[name])
    if given:
        raise ValueError(f"{', '.join(given)} cannot be set beside embedding: the embedding owns its map.")


def check_primitive_learner(primitives, max_skills: int, sphere_dim: int) -> None:
    """Validate a learner of the primitive rotations given to the model: its slots and its points' size."""
    from torchrl_sileo.world_model.primitives import PrimitiveRotations

    if not isinstance(primitives, PrimitiveRotations):
        raise ValueError(
            "primitives must be a PrimitiveRotations or a GeneratorRotations, got "
            f"{type(primitives).__name__}."
        )
    if (primitives.num_slots, primitives.sphere_dim) != (max_skills, sphere_dim):
        raise ValueError(
            f"primitives must have {max_skills} slots of sphere_dim {sphere_dim} (the model's skills and its "
            f"embedding's points), got {primitives.num_slots} slots of sphere_dim {primitives.sphere_dim}."
        )
