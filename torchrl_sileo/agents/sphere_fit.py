"""Skill rotations over a learned sphere of TD-MPC2's latent, trained at each pruning on the pruning buffer.

The closed-form rotations on TD-MPC2's own latent (made a sphere by its SimNorm simplices) predict the reward
through TD-MPC2's heads at no change's error on held-out walker episodes; on the same episodes, rotations over a
sphere learned from the latent (an encoder onto S^(n-1), a decoder back, and one generator per skill) beat the
per-skill affine map and TD-MPC2's own MLP on the latent, out of sample (``benchmarks/RESULTS.md``).
:class:`LearnedSphereFit` is that training, run by the SILEO agent (``latent_learner="learned_sphere"``) at each
pruning: Adam steps of :class:`~torchrl_sileo.latent.LatentRotationLoss` on windows of consecutive executed
transitions, rolled out by decoding and re-encoding each step, as the planner chains them.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from torchrl_sileo._validation import check_integer, check_real
from torchrl_sileo.latent import (
    GeneratorRotations,
    LatentModelTrainer,
    LatentRotationLoss,
    LearnedSphereEmbedding,
)
from torchrl_sileo.world_model import RotationWorldModel

__all__ = ["LearnedSphereFit"]


class LearnedSphereFit:
    """Train a :class:`~torchrl_sileo.RotationWorldModel` over a learned sphere on transitions in time order.

    Each call runs ``steps`` Adam steps (:class:`~torchrl_sileo.latent.LatentModelTrainer`, a cosine learning rate
    from ``lr``) on batches of ``batch_size`` windows, drawn with replacement. A window starts at every valid
    transition and rolls out open loop for up to ``horizon`` steps, stopping before the first transition that is
    not valid or that follows an episode's end (the loss's ``mask``): every valid transition is learned from, over
    as many steps as the data allows. The loss is :class:`~torchrl_sileo.latent.LatentRotationLoss` with
    ``reencode=True`` (each rotated point decoded and encoded again), a denoising ``input_noise`` on each window's first latent, and a
    ``consistency_coef``-weighted latent consistency beside the decoded prediction and the reconstruction: the
    regularised setting that scores best out of sample. The model keeps what it learned between calls (a warm
    start); the embedding's standardisation is set by the first call and frozen afterwards. The slots trained
    are marked learned (usable at once).

    Args:
        steps: the Adam steps per call.

    Keyword Args:
        horizon: the most transitions per window. Defaults to 5.
        batch_size: windows per step. Defaults to 256.
        lr: Adam's initial learning rate. Defaults to 1e-3.
        input_noise: standard deviation of the noise on each window's first standardised latent. Defaults to 0.2.
        consistency_coef: weight of the latent consistency. Defaults to 0.1.
        rho: weight decay over the horizon. Defaults to 0.5 (TD-MPC2's).

    Examples:
        >>> import torch
        >>> from torchrl_sileo import RotationWorldModel
        >>> from torchrl_sileo.latent import GeneratorRotations, LearnedSphereEmbedding
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> model = RotationWorldModel(4, 3, embedding=LearnedSphereEmbedding(4, sphere_dim=6, hidden=16),
        ...                            primitives=GeneratorRotations(3, 6), min_transitions=0)
        >>> x = torch.randn(41, 4).cumsum(0)  # one trajectory, one skill
        >>> fit = LearnedSphereFit(10, horizon=3, batch_size=8)
        >>> windows = fit(model, x[:-1], x[1:], torch.zeros(40, dtype=torch.long), torch.ones(40, dtype=torch.bool),
        ...               torch.zeros(40, dtype=torch.bool), generator=torch.Generator().manual_seed(0))
        >>> windows, model.usable_mask.tolist()
        (40, [True, False, False])
    """

    def __init__(
        self,
        steps: int,
        *,
        horizon: int = 5,
        batch_size: int = 256,
        lr: float = 1e-3,
        input_noise: float = 0.2,
        consistency_coef: float = 0.1,
        rho: float = 0.5,
    ) -> None:
        self.steps = check_integer("steps", steps, minimum=1)
        self.horizon = check_integer("horizon", horizon, minimum=1)
        self.batch_size = check_integer("batch_size", batch_size, minimum=1)
        self.lr = check_real("lr", lr, minimum=0.0, open_minimum=True)
        self.input_noise = check_real("input_noise", input_noise, minimum=0.0)
        self.consistency_coef = check_real("consistency_coef", consistency_coef, minimum=0.0)
        self.rho = check_real("rho", rho, minimum=0.0, maximum=1.0, open_minimum=True)

    def __call__(
        self,
        dynamics: RotationWorldModel,
        latent: torch.Tensor,
        next_latent: torch.Tensor,
        skill: torch.Tensor,
        valid: torch.Tensor,
        boundary: torch.Tensor,
        *,
        generator: torch.Generator | None = None,
    ) -> int:
        """Train ``dynamics`` on ``T`` transitions in time order; returns the number of windows, one per valid
        transition (0: nothing changes).

        Args:
            dynamics: a model whose embedding is a :class:`~torchrl_sileo.latent.LearnedSphereEmbedding` with a
                decoder and whose primitives are :class:`~torchrl_sileo.latent.GeneratorRotations`.
            latent, next_latent: each transition's input and next input ``(T, d)`` (TD-MPC2 latents in the agent).
            skill: the primitive slot each transition executed ``(T,)``.
            valid: the transitions the windows may hold ``(T,)`` (executed, not held out).
            boundary: the transitions after which time jumps ``(T,)`` (an episode's last step).
            generator: the windows' random draws.

        Raises:
            ValueError: for another kind of model, or inputs of mismatched lengths.
        """
        embedding = dynamics.embedding
        if not isinstance(embedding, LearnedSphereEmbedding) or not embedding.has_decoder:
            raise ValueError(
                "LearnedSphereFit needs a model built with embedding=LearnedSphereEmbedding(..., decoder=True), got "
                f"an embedding of type {type(embedding).__name__}."
            )
        if not isinstance(dynamics.primitives, GeneratorRotations):
            raise ValueError(
                "LearnedSphereFit trains rotations by gradient: it needs primitives=GeneratorRotations(...), got "
                f"{type(dynamics.primitives).__name__}."
            )
        n = latent.shape[0]
        lengths = {t.shape[0] for t in (next_latent, skill, valid, boundary)}
        if lengths != {n}:
            raise ValueError(
                f"every input must hold the same {n} transitions, got lengths {sorted(lengths)}."
            )
        if not bool(valid.any()):
            return 0
        if not embedding.standardised:
            embedding.fit(torch.cat([latent[valid], next_latent[valid]]))
        windows = self.windows(latent, next_latent, skill, valid, boundary)
        loss = LatentRotationLoss(
            dynamics, rho=self.rho, consistency_coef=self.consistency_coef, reencode=True,
            input_noise=self.input_noise,
        )  # fmt: skip
        trainer = LatentModelTrainer(loss, lr=self.lr, lr_schedule="cosine")
        with torch.enable_grad():
            trainer.train(
                lambda: windows[torch.randint(len(windows), (self.batch_size,), generator=generator)],
                self.steps, progress=False,
            )  # fmt: skip
        return len(windows)

    def windows(
        self,
        latent: torch.Tensor,
        next_latent: torch.Tensor,
        skill: torch.Tensor,
        valid: torch.Tensor,
        boundary: torch.Tensor,
    ) -> TensorDict:
        """The windows ``[W, horizon]`` of :meth:`__call__` (the same inputs), one per valid transition, with the
        loss's ``"mask"``: the steps each window rolls out. A window's steps past its end repeat its first one, so
        that no other transition is read (a held-out one, say).

        Examples:
            >>> fit = LearnedSphereFit(1, horizon=3)
            >>> x = torch.arange(6.0)[:, None]
            >>> w = fit.windows(x, x + 1, torch.zeros(6, dtype=torch.long),
            ...                 torch.tensor([True, True, True, False, True, True]), torch.zeros(6, dtype=torch.bool))
            >>> w["mask"].int().tolist()
            [[1, 1, 1], [1, 1, 0], [1, 0, 0], [1, 1, 0], [1, 0, 0]]
            >>> w["observation"][..., 0].int().tolist()
            [[0, 1, 2], [1, 2, 1], [2, 2, 2], [4, 5, 4], [5, 5, 5]]
        """
        n = latent.shape[0]
        starts = valid.nonzero().flatten()
        index = starts[:, None] + torch.arange(self.horizon, device=starts.device)
        rolling = index < n
        index = index.clamp_max(n - 1)
        rolling &= valid[index]
        rolling[:, 1:] &= ~boundary[index[:, :-1]]  # no step after an episode's end
        rolling = rolling.cumprod(-1).bool()  # a window stops at its first step that is not valid
        index = torch.where(rolling, index, starts[:, None])
        return TensorDict(
            {"observation": latent[index], "skill": skill[index], ("next", "observation"): next_latent[index],
             "mask": rolling},
            batch_size=index.shape,
        )  # fmt: skip
