"""A learned sphere embedding: an encoder from observations onto S^(n-1) and an optional decoder back.

:class:`LearnedSphereEmbedding` is the learned-latent ``p`` of the paper (contributions, section 1: "learned
rotations over either an observation space or a learned state latent space"), the counterpart of
:class:`~torchrl_sileo.SphereEmbedding`, whose map is fixed. A :class:`~torchrl_sileo.RotationWorldModel` built
with it (``embedding=``) rotates the encoded points, and decodes them back into observations.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP

from torchrl_sileo._validation import check_finite_tensor, check_integer, check_one_of

__all__ = ["LearnedSphereEmbedding", "LinearPath", "SphereProjection"]


class SphereProjection(nn.Module):
    """The last layer of an encoder onto the sphere: ``v / |v|`` (points of norm 1)."""

    def forward(self, vector: torch.Tensor) -> torch.Tensor:
        return nn.functional.normalize(vector, dim=-1, eps=1e-8)


class LinearPath(nn.Module):
    """``linear(x) + net(x)``: a network beside a linear map of its input, so that a near-linear map stays within
    reach of a small network trained on little data.

    Examples:
        >>> import torch
        >>> path = LinearPath(3, 2, torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.Tanh()))
        >>> x = torch.randn(4, 3)
        >>> bool(torch.allclose(path(x), path.linear(x) + path.net(x)))
        True
    """

    def __init__(
        self, in_features: int, out_features: int, net: nn.Module, *, dtype=None, device=None
    ) -> None:
        super().__init__()
        self.linear = nn.Linear(in_features, out_features, dtype=dtype, device=device)
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear(x) + self.net(x)


def _mlp(in_features: int, out_features: int, hidden: int, depth: int, dtype, device) -> nn.Module:
    """TD-MPC2's block: Linear, LayerNorm, Mish per hidden layer, a linear output."""
    return MLP(
        in_features=in_features, out_features=out_features, depth=depth, num_cells=hidden,
        activation_class=nn.Mish, norm_class=nn.LayerNorm, norm_kwargs={"normalized_shape": hidden},
        device=device,
    ).to(dtype)  # fmt: skip


class LearnedSphereEmbedding(nn.Module):
    """``p(x) = encoder((x - loc) / scale)`` on the unit sphere S^(n-1) of R^n, and its learned inverse.

    The encoder is an MLP (TD-MPC2's block: Linear, LayerNorm, Mish) whose output is projected onto the sphere
    (:class:`SphereProjection`); the optional decoder maps points of the sphere back to standardised
    observations. Both are :class:`~tensordict.nn.TensorDictModule` s (``encoder``: ``"observation"`` ->
    ``"latent"``, ``decoder``: ``"latent"`` -> ``"reconstruction"``; rename them with their ``in_keys`` /
    ``out_keys``), so they can run in a torchrl pipeline on their own. The standardisation (``loc``, ``scale``)
    is set once by :meth:`fit` and then frozen: the encoder's input does not drift under it while it learns.

    The embedding owns the map; the rotations belong to the world model's primitives
    (:class:`~torchrl_sileo.world_model.PrimitiveRotations` or
    :class:`~torchrl_sileo.latent.GeneratorRotations`). It is trained by
    :class:`~torchrl_sileo.latent.LatentRotationLoss`.

    Args:
        observation_dim: d, the size of the observations.
        sphere_dim: n, the size of the points (the sphere S^(n-1) of R^n). Defaults to 128.

    Keyword Args:
        hidden: width of the hidden layers. Defaults to 256.
        depth: hidden layers of the encoder and of the decoder. Defaults to 2.
        decoder: whether to build a decoder (needed to predict observations). Defaults to ``True``.
        encoder_net: a network of your own from standardised observations ``(..., d)`` to ``(..., n)`` instead of
            the MLP (its output is projected onto the sphere). Defaults to ``None``.
        decoder_net: a network of your own from points ``(..., n)`` to standardised observations ``(..., d)``
            instead of the MLP (with ``decoder=True``). Defaults to ``None``.
        linear_path: add a linear map of the input beside the encoder's and the decoder's networks
            (:class:`LinearPath`): with it a skill's predicted change, ``decode(R encode(x))``, can be near-linear in
            the observation, as an affine model is. Defaults to ``False``.
        readout: a module applied to the decoded observations (:meth:`unembed`) that puts them back where
            observations live: :class:`~torchrl_sileo.latent.SimNormProjection` for TD-MPC2 latents. It is not
            trained through (the losses score :meth:`decode`'s output). Defaults to ``None`` (none).
        dtype: ``torch.float32`` (default) or ``torch.float64``.
        device: device of the parameters.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> embedding = LearnedSphereEmbedding(5, sphere_dim=8, hidden=32)
        >>> embedding.fit(torch.randn(100, 5) * 3 + 1)
        >>> points = embedding.embed(torch.randn(4, 5))
        >>> points.shape, bool(torch.allclose(points.norm(dim=-1), torch.ones(4)))
        (torch.Size([4, 8]), True)
        >>> embedding.unembed(points).shape  # decoded observations
        torch.Size([4, 5])
        >>> embedding.encoder(TensorDict({"observation": torch.randn(4, 5)}, [4]))["latent"].shape
        torch.Size([4, 8])
    """

    loc: torch.Tensor
    scale: torch.Tensor

    #: the standardisation is fitted once (:meth:`fit`) and frozen
    normalization = "fixed"

    def __init__(
        self,
        observation_dim: int,
        sphere_dim: int = 128,
        *,
        hidden: int = 256,
        depth: int = 2,
        decoder: bool = True,
        encoder_net: nn.Module | None = None,
        decoder_net: nn.Module | None = None,
        linear_path: bool = False,
        readout: nn.Module | None = None,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        self.observation_dim = check_integer("observation_dim", observation_dim)
        self.sphere_dim = check_integer("sphere_dim", sphere_dim, minimum=2)
        check_integer("hidden", hidden)
        check_integer("depth", depth)
        check_one_of("dtype", dtype, (torch.float32, torch.float64))
        for name, net in (("encoder_net", encoder_net), ("decoder_net", decoder_net), ("readout", readout)):
            if net is not None and not isinstance(net, nn.Module):
                raise ValueError(f"{name} must be a torch.nn.Module or None, got {type(net).__name__}.")
        if not isinstance(linear_path, bool):
            raise ValueError(f"linear_path must be a bool, got {type(linear_path).__name__}.")
        if readout is not None and not decoder:
            raise ValueError("readout is given but decoder=False: a readout maps decoded observations.")
        if decoder_net is not None and not decoder:
            raise ValueError("decoder_net is given but decoder=False: pass decoder=True to use it.")
        if encoder_net is None:
            encoder_net = _mlp(observation_dim, sphere_dim, hidden, depth, dtype, device)
        if linear_path:
            encoder_net = LinearPath(observation_dim, sphere_dim, encoder_net, dtype=dtype, device=device)
        net = nn.Sequential(encoder_net, SphereProjection())
        self.encoder = TensorDictModule(net, in_keys=["observation"], out_keys=["latent"])
        self.decoder = None
        if decoder:
            if decoder_net is None:
                decoder_net = _mlp(sphere_dim, observation_dim, hidden, depth, dtype, device)
            if linear_path:
                decoder_net = LinearPath(sphere_dim, observation_dim, decoder_net, dtype=dtype, device=device)
            self.decoder = TensorDictModule(decoder_net, in_keys=["latent"], out_keys=["reconstruction"])
        self.readout = readout
        factory = {"dtype": dtype, "device": device}
        self.register_buffer("loc", torch.zeros(observation_dim, **factory))
        self.register_buffer("scale", torch.ones(observation_dim, **factory))

    def extra_repr(self) -> str:
        return f"observation_dim={self.observation_dim}, sphere_dim={self.sphere_dim}"

    @property
    def standardised(self) -> bool:
        """Whether the standardisation was ever set (by :meth:`fit` or loaded values); else it is the identity."""
        return bool((self.loc != 0).any() | (self.scale != 1).any())

    @property
    def has_decoder(self) -> bool:
        """Whether observations can be decoded (:meth:`unembed`)."""
        return self.decoder is not None

    def standardise(self, observation: torch.Tensor) -> torch.Tensor:
        """``(x - loc) / scale``: the observation in the units the decoder predicts."""
        return (observation.to(self.loc.dtype) - self.loc) / self.scale

    def embed(self, observation: torch.Tensor) -> torch.Tensor:
        """Points ``p(x)`` of the sphere, ``(..., n)``; differentiable, no input checks (a hot path)."""
        return self.embed_standardised(self.standardise(observation))

    def embed_standardised(self, standardised: torch.Tensor) -> torch.Tensor:
        """Points of observations already standardised (:meth:`standardise`, or :meth:`decode`'s output), so that
        a decoded point is encoded again without a round trip through the observation units."""
        return self.encoder.module(standardised)

    def decode(self, points: torch.Tensor) -> torch.Tensor:
        """Standardised observations ``(..., d)`` decoded from points ``(..., n)``.

        Raises:
            ValueError: if the embedding has no decoder.
        """
        if self.decoder is None:
            raise ValueError(
                "this LearnedSphereEmbedding has no decoder (decoder=False): it cannot map points back to "
                "observations; build it with decoder=True to predict observations."
            )
        return self.decoder.module(points)

    def unembed(self, points: torch.Tensor) -> torch.Tensor:
        """Observations ``(..., d)`` decoded from points ``(..., n)`` (:meth:`decode`, then un-standardised, then
        the ``readout`` if any)."""
        observation = torch.addcmul(self.loc, self.decode(points), self.scale)
        return observation if self.readout is None else self.readout(observation)

    def draw(self, noise: torch.Tensor) -> torch.Tensor:
        """A typical observation from standard normal ``noise`` ``(..., d)``: ``loc + scale * noise``."""
        return torch.addcmul(self.loc.to(noise), self.scale.to(noise), noise)

    def fit(self, observations: torch.Tensor) -> None:
        """Set the standardisation to the mean and standard deviation of ``observations`` ``(..., d)``.

        Raises:
            ValueError: for a wrong shape, fewer than 2 observations or non-finite values; nothing changes then.
        """
        check_finite_tensor("observations", observations)
        if observations.ndim == 0 or observations.shape[-1] != self.observation_dim:
            raise ValueError(
                f"observations must have shape (..., {self.observation_dim}), got {tuple(observations.shape)}."
            )
        x = observations.reshape(-1, self.observation_dim).to(self.loc)
        if x.shape[0] < 2:
            raise ValueError(f"observations must hold at least 2 observations, got {x.shape[0]}.")
        self.loc.copy_(x.mean(0))
        self.scale.copy_(x.std(0).clamp_min(1e-4))

    def fit_if_unset(self, observations: torch.Tensor) -> bool:
        """Never fits (returns ``False``): the standardisation of a learned map is set by :meth:`fit` before its
        training, and moving it afterwards would change the map the encoder learned."""
        return False

    def update(self, observations: torch.Tensor) -> None:
        """A no-op: the standardisation of a learned embedding stays as :meth:`fit` set it."""

    def same_as(self, other: object) -> bool:
        """Whether ``other`` is this embedding (two learned maps are never assumed equal)."""
        return other is self
