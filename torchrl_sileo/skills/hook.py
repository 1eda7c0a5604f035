"""SkillPruningHook: Algorithm 1 every N collected frames of a torchrl trainer's replay buffer."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torchrl.trainers import TrainerHookBase

from torchrl_sileo._validation import check_integer
from torchrl_sileo.skills.data import as_transitions
from torchrl_sileo.skills.library import SkillLibrary
from torchrl_sileo.skills.pruning import PruningConfig, PruningSummary, prune_skills

__all__ = ["SkillPruningHook"]


class SkillPruningHook(TrainerHookBase):
    """Prunes the skills every ``every`` collected frames from the trainer's replay buffer (torchrl trainer hook).

    Register it once on a :class:`torchrl.trainers.Trainer` (or torchrl's TD-MPC2 trainer):
    ``hook.register(trainer)`` adds it to the ``"post_steps"`` stage. At each call where the trainer's
    ``collected_frames`` has passed the next multiple of ``every``, the last ``buffer_size`` transitions of
    ``trainer.replay_buffer`` (all of them when ``None``) are pruned with :func:`prune_skills`. ``protected``
    is an optional callable returning the skill ids that must not be retired (e.g. the planner's plan). The
    summaries are kept in ``hook.summaries`` for logging, and passed to each callable of ``hook.listeners``, e.g.
    ``hook.listeners.append(lambda s: model.fit(s.labelled(), s.primitives))`` for a dynamics model.

    Args:
        target: a :class:`SkillLibrary`, or a ``SkillPruner`` transform (its library and config, and its mask
            is refreshed after pruning).

    Keyword Args:
        every: pruning frequency in collected frames (the paper's first knob).
        buffer_size: number of most recent transitions considered (the paper's third knob).
        config: the :class:`PruningConfig` (the transform's, or the defaults, when ``None``).
        protected: optional callable returning the ids never retired.
        **prune_kwargs: forwarded to :func:`prune_skills` (``policy``, ``value``, keys).

    Examples:
        >>> from torchrl_sileo.skills import SkillLibrary
        >>> hook = SkillPruningHook(SkillLibrary(6), every=10_000, buffer_size=50_000)
        >>> hook.state_dict()
        {'next_frame': 10000}
    """

    def __init__(
        self,
        target: Any,
        *,
        every: int,
        buffer_size: int | None = None,
        config: PruningConfig | None = None,
        protected: Callable[[], torch.Tensor] | None = None,
        **prune_kwargs: Any,
    ):
        check_integer("every", every)
        if buffer_size is not None:
            check_integer("buffer_size", buffer_size)
        library = target if isinstance(target, SkillLibrary) else getattr(target, "library", None)
        if not isinstance(library, SkillLibrary):
            raise ValueError(f"target must be a SkillLibrary or a SkillPruner, got {type(target).__name__}.")
        self.target = target
        self.library = library
        self.every = every
        self.buffer_size = buffer_size
        self.config = config if config is not None else getattr(target, "pruning", PruningConfig())
        self.protected = protected
        self.prune_kwargs = prune_kwargs
        self.next_frame = every
        self.summaries: list[PruningSummary] = []
        self.listeners: list[Callable[[PruningSummary], None]] = []
        self._trainer = None

    def register(self, trainer: Any, name: str = "skill_pruning") -> None:
        self._trainer = trainer
        trainer.register_module(name, self)
        trainer.register_op("post_steps", self)

    def state_dict(self) -> dict[str, Any]:
        return {"next_frame": self.next_frame}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.next_frame = int(state_dict["next_frame"])

    def maybe_prune(self, replay_buffer: Any, frames: int) -> PruningSummary | None:
        """Prunes from ``replay_buffer`` if ``frames`` has reached the next pruning frame (for hand-written loops)."""
        if frames < self.next_frame or len(replay_buffer) == 0:
            return None
        self.next_frame = (frames // self.every + 1) * self.every
        data = as_transitions(replay_buffer, self.buffer_size)
        protected = self.protected() if self.protected is not None else None
        summary = prune_skills(
            self.library, data, config=self.config, step=frames, protected=protected, **self.prune_kwargs
        )
        if hasattr(self.target, "update_mask"):
            self.target.update_mask()
        for listener in self.listeners:
            listener(summary)  # e.g. a dynamics model fitting the new primitives
        self.summaries.append(summary)
        return summary

    def __call__(self) -> None:
        if self._trainer is None:
            raise RuntimeError("SkillPruningHook must be registered on a trainer (hook.register(trainer)).")
        self.maybe_prune(self._trainer.replay_buffer, int(self._trainer.collected_frames))
