"""SILEO's dynamics model: one rotation of the observation sphere per primitive skill (paper, 3.1-3.2, A.3, A.4).

:class:`RotationWorldModel` owns the primitive rotations, their Wahba statistics and the sphere embedding of
observations; a composite skill's rotation is the product of its primitives' rotations, derived from the
sequences of the :class:`~torchrl_sileo.skills.SkillLibrary` it reads (the library owns the skill graph).
"""

from __future__ import annotations

import dataclasses
import logging
import warnings
from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_sileo import geometry
from torchrl_sileo._keys import AcceptsKeys
from torchrl_sileo._validation import check_finite_tensor, check_integer, check_one_of, check_real
from torchrl_sileo.embedding import SphereEmbedding
from torchrl_sileo.geometry._checks import check_rotation
from torchrl_sileo.geometry.sphere import _SQUARE_SAFE, POLE_EPS
from torchrl_sileo.skills.library import SkillLibrary

__all__ = ["RotationWorldModel"]

logger = logging.getLogger(__name__)

# The sparse CSR product of RotationWorldModel._rotate is a stable use of a "beta" API; keep its notice quiet.
warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta state")

#: Prediction paths of :meth:`RotationWorldModel.rotation_path`.
PREDICTION_PATHS = ("auto", "sparse", "padded", "buckets", "dense")
# Thresholds of the "auto" path, measured by benchmarks/bench_scaling.py (see benchmarks/speed.md).
_DENSE_MAX_WIDTH = 64  # K n up to this: one dense product against every skill
_PADDED_MIN_DIM = 40  # n from this: one batched product over padded skill buckets
_BUCKETS_MIN_DIM = 128  # n from this: one GEMM per skill bucket


def _rotate_sparse(y: torch.Tensor, skill: torch.Tensor, transposed: torch.Tensor) -> torch.Tensor:
    """``R_skill y`` as one sparse (N, K n) x dense (K n, n) product: sample i fills the n columns of its skill."""
    num, n = y.shape
    columns = (skill.unsqueeze(-1) * n + torch.arange(n, device=y.device)).reshape(-1)
    rows = torch.arange(0, num * n + 1, n, device=y.device)
    samples = torch.sparse_csr_tensor(
        rows, columns, y.reshape(-1), size=(num, transposed.shape[0] * n), check_invariants=False
    )
    return samples @ transposed.reshape(-1, n)


def _rotate_buckets(y: torch.Tensor, skill: torch.Tensor, transposed: torch.Tensor) -> torch.Tensor:
    """``R_skill y`` with the samples sorted by skill: one ``(N_k, n) x (n, n)`` GEMM per skill present."""
    order = torch.argsort(skill)
    used, counts = torch.unique_consecutive(skill[order], return_counts=True)
    ordered = y[order]
    out = torch.empty_like(ordered)
    start = 0
    for k, count in zip(used.tolist(), counts.tolist(), strict=True):
        torch.mm(ordered[start : start + count], transposed[k], out=out[start : start + count])
        start += count
    return torch.empty_like(y).index_copy_(0, order, out)


def _rotate_padded(y: torch.Tensor, skill: torch.Tensor, transposed: torch.Tensor) -> torch.Tensor:
    """``R_skill y`` as one batched product: the samples of each skill in a ``(K, m, n)`` block (``m`` the largest
    bucket, zero padding), times ``(K, n, n)``, then gathered back."""
    num_skills, n = transposed.shape[:2]
    order = torch.argsort(skill)
    counts = torch.bincount(skill, minlength=num_skills)
    ordered_skill = skill[order]
    position = torch.arange(y.shape[0], device=y.device) - (torch.cumsum(counts, 0) - counts)[ordered_skill]
    width = int(counts.max()) if y.shape[0] else 0
    slot = ordered_skill * width + position
    blocks = y.new_zeros(num_skills * width, n).index_copy_(0, slot, y[order])
    out = torch.bmm(blocks.view(num_skills, width, n), transposed).view(-1, n)
    return torch.empty_like(y).index_copy_(0, order, out.index_select(0, slot))


def _rotate_dense(y: torch.Tensor, skill: torch.Tensor, transposed: torch.Tensor) -> torch.Tensor:
    """``R_skill y`` as one GEMM against every skill, ``(N, n) x (n, K n)``, then a gather of each sample's block."""
    num_skills, n = transposed.shape[:2]
    every = y @ transposed.permute(1, 0, 2).reshape(n, num_skills * n)
    return every.view(-1, num_skills, n)[torch.arange(y.shape[0], device=y.device), skill]


class RotationWorldModel(AcceptsKeys, TensorDictModuleBase):
    """Predict the next observation of a skill as a rotation of the sphere-embedded observation.

    An observation ``x`` in R^d is embedded on the unit sphere S^d by a :class:`~torchrl_sileo.SphereEmbedding`
    ``p`` (standardisation, then the stereographic map of the paper's A.1.1 or the geodesic map of A.1.2),
    rotated and mapped back: ``x' = p^-1(R_k p(x))``. A prediction costs one mat-vec per sample, O(d^2) (A.4), computed
    by the product that is fastest for the shape (:meth:`rotation_path`).

    **Primitive skills** own a rotation in SO(d+1). :meth:`observe` streams (observation, skill, next
    observation) triples into per-skill Wahba accumulators (A.3), ``B_k = sum w p(x') p(x)^T``, decayed by
    ``forgetting``; a skill is re-solved (one batched SVD) once it has ``resolve_every`` new transitions, or on
    :meth:`solve`. :meth:`fit` restarts skills from a labelled batch of transitions (a pruning's new
    primitives); :meth:`set_rotation` plants a known rotation.

    **A statistically sound fit.** "No change" is the right prior for a short step, so a rotation is solved from
    ``B_k + identity_prior * I``: as if ``identity_prior * (d + 1)`` transitions of isotropically spread points
    had left them unchanged (``E[y y^T] = I / (d + 1)`` on S^d). The prior fades as data accumulates and makes
    every fit unique; without it (``identity_prior=0``) a fit from fewer than d transitions is not unique (rank of
    ``B_k`` below d) and a fit from a few more lies far from the identity. A fitted skill is *usable* once its
    optimum is unique (unless ``allow_non_unique``) and it has at least ``min_transitions`` transitions (counted
    without forgetting); a planted rotation is usable at once. The defaults (prior 2, 2d transitions) are chosen
    on held-out DMControl transitions, ``benchmarks/bench_model_quality.py``.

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

    rotations: torch.Tensor
    fitted: torch.Tensor
    planted: torch.Tensor
    unique: torch.Tensor
    transitions: torch.Tensor
    pending: torch.Tensor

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
        if resolve_every is not None:
            check_integer("resolve_every", resolve_every)
        self.resolve_every = resolve_every
        self.forgetting = check_real("forgetting", forgetting, minimum=0.0, maximum=1.0, open_minimum=True)
        self.identity_prior = check_real("identity_prior", identity_prior, minimum=0.0)
        min_transitions = 2 * self.observation_dim if min_transitions is None else min_transitions
        self.min_transitions = check_integer("min_transitions", min_transitions, minimum=0)
        self.allow_non_unique = bool(allow_non_unique)
        self.validate_inputs = validate_inputs
        self.prediction_path = check_one_of("prediction_path", prediction_path, PREDICTION_PATHS)
        check_one_of("dtype", dtype, (torch.float32, torch.float64))
        self.embedding = SphereEmbedding(
            observation_dim, sphere_map=sphere_map, sphere_scale=sphere_scale, normalization=normalization,
            min_scale=min_scale, dtype=dtype, device=device,
        )  # fmt: skip
        n, k = observation_dim + 1, self.max_skills
        self.sphere_dim = n
        self.accumulator = geometry.RotationAccumulator(
            k, n, forgetting=self.forgetting, dtype=dtype, device=device
        )
        self.register_buffer("rotations", torch.eye(n, dtype=dtype, device=device).expand(k, n, n).clone())
        # fitted: a rotation was solved from transitions or planted; unique: that optimum is unique (A.3);
        # transitions: observed per slot since its last reset, without forgetting
        self.register_buffer("fitted", torch.zeros(k, dtype=torch.bool, device=device))
        self.register_buffer("planted", torch.zeros(k, dtype=torch.bool, device=device))
        self.register_buffer("transitions", torch.zeros(k, dtype=torch.long, device=device))
        self.register_buffer("unique", torch.zeros(k, dtype=torch.bool, device=device))
        self.register_buffer("pending", torch.zeros(k, dtype=torch.long, device=device))
        self._cache: dict[str, object] = {}
        self.register_load_state_dict_post_hook(lambda module, _: module._cache.clear())
        self._init_keys()

    def _keys_changed(self) -> None:
        keys = self.tensor_keys
        self.in_keys = [keys.observation, keys.skill]
        self.out_keys = [keys.next_observation] + ([keys.trajectory] if keys.trajectory is not None else [])

    def extra_repr(self) -> str:
        return f"observation_dim={self.observation_dim}, max_skills={self.max_skills}"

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
    def primitive_usable(self) -> torch.Tensor:
        """``(max_skills,)`` bool: primitive slots whose rotation may be predicted with."""
        enough = self.planted | (self.transitions >= self.min_transitions)
        return self.fitted & enough & (self.unique | self.allow_non_unique)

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
        defined = self._all_steps(self.fitted)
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
        broken = self.library.active.to(self.fitted.device) & ~self.defined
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
            self._cache.update(rotations_key=key, rotations=rotations, stack=None)
        return self._cache["rotations"]

    def _stack(self) -> torch.Tensor:
        """``(K n, n)`` stack of the transposed skill rotations (cached with them)."""
        return self._transposed(self.skill_rotations(), "skill").reshape(-1, self.sphere_dim)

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
        """``R_skill @ y`` for ``y (N, n)`` and ``transposed`` ``(K, n, n)`` holding ``R_k^T``, by the path
        :meth:`rotation_path` picks for the shape."""
        path = self.rotation_path(y.shape[0], transposed.shape[0])
        if path == "buckets":
            return _rotate_buckets(y, skill, transposed)
        if path == "dense":
            return _rotate_dense(y, skill, transposed)
        if path == "padded":
            return _rotate_padded(y, skill, transposed)
        return _rotate_sparse(y, skill, transposed)

    def rotation_path(self, samples: int, skills: int) -> str:
        """The product :meth:`predict` uses for ``samples`` points and ``skills`` rotations: ``prediction_path``
        unless ``"auto"``, then by shape (``benchmarks/bench_scaling.py`` measures each path):

        - ``"sparse"``: one sparse (N, K n) x dense (K n, n) product, each row of the left factor holding one
          sample in the columns of its skill (no copy of any n x n matrix); fastest for small n, where a
          prediction is bounded by per-operation overhead, not arithmetic.
        - ``"padded"``: the samples sorted into one zero-padded ``(K, m, n)`` block per skill and one batched
          product with the ``(K, n, n)`` rotations (one call, each rotation read once, up to about twice the
          multiply-adds); fastest for medium n (about 40 to 128).
        - ``"buckets"``: the samples sorted by skill, one dense GEMM ``Y_k R_k^T`` per skill present (each rotation
          read once, no padding); fastest from n of about 128 when buckets hold several samples.
        - ``"dense"``: one GEMM against all the skills (``N K n^2`` multiply-adds), then a gather; only for a
          handful of small rotations (``K n <= 64``).
        """
        path = self.prediction_path
        if path != "auto":
            return path
        n = self.sphere_dim
        if skills * n <= _DENSE_MAX_WIDTH:
            return "dense"
        if samples < 2 * skills or n < _PADDED_MIN_DIM:
            return "sparse"
        return "buckets" if n >= _BUCKETS_MIN_DIM else "padded"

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
    def _affine(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """The stereographic embedding folded into ``(loc, 1 / (scale s), scale s)`` (cached until the statistics
        change); ``None`` for the geodesic map, which keeps :class:`SphereEmbedding`'s own code."""
        emb = self.embedding
        if emb.sphere_map_name != "stereographic":
            return None
        key = (id(emb.loc), emb.loc._version, id(emb.scale), emb.scale._version, emb.sphere_scale)
        if self._cache.get("affine_key") != key:
            out_scale = emb.scale * emb.sphere_scale
            self._cache.update(affine_key=key, affine=(emb.loc.clone(), 1.0 / out_scale, out_scale))
        return self._cache["affine"]

    def _embed_points(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`embed` of ``x (N, d)`` on the prediction path: the same map in fewer passes over the data
        (standardisation and the sphere map's scale in one product, the overflow guard of
        :func:`~torchrl_sileo.geometry.to_sphere` kept)."""
        affine = self._affine()
        if affine is None:
            return self.embedding.embed(x)
        loc, inverse, _ = affine
        z = (x.to(loc.dtype) - loc).mul_(inverse)
        m = z.abs().amax(-1, keepdim=True).mul_(1.0 / _SQUARE_SAFE).clamp_min_(1.0)
        z = z.div_(m)
        sq = torch.linalg.vecdot(z, z).unsqueeze(-1)
        inv = m.reciprocal()
        inv2 = inv * inv
        out = torch.empty(*z.shape[:-1], z.shape[-1] + 1, dtype=z.dtype, device=z.device)
        torch.div(z, m * sq + inv, out=out[..., :-1]).mul_(2.0)
        torch.div(sq - inv2, sq + inv2, out=out[..., -1:])
        return out

    def _unembed_points(self, y: torch.Tensor) -> torch.Tensor:
        """:meth:`unembed` on the prediction path (the cancellation-free denominator of
        :func:`~torchrl_sileo.geometry.from_sphere` and its clamp at the pole kept)."""
        affine = self._affine()
        if affine is None:
            return self.embedding.unembed(y)
        loc, _, out_scale = affine
        head, last = y[..., :-1], y[..., -1:]
        north = torch.linalg.vecdot(head, head).unsqueeze(-1).div_((1 + last).clamp_min_(1.0))
        denom = torch.where(last > 0, north, 1 - last).clamp_min_(POLE_EPS)
        return torch.addcmul(loc, head / denom, out_scale)

    def predict(self, observation: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
        """The predicted observation after ``skill`` (a composite runs to its end); no input checks."""
        batch = observation.shape[:-1]
        y = self._embed_points(observation.reshape(-1, self.observation_dim))
        transposed = self._transposed(self.skill_rotations(), "skill")
        y = self._rotate(y, skill.reshape(-1).to(y.device, torch.long), transposed)
        return self._unembed_points(y).reshape(*batch, self.observation_dim).to(observation.dtype)

    def predict_trajectory(self, observation: torch.Tensor, skill: torch.Tensor) -> torch.Tensor:
        """The observations after each primitive step of ``skill``: ``(..., L, d)`` with ``L`` the longest
        duration in the library; entries past a skill's duration repeat its last observation. No input checks."""
        batch = observation.shape[:-1]
        seq = self._sequences()[skill.reshape(-1).to(self.rotations.device, torch.long)]
        y = self._embed_points(observation.reshape(-1, self.observation_dim))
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
            self._unembed_points(points)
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
        key = self.tensor_keys
        if not torch.is_floating_point(observation) or observation.ndim == 0:
            raise ValueError(
                f"{key.observation!r} must be a floating tensor of shape (..., {self.observation_dim}), got "
                f"{observation.dtype} of shape {tuple(observation.shape)}."
            )
        if observation.shape[-1] != self.observation_dim:
            raise ValueError(
                f"{key.observation!r} must have shape (..., {self.observation_dim}), got {tuple(observation.shape)}."
            )
        skill = self._check_skill(skill, observation.shape[:-1])
        if skill.numel():
            usable = self._usable()
            inside = (skill >= 0) & (skill < self.max_skills)
            valid = torch.isfinite(observation).all() & inside.all()
            valid &= usable[skill.clamp(0, self.max_skills - 1)].all()
        else:
            valid = torch.isfinite(observation).all()
        if bool(valid):
            return skill
        check_finite_tensor(repr(key.observation), observation)
        if int(skill.min()) < 0 or int(skill.max()) >= self.max_skills:
            raise ValueError(
                f"{key.skill!r} must be in [0, {self.max_skills}), got {skill.unique().tolist()}."
            )
        raise ValueError(
            f"{key.skill!r} holds skills that are not usable: {skill[~usable[skill]].unique().tolist()}."
        )

    def _usable(self) -> torch.Tensor:
        """:attr:`usable_mask`, cached until a rotation's state, the usability rule or the library changes
        (for :meth:`check_inputs`; the public property returns a fresh tensor)."""
        lib = self.library
        self._sequences()  # refreshes the sequences' cache key
        key = (
            tuple((id(t), t._version) for t in (self.fitted, self.planted, self.transitions, self.unique)),
            self.min_transitions, self.allow_non_unique, self._cache.get("sequences_key"),
            None if lib is None else (id(lib.active), lib.active._version),
        )  # fmt: skip
        if self._cache.get("usable_key") != key:
            self._cache.update(usable_key=key, usable=self.usable_mask)
        return self._cache["usable"]

    def _check_skill(self, skill: torch.Tensor, batch_shape: torch.Size) -> torch.Tensor:
        name = repr(self.tensor_keys.skill)
        if not isinstance(skill, torch.Tensor) or skill.dtype.is_floating_point or skill.dtype == torch.bool:
            got = skill.dtype if isinstance(skill, torch.Tensor) else type(skill).__name__
            raise ValueError(f"{name} must hold integer skill indices, got {got}.")
        if skill.shape == (*batch_shape, 1) and skill.shape != batch_shape:
            skill = skill.squeeze(-1)
        if skill.shape != batch_shape:
            raise ValueError(
                f"{name} must have the observation's batch shape {tuple(batch_shape)}, got {tuple(skill.shape)}."
            )
        return skill.to(device=self.rotations.device, dtype=torch.long)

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
    def _check_primitives(self, skill: torch.Tensor, name: str) -> None:
        if skill.numel() and (int(skill.min()) < 0 or int(skill.max()) >= self.max_skills):
            raise ValueError(f"{name} must be in [0, {self.max_skills}), got {skill.unique().tolist()}.")
        if self.library is not None and skill.numel():
            lib = self.library
            primitive = (lib.length == 1) & (lib.parent < 0) & (lib.active | lib.referenced())
            bad = ~primitive.to(skill.device)[skill]
            if bool(bad.any()):
                raise ValueError(
                    f"{name} must name primitive skills of the library, got {skill[bad].unique().tolist()}."
                )

    def _transitions(self, tensordict: TensorDictBase, weights: torch.Tensor | None):
        """The validated ``(skill, before, after, weights)`` of a batch of primitive transitions, flattened."""
        key = self.tensor_keys
        before, after = tensordict.get(key.observation), tensordict.get(key.next_observation)
        for name, value in ((key.observation, before), (key.next_observation, after)):
            check_finite_tensor(repr(name), value)
            if value.ndim == 0 or value.shape[-1] != self.observation_dim:
                raise ValueError(
                    f"{name!r} must have shape (..., {self.observation_dim}), got {tuple(value.shape)}."
                )
        if after.shape != before.shape:
            raise ValueError(
                f"{key.next_observation!r} must have the shape of {key.observation!r} {tuple(before.shape)}, "
                f"got {tuple(after.shape)}."
            )
        skill = self._check_skill(tensordict.get(key.skill), before.shape[:-1]).reshape(-1)
        self._check_primitives(skill, repr(key.skill))
        if weights is not None:
            if weights.shape != before.shape[:-1]:
                raise ValueError(
                    f"weights must have shape {tuple(before.shape[:-1])}, got {tuple(weights.shape)}."
                )
            check_finite_tensor("weights", weights)
            if bool((weights < 0).any()):
                raise ValueError("weights must be non-negative, got negative values.")
            weights = weights.reshape(-1).to(self.rotations)
        dtype = self.rotations.dtype
        return (
            skill,
            before.reshape(-1, self.observation_dim).to(dtype),
            after.reshape(-1, self.observation_dim).to(dtype),
            weights,
        )

    def observe(self, tensordict: TensorDictBase, weights: torch.Tensor | None = None) -> None:
        """Accumulate the primitive transitions of ``tensordict`` and re-solve the skills that are due.

        Args:
            tensordict: the observation, the skill (primitive slots) and the next observation, any batch shape.
            weights: optional non-negative weights of the batch's shape.

        Raises:
            ValueError: on a wrong shape, a non-finite value, a skill out of range or not a primitive; nothing
                changes then.
        """
        skill, x, x_next, weights = self._transitions(tensordict, weights)
        if skill.numel() == 0:
            return
        self.embedding.update(torch.cat([x, x_next]))
        self.accumulator.add(skill, self.embed(x), self.embed(x_next), weights)
        counts = torch.bincount(skill, minlength=self.max_skills)
        self.pending.add_(counts)
        self.transitions.add_(counts)
        if self.resolve_every is not None:
            due = self.pending >= self.resolve_every
            if bool(due.any()):
                self.solve(due.nonzero().squeeze(-1))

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
        skill, x, x_next, weights = self._transitions(tensordict, weights)
        if sphere_map is not None:
            check_one_of("sphere_map", sphere_map, ("stereographic", "geodesic"))
        skills = skill.unique() if skills is None else self._indices(skills, "skills")
        self._check_primitives(skills, "skills")
        if not bool(torch.isin(skill, skills).all()):
            raise ValueError(f"the transitions' skills must be among skills {skills.tolist()}.")
        self.reset(skills)
        embed = self.embedding.embed
        self.accumulator.add(
            skill, embed(x, sphere_map=sphere_map), embed(x_next, sphere_map=sphere_map), weights
        )
        self.transitions.add_(torch.bincount(skill, minlength=self.max_skills))
        self.solve(skills)

    def solve(self, skills: torch.Tensor | Sequence[int] | None = None) -> None:
        """Re-solve the rotations of ``skills`` (default: every slot with data) in one batched SVD."""
        if skills is None:
            skills = (self.accumulator.count > 0).nonzero().squeeze(-1)
        else:
            skills = self._indices(skills, "skills")
            self._check_primitives(skills, "skills")
        if skills.numel() == 0:
            return
        eye = torch.eye(self.sphere_dim, dtype=self.rotations.dtype, device=self.rotations.device)
        rotation, unique = geometry.solve_wahba(self.accumulator.B[skills] + self.identity_prior * eye)
        has_data = self.accumulator.count[skills] > 0
        self.rotations[skills] = torch.where(has_data[:, None, None], rotation, self.rotations[skills])
        self.unique[skills] = torch.where(has_data, unique, self.unique[skills])
        self.fitted[skills] |= has_data
        self.planted[skills] &= ~has_data
        self.pending[skills] = 0
        logger.debug("re-solved %d skill rotations", skills.numel())

    def set_rotation(self, index: int, rotation: torch.Tensor) -> None:
        """Plant the rotation of primitive slot ``index`` (marked usable); its statistics are forgotten."""
        index = self._indices(index, "index")
        self._check_primitives(index, "index")
        n = self.sphere_dim
        if not isinstance(rotation, torch.Tensor) or rotation.shape != (n, n):
            got = tuple(rotation.shape) if isinstance(rotation, torch.Tensor) else type(rotation).__name__
            raise ValueError(f"rotation must be a ({n}, {n}) tensor, got {got}.")
        check_rotation(rotation.to(self.rotations.dtype), "rotation")
        self.reset(index)
        self.rotations[index] = rotation.to(self.rotations)
        self.fitted[index] = True
        self.planted[index] = True
        self.unique[index] = True

    def reset(self, skills: torch.Tensor | Sequence[int]) -> None:
        """Forget the statistics and rotations of primitive slots ``skills`` (back to the identity, unfitted)."""
        skills = self._indices(skills, "skills")
        self.accumulator.reset(skills)
        n = self.sphere_dim
        self.rotations[skills] = torch.eye(n, dtype=self.rotations.dtype, device=self.rotations.device)
        self.fitted[skills] = False
        self.planted[skills] = False
        self.unique[skills] = False
        self.pending[skills] = 0
        self.transitions[skills] = 0

    def _indices(self, indices: torch.Tensor | Sequence[int] | int, name: str) -> torch.Tensor:
        index = torch.as_tensor(indices, device=self.rotations.device)
        if index.dtype.is_floating_point or index.dtype == torch.bool:
            raise ValueError(f"{name} must hold integer skill indices, got dtype {index.dtype}.")
        index = index.reshape(-1).long()
        if index.numel() and not bool(((index >= 0) & (index < self.max_skills)).all()):
            raise ValueError(f"{name} must be in [0, {self.max_skills}), got {index.tolist()}.")
        return index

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
