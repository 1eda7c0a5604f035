"""The optimisation of rotations over a learned latent: gradient steps, and the closed-form refits between them."""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from torchrl_sileo._validation import check_integer, check_one_of, check_real
from torchrl_sileo.latent.generators import GeneratorRotations
from torchrl_sileo.latent.loss import LatentRotationLoss

__all__ = ["LatentModelTrainer"]

LR_SCHEDULES = ("constant", "cosine")


class LatentModelTrainer:
    """Optimise a :class:`~torchrl_sileo.latent.LatentRotationLoss`, with either learner of the rotations.

    * **Generators** (the model's primitives are :class:`~torchrl_sileo.latent.GeneratorRotations`): every
      :meth:`step` moves the embedding and the generators together; the slots seen in a batch are marked
      learned.
    * **Closed form** (:class:`~torchrl_sileo.world_model.PrimitiveRotations`, the paper's Wahba fit): every
      :meth:`step` moves the embedding only; :meth:`refit` re-encodes a set of transitions with the current
      encoder and solves each skill's rotation by Wahba (``RotationWorldModel.fit``: the statistics are rebuilt,
      none is kept from an older encoder). :meth:`train` refits every ``refit_every`` steps and ends with
      ``align_steps`` steps without a refit, so that the encoder and decoder agree with the final rotations.

    Args:
        loss: the :class:`~torchrl_sileo.latent.LatentRotationLoss` of the model.

    Keyword Args:
        lr: Adam's learning rate. Defaults to 1e-3.
        grad_clip: maximum gradient norm (TD-MPC2's 20). Defaults to 20.
        lr_schedule: the learning rate over a :meth:`train` run: ``"constant"`` (default) or ``"cosine"``
            (``lr * (1 + cos(pi * i / steps)) / 2`` at step ``i``, torch's ``CosineAnnealingLR``; each run starts
            again at ``lr``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_sileo import RotationWorldModel
        >>> from torchrl_sileo.latent import LatentModelTrainer, LatentRotationLoss, LearnedSphereEmbedding
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> model = RotationWorldModel(4, 2, embedding=LearnedSphereEmbedding(4, sphere_dim=6, hidden=16),
        ...                            min_transitions=0)
        >>> x = torch.randn(64, 3, 4)
        >>> slices = TensorDict({"observation": x, "skill": torch.zeros(64, 3, dtype=torch.long),
        ...                      ("next", "observation"): x.roll(1, -1)}, [64, 3])
        >>> trainer = LatentModelTrainer(LatentRotationLoss(model))
        >>> history = trainer.train(lambda: slices[:16], steps=20, refit=slices.reshape(-1), refit_every=10,
        ...                         align_steps=5, progress=False)
        >>> len(history), model.usable_mask.tolist()
        (20, [True, False])
    """

    def __init__(
        self,
        loss: LatentRotationLoss,
        *,
        lr: float = 1e-3,
        grad_clip: float = 20.0,
        lr_schedule: str = "constant",
    ) -> None:
        if not isinstance(loss, LatentRotationLoss):
            raise ValueError(f"loss must be a LatentRotationLoss, got {type(loss).__name__}.")
        self.loss = loss
        self.model = loss.model
        self.grad_clip = check_real("grad_clip", grad_clip, minimum=0.0, open_minimum=True)
        self.lr = check_real("lr", lr, minimum=0.0, open_minimum=True)
        self.lr_schedule = check_one_of("lr_schedule", lr_schedule, LR_SCHEDULES)
        self.parameters = [p for p in loss.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(self.parameters, lr=self.lr)

    @property
    def learns_generators(self) -> bool:
        """Whether the rotations are learned by gradient (:class:`~torchrl_sileo.latent.GeneratorRotations`)."""
        return isinstance(self.model.primitives, GeneratorRotations)

    def step(self, batch: TensorDictBase) -> dict[str, float]:
        """One Adam step on a batch of slices ``[B, H]``; returns the loss terms (floats) and the gradient norm."""
        losses = self.loss(batch)
        total = sum(losses.values())
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        norm = torch.nn.utils.clip_grad_norm_(self.parameters, self.grad_clip)
        self.optimizer.step()
        if self.learns_generators:
            self.model.primitives.mark_learned(torch.unique(batch.get(self.loss.tensor_keys.skill)))
        out = {key: float(value.detach()) for key, value in losses.items()}
        out["grad_norm"] = float(norm)
        return out

    def refit(self, transitions: TensorDictBase) -> None:
        """Solve the rotations of the skills of ``transitions`` (flat, the model's keys) by Wahba under the
        current encoder, their old statistics forgotten (``RotationWorldModel.fit``)."""
        self.model.fit(transitions)

    def train(
        self,
        sample: Callable[[], TensorDictBase],
        steps: int,
        *,
        refit: TensorDictBase | None = None,
        refit_every: int = 100,
        align_steps: int = 0,
        progress: bool = True,
    ) -> list[dict[str, float]]:
        """Run ``steps`` steps on batches from ``sample()``; returns the per-step losses.

        With ``refit`` (flat transitions), the rotations are refitted by :meth:`refit` before step 0 and every
        ``refit_every`` steps while more than ``align_steps`` steps remain. The closed-form learner needs it.

        Raises:
            ValueError: for a non-positive ``steps`` or ``refit_every``, a negative ``align_steps``, or a
                closed-form model without ``refit`` transitions.
        """
        check_integer("steps", steps)
        check_integer("refit_every", refit_every)
        check_integer("align_steps", align_steps, minimum=0)
        if refit is None and not self.learns_generators:
            raise ValueError(
                "refit must hold transitions: the model's rotations are closed-form (PrimitiveRotations), so they "
                "only move when refitted by Wahba under the current encoder."
            )
        for group in self.optimizer.param_groups:
            group["lr"] = self.lr
        schedule = None
        if self.lr_schedule == "cosine":
            schedule = torch.optim.lr_scheduler.CosineAnnealingLR(self.optimizer, T_max=steps)
        history = []
        for i in tqdm(range(steps), desc="train latent rotations", disable=not progress, leave=False):
            if refit is not None and i % refit_every == 0 and steps - i > align_steps:
                self.refit(refit)
            history.append(self.step(sample()))
            if schedule is not None:
                schedule.step()
        return history
