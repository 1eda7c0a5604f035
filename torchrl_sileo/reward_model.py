"""A reward model fitted from transitions: ridge regression of the reward on features of the next observation."""

from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_sileo._keys import AcceptsKeys
from torchrl_sileo._validation import check_finite_tensor, check_integer, check_real

__all__ = ["QuadraticRewardModel"]


def quadratic_features(x: torch.Tensor) -> torch.Tensor:
    """``[x, x * x, 1]``: the features ``(..., 2 d + 1)`` the reward is linear in."""
    return torch.cat([x, x * x, torch.ones_like(x[..., :1])], -1)


class QuadraticRewardModel(AcceptsKeys, TensorDictModuleBase):
    """Predict a transition's reward from its next observation, linear in ``[x', x' * x', 1]``, fitted by ridge.

    :meth:`fit` solves ``min_w |F w - r|^2 + ridge * N * |w|^2`` over ``N`` transitions (``F`` the features of
    the next observations, ``r`` the rewards) in float64 and keeps ``w``; :meth:`forward` writes ``F w`` at the
    reward key, so the model is the ``reward_module`` of a :class:`~torchrl_sileo.DiscreteMPPIPlanner`, which
    calls it after the dynamics on each imagined step. A reward model of this kind drives the planner of the
    demo (``recipes/demo.py``), refitted as the planner collects episodes; the ridge term keeps the fit defined
    on few transitions. :meth:`r_squared` scores it on held-out transitions.

    Keys (:meth:`set_keys`): ``next_observation`` (``("next", "observation")``) and ``reward``
    (``("next", "reward")``, written ``(..., 1)``).

    Args:
        observation_dim: d, the size of the observation.

    Keyword Args:
        ridge: the ridge strength, per transition (``>= 0``). Defaults to 1e-2.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> x = torch.randn(200, 3, generator=torch.Generator().manual_seed(0))
        >>> data = TensorDict({("next", "observation"): x, ("next", "reward"): (1 - x[:, :1] ** 2)}, [200])
        >>> reward = QuadraticRewardModel(3, ridge=0.0).fit(data)
        >>> [round(w, 4) + 0.0 for w in reward.weight.squeeze(-1).tolist()]  # x, then x * x, then 1
        [0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 1.0]
        >>> reward(TensorDict({("next", "observation"): torch.tensor([[2.0, 0.0, 0.0]])}, [1]))["next", "reward"]
        tensor([[-3.]])
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Tensordict keys of the reward model (``set_keys``).

        Attributes:
            next_observation (NestedKey): the observation the reward is predicted from. Defaults to
                ``("next", "observation")``.
            reward (NestedKey): the reward, read by :meth:`fit` and written by :meth:`forward`. Defaults to
                ``("next", "reward")``.
        """

        next_observation: NestedKey = ("next", "observation")
        reward: NestedKey = ("next", "reward")

    weight: torch.Tensor

    def __init__(self, observation_dim: int, *, ridge: float = 1e-2) -> None:
        super().__init__()
        self.observation_dim = check_integer("observation_dim", observation_dim)
        self.ridge = check_real("ridge", ridge, minimum=0.0)
        self.register_buffer("weight", torch.zeros(2 * observation_dim + 1, 1, dtype=torch.float64))
        self._init_keys()

    def _keys_changed(self) -> None:
        self.in_keys = [self.tensor_keys.next_observation]
        self.out_keys = [self.tensor_keys.reward]

    def extra_repr(self) -> str:
        return f"observation_dim={self.observation_dim}, ridge={self.ridge}"

    def _read(self, tensordict: TensorDictBase, name: str) -> torch.Tensor:
        key = getattr(self.tensor_keys, name)
        value = tensordict.get(key, None)
        if value is None:
            raise ValueError(f"{key!r} is missing from the input tensordict (the {name} key).")
        return value

    def _observations(self, tensordict: TensorDictBase) -> torch.Tensor:
        x = self._read(tensordict, "next_observation")
        if not torch.is_floating_point(x) or x.ndim == 0 or x.shape[-1] != self.observation_dim:
            raise ValueError(
                f"{self.tensor_keys.next_observation!r} must be a floating tensor of shape (..., "
                f"{self.observation_dim}), got {x.dtype} of shape {tuple(x.shape)}."
            )
        return x

    def fit(self, tensordict: TensorDictBase) -> QuadraticRewardModel:
        """Fit the weights to the transitions of ``tensordict`` (any batch shape); returns the model.

        Raises:
            ValueError: on a missing key, a wrong shape, no transitions or non-finite values; nothing changes then.
        """
        x = self._observations(tensordict)
        r = self._read(tensordict, "reward")
        if r.numel() != x.shape[:-1].numel():
            raise ValueError(
                f"{self.tensor_keys.reward!r} must hold one reward per transition {tuple(x.shape[:-1])}, got "
                f"shape {tuple(r.shape)}."
            )
        if r.numel() == 0:
            raise ValueError("fit needs at least one transition, got none.")
        check_finite_tensor(repr(self.tensor_keys.next_observation), x)
        check_finite_tensor(repr(self.tensor_keys.reward), r)
        f = quadratic_features(x.reshape(-1, self.observation_dim).double())
        r = r.double().reshape(-1, 1)
        eye = torch.eye(f.shape[-1], dtype=f.dtype, device=f.device)
        self.weight.copy_(torch.linalg.solve(f.mT @ f + self.ridge * f.shape[0] * eye, f.mT @ r))
        return self

    def predict(self, next_observation: torch.Tensor) -> torch.Tensor:
        """The predicted reward ``(..., 1)`` of observations ``(..., d)``, in their dtype; no input checks."""
        weight = self.weight.to(next_observation.device)
        return (quadratic_features(next_observation.double()) @ weight).to(next_observation.dtype)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the predicted reward of the next observation at the reward key."""
        return tensordict.set(self.tensor_keys.reward, self.predict(self._observations(tensordict)))

    def r_squared(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``1 - mean squared error / variance`` of the rewards of ``tensordict`` (1: perfect, 0: the mean)."""
        r = self._read(tensordict, "reward").double().reshape(-1)
        error = self.predict(self._observations(tensordict).double()).reshape(-1) - r
        return 1 - error.pow(2).mean() / r.var()
