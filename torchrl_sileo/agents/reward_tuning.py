"""Skill rotations tuned on the reward through TD-MPC2's reward head, as TD-MPC2 trains its own dynamics.

TD-MPC2 trains its dynamics MLP with its reward loss on the latents the MLP rolls out, so that its reward head reads
them well. Rotations solved in closed form from the latent's statistics know nothing of the reward: on the walker
agents of ``benchmarks/RESULTS.md`` they predict the reward 1-3 steps ahead at no change's error. :class:`RewardTuning`
turns each skill's rotation further, ``Q_k <- Q_k exp(G_k)`` with ``G_k`` skew-symmetric in the skills' shared
subspace, the ``G_k`` trained on executed skill-phase windows by the ``rho^t``-weighted squared error of the reward
through a frozen reward head, plus a weighted consistency of the rotated points with the observed ones and a
squared penalty that keeps each ``G_k`` near 0. The result is written as the slots' corrections
(:meth:`~torchrl_sileo.world_model.SubspaceRotations.correct`), which outlast the online re-solves.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from torchrl_sileo._validation import check_integer, check_real
from torchrl_sileo.world_model import RotationWorldModel

__all__ = ["RewardTuning", "window_starts"]


def window_starts(valid: torch.Tensor, boundary: torch.Tensor, length: int) -> torch.Tensor:
    """The starts ``t`` of the windows ``t .. t + length - 1`` whose steps are all ``valid`` and that cross no
    ``boundary`` (an episode's last step, ``("next", "done")``, may only end a window).

    Examples:
        >>> valid = torch.tensor([True, True, True, False, True, True])
        >>> window_starts(valid, torch.tensor([False, True, False, False, False, False]), 2).tolist()
        [0, 4]
    """
    n = valid.numel() - length + 1
    if n <= 0:
        return torch.zeros(0, dtype=torch.long, device=valid.device)
    ok = torch.ones(n, dtype=torch.bool, device=valid.device)
    for j in range(length):
        ok &= valid[j : j + n]
    for j in range(length - 1):
        ok &= ~boundary[j : j + n]
    return ok.nonzero().flatten()


class RewardTuning:
    """Tune the subspace rotations of a :class:`~torchrl_sileo.RotationWorldModel` on the reward (see the module
    docstring): ``steps`` Adam steps on batches of ``batch_size`` windows of ``horizon`` rotated steps.

    Args:
        steps: the Adam steps per call.

    Keyword Args:
        horizon: rotated steps per window (each scored at the step it reaches). Defaults to 3, TD-MPC2's.
        lr: Adam learning rate of the ``G_k``.
        consistency_coef: weight of the squared distance, on the sphere, of each rotated point to the observed one.
        anchor_coef: weight of the mean over slots of ``|G_k|^2``.
        batch_size: windows per step (drawn with replacement).
        rho: weight decay over the horizon (TD-MPC2's).

    Examples:
        >>> import torch
        >>> from torchrl_sileo import RotationWorldModel, SimplexSphere
        >>> from torchrl_sileo.world_model import SubspaceRotations
        >>> dynamics = RotationWorldModel(16, 4, embedding=SimplexSphere(16, 8),
        ...                               primitives=SubspaceRotations(4, 16, 4, min_transitions=0))
        >>> g = torch.Generator().manual_seed(0)
        >>> latent = SimplexSphere(16, 8).unembed(torch.randn(40, 16, generator=g))
        >>> reward = lambda z, a: z[..., :1]  # a reward head that reads the first entry
        >>> windows = RewardTuning(5, batch_size=8)(
        ...     dynamics, reward, latent[:-1], torch.zeros(39, 1), latent[1:, 0], torch.zeros(39, dtype=torch.long),
        ...     torch.ones(39, dtype=torch.bool), torch.zeros(39, dtype=torch.bool), next_latent=latent[1:], generator=g)
        >>> windows, bool(torch.allclose(dynamics.primitives.correction[1:], torch.eye(4)))  # slot 0 only
        (36, True)
    """

    def __init__(
        self,
        steps: int,
        *,
        horizon: int = 3,
        lr: float = 1e-3,
        consistency_coef: float = 0.1,
        anchor_coef: float = 1.0,
        batch_size: int = 256,
        rho: float = 0.5,
    ) -> None:
        self.steps = check_integer("steps", steps, minimum=1)
        self.horizon = check_integer("horizon", horizon, minimum=1)
        self.lr = check_real("lr", lr, minimum=0.0, open_minimum=True)
        self.consistency_coef = check_real("consistency_coef", consistency_coef, minimum=0.0)
        self.anchor_coef = check_real("anchor_coef", anchor_coef, minimum=0.0)
        self.batch_size = check_integer("batch_size", batch_size, minimum=1)
        self.rho = check_real("rho", rho, minimum=0.0, open_minimum=True)

    def __call__(
        self,
        dynamics: RotationWorldModel,
        reward: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        latent: torch.Tensor,
        action: torch.Tensor,
        target: torch.Tensor,
        skill: torch.Tensor,
        valid: torch.Tensor,
        boundary: torch.Tensor,
        *,
        next_latent: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> int:
        """Tune ``dynamics``'s rotations on ``T`` transitions in time order; returns the number of windows (0: no
        window, nothing changes).

        Args:
            dynamics: a model whose primitives share a subspace (:class:`~torchrl_sileo.world_model.SubspaceRotations`).
            reward: the frozen reward head, ``(latent (B, L), action (B, A)) -> (B, 1)``.
            latent, action, target: each transition's latent ``(T, L)``, action ``(T, A)`` and reward ``(T,)``.
            skill: the primitive slot each transition executed ``(T,)``.
            valid: the transitions the windows may hold ``(T,)`` (executed, not held out, usable slots).
            boundary: the transitions after which time jumps ``(T,)`` (an episode's last step).
            next_latent: the latents of the transitions' next observations ``(T, L)``, the consistency's targets.
            generator: the windows' random draws.

        Raises:
            ValueError: for primitives that share no subspace, or inputs of mismatched lengths.
        """
        primitives = dynamics.primitives
        basis = primitives.subspace
        if basis is None:
            raise ValueError(
                f"RewardTuning needs primitives that share a subspace (SubspaceRotations), got "
                f"{type(primitives).__name__}."
            )
        n = latent.shape[0]
        lengths = {t.shape[0] for t in (action, target, skill, valid, boundary, next_latent)}
        if lengths != {n}:
            raise ValueError(
                f"every input must hold the same {n} transitions, got lengths {sorted(lengths)}."
            )
        # the windows: the rotated steps and the one each reaches
        starts = window_starts(valid, boundary, self.horizon + 1)
        if not starts.numel():
            return 0
        sphere, basis = dynamics.embedding, basis.to(latent)
        start = primitives.subspace_rotations.to(latent)
        skew = torch.zeros_like(start, requires_grad=True)
        optimiser = torch.optim.Adam([skew], lr=self.lr)
        index = torch.arange(self.horizon + 1, device=starts.device)
        with torch.enable_grad():
            for _ in range(self.steps):
                pick = torch.randint(starts.numel(), (self.batch_size,), generator=generator).to(
                    starts.device
                )
                window = starts[pick, None] + index  # (B, horizon + 1)
                generators = skew - skew.mT
                rotations = (start @ torch.linalg.matrix_exp(generators))[skill[window[:, :-1]]]
                loss = self.anchor_coef * generators.pow(2).sum() / start.shape[0]
                y = sphere.embed(latent[window[:, 0]])
                for j in range(self.horizon):
                    c = y @ basis
                    y = y + ((rotations[:, j] @ c.unsqueeze(-1)).squeeze(-1) - c) @ basis.mT
                    z, t = sphere.unembed(y), window[:, j + 1]
                    y = sphere.embed(z)  # back through SimNorm's simplices, as each imagined step is
                    error = (reward(z, action[t]).squeeze(-1) - target[t]).pow(2).mean()
                    consistency = (y - sphere.embed(next_latent[window[:, j]])).pow(2).sum(-1).mean()
                    loss = loss + self.rho**j * (error + self.consistency_coef * consistency)
                # the gradient of the G_k alone: the reward head's parameters keep theirs (TD-MPC2's optimiser's)
                (skew.grad,) = torch.autograd.grad(loss, [skew])
                optimiser.step()
        slots = skill[starts[:, None] + index[:-1]].unique()
        with torch.no_grad():
            primitives.correct(slots, torch.linalg.matrix_exp(skew - skew.mT)[slots])
        return int(starts.numel())
