"""The skill library: structure and occurrence statistics of SILEO's primitive and composite skills.

SILEO (section 3.2, Algorithm 1) represents skills as a graph: primitives are cluster medoids of the agent's
continuous actions, and a composite ``c = a then b`` has ``a`` as its *parent* and ``b`` as its *continuation*.
This module is the one owner of that graph: which skills exist, what they execute and how often they occur. The
rotations of the primitives live in :class:`~torchrl_sileo.RotationWorldModel` (skill id == world-model slot),
which derives every composite's dynamics from the sequences stored here; drawing the graph is
:func:`torchrl_sileo.plotting.plot_skill_graph`'s.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import TensorDict
from torch import nn

from torchrl_sileo._validation import check_finite_tensor, check_integer, check_probability, check_real

__all__ = ["SkillLibrary"]

logger = logging.getLogger(__name__)

_FIELDS = (
    "primitive_action",
    "sequence",
    "length",
    "parent",
    "continuation",
    "occurrences",
    "created_step",
    "active",
)


class SkillLibrary(nn.Module):
    """A fixed-capacity store of primitive and composite skills (the skill graph of SILEO, section 3.2).

    Every field is a buffer with a leading dimension of ``max_skills`` (so ``state_dict`` round-trips and the
    shapes never change as skills come and go); :attr:`data` views them as a :class:`~tensordict.TensorDict`
    of batch size ``[max_skills]``:

    - ``primitive_action`` ``(max_skills, action_dim)``: the action of a primitive (zeros for a composite);
    - ``sequence`` ``(max_skills, max_length)``: the primitive skill ids a skill executes, padded with ``-1``
      (a primitive's sequence is its own id);
    - ``length``: the number of primitive steps; ``parent`` and ``continuation``: the links ``c = a then b``
      (``-1`` for a primitive);
    - ``occurrences``: decayed counts of recent use (see :meth:`record`); ``created_step``: the training step at
      which the skill was added; ``active``.

    A retired slot is reused by a later skill only once no active skill refers to it (through its sequence, its
    parent or its continuation), so composites keep expanding to the same primitive actions. Every method
    validates its input before it changes anything: an error leaves the library as it was.

    Args:
        action_dim: size of the base env's (continuous) action.

    Keyword Args:
        max_skills: capacity of the library. Defaults to 512 (the paper's limit).
        max_length: the longest composite, in primitive steps; 1 for a library of primitives only. Defaults to 8.
        decay: default factor by which the occurrence counts decay at each :meth:`record`. Defaults to 0.99.

    Examples:
        >>> import torch
        >>> lib = SkillLibrary(2, max_skills=8, max_length=4)
        >>> a = lib.add_primitive(torch.tensor([1.0, 0.0]), step=0)
        >>> b = lib.add_primitive(torch.tensor([0.0, 1.0]), step=0)
        >>> c = lib.add_composite(a, b, step=10)
        >>> actions, lengths = lib.expand(torch.tensor([c]))
        >>> actions[0, :2], lengths
        (tensor([[1., 0.],
                [0., 1.]]), tensor([2]))
        >>> lib.record(torch.tensor([a, a, c]))
        >>> lib.occurrences[:3]
        tensor([2., 0., 1.])
    """

    primitive_action: torch.Tensor
    sequence: torch.Tensor
    length: torch.Tensor
    parent: torch.Tensor
    continuation: torch.Tensor
    occurrences: torch.Tensor
    created_step: torch.Tensor
    active: torch.Tensor

    def __init__(self, action_dim: int, *, max_skills: int = 512, max_length: int = 8, decay: float = 0.99):
        super().__init__()
        self.action_dim = check_integer("action_dim", action_dim)
        self.max_skills = check_integer("max_skills", max_skills)
        self.max_length = check_integer("max_length", max_length, minimum=1)
        self.decay = check_probability("decay", decay, allow_zero=False)
        n = max_skills
        self.register_buffer("primitive_action", torch.zeros(n, action_dim))
        self.register_buffer("sequence", torch.full((n, max_length), -1, dtype=torch.long))
        self.register_buffer("length", torch.zeros(n, dtype=torch.long))
        self.register_buffer("parent", torch.full((n,), -1, dtype=torch.long))
        self.register_buffer("continuation", torch.full((n,), -1, dtype=torch.long))
        self.register_buffer("occurrences", torch.zeros(n))
        self.register_buffer("created_step", torch.zeros(n, dtype=torch.long))
        self.register_buffer("active", torch.zeros(n, dtype=torch.bool))

    # ------------------------------------------------------------------ views
    @property
    def data(self) -> TensorDict:
        """All fields as a TensorDict of batch size ``[max_skills]`` sharing the buffers' storage."""
        return TensorDict({k: getattr(self, k) for k in _FIELDS}, batch_size=[self.max_skills])

    @property
    def num_active(self) -> int:
        return int(self.active.sum())

    @property
    def is_primitive(self) -> torch.Tensor:
        """``(max_skills,)`` bool: active skills that are primitives."""
        return self.active & (self.parent < 0)

    @property
    def is_composite(self) -> torch.Tensor:
        """``(max_skills,)`` bool: active skills that are composites."""
        return self.active & (self.parent >= 0)

    def active_ids(self) -> torch.Tensor:
        """Ids of the active skills."""
        return self.active.nonzero().squeeze(-1)

    def primitive_ids(self) -> torch.Tensor:
        """Ids of the active primitives."""
        return self.is_primitive.nonzero().squeeze(-1)

    def referenced(self) -> torch.Tensor:
        """``(max_skills,)`` bool: slots that an active skill executes or links to (its sequence, parent and
        continuation). A retired skill that is still referenced keeps its slot and its primitive action."""
        ref = torch.zeros(self.max_skills + 1, dtype=torch.bool, device=self.active.device)
        act = self.active
        for links in (self.sequence[act].flatten(), self.parent[act], self.continuation[act]):
            ref[links[links >= 0]] = True
        return ref[:-1]

    def live_primitives(self) -> torch.Tensor:
        """Ids of the primitives that can still be executed: active, or retired but part of an active composite."""
        live = (self.parent < 0) & (self.length == 1) & (self.active | self.referenced())
        return live.nonzero().squeeze(-1)

    def has_free_slot(self) -> bool:
        """Whether a skill can be added: a slot that is neither active nor referenced."""
        return bool((~self.active & ~self.referenced()).any())

    def find(self, sequence: Sequence[int] | torch.Tensor) -> int | None:
        """The id of the active skill executing exactly this sequence of primitive ids, or ``None``."""
        seq = torch.as_tensor(sequence, dtype=torch.long, device=self.sequence.device).flatten()
        if seq.numel() == 0 or seq.numel() > self.max_length:
            return None
        padded = torch.full((self.max_length,), -1, dtype=torch.long, device=seq.device)
        padded[: seq.numel()] = seq
        hit = ((self.sequence == padded).all(1) & self.active).nonzero()
        return int(hit[0, 0]) if hit.numel() else None

    # --------------------------------------------------------------- checks
    def check_ids(
        self, ids: torch.Tensor | Sequence[int], name: str, *, allow_padding: bool = False
    ) -> torch.Tensor:
        """``ids`` as a long tensor, or a ``ValueError`` naming ``name`` if one is not an active skill id
        (``-1`` entries are padding with ``allow_padding``)."""
        ids = torch.as_tensor(ids, device=self.active.device)
        if ids.is_floating_point() or ids.dtype == torch.bool:
            raise ValueError(f"{name} must be integer skill ids, got dtype {ids.dtype}.")
        ids = ids.long()
        valid = ids if not allow_padding else ids[ids != -1]
        bad = (valid < 0) | (valid >= self.max_skills)
        if bool(bad.any()):
            raise ValueError(f"{name} must be in [0, {self.max_skills}), got {valid[bad].unique().tolist()}.")
        inactive = ~self.active[valid]
        if bool(inactive.any()):
            raise ValueError(f"{name} refers to inactive skills {valid[inactive].unique().tolist()}.")
        return ids

    def _free_slot(self) -> int:
        free = (~self.active & ~self.referenced()).nonzero()
        if free.numel() == 0:
            raise ValueError(
                f"the library is full: max_skills={self.max_skills} slots are active or still referenced by "
                "active composites; retire skills first."
            )
        return int(free[0, 0])

    # ------------------------------------------------------------- mutation
    def _write(self, slot: int, *, action, sequence, parent, continuation, step, occurrences) -> None:
        self.primitive_action[slot] = action
        self.sequence[slot] = -1
        self.sequence[slot, : sequence.numel()] = sequence
        self.length[slot] = sequence.numel()
        self.parent[slot] = parent
        self.continuation[slot] = continuation
        self.occurrences[slot] = occurrences
        self.created_step[slot] = step
        self.active[slot] = True

    @staticmethod
    def _check_scalars(step: int, occurrences: float) -> None:
        check_integer("step", step, minimum=0)
        check_real("occurrences", occurrences, minimum=0.0)

    def add_primitive(self, action: torch.Tensor, step: int, *, occurrences: float = 0.0) -> int:
        """Adds a primitive skill executing ``action`` (shape ``(action_dim,)``); returns its id."""
        action = torch.as_tensor(
            action, dtype=self.primitive_action.dtype, device=self.primitive_action.device
        )
        if action.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},), got {tuple(action.shape)}.")
        check_finite_tensor("action", action)
        self._check_scalars(step, occurrences)
        slot = self._free_slot()
        seq = torch.tensor([slot], device=self.sequence.device)
        self._write(
            slot, action=action, sequence=seq, parent=-1, continuation=-1, step=step, occurrences=occurrences
        )
        return slot

    def add_composite(self, a: int, b: int, step: int, *, occurrences: float = 0.0) -> int:
        """Adds the composite ``c = a then b`` (parent ``a``, continuation ``b``); returns its id.

        Its sequence is ``a``'s primitive sequence followed by ``b``'s.

        Raises:
            ValueError: if ``a`` or ``b`` is not an active skill, the composite would exceed ``max_length``
                steps, the same sequence is already an active skill, or the library is full.
        """
        ids = self.check_ids(torch.tensor([a, b]), "(a, b)")
        self._check_scalars(step, occurrences)
        la, lb = (int(v) for v in self.length[ids])
        if la + lb > self.max_length:
            raise ValueError(
                f"composite of a={a} (length {la}) and b={b} (length {lb}) exceeds max_length={self.max_length}."
            )
        seq = torch.cat([self.sequence[a, :la], self.sequence[b, :lb]])
        existing = self.find(seq)
        if existing is not None:
            raise ValueError(f"the composite of a={a} and b={b} already exists as skill {existing}.")
        slot = self._free_slot()
        self._write(
            slot,
            action=torch.zeros_like(self.primitive_action[0]),
            sequence=seq,
            parent=a,
            continuation=b,
            step=step,
            occurrences=occurrences,
        )
        return slot

    def retire(self, ids: torch.Tensor | Sequence[int]) -> None:
        """Deactivates skills; their slots are reused once no active skill refers to them."""
        ids = self.check_ids(ids, "ids")
        self.active[ids] = False
        self.occurrences[ids] = 0.0

    def set_occurrences(self, ids: torch.Tensor | Sequence[int], values: torch.Tensor) -> None:
        """Set the occurrence counts of active skills ``ids`` to ``values`` (finite, >= 0)."""
        ids = self.check_ids(ids, "ids")
        values = torch.as_tensor(values, dtype=self.occurrences.dtype, device=self.occurrences.device)
        values = values.expand(ids.shape)
        if not bool((torch.isfinite(values) & (values >= 0)).all()):
            raise ValueError(f"values must be finite and >= 0, got {values.tolist()}.")
        self.occurrences[ids] = values

    def record(self, skill_ids: torch.Tensor, decay: float | None = None) -> None:
        """Decays the occurrence counts by ``decay`` and adds one occurrence per entry of ``skill_ids``.

        ``skill_ids`` may have any shape; entries equal to ``-1`` (padding) are ignored.
        """
        decay = self.decay if decay is None else check_probability("decay", decay, allow_zero=False)
        ids = self.check_ids(skill_ids, "skill_ids", allow_padding=True).flatten()
        counts = torch.bincount(ids[ids >= 0], minlength=self.max_skills).to(self.occurrences.dtype)
        self.occurrences.mul_(decay).add_(counts)

    # ---------------------------------------------------------------- reads
    def expand(self, ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Primitive actions of skills: ``(*ids.shape, max_length, action_dim)`` (zero padded) and lengths."""
        ids = self.check_ids(ids, "ids")
        seq = self.sequence[ids]
        actions = self.primitive_action[seq.clamp(min=0)] * (seq >= 0).unsqueeze(-1)
        return actions, self.length[ids]

    def primitive_at(
        self, ids: torch.Tensor, position: torch.Tensor | int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The primitive a skill executes at ``position`` (0 first): its id (``-1`` past the skill's end) and its
        action (zeros past the end), for skills ``ids`` of any shape. The one skill executor: the
        :class:`~torchrl_sileo.skills.SkillPruner` transform and the agent's ``SkillPolicy`` both step with it.

        Examples:
            >>> import torch
            >>> lib = SkillLibrary(1, max_skills=4)
            >>> a = lib.add_primitive(torch.tensor([1.0]), step=0)
            >>> b = lib.add_primitive(torch.tensor([2.0]), step=0)
            >>> ab = lib.add_composite(a, b, step=0)
            >>> [lib.primitive_at(torch.tensor([ab]), j)[1].item() for j in range(3)]
            [1.0, 2.0, 0.0]
        """
        position = torch.as_tensor(position, device=self.sequence.device).expand_as(ids)
        inside = (position >= 0) & (position < self.length[ids])
        primitive = self.sequence[ids, position.clamp(0, self.max_length - 1)]
        primitive = torch.where(inside, primitive, torch.full_like(primitive, -1))
        action = self.primitive_action[primitive.clamp_min(0)] * inside.unsqueeze(-1)
        return primitive, action

    def nearest_primitive(self, action: torch.Tensor) -> torch.Tensor:
        """Ids of the active primitives nearest (Euclidean) to continuous actions ``(..., action_dim)``."""
        action = torch.as_tensor(action)
        if action.ndim == 0 or action.shape[-1] != self.action_dim:
            raise ValueError(f"action must have shape (..., {self.action_dim}), got {tuple(action.shape)}.")
        if not bool(self.is_primitive.any()):
            raise ValueError("the library has no active primitive skill.")
        check_finite_tensor("action", action)
        flat = action.reshape(-1, self.action_dim).to(self.primitive_action)
        dist = torch.cdist(flat, self.primitive_action)
        dist = dist.masked_fill(~self.is_primitive, float("inf"))
        return dist.argmin(-1).reshape(action.shape[:-1])

    def executed_primitive(
        self, action: torch.Tensor, tolerance: float | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The nearest active primitive of each action ``(..., action_dim)`` (:meth:`nearest_primitive`), and
        whether the action is that primitive's own: their largest absolute difference is at most ``tolerance``
        (the skill planner executed it, rather than TD-MPC2 or the seed phase acting near it). ``None`` counts every
        action as its nearest primitive's.

        Examples:
            >>> library = SkillLibrary(2, max_skills=4)
            >>> k = library.add_primitive(torch.tensor([1.0, 0.0]), step=0)
            >>> nearest, executed = library.executed_primitive(torch.tensor([[1.0, 0.0], [0.9, 0.1]]), 1e-5)
            >>> nearest.tolist(), executed.tolist()
            ([0, 0], [True, False])
        """
        nearest = self.nearest_primitive(action)
        if tolerance is None:
            return nearest, torch.ones_like(nearest, dtype=torch.bool)
        gap = (action - self.primitive_action[nearest].to(action)).abs().amax(-1)
        return nearest, gap <= tolerance

    def occurrence_entropy(self) -> torch.Tensor:
        """Shannon entropy (nats) of the occurrence distribution over active skills; 0 when nothing occurred."""
        occ = torch.where(self.active, self.occurrences, torch.zeros_like(self.occurrences)).double()
        p = occ / occ.sum().clamp(min=torch.finfo(torch.float64).tiny)
        return -(p * p.clamp(min=1e-300).log()).sum()

    # ------------------------------------------------------------- export
    def skill_graph(self) -> dict:
        """The skill graph of the active skills as a JSON-ready dict of ``nodes`` and ``edges``.

        Edges go from a composite's parent (``kind="parent"``) and continuation (``kind="continuation"``) to
        the composite, when those are active.
        """
        ids = self.active_ids().tolist()
        alive = set(ids)
        nodes, edges = [], []
        for i in ids:
            n = int(self.length[i])
            parent, cont = int(self.parent[i]), int(self.continuation[i])
            nodes.append(
                {
                    "id": i,
                    "kind": "primitive" if parent < 0 else "composite",
                    "length": n,
                    "sequence": self.sequence[i, :n].tolist(),
                    "parent": parent,
                    "continuation": cont,
                    "occurrences": float(self.occurrences[i]),
                    "created_step": int(self.created_step[i]),
                }
            )
            for src, kind in ((parent, "parent"), (cont, "continuation")):
                if src in alive:
                    edges.append({"source": src, "target": i, "kind": kind})
        return {"max_skills": self.max_skills, "nodes": nodes, "edges": edges}

    def to_json(self, path: str | Path | None = None) -> str:
        """The :meth:`skill_graph` as a JSON string, also written to ``path`` when given."""
        text = json.dumps(self.skill_graph(), indent=1)
        if path is not None:
            Path(path).write_text(text)
        return text

    def extra_repr(self) -> str:
        return f"action_dim={self.action_dim}, max_skills={self.max_skills}, max_length={self.max_length}"
