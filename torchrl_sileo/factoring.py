"""Factoring a target rotation into a short sequence of skills (paper, section 3.4).

The paper recasts long-horizon planning as an approximate factoring problem: given a rotation ``S`` for a task or
sub-task (fitted by Wahba's problem from matched start and goal observations), find skills whose product
approximates ``S``, using the geodesic distance as the objective of a (reversed) hill climber; the paper leaves
concrete implementations to future work. :func:`factor_rotation` searches skill sequences of length up to
``max_length``:

- ``search="beam"`` (default): a beam search, each depth extending every kept sequence by every allowed skill
  and keeping the ``beam_width`` best; exhaustive when ``beam_width >= K ** (max_length - 1)``;
- ``search="hill_climb"``: the paper's hill climber, best single-position substitutions from random sequences of
  each length;
- ``search="random"``: the best of ``samples`` uniformly random sequences of ``max_length`` skills (a baseline).

Sequences are scored by ``score="geodesic"`` (the geodesic distance of their product to the target) or
``score="points"`` (Wahba's cost on matched sphere points ``sum_i |R p(start_i) - p(goal_i)|^2``, which weighs
only the directions the points occupy). :func:`fit_target_rotation` fits the target from matched observations
in a world model's embedding, :func:`sequence_rotation` is the product of a sequence and :func:`matched_windows`
takes matched start and goal observations from a replay buffer. ``recipes/factoring.py`` shows what they find.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple, Protocol

import torch
from tensordict import TensorDictBase

from torchrl_sileo._validation import check_integer, check_one_of
from torchrl_sileo.geometry import compose, geodesic_distance, wahba
from torchrl_sileo.geometry._checks import check_rotation

__all__ = [
    "FactoringResult",
    "factor_rotation",
    "fit_target_rotation",
    "matched_windows",
    "sequence_rotation",
]

SEARCHES = ("beam", "hill_climb", "random")
SCORES = ("geodesic", "points")


class _SphereEmbedding(Protocol):
    def embed(self, observation: torch.Tensor) -> torch.Tensor: ...


class FactoringResult(NamedTuple):
    """The best sequence found (skill indices, first executed first), its score, the best per length, and the
    number of sequences scored.

    ``distance`` is the geodesic distance to the target with ``score="geodesic"``, Wahba's cost otherwise;
    ``best_per_length[l]`` is the best score found with exactly ``l`` skills (``l = 0`` is the identity; ``nan``
    for a length the search did not try).
    """

    sequence: list[int]
    distance: float
    best_per_length: list[float]
    scored: int


def factor_rotation(
    target: torch.Tensor,
    skills: torch.Tensor,
    *,
    max_length: int = 4,
    beam_width: int = 32,
    mask: torch.Tensor | None = None,
    search: str = "beam",
    score: str = "geodesic",
    points: tuple[torch.Tensor, torch.Tensor] | None = None,
    restarts: int = 4,
    samples: int = 1024,
    generator: torch.Generator | None = None,
) -> FactoringResult:
    """Find a sequence of skills whose rotation product ``R_sL ... R_s1`` is closest to ``target``.

    Args:
        target: ``(n, n)`` rotation to factor (with ``score="points"``, only its size is used).
        skills: ``(K, n, n)`` skill rotations.

    Keyword Args:
        max_length: longest sequence considered.
        beam_width: sequences kept per depth (``search="beam"``).
        mask: optional ``(K,)`` boolean tensor of the skills that may be used.
        search: ``"beam"``, ``"hill_climb"`` or ``"random"`` (module docstring).
        score: ``"geodesic"`` or ``"points"``.
        points: ``(start, goal)`` matched ``(N, n)`` sphere points, for ``score="points"``.
        restarts: random starts per length of the hill climber.
        samples: random sequences of ``search="random"``.
        generator: the random draws of the hill climber and of the random search.

    Returns:
        A :class:`FactoringResult`; the best sequence may be shorter than ``max_length`` (or empty).

    Examples:
        >>> import torch
        >>> from torchrl_sileo.factoring import factor_rotation
        >>> from torchrl_sileo.geometry import random_rotation
        >>> skills = random_rotation(4, (5,), generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        >>> target = skills[3] @ skills[1] @ skills[4]       # skill 4, then 1, then 3
        >>> result = factor_rotation(target, skills, max_length=3)
        >>> result.sequence, result.distance < 1e-9
        ([4, 1, 3], True)
    """
    n = check_rotation(target, "target")
    if target.ndim != 2:
        raise ValueError(f"target must have shape (n, n), got {tuple(target.shape)}.")
    if skills.ndim != 3 or check_rotation(skills, "skills") != n:
        raise ValueError(f"skills must have shape (K, {n}, {n}), got {tuple(skills.shape)}.")
    max_length = check_integer("max_length", max_length)
    beam_width = check_integer("beam_width", beam_width)
    check_one_of("search", search, SEARCHES)
    cost = _cost(target, score, points)
    allowed = torch.arange(skills.shape[0], device=skills.device)
    if mask is not None:
        if mask.shape != skills.shape[:1] or mask.dtype != torch.bool:
            raise ValueError(
                f"mask must be a boolean tensor of shape ({skills.shape[0]},), got {mask.shape}."
            )
        allowed = allowed[mask]
        if allowed.numel() == 0:
            raise ValueError("mask allows no skill.")
    with torch.no_grad():
        if search == "beam":
            return _beam(cost, skills, allowed, max_length, beam_width)
        generator = generator if generator is not None else torch.Generator().manual_seed(0)
        if search == "hill_climb":
            return _hill_climb(
                cost, skills, allowed, max_length, check_integer("restarts", restarts), generator
            )
        return _random(cost, skills, allowed, max_length, check_integer("samples", samples), generator)


def _cost(target: torch.Tensor, score: str, points) -> Callable[[torch.Tensor], torch.Tensor]:
    """The score of products ``(..., n, n)``, lower is better."""
    check_one_of("score", score, SCORES)
    if score == "geodesic":
        return lambda products: geodesic_distance(products, target)
    if points is None:
        raise ValueError("score='points' needs points=(start, goal), the matched sphere points.")
    start, goal = points
    if start.ndim != 2 or start.shape != goal.shape or start.shape[-1] != target.shape[-1]:
        raise ValueError(
            f"points must be two (N, {target.shape[-1]}) tensors, got {tuple(start.shape)} and {tuple(goal.shape)}."
        )
    # sum_i |R start_i - goal_i|^2 = const - 2 <R, B> with B = sum_i goal_i start_i^T: minimise -<R, B>.
    profile = (goal.mT @ start).to(target.dtype)
    return lambda products: -(products * profile).sum((-2, -1))


def _beam(cost, skills, allowed, max_length, beam_width) -> FactoringResult:
    eye = torch.eye(skills.shape[-1], dtype=skills.dtype, device=skills.device)
    candidates = skills[allowed]
    best_distance, best_sequence = float(cost(eye)), []
    best_per_length, scored = [best_distance], 0
    beam = eye[None]
    sequences = torch.zeros(1, 0, dtype=torch.long, device=skills.device)
    for _ in range(max_length):
        products = candidates[None] @ beam[:, None]  # (beam, K, n, n): each skill applied after each sequence
        scores = cost(products).flatten()
        scored += scores.numel()
        keep = torch.argsort(scores)[:beam_width]
        beam = products.flatten(0, 1)[keep]
        sequences = torch.cat(
            [sequences[keep // candidates.shape[0]], allowed[keep % candidates.shape[0], None]], 1
        )
        depth_best = float(scores[keep[0]])
        best_per_length.append(depth_best)
        if depth_best < best_distance:
            best_distance, best_sequence = depth_best, sequences[0].tolist()
    return FactoringResult(best_sequence, best_distance, best_per_length, scored)


def _hill_climb(cost, skills, allowed, max_length, restarts, generator) -> FactoringResult:
    """Best-improvement local search: a move replaces the skill at one position; all ``length * K`` moves are
    scored at once (``suffix @ R_k @ prefix``) and the best is taken while it lowers the score."""
    num, n = allowed.numel(), skills.shape[-1]
    candidates = skills[allowed]
    best_distance = float(cost(torch.eye(n, dtype=skills.dtype, device=skills.device)))
    best_sequence, best_per_length, scored = [], [best_distance], 0
    for length in range(1, max_length + 1):
        length_best = float("inf")
        for _ in range(restarts):
            sequence = allowed[torch.randint(num, (length,), generator=generator)]
            current = float(cost(sequence_rotation(skills, sequence)))
            scored += 1
            while True:
                prefix = [sequence_rotation(skills, sequence[:i]) for i in range(length)]
                suffix = [sequence_rotation(skills, sequence[i + 1 :]) for i in range(length)]
                scores = cost(
                    torch.stack([suffix[i] @ candidates @ prefix[i] for i in range(length)])
                ).flatten()
                scored += scores.numel()
                move = int(scores.argmin())
                if float(scores[move]) >= current - 1e-12:
                    break
                sequence[move // num], current = allowed[move % num], float(scores[move])
            length_best = min(length_best, current)
            if current < best_distance:
                best_sequence, best_distance = sequence.tolist(), current
        best_per_length.append(length_best)
    return FactoringResult(best_sequence, best_distance, best_per_length, scored)


def _random(cost, skills, allowed, max_length, samples, generator) -> FactoringResult:
    index = allowed[torch.randint(allowed.numel(), (samples, max_length), generator=generator)]
    product = skills[index[:, 0]]
    for step in range(1, max_length):
        product = skills[index[:, step]] @ product
    scores = cost(product)
    best = int(scores.argmin())
    identity = float(cost(torch.eye(skills.shape[-1], dtype=skills.dtype, device=skills.device)))
    per_length = [identity] + [float("nan")] * (max_length - 1) + [float(scores[best])]
    return FactoringResult(index[best].tolist(), float(scores[best]), per_length, samples)


def beam_evaluations(num_skills: int, max_length: int, beam_width: int) -> int:
    """Sequences the beam search scores: ``min(beam_width, K ** (depth - 1)) * K`` per depth.

    Examples:
        >>> beam_evaluations(5, 3, 4)  # 5, then 4 x 5, then 4 x 5
        45
    """
    return sum(min(beam_width, num_skills**depth) * num_skills for depth in range(max_length))


def sequence_rotation(skills: torch.Tensor, sequence: Sequence[int] | torch.Tensor) -> torch.Tensor:
    """The rotation ``R_sL ... R_s1`` of executing ``sequence`` (first skill first); the identity when empty.

    Args:
        skills: ``(K, n, n)`` skill rotations.
        sequence: skill indices, first executed first.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.factoring import sequence_rotation
        >>> from torchrl_sileo.geometry import random_rotation
        >>> skills = random_rotation(3, (4,), generator=torch.Generator().manual_seed(0))
        >>> torch.allclose(sequence_rotation(skills, [2, 0]), skills[0] @ skills[2])
        True
        >>> torch.equal(sequence_rotation(skills, []), torch.eye(3))
        True
    """
    if skills.ndim != 3 or skills.shape[-1] != skills.shape[-2]:
        raise ValueError(f"skills must have shape (K, n, n), got {tuple(skills.shape)}.")
    index = torch.as_tensor(sequence, dtype=torch.long, device=skills.device).reshape(-1)
    if index.numel() and bool(((index < 0) | (index >= skills.shape[0])).any()):
        raise ValueError(f"sequence must hold skill indices in [0, {skills.shape[0]}), got {index.tolist()}.")
    rotation = torch.eye(skills.shape[-1], dtype=skills.dtype, device=skills.device)
    for skill in skills[index]:
        rotation = compose(rotation, skill)
    return rotation


def fit_target_rotation(
    start: torch.Tensor,
    goal: torch.Tensor,
    embedding: _SphereEmbedding | None = None,
    weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The rotation ``S`` of a task or sub-task, ``S p(start_i) ~ p(goal_i)`` in least squares (paper, 3.4).

    ``p`` is ``embedding.embed`` (of a :class:`~torchrl_sileo.RotationWorldModel`: its normalisation, then its
    sphere map), so ``S`` lives where the model's skill rotations do and can be factored into them with
    :func:`factor_rotation`. Without ``embedding``, ``start`` and ``goal`` are taken as points of the sphere
    already. ``S`` solves Wahba's problem on the matched pairs; it is unique once the pairs span at least
    ``n - 1`` directions of ``R^n`` (see :func:`~torchrl_sileo.geometry.wahba`).

    Args:
        start: ``(N, d)`` observations of the start region.
        goal: ``(N, d)`` matched observations of the goal region.
        embedding: object with an ``embed(observation)`` method (to S^d); ``None`` for sphere points.
        weights: optional non-negative ``(N,)`` weights of the pairs.

    Returns:
        ``(rotation, unique)``: the ``(n, n)`` rotation and a boolean scalar tensor.

    Examples:
        >>> import torch
        >>> from torchrl_sileo import RotationWorldModel
        >>> from torchrl_sileo.factoring import fit_target_rotation, factor_rotation
        >>> from torchrl_sileo.geometry import random_rotation
        >>> g = torch.Generator().manual_seed(0)
        >>> model = RotationWorldModel(4, max_skills=3, normalization="none", dtype=torch.float64)
        >>> for k, r in enumerate(random_rotation(5, (3,), generator=g, dtype=torch.float64)):
        ...     model.set_rotation(k, r)
        >>> start = torch.randn(10, 4, generator=g, dtype=torch.float64)
        >>> goal = model.predict(model.predict(start, torch.full((10,), 2)), torch.full((10,), 0))
        >>> target, unique = fit_target_rotation(start, goal, model)
        >>> factor_rotation(target, model.rotations, max_length=2).sequence, bool(unique)
        ([2, 0], True)
    """
    if start.ndim != 2 or goal.shape != start.shape:
        raise ValueError(
            f"start and goal must both have shape (N, d), got {tuple(start.shape)} and {tuple(goal.shape)}."
        )
    before = start if embedding is None else embedding.embed(start)
    after = goal if embedding is None else embedding.embed(goal)
    return wahba(before, after, weights, return_unique=True)


def matched_windows(data: TensorDictBase, length: int, window: int) -> list[dict[str, torch.Tensor]]:
    """Matched start and goal observations ``length`` agent steps apart, ``window`` starts at a time.

    ``data`` is a time-ordered ``(T,)`` TensorDict of transitions with ``"observation"``, ``("next",
    "observation")``, ``"episode"`` and ``"primitive"`` (as the SILEO agent's replay buffer stores them). A start
    ``t`` counts when the transitions ``t .. t + length - 1`` chain (same episode, each next observation the
    following observation); its goal is the next observation of ``t + length - 1``. Each window holds
    ``start``, ``goal`` and the ``(window, length)`` executed ``primitive`` indices (-1 where TD-MPC2's
    continuous planner acted).
    """
    length, window = check_integer("length", length), check_integer("window", window)
    obs, nxt = data["observation"], data["next", "observation"]
    episode, primitive = data["episode"], data["primitive"]
    chained = (episode[1:] == episode[:-1]) & (nxt[:-1] == obs[1:]).all(-1)
    count = obs.shape[0] - length + 1
    valid = torch.ones(max(count, 0), dtype=torch.bool)
    for step in range(length - 1):
        valid &= chained[step : step + count]
    windows, run = [], []
    for t in range(count):
        if not bool(valid[t]):
            run = []
            continue
        run.append(t)
        if len(run) == window:
            index = torch.tensor(run)
            steps = index[:, None] + torch.arange(length)
            windows.append(
                {"start": obs[index], "goal": nxt[index + length - 1], "primitive": primitive[steps]}
            )
            run = []
    return windows
