"""The optimiser step of skill rotations learned by gradient on TD-MPC2's latent, after each TD-MPC2 update."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_sileo._validation import check_real
from torchrl_sileo.latent import LatentRotationLoss
from torchrl_sileo.skills.library import SkillLibrary
from torchrl_sileo.world_model import RotationWorldModel

__all__ = ["RotationConsistencyStep"]


class RotationConsistencyStep:
    """One Adam step of the rotation consistency on TD-MPC2's ``[B, H]`` slices (SILEO agent, latent space).

    Each step of a slice is labelled by the library's primitive nearest to its action (Algorithm 1's EXTRACT);
    with ``label_tolerance`` only the steps whose action equals that primitive's (largest absolute difference at
    most the tolerance: a primitive the skill planner executed) keep their label, and the others are masked: the
    seed phase's random actions and TD-MPC2's continuous ones are not executions of their nearest primitive
    (``benchmarks/latent_agent/``: on the walker budget they are half of the buffer, their median gap to the
    nearest primitive twice the spacing of the primitives). The slices are rolled out by those primitives' rotations from the encoded first observation and compared with
    the encoded next observations (:class:`~torchrl_sileo.latent.LatentRotationLoss` through ``encoder``: on the
    sphere and on the read-out latent, TD-MPC2's ``rho^t`` weights). Steps that are held out or whose primitive is
    not usable are masked. The optimiser holds the rotations' parameters and, with ``encoder_lr``, the encoder's:
    the term then shapes TD-MPC2's encoder too (a second optimiser beside TD-MPC2's own, which torchrl's stepper
    owns). Gradients are clipped to ``grad_clip_norm``, as TD-MPC2's are.

    Args:
        dynamics: the :class:`~torchrl_sileo.RotationWorldModel` on TD-MPC2's latent, with gradient-learned
            primitives (:class:`~torchrl_sileo.latent.GeneratorRotations`).
        library: the :class:`~torchrl_sileo.skills.SkillLibrary` whose primitives label the actions.
        encoder: TD-MPC2's encoder network (observations to latents).

    Keyword Args:
        rho: weight decay over the horizon (TD-MPC2's).
        coef: weight of both terms.
        lr: Adam learning rate of the rotations.
        encoder_lr: Adam learning rate of the encoder; ``None`` leaves the encoder out.
        grad_clip_norm: gradient-norm clip.
        label_tolerance: keep only the steps whose action is within this (largest absolute difference) of its
            nearest primitive's; ``None`` (default) labels every step by its nearest primitive. A batch with no
            step left makes no optimiser step (and returns a zero loss).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_sileo import RotationWorldModel, SimplexSphere, SkillLibrary
        >>> from torchrl_sileo.latent import GeneratorRotations
        >>> library = SkillLibrary(2, max_skills=4)
        >>> k = library.add_primitive(torch.tensor([1.0, 0.0]), step=0)
        >>> dynamics = RotationWorldModel(16, library=library, embedding=SimplexSphere(16),
        ...                               primitives=GeneratorRotations(4, 16, num_generators=3))
        >>> dynamics.primitives.mark_learned([k])
        >>> encoder = torch.nn.Sequential(torch.nn.Linear(5, 16), torch.nn.Unflatten(-1, (2, 8)),
        ...                               torch.nn.Softmax(-1), torch.nn.Flatten(-2))
        >>> step = RotationConsistencyStep(dynamics, library, encoder, encoder_lr=1e-4)
        >>> batch = TensorDict({"observation": torch.randn(4, 3, 5), ("next", "observation"): torch.randn(4, 3, 5),
        ...                     "action": torch.tensor([1.0, 0.0]).expand(4, 3, 2)}, [4, 3])
        >>> bool(step(batch, held_out=torch.zeros(4, 3, dtype=torch.bool)) > 0)
        True
    """

    def __init__(
        self,
        dynamics: RotationWorldModel,
        library: SkillLibrary,
        encoder: torch.nn.Module,
        *,
        rho: float = 0.5,
        coef: float = 1.0,
        lr: float = 1e-3,
        encoder_lr: float | None = None,
        grad_clip_norm: float = 20.0,
        label_tolerance: float | None = None,
    ) -> None:
        coef = check_real("rotation_coef", coef, minimum=0.0)
        if label_tolerance is not None:
            label_tolerance = check_real("label_tolerance", label_tolerance, minimum=0.0)
        self.label_tolerance = label_tolerance
        self.dynamics, self.library = dynamics, library
        self.loss = LatentRotationLoss(
            dynamics, encoder=encoder, rho=rho, consistency_coef=coef, prediction_coef=coef
        )
        groups = [{"params": list(dynamics.primitives.parameters())}]
        if encoder_lr is not None:
            groups.append({"params": list(encoder.parameters()), "lr": encoder_lr})
        self.optimizer = torch.optim.Adam(
            groups, lr=check_real("rotation_lr", lr, minimum=0.0, open_minimum=True)
        )
        self.grad_clip_norm = check_real("grad_clip_norm", grad_clip_norm, minimum=0.0, open_minimum=True)

    def __call__(self, batch: TensorDictBase, held_out: torch.Tensor) -> torch.Tensor:
        """One step on the slices of ``batch`` (``observation``, ``action``, ``("next", "observation")``), the
        ``held_out`` steps masked (and, with ``label_tolerance``, the steps that executed no primitive); returns
        the detached loss."""
        action = batch.get("action")
        labels, executed = self.library.executed_primitive(action, self.label_tolerance)
        mask = ~held_out & self.dynamics.primitive_usable[labels]
        if self.label_tolerance is not None:
            mask &= executed
            if not bool(mask.any()):  # nothing to learn from: no step, so that Adam's moments do not move
                return action.new_zeros(())
        td = TensorDict(
            {"observation": batch.get("observation"), "skill": labels, "mask": mask,
             ("next", "observation"): batch.get(("next", "observation"))},
            batch_size=batch.batch_size,
        )  # fmt: skip
        out = self.loss(td)
        loss = out.get("loss_consistency") + out.get("loss_prediction")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        params = [p for group in self.optimizer.param_groups for p in group["params"]]
        torch.nn.utils.clip_grad_norm_(params, self.grad_clip_norm)
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        return loss.detach()

    def state_dict(self) -> dict:
        """The optimiser's state (the parameters belong to the dynamics and to TD-MPC2)."""
        return self.optimizer.state_dict()

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`."""
        self.optimizer.load_state_dict(state)
