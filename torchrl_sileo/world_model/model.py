"""The rotation world model: predictions of skills as rotations of the sphere-embedded observation."""

from __future__ import annotations

import dataclasses
import logging
import warnings
from collections.abc import Callable, Sequence

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_sileo._keys import AcceptsKeys
from torchrl_sileo._validation import check_integer, check_one_of
from torchrl_sileo.embedding import SphereEmbedding
from torchrl_sileo.geometry.products import PRODUCT_PATHS, product_path, rotate_points
from torchrl_sileo.latent.embedding import LearnedSphereEmbedding
from torchrl_sileo.skills.library import SkillLibrary
from torchrl_sileo.world_model import compat, inputs
from torchrl_sileo.world_model.composites import CompositeSkills, skill_slots
from torchrl_sileo.world_model.primitives import PrimitiveRotations

__all__ = ["RotationWorldModel"]

logger = logging.getLogger(__name__)


class RotationWorldModel(AcceptsKeys, TensorDictModuleBase):
    """Predict the next observation of a skill as a rotation of the sphere-embedded observation.

    An observation ``x`` in R^d is embedded on the sphere S^d by a :class:`~torchrl_sileo.SphereEmbedding` ``p``
    (the stereographic map of A.1.1 or the geodesic map of A.1.2), rotated and mapped back, ``x' = p^-1(R_k
    p(x))``: one mat-vec per sample, O(d^2) (A.4), by the product fastest for the shape (:meth:`rotation_path`).
    **Primitive skills** own a rotation in SO(d+1), learned by :attr:`primitives` (a
    :class:`~torchrl_sileo.world_model.PrimitiveRotations`) from Wahba statistics (A.3) under an identity prior,
    the defaults chosen on held-out DMControl transitions (``benchmarks/bench_model_quality.py``). **Composite
    skills** come from ``library`` (slot ``k`` is its skill ``k``): a composite's rotation is the product of its
    primitives' (:meth:`skill_rotations`), its duration the library's length; without a library every slot is a
    primitive of duration 1.

    Keys (:meth:`set_keys`): ``"observation"``, ``"skill"``, ``("next", "observation")`` and ``trajectory``
    (default ``None``: not written), the observations after each primitive step, ``(..., max duration, d)``.

    Reference: SILEO paper, sections 3.1 and 3.2 and appendices A.1, A.3 and A.4.

    Args:
        observation_dim: d, the size of the observation.
        max_skills: number of skill slots; the library's when one is given.

    Keyword Args:
        library: the :class:`~torchrl_sileo.skills.SkillLibrary` whose composites this model predicts.
        embedding: the map onto the sphere: ``None`` (default) builds a :class:`~torchrl_sileo.SphereEmbedding`
            from the four options below; a :class:`~torchrl_sileo.latent.LearnedSphereEmbedding` (with those
            options left at their defaults) makes the rotations act on a learned latent, of its ``sphere_dim``.
        primitives: the learner of the primitive rotations: ``None`` (default) builds the closed-form
            :class:`~torchrl_sileo.world_model.PrimitiveRotations` from the options below; a
            :class:`~torchrl_sileo.latent.GeneratorRotations` (``max_skills`` slots of the embedding's
            ``sphere_dim``) learns them by gradient; a :class:`~torchrl_sileo.world_model.SubspaceRotations`
            makes every rotation turn one shared subspace, and the model predicts in its coordinates.
        sphere_map, sphere_scale, normalization, min_scale: the :class:`~torchrl_sileo.SphereEmbedding`
            (defaults ``"stereographic"``, ``sqrt(d)``, ``"running"``, 1e-4).
        resolve_every: re-solve a skill after this many new transitions; ``None`` (default) to solve only on
            demand with :meth:`solve`.
        forgetting: decay factor of the accumulators per transition of a skill, in ``(0, 1]``. Defaults to 1.
        identity_prior: strength of the identity prior, in pseudo "no change" transitions per dimension of the
            sphere (``B + identity_prior * I``). Defaults to 2.
        min_transitions: transitions a fitted skill needs to be usable; ``None`` (default): ``2 (n - 1)`` for points
            of size n, ``2 d`` on the observation sphere.
        allow_non_unique: whether skills with a non-unique rotation are usable. Defaults to ``False``.
        validate_inputs: whether :meth:`forward` checks its inputs (one host synchronisation per call). The
            planner validates once per plan and turns it off inside its search. Defaults to ``True``.
        prediction_path: the product of the rotations with the embedded points, one of ``"auto"`` (default: by
            shape, :meth:`rotation_path`), ``"sparse"``, ``"padded"``, ``"buckets"`` or ``"dense"``; every path gives the same
            predictions up to float rounding.
        dtype: ``torch.float32`` (default) or ``torch.float64``.
        device: device of the buffers.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_sileo import RotationWorldModel, SkillLibrary
        >>> from torchrl_sileo.geometry import random_rotation
        >>> library = SkillLibrary(2, max_skills=4)
        >>> a = library.add_primitive(torch.tensor([1.0, 0.0]), step=0)
        >>> b = library.add_primitive(torch.tensor([0.0, 1.0]), step=0)
        >>> abb = library.add_composite(a, library.add_composite(b, b, step=0), step=0)  # a, then b twice
        >>> model = RotationWorldModel(3, library=library, normalization="none")
        >>> for k in (a, b):
        ...     model.set_rotation(k, random_rotation(4, generator=torch.Generator().manual_seed(k)))
        >>> model.duration.tolist(), model.usable_mask.tolist()
        ([1, 1, 2, 3], [True, True, True, True])
        >>> x = torch.randn(5, 3)
        >>> td = model(TensorDict({"observation": x, "skill": torch.full((5,), abb)}, [5]))
        >>> then = model.predict(model.predict(model.predict(x, torch.full((5,), a)), torch.full((5,), b)),
        ...                      torch.full((5,), b))
        >>> torch.allclose(td["next", "observation"], then, atol=1e-4)
        True
        >>> # learn a skill from transitions (noiseless: no identity prior needed)
        >>> learner = RotationWorldModel(3, max_skills=4, normalization="none", identity_prior=0.0)
        >>> learner.observe(TensorDict({"observation": x.repeat(8, 1), "skill": torch.zeros(40, dtype=torch.long),
        ...     ("next", "observation"): model.predict(x.repeat(8, 1), torch.zeros(40, dtype=torch.long))}, [40]))
        >>> learner.solve()
        >>> torch.allclose(learner.rotations[0], model.rotations[0], atol=1e-4)
        True
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Tensordict keys of the model (``set_keys``).

        Attributes:
            observation (NestedKey): the observation. Defaults to ``"observation"``.
            skill (NestedKey): the skill index. Defaults to ``"skill"``.
            next_observation (NestedKey): the prediction. Defaults to ``("next", "observation")``.
            trajectory (NestedKey): optional observations after each primitive step. Defaults to ``None``.
        """

        observation: NestedKey = "observation"
        skill: NestedKey = "skill"
        next_observation: NestedKey = ("next", "observation")
        trajectory: NestedKey | None = None

    def __init__(
        self,
        observation_dim: int,
        max_skills: int | None = None,
        *,
        library: SkillLibrary | None = None,
        embedding: SphereEmbedding | LearnedSphereEmbedding | None = None,
        primitives: PrimitiveRotations | None = None,
        sphere_map: str = "stereographic",
        sphere_scale: float | None = None,
        normalization: str = "running",
        min_scale: float = 1e-4,
        resolve_every: int | None = None,
        forgetting: float = 1.0,
        identity_prior: float = 2.0,
        min_transitions: int | None = None,
        allow_non_unique: bool = False,
        validate_inputs: bool = True,
        prediction_path: str = "auto",
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        self.observation_dim = check_integer("observation_dim", observation_dim)
        self.max_skills = skill_slots(library, max_skills)
        self.validate_inputs = validate_inputs
        self.prediction_path = check_one_of("prediction_path", prediction_path, PRODUCT_PATHS)
        check_one_of("dtype", dtype, (torch.float32, torch.float64))
        if embedding is None:
            embedding = SphereEmbedding(
                observation_dim, sphere_map=sphere_map, sphere_scale=sphere_scale, normalization=normalization,
                min_scale=min_scale, dtype=dtype, device=device,
            )  # fmt: skip
        else:
            inputs.check_embedding(embedding, observation_dim, sphere_map=sphere_map, sphere_scale=sphere_scale,
                                   normalization=normalization)  # fmt: skip
        self.embedding = embedding
        self.sphere_dim = embedding.sphere_dim
        if primitives is None:
            primitives = PrimitiveRotations(
                self.max_skills, self.sphere_dim, forgetting=forgetting, identity_prior=identity_prior,
                min_transitions=2 * self.sphere_dim - 2 if min_transitions is None else min_transitions,
                allow_non_unique=allow_non_unique, resolve_every=resolve_every, dtype=dtype, device=device,
            )  # fmt: skip
        else:
            inputs.check_primitive_learner(primitives, self.max_skills, self.sphere_dim)
        self.primitives = primitives
        # the library is read, not owned: not a submodule, not in this model's state_dict
        self._composites = CompositeSkills(library, self.primitives, self.max_skills)
        self.register_load_state_dict_pre_hook(compat.move_old_state)
        self.register_load_state_dict_post_hook(lambda module, _: module._composites.clear())
        self._init_keys()

    def _keys_changed(self) -> None:
        keys = self.tensor_keys
        self.in_keys = [keys.observation, keys.skill]
        self.out_keys = [keys.next_observation] + ([keys.trajectory] if keys.trajectory is not None else [])

    def extra_repr(self) -> str:
        return f"observation_dim={self.observation_dim}, max_skills={self.max_skills}"

    def __getattr__(self, name: str):
        if name in compat.MOVED_ATTRIBUTES:
            return compat.moved_attribute(self, name)
        return super().__getattr__(name)

    # ------------------------------------------------------------------ skill state
    @property
    def library(self) -> SkillLibrary | None:
        """The :class:`~torchrl_sileo.skills.SkillLibrary` whose skills this model predicts (read, not owned)."""
        return self._composites.library

    @property
    def num_skills(self) -> int:
        """Number of skill slots (:class:`~torchrl_sileo.SkillDynamics`)."""
        return self.max_skills

    @property
    def rotations(self) -> torch.Tensor:
        """``(max_skills, n, n)``: the primitive rotations (:attr:`primitives`); composites' are
        :meth:`skill_rotations`."""
        return self.primitives.rotations

    @property
    def primitive_usable(self) -> torch.Tensor:
        """``(max_skills,)`` bool: primitive slots whose rotation may be predicted with."""
        return self.primitives.usable

    @property
    def duration(self) -> torch.Tensor:
        """``(max_skills,)`` long: primitive steps per skill (the library's length; 1 without a library)."""
        return self._composites.duration()

    @property
    def defined(self) -> torch.Tensor:
        """``(max_skills,)`` bool: skills whose every primitive has a rotation (active ones, with a library)."""
        return self._composites.defined()

    @property
    def usable_mask(self) -> torch.Tensor:
        """``(max_skills,)`` bool: skills that may be predicted: defined, and unique unless allowed."""
        return self._composites.usable()

    def verify(self) -> None:
        """Check the invariant between the library and the model: every active skill's primitives have a
        rotation, so a skill the library lists is one the model predicts.

        Raises:
            ValueError: naming the active skills that execute a primitive without a rotation.
        """
        self._composites.verify()

    # ------------------------------------------------------------------ rotations
    def skill_rotations(self) -> torch.Tensor:
        """``(max_skills, n, n)``: the rotation of every skill, composites as products of their primitives'
        (``R_L ... R_1`` for a sequence executed first to last); cached until a rotation or the library changes."""
        return self._composites.rotations()

    def _rotate(self, y: torch.Tensor, skill: torch.Tensor, transposed: torch.Tensor) -> torch.Tensor:
        """``R_skill y`` for ``y (N, m)`` and ``transposed`` ``(K, m, m)`` holding ``R_k^T``, by :meth:`rotation_path`."""
        return rotate_points(
            y, skill, transposed, self.rotation_path(y.shape[0], transposed.shape[0], transposed.shape[-1])
        )

    def _rotator(self, composites: bool) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
        """``rotate(y, index)``: the points ``y (N, n)`` rotated by the skills ``index`` (``composites``) or by the
        primitive slots ``index``; in the ``r`` coordinates of the primitives' shared subspace when they have one
        (``y + U (Q - I) U^T y``, :class:`~torchrl_sileo.world_model.SubspaceRotations`)."""
        basis = self.primitives.subspace
        if basis is None:
            rotations = self.skill_rotations() if composites else self.rotations
            transposed = self._composites.transposed(rotations, "skill" if composites else "primitive")
            return lambda y, index: self._rotate(y, index, transposed)
        small = self.primitives.subspace_rotations
        small = self._composites.rotations(small) if composites else small
        transposed = self._composites.transposed(
            small, "subspace skill" if composites else "subspace primitive"
        )

        def rotate(y: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
            a = y @ basis
            return torch.addmm(y, self._rotate(a, index, transposed) - a, basis.mT)

        return rotate

    def rotation_path(self, samples: int, skills: int, size: int | None = None) -> str:
        """The product :meth:`predict` uses for ``samples`` points and ``skills`` rotations of ``size`` (default:
        the sphere's; the subspace's with :class:`~torchrl_sileo.world_model.SubspaceRotations`): ``prediction_path``
        unless ``"auto"``, then by shape (:func:`~torchrl_sileo.geometry.products.product_path`)."""
        path = self.prediction_path
        if path != "auto":
            return path
        if size is None:
            basis = self.primitives.subspace
            size = self.sphere_dim if basis is None else basis.shape[-1]
        return product_path(samples, skills, size)

    def embed(self, observation: torch.Tensor) -> torch.Tensor:
        """The points ``p(x)`` of S^d that the rotations act on (:meth:`SphereEmbedding.embed`)."""
        return self.embedding.embed(observation)

    def unembed(self, points: torch.Tensor) -> torch.Tensor:
        """The inverse of :meth:`embed`."""
        return self.embedding.unembed(points)

    def fit_normalization(self, observations: torch.Tensor) -> None:
        """Fit the embedding's standardisation to ``observations`` (:meth:`SphereEmbedding.fit`)."""
        self.embedding.fit(observations)

    @property
    def loc(self) -> torch.Tensor:
        return self.embedding.loc

    @property
    def scale(self) -> torch.Tensor:
        return self.embedding.scale

    # ------------------------------------------------------------------ prediction
    def predict(self, observation: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
        """The predicted observation after ``skill`` (a composite runs to its end); no input checks."""
        batch = observation.shape[:-1]
        y = self.embedding.embed(observation.reshape(-1, self.observation_dim))
        y = self._rotator(composites=True)(y, skill.reshape(-1).to(y.device, torch.long))
        return self.embedding.unembed(y).reshape(*batch, self.observation_dim).to(observation.dtype)

    def predict_trajectory(self, observation: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
        """The observations after each primitive step of ``skill``: ``(..., L, d)`` with ``L`` the longest
        duration in the library; entries past a skill's duration repeat its last observation. No input checks."""
        batch = observation.shape[:-1]
        skill = skill.reshape(-1).to(self.primitives.fitted.device, torch.long)
        y = self.embedding.embed(observation.reshape(-1, self.observation_dim))
        points = self._composites.trajectory(y, skill, self._rotator(composites=False))
        return (
            self.embedding.unembed(points)
            .reshape(*batch, points.shape[1], self.observation_dim)
            .to(observation.dtype)
        )

    def check_inputs(self, observation: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
        """Validate an observation ``(..., d)`` and skill indices of its batch shape; return the skills (long).

        One host synchronisation when the inputs are valid (the checks are reduced together).

        Raises:
            ValueError: on a wrong dtype or shape, a non-finite observation, or a skill that is out of range or
                not usable (naming the skills).
        """
        return inputs.check_prediction(self, observation, skill)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the prediction (and the trajectory, when its key is set) for the observation and skill."""
        key = self.tensor_keys
        if self.validate_inputs:
            observation, skill = inputs.read(tensordict, key.observation), inputs.read(tensordict, key.skill)
            skill = self.check_inputs(observation, skill)
        else:
            observation, skill = tensordict.get(key.observation), tensordict.get(key.skill)
            skill = skill.reshape(observation.shape[:-1])
        if key.trajectory is None:
            tensordict.set(key.next_observation, self.predict(observation, skill))
            return tensordict
        trajectory = self.predict_trajectory(observation, skill)
        tensordict.set(key.trajectory, trajectory)
        tensordict.set(key.next_observation, trajectory[..., -1, :])
        return tensordict

    # ------------------------------------------------------------------ learning
    def observe(self, tensordict: TensorDictBase, weights: torch.Tensor | None = None) -> None:
        """Accumulate the primitive transitions of ``tensordict`` and re-solve the skills that are due.

        Args:
            tensordict: the observation, the skill (primitive slots) and the next observation, any batch shape.
            weights: optional non-negative weights of the batch's shape.

        Raises:
            ValueError: on a wrong shape, a non-finite value, a skill out of range or not a primitive; nothing
                changes then.
        """
        skill, x, x_next, weights = inputs.check_transitions(self, tensordict, weights)
        if skill.numel() == 0:
            return
        if self.embedding.normalization == "fixed" and not self.embedding.standardised:
            warnings.warn(
                "RotationWorldModel.observe: normalization='fixed' was never fitted, so the standardisation is the "
                "identity; call fit_normalization(observations) first, or use normalization='running' or 'none'.",
                stacklevel=2,
            )
        self.embedding.update(torch.cat([x, x_next]))
        with torch.no_grad():
            self.primitives.add(skill, self.embed(x), self.embed(x_next), weights)
        self.primitives.solve_due()

    def fit(
        self,
        tensordict: TensorDictBase,
        skills: torch.Tensor | Sequence[int] | None = None,
        *,
        sphere_map: str | None = None,
        weights: torch.Tensor | None = None,
    ) -> None:
        """Restart the rotations of ``skills`` from the labelled transitions of ``tensordict`` and solve them.

        ``skills`` (default: those the transitions are labelled with) forget their statistics first. With
        ``sphere_map`` the transitions are embedded with that map instead of the model's (the walker "two
        projections" ablation: rotations built under one map, updated online under the other). The running
        normalisation is not updated, except that a standardisation never fitted nor updated (``"running"`` or
        ``"fixed"`` before any :meth:`fit_normalization` or :meth:`observe`) is first fitted to the observations
        of these transitions, before and after, so that the rotations are never solved under an identity
        standardisation by accident (a learned embedding's standardisation belongs to its training and is never
        moved here). ``weights`` are optional non-negative weights of the transitions.
        """
        skill, x, x_next, weights, skills = inputs.check_fit(self, tensordict, skills, sphere_map, weights)
        if self.embedding.fit_if_unset(torch.cat([x, x_next])):
            logger.info(
                "RotationWorldModel.fit: fitted the unfitted standardisation to %d transitions", len(x)
            )
        self.primitives.reset(skills)
        embed = (
            self.embedding.embed
            if sphere_map is None
            else lambda v: self.embedding.embed(v, sphere_map=sphere_map)
        )
        with torch.no_grad():
            self.primitives.add(skill, embed(x), embed(x_next), weights)
        self.primitives.solve(skills)

    def fit_subspace(self, tensordict: TensorDictBase) -> None:
        """Refit the subspace the primitives share (:meth:`SubspaceRotations.fit_basis
        <torchrl_sileo.world_model.SubspaceRotations.fit_basis>`) to the embedded points of the labelled
        transitions of ``tensordict``, before and after, and re-solve every primitive with data under it.

        Raises:
            ValueError: when the primitives share no subspace (they are not a
                :class:`~torchrl_sileo.world_model.SubspaceRotations`), on the input errors of :meth:`fit`, or for
                fewer points than the subspace's size; nothing changes then.
        """
        if self.primitives.subspace is None:
            raise ValueError(
                f"fit_subspace needs primitives that share a subspace (SubspaceRotations), got "
                f"{type(self.primitives).__name__}."
            )
        _, x, x_next, _ = inputs.check_transitions(self, tensordict, None)
        with torch.no_grad():
            self.primitives.fit_basis(torch.cat([self.embed(x), self.embed(x_next)]))

    def solve(self, skills: torch.Tensor | Sequence[int] | None = None) -> None:
        """Re-solve the rotations of primitive ``skills`` (default: every slot with data) in one batched SVD."""
        if skills is not None:
            skills = self.primitives.indices(skills, "skills")
            inputs.check_primitives(self, skills, "skills")
        self.primitives.solve(skills)

    def set_rotation(self, index: int, rotation: torch.Tensor) -> None:
        """Plant the rotation of primitive slot ``index`` (marked usable); its statistics are forgotten."""
        inputs.check_primitives(self, self.primitives.indices(index, "index"), "index")
        self.primitives.plant(index, rotation)

    def reset(self, skills: torch.Tensor | Sequence[int]) -> None:
        """Forget the statistics and rotations of primitive slots ``skills`` (back to the identity, unfitted)."""
        self.primitives.reset(skills)

    # ------------------------------------------------------------------ transfer
    def transitions_batch(
        self, observation: torch.Tensor, skill: torch.Tensor, next_observation: torch.Tensor
    ):
        """A TensorDict of transitions under this model's keys (for :meth:`observe` and :meth:`fit`)."""
        key = self.tensor_keys
        return TensorDict(
            {key.observation: observation, key.skill: skill, key.next_observation: next_observation},
            batch_size=skill.shape,
        )
