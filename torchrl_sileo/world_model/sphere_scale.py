"""The sphere scale of a :class:`~torchrl_sileo.RotationWorldModel` chosen from its training transitions.

The sphere map's scale decides where standardised observations land on S^d (near the pole, around the equator,
or squashed against the far pole), and so how well one rotation per skill explains them: on DMControl data it
moves the held-out error by up to 1.6x (``benchmarks/sphere_scale.md``). :func:`choose_sphere_scale` picks it
from a grid by held-out-within-training error, as the identity prior was chosen, and refits the rotations
under it. The embedding keeps owning the scale (:attr:`~torchrl_sileo.SphereEmbedding.sphere_scale`, saved in
its ``state_dict``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

from torchrl_sileo._validation import check_integer, check_real
from torchrl_sileo.embedding import SphereEmbedding
from torchrl_sileo.geometry.products import product_path, rotate_points
from torchrl_sileo.geometry.sphere import SPHERE_MAPS
from torchrl_sileo.world_model import inputs
from torchrl_sileo.world_model.model import RotationWorldModel
from torchrl_sileo.world_model.primitives import PrimitiveRotations

__all__ = ["SphereScaleChoice", "choose_sphere_scale", "default_sphere_scales"]

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class SphereScaleChoice:
    """What :func:`choose_sphere_scale` decided.

    Attributes:
        sphere_scale: the chosen scale (now the model's).
        candidates: the scales compared, in the order given.
        scores: per candidate, the validation 1-step squared error over that of "no change", pooled over folds
            (lower is better; 1 is no better than no change).
        folds: the number of folds.
        by_episode: whether the folds split episodes (``True``) or contiguous runs of transitions.
    """

    sphere_scale: float
    candidates: tuple[float, ...]
    scores: tuple[float, ...]
    folds: int
    by_episode: bool


def default_sphere_scales(observation_dim: int) -> tuple[float, ...]:
    """The default grid of :func:`choose_sphere_scale`: ``sqrt(d) * {1/4, 1/2, 1, 2}`` and 1, ascending.

    Examples:
        >>> [round(s, 3) for s in default_sphere_scales(16)]
        [1.0, 2.0, 4.0, 8.0]
        >>> [round(s, 3) for s in default_sphere_scales(24)]
        [1.0, 1.225, 2.449, 4.899, 9.798]
    """
    root = math.sqrt(check_integer("observation_dim", observation_dim))
    return tuple(sorted({1.0, *(root * f for f in (0.25, 0.5, 1.0, 2.0))}))


def choose_sphere_scale(
    model: RotationWorldModel,
    transitions: TensorDictBase,
    skills: torch.Tensor | Sequence[int] | None = None,
    *,
    candidates: Sequence[float] | None = None,
    episode: torch.Tensor | None = None,
    folds: int = 3,
    sphere_map: str | None = None,
) -> SphereScaleChoice:
    """Choose the model's sphere scale from ``transitions`` by held-out-within-training error, then refit on all.

    The transitions are split into ``folds`` folds: by episode when ``episode`` ids are given (contiguous blocks
    of the episodes in the order of their ids), else into contiguous runs of the transitions in the order given
    (time order, for a replay buffer's). For each candidate scale and each fold, the rotations of the skills are
    fitted on the other folds as :meth:`RotationWorldModel.fit` fits them (the model's identity prior and
    forgetting), a skill predicts where the refitted model will (its usability rule, the count taken on all
    ``transitions``; no change otherwise), and the fold's 1-step squared error in standardised units is divided
    by that of "no change". The candidate with the lowest pooled ratio becomes
    :attr:`SphereEmbedding.sphere_scale` (on a tie, the current scale if it is a candidate, else the first) and
    the rotations of ``skills`` are refitted on all ``transitions`` (:meth:`RotationWorldModel.fit`). The
    model's normalisation is used as it is: fit it first. The cost is one accumulation and one batched SVD per
    candidate and fold.

    Args:
        model: the :class:`~torchrl_sileo.RotationWorldModel` whose sphere scale is chosen.
        transitions: labelled primitive transitions under the model's keys, any batch shape.
        skills: the primitive slots refitted (default: those the transitions are labelled with), as for
            :meth:`RotationWorldModel.fit`.

    Keyword Args:
        candidates: the scales compared (default :func:`default_sphere_scales`), positive.
        episode: integer episode ids of the transitions' batch shape; ``None``: contiguous folds.
        folds: the number of folds, at least 2. Defaults to 3.
        sphere_map: as for :meth:`RotationWorldModel.fit`, the map the transitions are embedded with instead of
            the model's.

    Returns:
        A :class:`SphereScaleChoice`.

    Raises:
        ValueError: naming the argument, for a model without a :class:`~torchrl_sileo.SphereEmbedding`, an
            empty grid, a non-positive or non-finite candidate, ``folds`` below 2, episode ids of the wrong shape
            or dtype, a fold without transitions, or transitions that :meth:`RotationWorldModel.fit` refuses;
            nothing changes then.

    Examples:
        >>> import torch
        >>> from torchrl_sileo import RotationWorldModel, SphereEmbedding
        >>> # a planted world: observations rotate exactly on the sphere of scale 3
        >>> truth = SphereEmbedding(4, sphere_scale=3.0, normalization="none")
        >>> g = torch.Generator().manual_seed(0)
        >>> a = torch.randn(5, 5, generator=g)
        >>> r = torch.linalg.matrix_exp(0.2 * (a - a.T))
        >>> x = torch.randn(300, 4, generator=g)
        >>> x_next = truth.unembed(truth.embed(x) @ r.T)
        >>> model = RotationWorldModel(4, 1, normalization="none", identity_prior=0.0)
        >>> skill = torch.zeros(300, dtype=torch.long)
        >>> choice = choose_sphere_scale(model, model.transitions_batch(x, skill, x_next),
        ...                              candidates=(1.0, 3.0, 9.0))
        >>> choice.sphere_scale, model.embedding.sphere_scale, torch.allclose(model.rotations[0], r, atol=1e-3)
        (3.0, 3.0, True)
    """
    # ---- validate everything before anything changes
    if not isinstance(model.embedding, SphereEmbedding):
        raise ValueError(
            f"model must embed observations with a SphereEmbedding (a sphere map with a scale), got "
            f"{type(model.embedding).__name__}."
        )
    skill, x, x_next, _, skills = inputs.check_fit(model, transitions, skills, sphere_map, None)
    grid = default_sphere_scales(model.observation_dim) if candidates is None else tuple(candidates)
    if not grid:
        raise ValueError("candidates must hold at least one sphere scale, got an empty sequence.")
    grid = tuple(
        check_real(f"candidates[{i}]", c, minimum=0.0, open_minimum=True) for i, c in enumerate(grid)
    )
    folds = check_integer("folds", folds, minimum=2)
    fold = _folds(transitions, episode, skill.shape[0], folds).to(skill.device)

    # ---- score each candidate on each fold
    embedding = model.embedding
    sphere = SPHERE_MAPS[sphere_map or embedding.sphere_map_name]
    loc, scale = embedding.loc.to(x), embedding.scale.to(x)
    z, z_next = (x - loc) / scale, (x_next - loc) / scale
    base = (z - z_next).pow(2).sum(-1)
    # a skill predicts in a fold when the refitted model will predict with it: the usability rule's count is
    # that of all the transitions, not of the fold's share
    enough = torch.bincount(skill, minlength=model.max_skills) >= model.primitives.min_transitions
    scores = []
    for s in grid:
        y, y_next = sphere.to_sphere(z, s), sphere.to_sphere(z_next, s)
        error = torch.zeros((), dtype=z.dtype, device=z.device)
        for f in range(folds):
            fit, held = fold != f, fold == f
            slots = _fitted_slots(model, skill[fit], y[fit], y_next[fit])
            k = skill[held]
            transposed = slots.rotations.mT.contiguous()
            path = product_path(int(held.sum()), slots.num_slots, slots.sphere_dim)
            predicted = sphere.from_sphere(rotate_points(y[held], k, transposed, path), s)
            predicted = torch.where((slots.usable & enough)[k, None], predicted, z[held])
            error = error + (predicted - z_next[held]).pow(2).sum()
        scores.append(float(error / base.sum().clamp_min(torch.finfo(base.dtype).tiny)))
    # ties (e.g. no skill usable in any fold: every score 1) keep the current scale when it is a candidate
    current = embedding.sphere_scale
    best = min(range(len(grid)), key=lambda i: (not math.isfinite(scores[i]), scores[i], grid[i] != current))

    # ---- the choice, and the refit on all transitions
    embedding.sphere_scale = grid[best]
    model.fit(transitions, skills, sphere_map=sphere_map)
    log.info("sphere scale %.4g chosen from %s (scores %s)", grid[best], grid, [round(v, 4) for v in scores])
    return SphereScaleChoice(grid[best], grid, tuple(scores), folds, episode is not None)


def _folds(transitions: TensorDictBase, episode: torch.Tensor | None, count: int, folds: int) -> torch.Tensor:
    """The fold of each flattened transition: blocks of episodes, or contiguous runs without episode ids."""
    if episode is None:
        if count < folds:
            raise ValueError(
                f"transitions must hold at least folds={folds} transitions (one per fold), got {count}."
            )
        return torch.arange(count) * folds // count
    if (
        not isinstance(episode, torch.Tensor)
        or episode.dtype.is_floating_point
        or episode.dtype == torch.bool
    ):
        got = episode.dtype if isinstance(episode, torch.Tensor) else type(episode).__name__
        raise ValueError(f"episode must be an integer tensor of episode ids, got {got}.")
    if episode.shape != transitions.batch_size:
        raise ValueError(
            f"episode must have the transitions' batch shape {tuple(transitions.batch_size)}, "
            f"got {tuple(episode.shape)}."
        )
    ids, index = torch.unique(episode.reshape(-1).cpu(), return_inverse=True)
    if len(ids) < folds:
        raise ValueError(
            f"episode must hold at least folds={folds} distinct episodes (one per fold), got {len(ids)}."
        )
    return (index * folds // len(ids)).to(episode.device)


def _fitted_slots(
    model: RotationWorldModel, skill: torch.Tensor, y: torch.Tensor, y_next: torch.Tensor
) -> PrimitiveRotations:
    """Fresh primitive rotations with the model's prior and forgetting, fitted on ``y -> y_next`` as ``model.fit``
    fits; usable when fitted and unique (unless the model allows otherwise), whatever their count."""
    own = model.primitives
    slots = PrimitiveRotations(
        own.num_slots, own.sphere_dim, forgetting=own.forgetting, identity_prior=own.identity_prior,
        min_transitions=0, allow_non_unique=own.allow_non_unique,
        dtype=own.rotations.dtype, device=own.rotations.device,
    )  # fmt: skip
    slots.add(skill, y, y_next)
    slots.solve()
    return slots
