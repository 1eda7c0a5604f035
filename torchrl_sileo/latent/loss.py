"""The objective of rotations over a learned latent: multi-step consistency, decoded prediction, reconstruction."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_sileo._validation import check_real
from torchrl_sileo.geometry.products import rotate_points
from torchrl_sileo.latent.embedding import LearnedSphereEmbedding

__all__ = ["LatentRotationLoss"]


class LatentRotationLoss(LossModule):
    """Train a learned sphere embedding (and gradient-learned rotations) so that skills act as rotations.

    On slices of ``H`` consecutive primitive transitions (``[B, H]``, torchrl's ``SliceSampler`` layout
    ``"batch_time"``), the first observation is encoded, ``z_0 = p(x_0)``, and rolled out open loop by the
    executed skills' rotations, ``z_(t+1) = R_(k_t) z_t``. Three terms, each weighted by ``rho^t`` over the
    horizon and divided by ``H`` as in TD-MPC2 (``tdmpc2.py``, ``_update``):

    * ``loss_consistency``: ``|z_(t+1) - sg(p(x_(t+1)))|^2``, the targets encoded without gradient;
    * ``loss_prediction``: ``|decode(z_(t+1)) - x_(t+1)|^2`` in standardised units (with a decoder);
    * ``loss_reconstruction``: ``|decode(p(x)) - x|^2`` over every observation of the slice (with a decoder).

    The decoded terms keep the latent from collapsing: a constant latent has zero consistency error. The
    rotations are the model's primitives': with :class:`~torchrl_sileo.latent.GeneratorRotations` they receive
    gradients; with the closed-form :class:`~torchrl_sileo.world_model.PrimitiveRotations` they are constants
    here and refitted by Wahba between steps (:class:`~torchrl_sileo.latent.LatentModelTrainer`).

    Reference: SILEO paper, sections 1 and 5; TD-MPC2 (Hansen et al., ICLR 2024) for the latent consistency;
    the Homomorphism Autoencoder (Keurti et al., ICML 2023) for rotations ``exp(G)`` trained with a decoder.

    With ``encoder`` (a network from observations to the model's inputs: TD-MPC2's encoder for a model on
    TD-MPC2's latent, whose embedding is a :class:`~torchrl_sileo.latent.SimplexSphere`), the points are
    ``p(encoder(x))``; the encoder receives the gradients (it learns a latent in which skills are rotations) and
    the targets are its encodings without gradient. The prediction is then read out by the embedding's inverse,
    ``|p^-1(z_(t+1)) - sg(encoder(x_(t+1)))|^2`` (on TD-MPC2's latent: the renormalised simplices, TD-MPC2's own
    consistency), and there is no reconstruction. On :class:`~torchrl_sileo.latent.SimplexSphere` the two terms
    differ: the read-out forgets signs and group norms, so the consistency on the sphere is what makes a chain of
    skills agree with their composite (a product of rotations, read out once). With a ``mask`` entry in the input (``[B, H]`` bool), the open-loop rollout
    of a slice stops at its first masked step: a step counts while every step before it, and itself, is valid,
    and each step's error is averaged over the slices still rolling (masked steps may hold any skill index).

    With ``reencode=True`` the rollout is the chain that :meth:`~torchrl_sileo.RotationWorldModel.predict` runs
    (the observation-space imagination and the skill planner chain skills so): after each step the rotated
    point is decoded and encoded again, ``z_(t+1) = p(decode(R_(k_t) z_t))``, and the gradients flow through the
    decoder and encoder of every step. The three terms are the same, measured on each step's rotated point
    before it is re-encoded. It needs a decoder and no ``encoder``.

    Args:
        model: a :class:`~torchrl_sileo.RotationWorldModel` whose embedding is a
            :class:`~torchrl_sileo.latent.LearnedSphereEmbedding` (or any embedding, with ``encoder``).

    Keyword Args:
        encoder: optional module from observations ``(..., d)`` to the model's observations (see above).
        rho: weight decay over the horizon, in ``(0, 1]``. Defaults to 0.5 (TD-MPC2's).
        consistency_coef: weight of the latent consistency. Defaults to 1.
        prediction_coef: weight of the decoded prediction. Defaults to 1.
        reconstruction_coef: weight of the reconstruction. Defaults to 1.
        reencode: roll out by decoding and encoding each step's prediction again (see above). Defaults to
            ``False`` (the rollout stays in the latent).
        input_noise: standard deviation of a Gaussian noise added to each slice's first observation, in the
            standardised units, before it is encoded (the targets stay clean): a denoising regulariser for a
            model that overfits few episodes. Needs no ``encoder``. Defaults to 0 (no noise).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_sileo import RotationWorldModel
        >>> from torchrl_sileo.latent import GeneratorRotations, LatentRotationLoss, LearnedSphereEmbedding
        >>> embedding = LearnedSphereEmbedding(4, sphere_dim=6, hidden=16)
        >>> model = RotationWorldModel(4, 2, embedding=embedding, primitives=GeneratorRotations(2, 6))
        >>> loss = LatentRotationLoss(model)
        >>> x = torch.randn(8, 3, 4)  # 8 slices of 3 steps
        >>> batch = TensorDict({"observation": x, "skill": torch.zeros(8, 3, dtype=torch.long),
        ...                     ("next", "observation"): x + 0.1}, [8, 3])
        >>> out = loss(batch)
        >>> sorted(out.keys())
        ['loss_consistency', 'loss_prediction', 'loss_reconstruction']
        >>> sum(out.values()).backward()
        >>> model.primitives.generators.grad is not None
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys, set with ``.set_keys(key_name=key_value)``.

        Attributes:
            observation (NestedKey): the observations ``[B, H, d]``. Defaults to ``"observation"``.
            skill (NestedKey): the executed primitive slots ``[B, H]``. Defaults to ``"skill"``.
            next_observation (NestedKey): the observations after each step. Defaults to ``("next", "observation")``.
            mask (NestedKey): optional valid steps ``[B, H]`` (see above). Defaults to ``"mask"``.
        """

        observation: NestedKey = "observation"
        skill: NestedKey = "skill"
        next_observation: NestedKey = ("next", "observation")
        mask: NestedKey = "mask"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self,
        model,
        *,
        encoder: torch.nn.Module | None = None,
        rho: float = 0.5,
        consistency_coef: float = 1.0,
        prediction_coef: float = 1.0,
        reconstruction_coef: float = 1.0,
        reencode: bool = False,
        input_noise: float = 0.0,
    ) -> None:
        embedding = getattr(model, "embedding", None)
        if embedding is None or (encoder is None and not isinstance(embedding, LearnedSphereEmbedding)):
            raise ValueError(
                "model must be a RotationWorldModel built with embedding=LearnedSphereEmbedding(...), or the loss "
                f"needs an encoder; got an embedding of type {type(embedding).__name__} and no encoder."
            )
        if encoder is not None and not isinstance(encoder, torch.nn.Module):
            raise ValueError(f"encoder must be a torch.nn.Module or None, got {type(encoder).__name__}.")
        if not isinstance(reencode, bool):
            raise ValueError(f"reencode must be a bool, got {type(reencode).__name__}.")
        if reencode and (encoder is not None or not embedding.has_decoder):
            raise ValueError(
                "reencode=True decodes each step's prediction and encodes it again: it needs a "
                "LearnedSphereEmbedding with a decoder and no encoder; got "
                + (
                    "an encoder."
                    if encoder is not None
                    else "an embedding without a decoder (decoder=False)."
                )
            )
        input_noise = check_real("input_noise", input_noise, minimum=0.0)
        if input_noise > 0 and encoder is not None:
            raise ValueError(
                "input_noise perturbs the standardised observations of a LearnedSphereEmbedding: it needs no "
                "encoder; got an encoder."
            )
        super().__init__()
        self.model = model
        self.input_noise = input_noise
        self.encoder = encoder
        self.rho = check_real("rho", rho, minimum=0.0, maximum=1.0, open_minimum=True)
        self.consistency_coef = check_real("consistency_coef", consistency_coef, minimum=0.0)
        self.prediction_coef = check_real("prediction_coef", prediction_coef, minimum=0.0)
        self.reconstruction_coef = check_real("reconstruction_coef", reconstruction_coef, minimum=0.0)
        self.reencode = reencode

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        return [keys.observation, keys.skill, keys.next_observation]

    @property
    def out_keys(self) -> list[str]:
        return ["loss_consistency", "loss_prediction", "loss_reconstruction"]

    def _inputs(
        self, tensordict: TensorDictBase
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        keys, d = self.tensor_keys, self.model.observation_dim
        values = []
        for name in ("observation", "skill", "next_observation"):
            key = getattr(keys, name)
            value = tensordict.get(key, None)
            if value is None:
                raise ValueError(
                    f"the input has no {name} at key {key!r} (keys: {list(tensordict.keys(True, True))}); rename "
                    f"the key with set_keys({name}=...)."
                )
            values.append(value)
        x, skill, x_next = values
        d = x.shape[-1] if self.encoder is not None else d  # the encoder's input size is its own
        if tensordict.batch_dims != 2 or x.shape != (*tensordict.batch_size, d) or x_next.shape != x.shape:
            raise ValueError(
                f"the input must be slices [B, H] of observations (B, H, {d}) and next observations of the same "
                f"shape, got batch size {tuple(tensordict.batch_size)}, observation {tuple(x.shape)} and next "
                f"observation {tuple(x_next.shape)}."
            )
        if skill.dtype.is_floating_point or skill.dtype == torch.bool:
            raise ValueError(f"{keys.skill!r} must hold integer skill indices, got dtype {skill.dtype}.")
        skill = skill.reshape(tensordict.batch_size).long()
        mask = tensordict.get(keys.mask, None)
        if mask is not None:
            if mask.dtype != torch.bool or mask.numel() != skill.numel():
                raise ValueError(
                    f"{keys.mask!r} must be a bool mask of the batch size {tuple(tensordict.batch_size)}, got "
                    f"dtype {mask.dtype} and shape {tuple(mask.shape)}."
                )
            mask = mask.reshape(skill.shape).cumprod(-1).bool()  # a slice stops at its first invalid step
        num_slots = self.model.primitives.num_slots
        inside = (skill >= 0) & (skill < num_slots)
        if not bool((inside if mask is None else inside | ~mask).all()):
            raise ValueError(f"{keys.skill!r} must hold primitive slots in [0, {num_slots}).")
        return x, skill if mask is None else skill.masked_fill(~mask, 0), x_next, mask

    def _embed(self, observation: torch.Tensor) -> torch.Tensor:
        """The points of the observations: ``p(x)``, or ``p(encoder(x))`` with an encoder."""
        if self.encoder is not None:
            observation = self.encoder(observation)
        return self.model.embedding.embed(observation)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Return ``loss_consistency``, ``loss_prediction`` and ``loss_reconstruction`` (0 without a decoder)."""
        x, skill, x_next, mask = self._inputs(tensordict)
        embedding = self.model.embedding
        horizon = x.shape[1]
        # one batched product per step over the rotations of the skills in the batch, each computed once
        # (differentiable, unlike the model's fastest path)
        used, index = skill.unique(return_inverse=True)
        transposed = self.model.primitives.rotations_of(used).mT
        with torch.no_grad():
            targets = self._embed(x_next)
        if self.input_noise > 0:  # the start encoded from a noisy copy of its observation
            start = embedding.standardise(x[:, 0])
            z = embedding.embed_standardised(start + self.input_noise * torch.randn_like(start))
        else:
            z = self._embed(x[:, 0])
        consistency = prediction = z.new_zeros(())
        if self.encoder is not None:  # the model's own observations, read out by the embedding's inverse
            read = embedding.unembed
            with torch.no_grad():
                target_obs = self.encoder(x_next)
        else:
            read = embedding.decode if embedding.has_decoder else None
            target_obs = embedding.standardise(x_next) if embedding.has_decoder else None
        decode = read is not None
        for t in range(horizon):
            z = rotate_points(z, index[:, t], transposed, "padded")
            weight = self.rho**t
            rolling = None if mask is None else mask[:, t]
            consistency = consistency + weight * _mean((z - targets[:, t]).pow(2).sum(-1), rolling)
            if decode:
                decoded = read(z)
                error = (decoded - target_obs[:, t]).pow(2).mean(-1)
                prediction = prediction + weight * _mean(error, rolling)
                if self.reencode:  # p(unembed(z)), from the standardised prediction
                    z = embedding.embed_standardised(decoded)
        reconstruction = z.new_zeros(())
        if decode and self.encoder is None:
            every = torch.cat([x, x_next[:, -1:]], 1)
            reconstruction = (
                (embedding.decode(embedding.embed(every)) - embedding.standardise(every)).pow(2).mean()
            )
        return TensorDict(
            {
                "loss_consistency": self.consistency_coef * consistency / horizon,
                "loss_prediction": self.prediction_coef * prediction / horizon,
                "loss_reconstruction": self.reconstruction_coef * reconstruction,
            },
            batch_size=[],
        )


def _mean(error: torch.Tensor, rolling: torch.Tensor | None) -> torch.Tensor:
    """The mean of per-slice errors ``(B,)``, over the slices still rolling when a mask is given."""
    if rolling is None:
        return error.mean()
    weight = rolling.to(error.dtype)
    return (error * weight).sum() / weight.sum().clamp_min(1)
