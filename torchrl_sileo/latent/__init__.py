"""Rotations over a learned latent space: the paper's second representation, trained end to end.

* :class:`LearnedSphereEmbedding`: an encoder from observations onto a sphere, and an optional decoder (with
  :class:`LinearPath`, a linear map beside each network);
* :class:`GeneratorRotations`: rotations ``exp(G_k)`` learned by gradient (the closed-form learner is
  :class:`~torchrl_sileo.world_model.PrimitiveRotations`, the paper's Wahba fit);
* :class:`LatentRotationLoss`: multi-step latent consistency, decoded prediction and reconstruction;
* :class:`LatentModelTrainer`: the optimisation, with the closed-form refits between gradient steps;
* :class:`SimplexSphere`: TD-MPC2's SimNorm latent as a sphere, for rotations on TD-MPC2's own latent;
  :class:`SimNormProjection`, the read-out that puts a network's predicted latents back onto its simplices.

A :class:`~torchrl_sileo.RotationWorldModel` built with ``embedding=LearnedSphereEmbedding(...)`` (and
optionally ``primitives=GeneratorRotations(...)``) predicts with them; composites stay exact products of their
primitives' rotations.
"""

from __future__ import annotations

from torchrl_sileo.latent.embedding import LearnedSphereEmbedding, LinearPath, SphereProjection
from torchrl_sileo.latent.generators import GeneratorRotations, rotation_log
from torchrl_sileo.latent.loss import LatentRotationLoss
from torchrl_sileo.latent.simplex import SimNormProjection, SimplexSphere
from torchrl_sileo.latent.trainer import LatentModelTrainer

__all__ = [
    "GeneratorRotations",
    "LatentModelTrainer",
    "LatentRotationLoss",
    "LearnedSphereEmbedding",
    "LinearPath",
    "SimNormProjection",
    "SimplexSphere",
    "SphereProjection",
    "rotation_log",
]
