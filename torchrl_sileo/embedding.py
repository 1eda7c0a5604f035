"""The sphere embedding of observations: standardisation, then a sphere map onto S^d (paper, appendix A.1).

:class:`SphereEmbedding` is the ``p`` of the paper, ``p(x) = map((x - loc) / scale)``: the points that SILEO's
rotations act on. The sphere maps are only well-conditioned near the origin: raw DMControl observations hold
joint velocities of magnitude 10 and more, which the stereographic map squashes against the pole (a unit change
of velocity then moves the point by less than 1e-2 on the sphere), so observations are standardised first.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from torchrl_sileo._cache import TensorVersions
from torchrl_sileo._validation import check_finite_tensor, check_one_of, check_real
from torchrl_sileo.geometry.sphere import _SQUARE_SAFE, POLE_EPS, SPHERE_MAPS

__all__ = ["NORMALIZATIONS", "SphereEmbedding"]

#: ``"running"``: statistics updated by every :meth:`SphereEmbedding.update`; ``"fixed"``: set once by
#: :meth:`SphereEmbedding.fit` and then frozen; ``"none"``: no standardisation.
NORMALIZATIONS = ("running", "fixed", "none")


class SphereEmbedding(nn.Module):
    """``p(x) = sphere_map((x - loc) / scale)`` from R^d to the unit sphere S^d in R^(d+1), and its inverse.

    Standardised observations have norm about ``sqrt(d)``, so the sphere map's own scale defaults to
    ``sqrt(d)``: typical states then lie around the equator of S^d.

    Args:
        observation_dim: d.

    Keyword Args:
        sphere_map: ``"stereographic"`` (the paper's, conformal; default) or ``"geodesic"`` (isometric along
            geodesics through the pole, A.1.2).
        sphere_scale: scale of the sphere map; defaults to ``sqrt(d)`` with a normalisation, 1 without. It can
            be set later (:attr:`sphere_scale`, e.g. chosen from data by
            :func:`~torchrl_sileo.world_model.choose_sphere_scale`) and is saved in the ``state_dict``.
        normalization: one of :data:`NORMALIZATIONS` (default ``"running"``).
        min_scale: lower bound of the standard deviation of each dimension. Defaults to 1e-4.
        dtype: ``torch.float32`` (default) or ``torch.float64``; observations are converted to it.
        device: device of the statistics.

    Examples:
        >>> import torch
        >>> embedding = SphereEmbedding(3, normalization="fixed")
        >>> embedding.fit(torch.randn(100, 3) * 5 + 2)
        >>> x = torch.randn(4, 3)
        >>> points = embedding.embed(x)
        >>> points.shape, torch.allclose(points.norm(dim=-1), torch.ones(4))
        (torch.Size([4, 4]), True)
        >>> torch.allclose(embedding.unembed(points), x, atol=1e-4)
        True
        >>> embedding.sphere_scale = 0.5  # a checkpoint keeps it
        >>> restored = SphereEmbedding(3, normalization="fixed")
        >>> _ = restored.load_state_dict(embedding.state_dict())
        >>> restored.sphere_scale, restored.same_as(embedding)
        (0.5, True)
    """

    loc: torch.Tensor
    scale: torch.Tensor
    stored_sphere_scale: torch.Tensor

    def __init__(
        self,
        observation_dim: int,
        *,
        sphere_map: str = "stereographic",
        sphere_scale: float | None = None,
        normalization: str = "running",
        min_scale: float = 1e-4,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        self.sphere_map_name = check_one_of("sphere_map", sphere_map, tuple(SPHERE_MAPS))
        self.normalization = check_one_of("normalization", normalization, NORMALIZATIONS)
        if sphere_scale is None:
            sphere_scale = 1.0 if normalization == "none" else math.sqrt(observation_dim)
        self.min_scale = check_real("min_scale", min_scale, minimum=0.0, open_minimum=True)
        check_one_of("dtype", dtype, (torch.float32, torch.float64))
        self.observation_dim = observation_dim
        factory = {"dtype": dtype, "device": device}
        self.register_buffer("loc", torch.zeros(observation_dim, **factory))
        self.register_buffer("scale", torch.ones(observation_dim, **factory))
        self.register_buffer("stat_count", torch.zeros((), **factory))
        self.register_buffer("stat_mean", torch.zeros(observation_dim, **factory))
        self.register_buffer("stat_m2", torch.zeros(observation_dim, **factory))
        # the sphere scale: a float read by the hot paths, mirrored in a float64 buffer for checkpoints
        self.register_buffer("stored_sphere_scale", torch.zeros((), dtype=torch.float64, device=device))
        self._cache: dict[str, object] = {}
        self.sphere_scale = sphere_scale
        self.register_load_state_dict_pre_hook(_keep_scale_of_old_checkpoints)
        self.register_load_state_dict_post_hook(_read_loaded_scale)

    @property
    def sphere_scale(self) -> float:
        """The scale of the sphere map (positive); setting it clears the cached affine map."""
        return self._sphere_scale

    @sphere_scale.setter
    def sphere_scale(self, value: float) -> None:
        value = check_real("sphere_scale", value, minimum=0.0, open_minimum=True)
        self._sphere_scale = float(value)
        self.stored_sphere_scale.fill_(value)
        self._cache.clear()

    @property
    def standardised(self) -> bool:
        """Whether the standardisation was ever set (statistics gathered, or values fitted or loaded); one never
        set is the identity."""
        return bool((self.stat_count > 0) | (self.loc != 0).any() | (self.scale != 1).any())

    @property
    def sphere_dim(self) -> int:
        """n = d + 1, the size of the points."""
        return self.observation_dim + 1

    def extra_repr(self) -> str:
        return (
            f"observation_dim={self.observation_dim}, sphere_map={self.sphere_map_name!r}, "
            f"normalization={self.normalization!r}, sphere_scale={self.sphere_scale:.3g}"
        )

    def _affine(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(loc, 1 / (scale s), scale s)`` with ``s`` the sphere map's scale, cached until the statistics change."""
        key = (TensorVersions(self.loc, self.scale), self.sphere_scale)
        if self._cache.get("affine_key") != key:
            out_scale = self.scale * self.sphere_scale
            self._cache.update(affine_key=key, affine=(self.loc.clone(), 1.0 / out_scale, out_scale))
        return self._cache["affine"]

    def embed(self, observation: torch.Tensor, *, sphere_map: str | None = None) -> torch.Tensor:
        """Points ``p(x)`` of S^d, ``(..., d + 1)``, in the embedding's dtype; ``sphere_map`` overrides the map.

        No input checks (a hot path): callers validate their inputs once. The stereographic map runs in few
        passes over the data (standardisation and the map's scale in one product), with the overflow guard of
        :func:`~torchrl_sileo.geometry.to_sphere`.
        """
        name = sphere_map or self.sphere_map_name
        if name != "stereographic":
            z = (observation.to(self.loc.dtype) - self.loc) / self.scale
            return SPHERE_MAPS[name].to_sphere(z, self.sphere_scale)
        loc, inverse, _ = self._affine()
        z = (observation.to(loc.dtype) - loc).mul_(inverse)
        m = z.abs().amax(-1, keepdim=True).mul_(1.0 / _SQUARE_SAFE).clamp_min_(1.0)
        z = z.div_(m)
        sq = torch.linalg.vecdot(z, z).unsqueeze(-1)
        inv = m.reciprocal()
        inv2 = inv * inv
        out = torch.empty(*z.shape[:-1], z.shape[-1] + 1, dtype=z.dtype, device=z.device)
        torch.div(z, m * sq + inv, out=out[..., :-1]).mul_(2.0)
        torch.div(sq - inv2, sq + inv2, out=out[..., -1:])
        return out

    def unembed(self, points: torch.Tensor) -> torch.Tensor:
        """The inverse of :meth:`embed`: points ``(..., d + 1)`` of S^d back to observations ``(..., d)`` (the
        cancellation-free denominator of :func:`~torchrl_sileo.geometry.from_sphere` and its clamp at the pole)."""
        if self.sphere_map_name != "stereographic":
            z = SPHERE_MAPS[self.sphere_map_name].from_sphere(points, self.sphere_scale)
            return z * self.scale + self.loc
        loc, _, out_scale = self._affine()
        head, last = points[..., :-1], points[..., -1:]
        north = torch.linalg.vecdot(head, head).unsqueeze(-1).div_((1 + last).clamp_min_(1.0))
        denom = torch.where(last > 0, north, 1 - last).clamp_min_(POLE_EPS)
        return torch.addcmul(loc, head / denom, out_scale)

    def draw(self, noise: torch.Tensor) -> torch.Tensor:
        """A typical observation from standard normal ``noise`` ``(..., d)``: ``loc + scale * noise``."""
        return torch.addcmul(self.loc.to(noise), self.scale.to(noise), noise)

    # ------------------------------------------------------------------ statistics
    def _rows(self, observations: torch.Tensor, name: str, minimum: int) -> torch.Tensor:
        check_finite_tensor(name, observations)
        if observations.ndim == 0 or observations.shape[-1] != self.observation_dim:
            raise ValueError(
                f"{name} must have shape (..., {self.observation_dim}), got {tuple(observations.shape)}."
            )
        x = observations.reshape(-1, self.observation_dim).to(self.loc)
        if x.shape[0] < minimum:
            raise ValueError(f"{name} must hold at least {minimum} observation(s), got {x.shape[0]}.")
        return x

    def _merge(self, x: torch.Tensor, count0, mean0, m2_0) -> tuple[torch.Tensor, ...]:
        """Chan et al.'s parallel update of a count, mean and sum of squared deviations; raises on overflow."""
        count = torch.as_tensor(float(x.shape[0]), dtype=x.dtype, device=x.device)
        mean = x.mean(0)
        m2 = ((x - mean) ** 2).sum(0)
        total = count0 + count
        delta = mean - mean0
        mean = mean0 + delta * count / total
        m2 = m2_0 + m2 + delta**2 * count0 * count / total
        if not bool(torch.isfinite(m2).all() & torch.isfinite(mean).all()):
            raise ValueError(
                f"observations are too large for {self.loc.dtype}: their variance overflows; rescale them or use "
                "dtype=torch.float64."
            )
        return total, mean, m2

    def _commit(self, total: torch.Tensor, mean: torch.Tensor, m2: torch.Tensor) -> None:
        self.stat_count.copy_(total)
        self.stat_mean.copy_(mean)
        self.stat_m2.copy_(m2)
        variance = m2 / (total - 1).clamp_min(1.0)
        self.loc.copy_(mean)
        self.scale.copy_(torch.where(total > 1, variance.sqrt(), 1.0).clamp_min(self.min_scale))

    def fit(self, observations: torch.Tensor) -> None:
        """Set the standardisation to the mean and standard deviation of ``observations`` ``(..., d)``.

        With ``normalization="running"`` the fitted values also seed the running statistics.

        Raises:
            ValueError: with ``normalization="none"``, fewer than 2 observations, non-finite values or values
                whose variance overflows the dtype; nothing changes then.
        """
        if self.normalization == "none":
            raise ValueError("fit needs normalization='running' or 'fixed', got 'none'.")
        x = self._rows(observations, "observations", 2)
        zero = torch.zeros_like(self.stat_mean)
        self._commit(*self._merge(x, torch.zeros_like(self.stat_count), zero, zero))

    def fit_if_unset(self, observations: torch.Tensor) -> bool:
        """:meth:`fit` to ``observations`` when the standardisation was never set (and there is one); returns
        whether it fitted."""
        if self.normalization == "none" or self.standardised:
            return False
        self.fit(observations)
        return True

    def update(self, observations: torch.Tensor) -> None:
        """Add ``observations`` to the running statistics (``normalization="running"`` only; otherwise a no-op)."""
        if self.normalization != "running":
            return
        x = self._rows(observations, "observations", 1)
        self._commit(*self._merge(x, self.stat_count, self.stat_mean, self.stat_m2))

    def same_as(self, other: SphereEmbedding) -> bool:
        """Whether ``other`` embeds every observation exactly as this one does."""
        return (
            self.sphere_map_name == other.sphere_map_name
            and self.sphere_scale == other.sphere_scale
            and self.normalization == other.normalization
            and torch.equal(self.loc, other.loc.to(self.loc))
            and torch.equal(self.scale, other.scale.to(self.scale))
        )


def _keep_scale_of_old_checkpoints(module: SphereEmbedding, state_dict: dict, prefix: str, *args) -> None:
    """A checkpoint written before the sphere scale was saved keeps the module's scale (a load pre-hook)."""
    state_dict.setdefault(prefix + "stored_sphere_scale", module.stored_sphere_scale.clone())


def _read_loaded_scale(module: SphereEmbedding, incompatible) -> None:
    """After a load, the hot paths' float follows the loaded buffer (a load post-hook)."""
    module.sphere_scale = float(module.stored_sphere_scale)
