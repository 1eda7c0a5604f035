"""The skills of :class:`~torchrl_sileo.RotationWorldModel` as sequences of primitive slots: their durations,
which of them can be predicted, and their rotations as products of the primitives' (paper, 3.2)."""

from __future__ import annotations

from collections.abc import Callable

import torch

from torchrl_sileo._cache import TensorVersions
from torchrl_sileo._validation import check_integer
from torchrl_sileo.skills.library import SkillLibrary
from torchrl_sileo.world_model.primitives import PrimitiveRotations

__all__ = ["CompositeSkills", "skill_slots"]


def skill_slots(library: SkillLibrary | None, max_skills: int | None) -> int:
    """The number of skill slots of a model that reads ``library``: the library's, else ``max_skills``.

    Raises:
        ValueError: when ``library`` is not a :class:`~torchrl_sileo.skills.SkillLibrary`, when ``max_skills``
            differs from the library's, or when neither is given.
    """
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
    return check_integer("max_skills", max_skills)


class CompositeSkills:
    """Derive every skill's primitive sequence, duration, usability and rotation from a library and the primitives.

    Slot ``k`` is skill ``k`` of ``library``; a composite's rotation is the product of its primitives' rotations
    and its duration the library's length. Without a library every slot is a primitive of duration 1. Nothing
    here is owned or saved: each result is cached until the library or a primitive's state changes, and
    :meth:`clear` drops the caches.

    Args:
        library: the :class:`~torchrl_sileo.skills.SkillLibrary` read (not owned), or ``None``.
        primitives: the :class:`~torchrl_sileo.world_model.PrimitiveRotations` of the slots.
        max_skills: number of skill slots (:func:`skill_slots`).

    Examples:
        >>> import torch
        >>> from torchrl_sileo import SkillLibrary
        >>> from torchrl_sileo.world_model import PrimitiveRotations
        >>> library = SkillLibrary(2, max_skills=3)
        >>> a = library.add_primitive(torch.tensor([1.0, 0.0]), step=0)
        >>> aa = library.add_composite(a, a, step=0)
        >>> primitives = PrimitiveRotations(3, 3)
        >>> primitives.plant(a, torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
        >>> skills = CompositeSkills(library, primitives, 3)
        >>> skills.duration().tolist(), skills.usable().tolist()
        ([1, 2, 1], [True, True, False])
        >>> skills.rotations()[aa]  # two quarter turns
        tensor([[-1.,  0.,  0.],
                [ 0., -1.,  0.],
                [ 0.,  0.,  1.]])
    """

    def __init__(self, library: SkillLibrary | None, primitives: PrimitiveRotations, max_skills: int) -> None:
        self.library = library
        self.primitives = primitives
        self.max_skills = max_skills
        self._cache: dict[str, object] = {}

    def clear(self) -> None:
        """Drop every cached result (after the primitives' state is loaded)."""
        self._cache.clear()

    def sequences(self) -> torch.Tensor:
        """``(max_skills, L)`` primitive slots each skill executes (``-1`` padded), ``L`` the longest duration."""
        lib, rotations = self.library, self.primitives.rotations
        if lib is None:
            return torch.arange(self.max_skills, device=rotations.device)[:, None]
        key = ("sequences", lib, TensorVersions(lib.sequence, lib.length, lib.active))
        if self._cache.get("sequences_key") != key:
            longest = max(int(lib.length.max()), 1)
            seq = lib.sequence[:, :longest].to(rotations.device).clone()
            slots = torch.arange(self.max_skills, device=seq.device)
            seq[:, 0] = torch.where(
                lib.length.to(seq.device) > 0, seq[:, 0], slots
            )  # unused slots: themselves
            self._cache.update(sequences_key=key, sequences=seq)
        return self._cache["sequences"]

    def duration(self) -> torch.Tensor:
        """``(max_skills,)`` long: primitive steps per skill (the library's length; 1 without a library)."""
        return (self.sequences() >= 0).sum(-1)

    def _all_steps(self, flags: torch.Tensor) -> torch.Tensor:
        """``(max_skills,)`` bool: skills whose every primitive step has its ``flags`` set."""
        seq = self.sequences()
        return (flags[seq.clamp_min(0)] | (seq < 0)).all(-1)

    def _active(self, flags: torch.Tensor) -> torch.Tensor:
        """``flags`` of the skills, restricted to the library's active ones (with a library)."""
        return flags if self.library is None else flags & self.library.active.to(flags.device)

    def defined(self) -> torch.Tensor:
        """``(max_skills,)`` bool: skills whose every primitive has a rotation (active ones, with a library)."""
        return self._active(self._all_steps(self.primitives.fitted))

    def usable(self) -> torch.Tensor:
        """``(max_skills,)`` bool: skills that may be predicted: defined, and unique unless allowed."""
        return self._active(self._all_steps(self.primitives.usable))

    def cached_usable(self) -> torch.Tensor:
        """:meth:`usable`, cached until a rotation's state, the usability rule or the library changes (for
        the model's input checks; :meth:`usable` returns a fresh tensor)."""
        lib, prims = self.library, self.primitives
        self.sequences()  # refreshes the sequences' cache key
        key = (
            TensorVersions(prims.fitted, prims.planted, prims.transitions, prims.unique),
            prims.min_transitions, prims.allow_non_unique, self._cache.get("sequences_key"),
            None if lib is None else TensorVersions(lib.active),
        )  # fmt: skip
        if self._cache.get("usable_key") != key:
            self._cache.update(usable_key=key, usable=self.usable())
        return self._cache["usable"]

    def verify(self) -> None:
        """Check that every active skill's primitives have a rotation.

        Raises:
            ValueError: naming the active skills that execute a primitive without a rotation.
        """
        if self.library is None:
            return
        broken = self.library.active.to(self.primitives.rotations.device) & ~self.defined()
        if bool(broken.any()):
            ids = broken.nonzero().flatten().tolist()
            raise ValueError(
                f"skills {ids} are active in the library but execute primitives without a rotation "
                f"(primitives {sorted(set(self.sequences()[ids].flatten().tolist()) - {-1})} are not all fitted)."
            )

    def rotations(self, primitive: torch.Tensor | None = None) -> torch.Tensor:
        """``(max_skills, n, n)``: the rotation of every skill, composites as products of their primitives'
        (``R_L ... R_1`` for a sequence executed first to last); cached until a rotation or the library changes.

        ``primitive`` ``(max_skills, r, r)`` replaces the primitives' rotations by another form of them whose
        products are the skills' (the ``Q_k`` of :class:`~torchrl_sileo.world_model.SubspaceRotations`), cached
        apart."""
        name = "rotations" if primitive is None else "other_rotations"
        seq = self.sequences()
        primitive = self.primitives.rotations if primitive is None else primitive
        key = (TensorVersions(primitive), self._cache.get("sequences_key"))
        if self._cache.get(f"{name}_key") != key:
            steps = seq.shape[1]
            if steps == 1:
                rotations = primitive
            else:
                eye = torch.eye(primitive.shape[-1], dtype=primitive.dtype, device=primitive.device)
                rotations = primitive[seq[:, 0].clamp_min(0)]
                composite = (seq[:, 1] >= 0).nonzero().squeeze(-1)
                product = rotations[composite]
                for step in range(1, steps):
                    index = seq[composite, step]
                    step_rotation = torch.where(
                        (index >= 0)[:, None, None], primitive[index.clamp_min(0)], eye
                    )
                    product = step_rotation @ product
                rotations = rotations.index_copy(0, composite, product)
            self._cache.update({f"{name}_key": key, name: rotations})
        return self._cache[name]

    def trajectory(
        self,
        y: torch.Tensor,
        skill: torch.Tensor,
        rotate: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    ) -> torch.Tensor:
        """``(N, L, n)``: the points after each primitive step of ``skill`` ``(N,)`` from ``y (N, n)``, with
        ``rotate(y, slots)`` the points ``y`` rotated by the primitives ``slots``; entries past a skill's duration
        repeat its last point."""
        seq = self.sequences()[skill]
        if seq.shape[1] == 1:
            return rotate(y, seq[:, 0]).unsqueeze(1)
        points = y.new_empty(y.shape[0], seq.shape[1], y.shape[1])
        for step in range(seq.shape[1]):
            index = seq[:, step]
            y = torch.where((index >= 0)[:, None], rotate(y, index.clamp_min(0)), y)
            points[:, step] = y
        return points

    def transposed(self, rotations: torch.Tensor, name: str) -> torch.Tensor:
        """``(K, n, n)`` contiguous ``R_k^T`` of ``rotations`` (the skills' or the primitives', told apart by
        ``name``), cached until they change: the model's products read them as right-hand operands."""
        key = TensorVersions(rotations)
        if self._cache.get(f"{name}_transposed_key") != key:
            self._cache.update(
                {f"{name}_transposed_key": key, f"{name}_transposed": rotations.mT.contiguous()}
            )
        return self._cache[f"{name}_transposed"]
