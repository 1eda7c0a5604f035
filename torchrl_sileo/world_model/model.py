"""The rotation world model: predictions of skills as rotations of the sphere-embedded observation."""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_sileo._keys import AcceptsKeys
from torchrl_sileo._validation import check_integer, check_one_of
from torchrl_sileo.embedding import SphereEmbedding
from torchrl_sileo.geometry.products import PRODUCT_PATHS, product_path, rotate_points
from torchrl_sileo.skills.library import SkillLibrary
from torchrl_sileo.world_model import inputs
from torchrl_sileo.world_model.primitives import PrimitiveRotations

__all__ = ["RotationWorldModel"]

# Buffers that lived on the model before they moved to its ``primitives`` (old checkpoints still load).
_MOVED_STATE = ("rotations", "fitted", "planted", "unique", "transitions", "pending", "accumulator.B",
                "accumulator.count")  # fmt: skip
# Attributes that moved to ``primitives``: deprecated aliases on the model for one release.
_MOVED_ATTRIBUTES = frozenset({"fitted", "planted", "unique", "transitions", "pending", "accumulator",
                               "identity_prior", "min_transitions", "allow_non_unique", "forgetting",
                               "resolve_every"})  # fmt: skip


class RotationWorldModel(AcceptsKeys, TensorDictModuleBase):
    """Predict the next observation of a skill as a rotation of the sphere-embedded observation.

    An observation ``x`` in R^d is embedded on the unit sphere S^d by a :class:`~torchrl_sileo.SphereEmbedding`
    ``p`` (standardisation, then the stereographic map of the paper's A.1.1 or the geodesic map of A.1.2),
    rotated and mapped back: ``x' = p^-1(R_k p(x))``. A prediction costs one mat-vec per sample, O(d^2) (A.4), computed
    by the product that is fastest for the shape (:meth:`rotation_path`).

    **Primitive skills** own a rotation in SO(d+1), kept with its statistics by :attr:`primitives` (a
    :class:`~torchrl_sileo.world_model.PrimitiveRotations`). :meth:`observe` streams (observation, skill, next
    observation) triples into per-skill Wahba accumulators (A.3), ``B_k = sum w p(x') p(x)^T``, decayed by
    ``forgetting``; a skill is re-solved (one batched SVD) once it has ``resolve_every`` new transitions, or on
    :meth:`solve`. :meth:`fit` restarts skills from a labelled batch of transitions (a pruning's new
    primitives); :meth:`set_rotation` plants a known rotation.

    A rotation is solved under an identity prior and is usable once it has enough transitions
    (:class:`~torchrl_sileo.world_model.PrimitiveRotations` says why); the defaults (prior 2, 2d transitions) are
    chosen on held-out DMControl transitions, ``benchmarks/bench_model_quality.py``.

    **Composite skills** come from ``library``: slot ``k`` here is skill ``k`` there, and a composite's rotation is
    the product of its primitives' rotations (``skill_rotations``), its duration the library's length. Without a
    library every slot is a primitive of duration 1.

    The keys are ``"observation"``, ``"skill"`` and ``("next", "observation")`` (rename them with
    :meth:`set_keys`); ``trajectory`` (default ``None``: not written) receives the observations after each
    primitive step of the skill, ``(..., max duration, d)``, for rewards scored step by step.

    Reference: SILEO paper, sections 3.1 and 3.2 and appendices A.1, A.3 and A.4.

    Args:
        observation_dim: d, the size of the observation.
        max_skills: number of skill slots; the library's when one is given.

    Keyword Args:
        library: the :class:`~torchrl_sileo.skills.SkillLibrary` whose composites this model predicts.
        sphere_map, sphere_scale, normalization, min_scale: the :class:`~torchrl_sileo.SphereEmbedding`
            (defaults ``"stereographic"``, ``sqrt(d)``, ``"running"``, 1e-4).
        resolve_every: re-solve a skill after this many new transitions; ``None`` (default) to solve only on
            demand with :meth:`solve`.
        forgetting: decay factor of the accumulators per transition of a skill, in ``(0, 1]``. Defaults to 1.
        identity_prior: strength of the identity prior, in pseudo "no change" transitions per dimension of the
            sphere (``B + identity_prior * I``). Defaults to 2.
        min_transitions: transitions a fitted skill needs to be usable; ``None`` (default): ``2 d``.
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
        if library is not None:
            if not isinstance(library, SkillLibrary):
                raise ValueError(f"library must be a SkillLibrary, got {type(library).__name__}.")
            if max_skills is not None and max_skills != library.max_skills:
                raise ValueError(
                    f"max_skills must be the library's ({library.max_skills}) or None, got {max_skills!r}."
                )
            max_skills = library.max_skills
        elif max_skills is None:
            raise ValueError("max_skills must be given when there is no library, got None.")
        self.max_skills = check_integer("max_skills", max_skills)
        self.__dict__["_library"] = (
            library  # read, not owned: not a submodule, not in this model's state_dict
        )
        self.validate_inputs = validate_inputs
        self.prediction_path = check_one_of("prediction_path", prediction_path, PRODUCT_PATHS)
        check_one_of("dtype", dtype, (torch.float32, torch.float64))
        self.embedding = SphereEmbedding(
            observation_dim, sphere_map=sphere_map, sphere_scale=sphere_scale, normalization=normalization,
            min_scale=min_scale, dtype=dtype, device=device,
        )  # fmt: skip
        self.sphere_dim = observation_dim + 1
        self.primitives = PrimitiveRotations(
            self.max_skills, self.sphere_dim, forgetting=forgetting, identity_prior=identity_prior,
            min_transitions=2 * self.observation_dim if min_transitions is None else min_transitions,
            allow_non_unique=allow_non_unique, resolve_every=resolve_every, dtype=dtype, device=device,
        )  # fmt: skip
        self._cache: dict[str, object] = {}
        self.register_load_state_dict_pre_hook(_move_old_state)
        self.register_load_state_dict_post_hook(lambda module, _: module._cache.clear())
        self._init_keys()

    def _keys_changed(self) -> None:
        keys = self.tensor_keys
        self.in_keys = [keys.observation, keys.skill]
        self.out_keys = [keys.next_observation] + ([keys.trajectory] if keys.trajectory is not None else [])

    def extra_repr(self) -> str:
        return f"observation_dim={self.observation_dim}, max_skills={self.max_skills}"

    def __getattr__(self, name: str):
        if name in _MOVED_ATTRIBUTES:
            warnings.warn(
                f"RotationWorldModel.{name} is deprecated: use model.primitives.{name}.",
                FutureWarning,
                stacklevel=2,
            )
            return getattr(self.primitives, name)
        return super().__getattr__(name)

    # ------------------------------------------------------------------ skill state
    @property
    def library(self) -> SkillLibrary | None:
        """The :class:`~torchrl_sileo.skills.SkillLibrary` whose skills this model predicts (read, not owned)."""
        return self.__dict__["_library"]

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

    def _sequences(self) -> torch.Tensor:
        """``(max_skills, L)`` primitive slots each skill executes (``-1`` padded), ``L`` the longest duration."""
        lib = self.library
        if lib is None:
            return torch.arange(self.max_skills, device=self.rotations.device)[:, None]
        key = ("sequences", id(lib), lib.sequence._version, lib.length._version, lib.active._version)
        if self._cache.get("sequences_key") != key:
            longest = max(int(lib.length.max()), 1)
            seq = lib.sequence[:, :longest].to(self.rotations.device).clone()
            slots = torch.arange(self.max_skills, device=seq.device)
            seq[:, 0] = torch.where(
                lib.length.to(seq.device) > 0, seq[:, 0], slots
            )  # unused slots: themselves
            self._cache.update(sequences_key=key, sequences=seq)
        return self._cache["sequences"]

    @property
    def duration(self) -> torch.Tensor:
        """``(max_skills,)`` long: primitive steps per skill (the library's length; 1 without a library)."""
        return (self._sequences() >= 0).sum(-1)

    def _all_steps(self, flags: torch.Tensor) -> torch.Tensor:
        seq = self._sequences()
        return (flags[seq.clamp_min(0)] | (seq < 0)).all(-1)

    @property
    def defined(self) -> torch.Tensor:
        """``(max_skills,)`` bool: skills whose every primitive has a rotation (active ones, with a library)."""
        defined = self._all_steps(self.primitives.fitted)
        return defined if self.library is None else defined & self.library.active.to(defined.device)

    @property
    def usable_mask(self) -> torch.Tensor:
        """``(max_skills,)`` bool: skills that may be predicted: defined, and unique unless allowed."""
        usable = self._all_steps(self.primitive_usable)
        return usable if self.library is None else usable & self.library.active.to(usable.device)

    def verify(self) -> None:
        """Check the invariant between the library and the model: every active skill's primitives have a
        rotation, so a skill the library lists is one the model predicts.

        Raises:
            ValueError: naming the active skills that execute a primitive without a rotation.
        """
        if self.library is None:
            return
        broken = self.library.active.to(self.rotations.device) & ~self.defined
        if bool(broken.any()):
            ids = broken.nonzero().flatten().tolist()
            raise ValueError(
                f"skills {ids} are active in the library but execute primitives without a rotation "
                f"(primitives {sorted(set(self._sequences()[ids].flatten().tolist()) - {-1})} are not all fitted)."
            )

    # ------------------------------------------------------------------ rotations
    def skill_rotations(self) -> torch.Tensor:
        """``(max_skills, n, n)``: the rotation of every skill, composites as products of their primitives'
        (``R_L ... R_1`` for a sequence executed first to last); cached until a rotation or the library changes."""
        seq = self._sequences()
        key = (self.rotations._version, id(self.rotations), self._cache.get("sequences_key"))
        if self._cache.get("rotations_key") != key:
            steps = seq.shape[1]
            if steps == 1:
                rotations = self.rotations
            else:
                eye = torch.eye(self.sphere_dim, dtype=self.rotations.dtype, device=self.rotations.device)
                rotations = self.rotations[seq[:, 0].clamp_min(0)]
                composite = (seq[:, 1] >= 0).nonzero().squeeze(-1)
                product = rotations[composite]
                for step in range(1, steps):
                    index = seq[composite, step]
                    step_rotation = torch.where(
                        (index >= 0)[:, None, None], self.rotations[index.clamp_min(0)], eye
                    )
                    product = step_rotation @ product
                rotations = rotations.index_copy(0, composite, product)
            self._cache.update(rotations_key=key, rotations=rotations)
        return self._cache["rotations"]

    def _transposed(self, rotations: torch.Tensor, name: str) -> torch.Tensor:
        """``(K, n, n)`` contiguous ``R_k^T`` of ``rotations`` (the skills' or the primitives'), cached until they
        change: the products of :meth:`_rotate` read them as right-hand operands."""
        key = (id(rotations), rotations._version)
        if self._cache.get(f"{name}_transposed_key") != key:
            self._cache.update(
                {f"{name}_transposed_key": key, f"{name}_transposed": rotations.mT.contiguous()}
            )
        return self._cache[f"{name}_transposed"]

    def _rotate(self, y: torch.Tensor, skill: torch.Tensor, transposed: torch.Tensor) -> torch.Tensor:
        """``R_skill y`` for ``y (N, n)`` and ``transposed`` ``(K, n, n)`` holding ``R_k^T``, by :meth:`rotation_path`."""
        return rotate_points(y, skill, transposed, self.rotation_path(y.shape[0], transposed.shape[0]))

    def rotation_path(self, samples: int, skills: int) -> str:
        """The product :meth:`predict` uses for ``samples`` points and ``skills`` rotations: ``prediction_path``
        unless ``"auto"``, then by shape (:func:`~torchrl_sileo.geometry.products.product_path`)."""
        path = self.prediction_path
        return product_path(samples, skills, self.sphere_dim) if path == "auto" else path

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
        transposed = self._transposed(self.skill_rotations(), "skill")
        y = self._rotate(y, skill.reshape(-1).to(y.device, torch.long), transposed)
        return self.embedding.unembed(y).reshape(*batch, self.observation_dim).to(observation.dtype)

    def predict_trajectory(self, observation: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
        """The observations after each primitive step of ``skill``: ``(..., L, d)`` with ``L`` the longest
        duration in the library; entries past a skill's duration repeat its last observation. No input checks."""
        batch = observation.shape[:-1]
        seq = self._sequences()[skill.reshape(-1).to(self.rotations.device, torch.long)]
        y = self.embedding.embed(observation.reshape(-1, self.observation_dim))
        transposed = self._transposed(self.rotations, "primitive")
        if seq.shape[1] == 1:
            points = self._rotate(y, seq[:, 0], transposed).unsqueeze(1)
        else:
            points = y.new_empty(y.shape[0], seq.shape[1], y.shape[1])
            for step in range(seq.shape[1]):
                index = seq[:, step]
                y = torch.where((index >= 0)[:, None], self._rotate(y, index.clamp_min(0), transposed), y)
                points[:, step] = y
        return (
            self.embedding.unembed(points)
            .reshape(*batch, seq.shape[1], self.observation_dim)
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

    def _usable(self) -> torch.Tensor:
        """:attr:`usable_mask`, cached until a rotation's state, the usability rule or the library changes
        (for :meth:`check_inputs`; the public property returns a fresh tensor)."""
        lib, prims = self.library, self.primitives
        self._sequences()  # refreshes the sequences' cache key
        key = (
            tuple((id(t), t._version) for t in (prims.fitted, prims.planted, prims.transitions, prims.unique)),
            prims.min_transitions, prims.allow_non_unique, self._cache.get("sequences_key"),
            None if lib is None else (id(lib.active), lib.active._version),
        )  # fmt: skip
        if self._cache.get("usable_key") != key:
            self._cache.update(usable_key=key, usable=self.usable_mask)
        return self._cache["usable"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the prediction (and the trajectory, when its key is set) for the observation and skill."""
        key = self.tensor_keys
        observation = tensordict.get(key.observation)
        skill = tensordict.get(key.skill)
        if self.validate_inputs:
            skill = self.check_inputs(observation, skill)
        else:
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
        self.embedding.update(torch.cat([x, x_next]))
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
        normalisation is not updated. ``weights`` are optional non-negative weights of the transitions.
        """
        skill, x, x_next, weights = inputs.check_transitions(self, tensordict, weights)
        if sphere_map is not None:
            check_one_of("sphere_map", sphere_map, ("stereographic", "geodesic"))
        skills = skill.unique() if skills is None else self.primitives.indices(skills, "skills")
        inputs.check_primitives(self, skills, "skills")
        if not bool(torch.isin(skill, skills).all()):
            raise ValueError(f"the transitions' skills must be among skills {skills.tolist()}.")
        self.primitives.reset(skills)
        embed = self.embedding.embed
        self.primitives.add(
            skill, embed(x, sphere_map=sphere_map), embed(x_next, sphere_map=sphere_map), weights
        )
        self.primitives.solve(skills)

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


def _move_old_state(module: torch.nn.Module, state_dict: dict, prefix: str, *args) -> None:
    """Rename the primitives' buffers of a checkpoint written before they moved to ``primitives``."""
    for name in _MOVED_STATE:
        if prefix + name in state_dict and prefix + "primitives." + name not in state_dict:
            state_dict[prefix + "primitives." + name] = state_dict.pop(prefix + name)
