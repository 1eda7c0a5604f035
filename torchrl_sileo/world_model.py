"""SILEO's dynamics model: one rotation of the observation sphere per skill (paper, sections 3.1-3.2, A.3, A.4).

:class:`RotationWorldModel` predicts the next observation of a skill with one gather and one batched
mat-vec on the sphere; :class:`ImaginedSkillEnv` wraps it as a torchrl model-based environment whose action is
a skill index.
"""

from __future__ import annotations

import logging
import math
import warnings
from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from torchrl_sileo import geometry

__all__ = ["ImaginedSkillEnv", "RotationWorldModel"]

logger = logging.getLogger(__name__)

# The one sparse CSR product of RotationWorldModel._rotate is a stable use of a "beta" API; keep its notice quiet.
warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta state")

_NORMALIZATIONS = ("running", "fixed", "none")
_SPHERE_MAPS = ("stereographic", "geodesic")


def _next_key(key: NestedKey) -> NestedKey:
    if isinstance(key, tuple):
        return ("next", *key)
    return ("next", key)


class RotationWorldModel(TensorDictModuleBase):
    """Predict the next observation of a skill as a rotation of the sphere-mapped observation.

    Each of up to ``max_skills`` skill slots holds a rotation ``R_k`` in SO(d+1). An observation ``x`` in R^d is
    normalised, ``z = (x - loc) / scale``, mapped onto the unit sphere S^d by the sphere map (stereographic,
    the paper's appendix A.1.1, or the isometric geodesic map of A.1.2), rotated, and mapped back:
    ``x' = scale * p^-1(R_k p(z)) + loc``. A prediction costs one gather of ``R_k`` and one batched mat-vec,
    O(d^2) (appendix A.4), for any leading batch shape.

    **Normalisation.** The sphere maps are only well-conditioned near the origin: raw DMControl observations
    hold joint velocities of magnitude 10 and more, which the stereographic map squashes against the pole
    (where a unit change of velocity moves the point by less than 1e-2 on the sphere, and the fitted rotations
    cannot tell such states apart). Observations are therefore standardised first, either with running
    statistics updated by :meth:`observe` (``normalization="running"``, the default), or with a mean and
    scale fitted once by :meth:`fit_normalization` (``"fixed"``: the map stays the same while rotations
    accumulate, the natural choice after a pre-training phase), or not at all (``"none"``). Standardised
    observations have norm about ``sqrt(d)``, so the sphere map's own ``sphere_scale`` defaults to ``sqrt(d)``:
    typical states then lie around the equator of S^d. With running statistics, the accumulated matrices mix
    transitions mapped under earlier statistics; a ``forgetting`` factor below one lets them fade.

    **Learning.** :meth:`observe` adds (observation, skill, next observation) triples to per-skill streaming
    accumulators of Wahba's problem (paper, A.3): ``B_k = sum w p(z') p(z)^T``, decayed by ``forgetting``. The
    rotations are re-solved in one batched SVD when a skill has collected ``resolve_every`` new transitions,
    or on demand with :meth:`solve`. A skill whose solution is not unique (rank of ``B_k`` below d, i.e. too
    few transitions) is marked in ``unique`` and is usable only with ``allow_non_unique=True``.

    **Composite skills.** :meth:`set_composite` makes a slot the sequence of existing skills: its rotation is
    the product of theirs (refreshed whenever they are re-solved), its ``duration`` the number of primitive
    steps. Predicting a composite costs as much as predicting a primitive.

    Skill slots are shared with :class:`torchrl_sileo.skills.SkillLibrary`: slot ``k`` here is skill ``k``
    there.

    Reference: SILEO paper, sections 3.1 and 3.2 and appendices A.1, A.3 and A.4.

    Args:
        observation_dim: d, the size of the observation.
        max_skills: number of skill slots.

    Keyword Args:
        sphere_map: ``"stereographic"`` (default) or ``"geodesic"``.
        sphere_scale: scale passed to the sphere map; defaults to ``sqrt(d)`` with a normalisation, 1 without.
        normalization: ``"running"`` (default), ``"fixed"`` or ``"none"``; see above.
        min_scale: lower bound of the normalisation scale of each dimension. Defaults to 1e-4.
        resolve_every: re-solve a skill after this many new transitions; ``None`` (default) to solve only on
            demand with :meth:`solve`.
        forgetting: decay factor of the accumulators per transition of a skill, in ``(0, 1]``. Defaults to 1.
        allow_non_unique: whether skills with a non-unique rotation are usable. Defaults to ``False``.
        max_composite_length: longest composite, in primitive steps. Defaults to 8.
        observation_key: defaults to ``"observation"``; the prediction is written under
            ``("next", observation_key)``.
        skill_key: defaults to ``"skill"``.
        validate_inputs: whether :meth:`forward` checks its inputs (one host synchronisation per call, besides
            the finiteness checks of the geometry's sphere maps). The planner turns it off inside its search
            loop. Defaults to ``True``.
        dtype: ``torch.float32`` (default) or ``torch.float64``.
        device: device of the buffers.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_sileo import RotationWorldModel
        >>> from torchrl_sileo.geometry import random_rotation
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> model = RotationWorldModel(3, max_skills=4, normalization="none")
        >>> model.set_rotation(0, random_rotation(4, dtype=torch.float32))
        >>> model.set_rotation(1, random_rotation(4, dtype=torch.float32))
        >>> model.set_composite(2, [0, 1, 1])
        >>> model.duration.tolist(), model.usable_mask.tolist()
        ([1, 1, 3, 1], [True, True, True, False])
        >>> td = TensorDict({"observation": torch.randn(5, 3), "skill": torch.tensor([0, 1, 2, 2, 0])}, [5])
        >>> model(td)["next", "observation"].shape
        torch.Size([5, 3])
        >>> # learn a skill from transitions
        >>> before = torch.randn(64, 3)
        >>> after = model.predict(before, torch.zeros(64, dtype=torch.long))
        >>> learner = RotationWorldModel(3, max_skills=4, normalization="none", resolve_every=32)
        >>> learner.observe(TensorDict(
        ...     {"observation": before, "skill": torch.zeros(64, dtype=torch.long), ("next", "observation"): after},
        ...     [64],
        ... ))
        >>> torch.allclose(learner.rotations[0], model.rotations[0], atol=1e-4)
        True
    """

    def __init__(
        self,
        observation_dim: int,
        max_skills: int,
        *,
        sphere_map: str = "stereographic",
        sphere_scale: float | None = None,
        normalization: str = "running",
        min_scale: float = 1e-4,
        resolve_every: int | None = None,
        forgetting: float = 1.0,
        allow_non_unique: bool = False,
        max_composite_length: int = 8,
        observation_key: NestedKey = "observation",
        skill_key: NestedKey = "skill",
        validate_inputs: bool = True,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        for name, value in {
            "observation_dim": observation_dim,
            "max_skills": max_skills,
            "max_composite_length": max_composite_length,
        }.items():
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"{name} must be a positive integer, got {value!r}.")
        if sphere_map not in _SPHERE_MAPS:
            raise ValueError(f"sphere_map must be one of {_SPHERE_MAPS}, got {sphere_map!r}.")
        if normalization not in _NORMALIZATIONS:
            raise ValueError(f"normalization must be one of {_NORMALIZATIONS}, got {normalization!r}.")
        if sphere_scale is None:
            sphere_scale = 1.0 if normalization == "none" else math.sqrt(observation_dim)
        if not (isinstance(sphere_scale, (int, float)) and math.isfinite(sphere_scale) and sphere_scale > 0):
            raise ValueError(f"sphere_scale must be positive and finite, got {sphere_scale!r}.")
        if not (isinstance(min_scale, (int, float)) and math.isfinite(min_scale) and min_scale > 0):
            raise ValueError(f"min_scale must be positive and finite, got {min_scale!r}.")
        if resolve_every is not None and (
            isinstance(resolve_every, bool) or not isinstance(resolve_every, int) or resolve_every <= 0
        ):
            raise ValueError(f"resolve_every must be a positive integer or None, got {resolve_every!r}.")
        if not (isinstance(forgetting, (int, float)) and 0 < forgetting <= 1):
            raise ValueError(f"forgetting must be in (0, 1], got {forgetting!r}.")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}.")

        self.observation_dim = observation_dim
        self.max_skills = max_skills
        self.sphere_dim = observation_dim + 1
        self.sphere_map_name = sphere_map
        self._sphere = geometry.sphere_map(sphere_map)
        self.sphere_scale = float(sphere_scale)
        self.normalization = normalization
        self.min_scale = float(min_scale)
        self.resolve_every = resolve_every
        self.forgetting = float(forgetting)
        self.allow_non_unique = bool(allow_non_unique)
        self.max_composite_length = max_composite_length
        self.observation_key = observation_key
        self.skill_key = skill_key
        self.next_observation_key = _next_key(observation_key)
        self.validate_inputs = validate_inputs
        self.in_keys = [observation_key, skill_key]
        self.out_keys = [self.next_observation_key]

        n, k = self.sphere_dim, max_skills
        factory = {"dtype": dtype, "device": device}
        self.accumulator = geometry.RotationAccumulator(
            k, n, forgetting=self.forgetting, dtype=dtype, device=device
        )
        self.register_buffer("rotations", torch.eye(n, **factory).expand(k, n, n).clone())
        self.register_buffer("defined", torch.zeros(k, dtype=torch.bool, device=device))
        self.register_buffer("unique", torch.zeros(k, dtype=torch.bool, device=device))
        self.register_buffer("duration", torch.ones(k, dtype=torch.long, device=device))
        self.register_buffer(
            "composite", torch.full((k, max_composite_length), -1, dtype=torch.long, device=device)
        )
        self.register_buffer("pending", torch.zeros(k, dtype=torch.long, device=device))
        self.register_buffer("loc", torch.zeros(observation_dim, **factory))
        self.register_buffer("scale", torch.ones(observation_dim, **factory))
        self.register_buffer("stat_count", torch.zeros((), **factory))
        self.register_buffer("stat_mean", torch.zeros(observation_dim, **factory))
        self.register_buffer("stat_m2", torch.zeros(observation_dim, **factory))
        self._stack: torch.Tensor | None = None
        self._stack_source: tuple[torch.Tensor | None, int] = (None, -1)

    # ------------------------------------------------------------------ state
    @property
    def is_composite(self) -> torch.Tensor:
        """Boolean ``(max_skills,)``: which slots hold composite skills."""
        return self.composite[:, 0] >= 0

    @property
    def usable_mask(self) -> torch.Tensor:
        """Boolean ``(max_skills,)``: skills that may be predicted (defined, and unique unless allowed)."""
        if self.allow_non_unique:
            return self.defined.clone()
        return self.defined & self.unique

    # ------------------------------------------------------------- prediction
    def _normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.loc) / self.scale

    def _denormalize(self, z: torch.Tensor) -> torch.Tensor:
        return z * self.scale + self.loc

    def embed(self, observation: torch.Tensor) -> torch.Tensor:
        """The points ``p(z)`` on S^d that the rotations act on: normalised, then sphere-mapped.

        Args:
            observation: ``(..., d)``.

        Returns:
            ``(..., d + 1)`` unit vectors, in the model's dtype.

        Examples:
            >>> import torch
            >>> from torchrl_sileo import RotationWorldModel
            >>> model = RotationWorldModel(3, max_skills=2, normalization="none")
            >>> model.embed(torch.zeros(2, 3))    # the origin maps to the south pole
            tensor([[ 0.,  0.,  0., -1.],
                    [ 0.,  0.,  0., -1.]])
        """
        x = observation.to(self.rotations.dtype)
        return self._sphere.to_sphere(self._normalize(x), scale=self.sphere_scale)

    def unembed(self, points: torch.Tensor) -> torch.Tensor:
        """The inverse of :meth:`embed`: points ``(..., d + 1)`` of S^d back to observations ``(..., d)``.

        Examples:
            >>> import torch
            >>> from torchrl_sileo import RotationWorldModel
            >>> model = RotationWorldModel(3, max_skills=2)
            >>> model.fit_normalization(torch.randn(100, 3) * 5 + 2)
            >>> x = torch.randn(4, 3)
            >>> torch.allclose(model.unembed(model.embed(x)), x, atol=1e-4)
            True
        """
        return self._denormalize(self._sphere.from_sphere(points, scale=self.sphere_scale))

    def predict(self, observation: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
        """Predicted next observation, shape of ``observation``, for skill indices of its leading shape.

        No input checks: :meth:`forward` does them.
        """
        batch_shape = observation.shape[:-1]
        y = self.embed(observation.reshape(-1, self.observation_dim))
        y_next = self._rotate(y, skill.reshape(-1))
        x_next = self.unembed(y_next)
        return x_next.reshape(*batch_shape, self.observation_dim).to(observation.dtype)

    def _rotate(self, y: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
        """``R_skill @ y`` for ``y`` of shape ``(N, n)``, as one sparse-dense product.

        Gathering one ``n x n`` rotation per sample copies ``N n^2`` floats, which is memory-bound and dominates
        at large ``d``. Instead the samples form a sparse ``(N, K n)`` matrix holding ``y_i`` in the columns of
        skill ``k_i``, multiplied by the ``(K n, n)`` stack of transposed rotations: ``N n^2`` multiply-adds,
        the stack read once, static shapes (no host synchronisation).
        """
        num, n = y.shape
        columns = (skill.unsqueeze(-1) * n + torch.arange(n, device=y.device)).reshape(-1)
        rows = torch.arange(0, num * n + 1, n, device=y.device)
        samples = torch.sparse_csr_tensor(
            rows, columns, y.reshape(-1), size=(num, self.max_skills * n), check_invariants=False
        )
        return samples @ self._stacked_rotations()

    def _stacked_rotations(self) -> torch.Tensor:
        """``(K n, n)`` stack of the transposed rotations, cached until ``rotations`` changes in any way."""
        rotations = self.rotations
        source, version = self._stack_source
        if source is not rotations or version != rotations._version:
            self._stack = rotations.mT.reshape(-1, rotations.shape[-1]).contiguous()
            self._stack_source = (rotations, rotations._version)
        return self._stack

    def _check_observation(self, observation: torch.Tensor, name: NestedKey) -> None:
        if not torch.is_floating_point(observation) or observation.ndim == 0:
            raise ValueError(
                f"{name!r} must be a floating tensor of shape (..., {self.observation_dim}), got "
                f"{observation.dtype} of shape {tuple(observation.shape)}."
            )
        if observation.shape[-1] != self.observation_dim:
            raise ValueError(
                f"{name!r} must have shape (..., {self.observation_dim}), got {tuple(observation.shape)}."
            )

    def _check_skill(self, skill: torch.Tensor, batch_shape: torch.Size) -> torch.Tensor:
        if skill.dtype.is_floating_point or skill.dtype == torch.bool or skill.is_complex():
            raise ValueError(f"{self.skill_key!r} must hold integer skill indices, got dtype {skill.dtype}.")
        if skill.shape == (*batch_shape, 1) and skill.shape != batch_shape:
            skill = skill.squeeze(-1)
        if skill.shape != batch_shape:
            raise ValueError(
                f"{self.skill_key!r} must have the observation's batch shape {tuple(batch_shape)}, got "
                f"{tuple(skill.shape)}."
            )
        return skill.to(device=self.rotations.device, dtype=torch.long)

    def _raise_bad_values(
        self,
        observations: dict[NestedKey, torch.Tensor],
        skill: torch.Tensor,
        allowed: torch.Tensor,
        what: str,
    ) -> None:
        """Raise the ValueError that explains which check of :meth:`_check_values` failed."""
        for name, value in observations.items():
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"{name!r} must be finite, got non-finite values.")
        out_of_range = (skill < 0) | (skill >= self.max_skills)
        if bool(out_of_range.any()):
            raise ValueError(
                f"{self.skill_key!r} must be in [0, {self.max_skills}), got {skill[out_of_range].unique().tolist()}."
            )
        bad = skill[~allowed[skill]].unique().tolist()
        raise ValueError(f"{self.skill_key!r} holds skills that are not {what}: {bad}.")

    def _check_values(
        self,
        observations: dict[NestedKey, torch.Tensor],
        skill: torch.Tensor,
        allowed: torch.Tensor,
        what: str,
    ) -> None:
        """Check finiteness, range and availability with one host synchronisation."""
        in_range = (skill >= 0) & (skill < self.max_skills)
        checks = [torch.isfinite(value).all() for value in observations.values()]
        checks.append(in_range.all())
        checks.append(allowed[skill.clamp(0, self.max_skills - 1)].all())
        if not bool(torch.stack(checks).all()):
            self._raise_bad_values(observations, skill, allowed, what)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the predicted ``("next", observation_key)`` for the observation and skill of ``tensordict``."""
        observation = tensordict.get(self.observation_key)
        skill = tensordict.get(self.skill_key)
        if self.validate_inputs:
            self._check_observation(observation, self.observation_key)
            skill = self._check_skill(skill, observation.shape[:-1])
            self._check_values({self.observation_key: observation}, skill, self.usable_mask, "usable")
        elif skill.shape != observation.shape[:-1]:
            skill = skill.reshape(observation.shape[:-1])
        tensordict.set(self.next_observation_key, self.predict(observation, skill))
        return tensordict

    # --------------------------------------------------------------- learning
    def _update_statistics(self, x: torch.Tensor) -> None:
        """Chan et al.'s parallel update of the running mean and sum of squared deviations."""
        count = torch.as_tensor(float(x.shape[0]), dtype=x.dtype, device=x.device)
        mean = x.mean(0)
        m2 = ((x - mean) ** 2).sum(0)
        total = self.stat_count + count
        delta = mean - self.stat_mean
        self.stat_mean.add_(delta * count / total)
        self.stat_m2.add_(m2 + delta**2 * self.stat_count * count / total)
        self.stat_count.copy_(total)
        variance = self.stat_m2 / (self.stat_count - 1).clamp_min(1.0)
        self.loc.copy_(self.stat_mean)
        self.scale.copy_(torch.where(self.stat_count > 1, variance.sqrt(), 1.0).clamp_min(self.min_scale))

    def fit_normalization(self, observations: torch.Tensor) -> None:
        """Set the normalisation to the mean and standard deviation of ``observations`` (``(..., d)``).

        With ``normalization="running"`` the fitted values also seed the running statistics.
        """
        if self.normalization == "none":
            raise ValueError("fit_normalization needs normalization='running' or 'fixed', got 'none'.")
        self._check_observation(observations, "observations")
        x = observations.reshape(-1, self.observation_dim).to(self.loc)
        if x.shape[0] < 2 or not bool(torch.isfinite(x).all()):
            raise ValueError(
                f"observations must be finite and hold at least 2 rows, got shape {tuple(observations.shape)}."
            )
        self.stat_count.zero_()
        self.stat_mean.zero_()
        self.stat_m2.zero_()
        self._update_statistics(x)

    def observe(self, tensordict: TensorDictBase, weights: torch.Tensor | None = None) -> None:
        """Accumulate the transitions of ``tensordict`` and re-solve the skills that are due.

        Args:
            tensordict: holds ``observation_key`` and ``("next", observation_key)`` of shape ``(*batch, d)``
                and ``skill_key`` of shape ``batch`` (primitive skill indices); any batch shape.
            weights: optional non-negative weights of shape ``batch``.

        Raises:
            ValueError: on a wrong shape, a non-finite observation, a skill index out of range or a composite
                skill. No state is changed then.
        """
        before = tensordict.get(self.observation_key)
        after = tensordict.get(self.next_observation_key)
        skill = tensordict.get(self.skill_key)
        self._check_observation(before, self.observation_key)
        self._check_observation(after, self.next_observation_key)
        if after.shape != before.shape:
            raise ValueError(
                f"{self.next_observation_key!r} must have the shape of {self.observation_key!r} "
                f"{tuple(before.shape)}, got {tuple(after.shape)}."
            )
        skill = self._check_skill(skill, before.shape[:-1]).reshape(-1)
        if weights is not None:
            if weights.shape != before.shape[:-1]:
                raise ValueError(
                    f"weights must have shape {tuple(before.shape[:-1])}, got {tuple(weights.shape)}."
                )
            weights = weights.reshape(-1).to(self.rotations)
            if not bool((torch.isfinite(weights) & (weights >= 0)).all()):
                raise ValueError("weights must be finite and non-negative, got other values.")
        self._check_values(
            {self.observation_key: before, self.next_observation_key: after},
            skill,
            ~self.is_composite,
            "primitive",
        )
        x = before.reshape(-1, self.observation_dim).to(self.rotations.dtype)
        x_next = after.reshape(-1, self.observation_dim).to(self.rotations.dtype)
        if self.normalization == "running":
            self._update_statistics(torch.cat([x, x_next]))
        y, y_next = self.embed(x), self.embed(x_next)
        self.accumulator.add(skill, y, y_next, weights)
        self.pending.add_(torch.bincount(skill, minlength=self.max_skills))
        if self.resolve_every is not None:
            due = self.pending >= self.resolve_every
            if bool(due.any()):
                self.solve(due.nonzero().squeeze(-1))

    def solve(self, skills: torch.Tensor | Sequence[int] | None = None) -> None:
        """Re-solve the rotations of ``skills`` (default: every primitive with data) in one batched SVD."""
        if skills is None:
            skills = ((self.accumulator.count > 0) & ~self.is_composite).nonzero().squeeze(-1)
        else:
            skills = self._check_indices(skills, "skills")
            if bool(self.is_composite[skills].any()):
                raise ValueError(
                    f"skills must be primitive, got composites {skills[self.is_composite[skills]].tolist()}."
                )
        if skills.numel() == 0:
            return
        rotation, unique = self.accumulator.solve(skills)
        has_data = self.accumulator.count[skills] > 0
        self.rotations[skills] = torch.where(
            has_data[:, None, None], rotation.to(self.rotations), self.rotations[skills]
        )
        self.unique[skills] = unique & has_data
        self.defined[skills] = has_data | self.defined[skills]
        self.pending[skills] = 0
        self._refresh_composites()
        logger.debug("re-solved %d skill rotations", skills.numel())

    def _check_indices(self, indices: torch.Tensor | Sequence[int] | int, name: str) -> torch.Tensor:
        index = torch.as_tensor(indices, device=self.rotations.device)
        if index.dtype.is_floating_point or index.dtype == torch.bool:
            raise ValueError(f"{name} must hold integer skill indices, got dtype {index.dtype}.")
        index = index.reshape(-1).long()
        if index.numel() and not bool(((index >= 0) & (index < self.max_skills)).all()):
            raise ValueError(f"{name} must be in [0, {self.max_skills}), got {index.tolist()}.")
        return index

    def set_rotation(self, index: int, rotation: torch.Tensor) -> None:
        """Plant the rotation of primitive skill ``index`` (marked defined and unique)."""
        index = int(self._check_indices(index, "index")[0])
        n = self.sphere_dim
        if rotation.shape != (n, n) or not rotation.is_floating_point():
            raise ValueError(
                f"rotation must be a floating ({n}, {n}) matrix, got shape {tuple(rotation.shape)}."
            )
        rotation = rotation.to(self.rotations)
        eye = torch.eye(n, dtype=rotation.dtype, device=rotation.device)
        tol = 1e-4 if rotation.dtype == torch.float32 else 1e-8
        if (
            not bool(torch.isfinite(rotation).all())
            or not torch.allclose(rotation.T @ rotation, eye, atol=tol)
            or (torch.linalg.det(rotation) <= 0)
        ):
            raise ValueError("rotation must be in SO(n): finite, orthogonal, with determinant +1.")
        if bool(self.is_composite[index]):
            raise ValueError(f"index {index} holds a composite skill; reset it first.")
        self.rotations[index] = rotation
        self.defined[index] = True
        self.unique[index] = True
        self._refresh_composites()

    def set_composite(self, index: int, sequence: Sequence[int] | torch.Tensor) -> None:
        """Make slot ``index`` the composite skill that executes ``sequence`` (existing skills) in order.

        Composites in ``sequence`` are expanded to their primitives; the rotation is the product of theirs
        (``compose``, "first then next"), the duration the number of primitive steps.
        """
        index = int(self._check_indices(index, "index")[0])
        sequence = self._check_indices(sequence, "sequence")
        if sequence.numel() < 2:
            raise ValueError(f"sequence must hold at least 2 skills, got {sequence.tolist()}.")
        if bool((sequence == index).any()):
            raise ValueError(
                f"sequence must not contain the composite's own index {index}, got {sequence.tolist()}."
            )
        if not bool(self.defined[sequence].all()):
            raise ValueError(
                f"sequence must hold existing skills, got undefined {sequence[~self.defined[sequence]].tolist()}."
            )
        primitives = []
        for skill in sequence.tolist():
            if bool(self.is_composite[skill]):
                row = self.composite[skill]
                primitives.extend(row[row >= 0].tolist())
            else:
                primitives.append(skill)
        if len(primitives) > self.max_composite_length:
            raise ValueError(
                f"sequence expands to {len(primitives)} primitive steps, more than max_composite_length="
                f"{self.max_composite_length}."
            )
        self.composite[index] = -1
        self.composite[index, : len(primitives)] = torch.as_tensor(primitives, device=self.composite.device)
        self.duration[index] = len(primitives)
        self.accumulator.reset(torch.as_tensor([index], device=self.composite.device))
        self.pending[index] = 0
        self._refresh_composites()

    def reset_skills(self, indices: torch.Tensor | Sequence[int]) -> None:
        """Empty the slots ``indices`` (rotation identity, no data); composites built on them become undefined."""
        indices = self._check_indices(indices, "indices")
        self.accumulator.reset(indices)
        n = self.sphere_dim
        self.rotations[indices] = torch.eye(n, dtype=self.rotations.dtype, device=self.rotations.device)
        self.defined[indices] = False
        self.unique[indices] = False
        self.composite[indices] = -1
        self.duration[indices] = 1
        self.pending[indices] = 0
        self._refresh_composites()

    def _refresh_composites(self) -> None:
        """Recompute the rotation and status of every composite from its primitives, batched over composites."""
        slots = self.is_composite.nonzero().squeeze(-1)
        if slots.numel() == 0:
            return
        steps = self.composite[slots]
        valid = steps >= 0
        safe = steps.clamp_min(0)
        n = self.sphere_dim
        eye = torch.eye(n, dtype=self.rotations.dtype, device=self.rotations.device)
        rotation = eye.expand(slots.numel(), n, n)
        for step in range(self.max_composite_length):
            step_rotation = torch.where(valid[:, step, None, None], self.rotations[safe[:, step]], eye)
            rotation = geometry.compose(rotation, step_rotation)
        self.rotations[slots] = rotation
        self.defined[slots] = (self.defined[safe] | ~valid).all(-1)
        self.unique[slots] = (self.unique[safe] | ~valid).all(-1)

    # ---------------------------------------------------------------- metrics
    def prediction_error(self, trajectory: TensorDictBase, horizon: int = 1) -> torch.Tensor:
        """Mean L2 error, in observation space, of ``horizon``-step open-loop predictions along ``trajectory``.

        Args:
            trajectory: TensorDict of batch shape ``(..., T)`` (time last) with the observation, the skill and
                the next observation; windows that cross a ``("next", "done")`` flag are left out.
            horizon: number of skills chained from each start.

        Returns:
            A scalar tensor (nan when no window fits).
        """
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon <= 0:
            raise ValueError(f"horizon must be a positive integer, got {horizon!r}.")
        if trajectory.batch_dims == 0:
            raise ValueError(
                "trajectory must have a time dimension (batch shape (..., T)), got batch shape ()."
            )
        observation = trajectory.get(self.observation_key)
        target = trajectory.get(self.next_observation_key)
        self._check_observation(observation, self.observation_key)
        skill = self._check_skill(trajectory.get(self.skill_key), observation.shape[:-1])
        self._check_values({self.observation_key: observation}, skill, self.usable_mask, "usable")
        length = observation.shape[-2]
        starts = length - horizon + 1
        if starts <= 0:
            return observation.new_tensor(math.nan)
        done = trajectory.get(("next", "done"), None)
        if done is None:
            done = torch.zeros(observation.shape[:-1], dtype=torch.bool, device=observation.device)
        done = done.reshape(observation.shape[:-1]).to(torch.bool)
        state = observation[..., :starts, :]
        broken = torch.zeros_like(done[..., :starts])
        for step in range(horizon):
            state = self.predict(state, skill[..., step : step + starts])
            if step < horizon - 1:
                broken = broken | done[..., step : step + starts]
        error = (state - target[..., horizon - 1 : horizon - 1 + starts, :]).norm(dim=-1)
        keep = ~broken
        return (error * keep).sum() / keep.sum()

    def prediction_metrics(
        self, trajectory: TensorDictBase, horizons: Sequence[int] = (1, 5)
    ) -> dict[str, float]:
        """``{"prediction_error/<k>_step": error}`` for each horizon ``k``, as floats for a logger."""
        return {f"prediction_error/{k}_step": float(self.prediction_error(trajectory, k)) for k in horizons}


class ImaginedSkillEnv(ModelBasedEnvBase):
    """A torchrl environment that imagines transitions with a skill world model; its action is a skill index.

    Each step feeds the observation and the chosen skill to ``world_model`` (which writes
    ``("next", observation_key)``, e.g. :class:`RotationWorldModel`), then the same step TensorDict to
    ``reward_module``, any TensorDict module writing ``("next", "reward")`` (in the SILEO agent, TD-MPC2's
    reward head applied to the encoded predicted observation and the skill's primitive action), and
    optionally to ``done_module`` (writing ``("next", "done")``; never done otherwise). The action spec is a
    :class:`~torchrl.data.Categorical` over the skill slots whose mask follows the world model's
    ``usable_mask`` at every reset and step.

    :meth:`reset` takes the start observation from its ``tensordict`` argument; without one it draws
    ``loc + scale * N(0, 1)`` from the world model's normalisation (standard normal without one).

    Args:
        world_model: skill world model (reads ``observation_key`` and ``skill_key``).
        reward_module: TensorDict module writing ``("next", "reward")``.

    Keyword Args:
        done_module: optional TensorDict module writing ``("next", "done")``.
        num_skills: defaults to ``world_model.max_skills``.
        observation_dim: defaults to ``world_model.observation_dim``.
        batch_size: environment batch size. Defaults to ``()``.
        device: defaults to the device of the world model's buffers (cpu without any).

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_sileo import ImaginedSkillEnv, RotationWorldModel
        >>> from torchrl_sileo.geometry import random_rotation
        >>> model = RotationWorldModel(4, max_skills=3, normalization="none")
        >>> model.set_rotation(0, random_rotation(5, dtype=torch.float32))
        >>> model.set_rotation(2, random_rotation(5, dtype=torch.float32))
        >>> reward = TensorDictModule(
        ...     lambda x: -x.norm(dim=-1, keepdim=True), in_keys=[("next", "observation")], out_keys=[("next", "reward")]
        ... )
        >>> env = ImaginedSkillEnv(model, reward, batch_size=[2])
        >>> check_env_specs(env)
        >>> rollout = env.rollout(4)
        >>> rollout["skill"].shape, bool((rollout["skill"] != 1).all())
        (torch.Size([2, 4]), True)
    """

    def __init__(
        self,
        world_model: TensorDictModuleBase,
        reward_module: TensorDictModuleBase,
        *,
        done_module: TensorDictModuleBase | None = None,
        num_skills: int | None = None,
        observation_dim: int | None = None,
        batch_size: Sequence[int] | torch.Size = (),
        device: torch.device | str | None = None,
    ) -> None:
        num_skills = num_skills if num_skills is not None else getattr(world_model, "max_skills", None)
        observation_dim = (
            observation_dim if observation_dim is not None else getattr(world_model, "observation_dim", None)
        )
        if not isinstance(num_skills, int) or num_skills <= 0:
            raise ValueError(
                f"num_skills must be a positive integer (or given by the world model), got {num_skills!r}."
            )
        if not isinstance(observation_dim, int) or observation_dim <= 0:
            raise ValueError(
                f"observation_dim must be a positive integer (or given by the world model), got {observation_dim!r}."
            )
        if device is None:
            buffer = next(iter(world_model.buffers()), None)
            device = buffer.device if buffer is not None else torch.device("cpu")
        super().__init__(
            world_model, device=device, batch_size=torch.Size(batch_size), allow_done_after_reset=True
        )
        self.reward_module = reward_module
        self.done_module = done_module
        self.num_skills = num_skills
        self.observation_dim = observation_dim
        self.observation_key = getattr(world_model, "observation_key", "observation")
        self.skill_key = getattr(world_model, "skill_key", "skill")
        self.next_observation_key = _next_key(self.observation_key)
        self.observation_spec = Composite(
            {self.observation_key: Unbounded(shape=(*self.batch_size, observation_dim), device=self.device)},
            shape=self.batch_size,
            device=self.device,
        )
        self.full_action_spec = Composite(
            {
                self.skill_key: Categorical(
                    num_skills, shape=self.batch_size, device=self.device, mask=self._skill_mask()
                )
            },
            shape=self.batch_size,
            device=self.device,
        )
        self.reward_spec = Unbounded(shape=(*self.batch_size, 1), device=self.device)

    def _skill_mask(self) -> torch.Tensor:
        usable = getattr(self.world_model, "usable_mask", None)
        if usable is None:
            usable = torch.ones(self.num_skills, dtype=torch.bool)
        return usable.to(self.device).expand(*self.batch_size, self.num_skills).clone()

    def _refresh_mask(self) -> None:
        self.full_action_spec[self.skill_key].update_mask(self._skill_mask())

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._refresh_mask()
        observation = None if tensordict is None else tensordict.get(self.observation_key, None)
        if observation is None:
            loc = getattr(self.world_model, "loc", None)
            scale = getattr(self.world_model, "scale", None)
            noise = torch.randn(*self.batch_size, self.observation_dim, device=self.device)
            observation = noise if loc is None else loc.to(noise) + scale.to(noise) * noise
        elif observation.shape[-1] != self.observation_dim:
            raise ValueError(
                f"{self.observation_key!r} must have shape (..., {self.observation_dim}), got {tuple(observation.shape)}."
            )
        out = TensorDict(
            {self.observation_key: observation.to(self.device)},
            batch_size=self.batch_size,
            device=self.device,
        )
        zero_done = self.full_done_spec.zero()
        for key in zero_done.keys(include_nested=True, leaves_only=True):
            out.set(key, zero_done.get(key))
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        step_td = TensorDict(
            {
                self.observation_key: tensordict.get(self.observation_key),
                self.skill_key: tensordict.get(self.skill_key),
            },
            batch_size=tensordict.batch_size,
            device=self.device,
        )
        self.world_model(step_td)
        self.reward_module(step_td)
        if self.done_module is not None:
            self.done_module(step_td)
        shape = (*tensordict.batch_size, 1)
        done = step_td.get(("next", "done"), None)
        done = (
            torch.zeros(shape, dtype=torch.bool, device=self.device) if done is None else done.reshape(shape)
        )
        out = TensorDict(
            {
                self.observation_key: step_td.get(self.next_observation_key),
                "reward": step_td.get(("next", "reward")).reshape(shape).to(torch.float32),
                "done": done.to(torch.bool),
                "terminated": done.to(torch.bool).clone(),
            },
            batch_size=tensordict.batch_size,
            device=self.device,
        )
        self._refresh_mask()
        return out
