"""TD-MPC2's dynamics as a rotation of its latent by the action: ``z' = unembed(R(a) embed(z))``, ``R(a)`` in SO(L).

The paper's section 5 proposes to learn "a continuous morphism defined over a continuous space of actions and
with values in SO(d)". :class:`ActionRotationDynamics` is that morphism for TD-MPC2's latent: a drop-in for the
world model's dynamics MLP (same call, same keys), trained by TD-MPC2's consistency loss and planned by its MPPI
search unchanged. SimNorm's latent lives on a product of simplices, so the rotation acts on the sphere of
:class:`~torchrl_sileo.latent.simplex.SimplexSphere` (``embed(z) = sqrt(z / G)``, ``unembed`` squares each
group back onto its simplex).

The rotation turns ``L / 2`` fixed planes of a learned orthonormal basis ``Q`` by angles linear in the action::

    R(a) = Q^T B(theta(a)) Q,    theta(a) = W a + b,    B = diag of the 2x2 rotations by theta_1 .. theta_{L/2}

so ``R(a) z`` costs two products with ``Q`` and one elementwise turn, and sequences compose exactly:
``R(a_T) ... R(a_1) = Q^T B(theta(a_1) + ... + theta(a_T)) Q`` (:meth:`~ActionRotationDynamics.sequence_rotation`),
and ``R(a) R(a') = R(a + a') R(0)``: the actions act as a representation of their additive group, up to the
rotation ``R(0)`` of the bias. ``Q`` is the Cayley transform ``(I - A)^-1 (I + A)`` of a skew-symmetric
``A = P - P^T``; without gradients (the planner's search) it is computed once per value of ``P``.

Why this parameterisation (``benchmarks/action_rotations.md``, from ``benchmarks/bench_action_rotations.py``):
at the planner's shape (batch 512, 6 iterations x horizon 3, forward only, one thread) the fixed planes cost
0.19x TD-MPC2's dynamics MLP at the 1M size (latent 128) and 0.30x at 5M (latent 512); recomputing ``Q`` at every
call would make that 0.30x and 1.12x, hence the cache. A matrix exponential per sample costs 84x and 1114x the
MLP, a Cayley solve per sample 14x and 130x, the Taylor exp-times-vector 1.45x and 7.4x, a product of 8
Householder reflections 0.26x and 0.22x. Fitted for 300 Adam steps to the same synthetic transitions (held-out
MSE over no change's, 3 seeds), the fixed planes beat the MLP on a random rotation field (0.25 against 0.27 at
latent 32, 0.25 against 0.71 at 128) and match the best on a residual MLP field (0.53 against 0.52 at 32, the
best at 128), and beat the Householder product on both. They lose to the generator families (exp, Cayley,
Taylor: 0.04-0.06) on the rotation field, which does not commute while every ``R(a)`` here does: that is the
price of the exact sequence products, which only this family has in closed form, and of a cost below the MLP's.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import WorldModel

from torchrl_sileo._validation import check_real
from torchrl_sileo.agents.sphere_dynamics import SphereDynamics

__all__ = ["ActionRotationDynamics", "with_rotation_dynamics"]


class ActionRotationDynamics(SphereDynamics):
    """TD-MPC2's dynamics ``(latent, action) -> next latent`` as the rotation ``R(a) = Q^T B(W a + b) Q`` in SO(L).

    The next latent is ``unembed(R(a) embed(z))`` with :class:`~torchrl_sileo.latent.simplex.SimplexSphere`'s
    maps, so SimNorm latents go to SimNorm latents. It is called as the MLP it replaces: on the concatenation
    ``(..., L + A)`` of latent and action (as :class:`~torchrl_sileo.agents.BatchedTdMpc2Planner` calls it) or
    on the two tensors (as a :class:`~tensordict.nn.TensorDictModule` with ``in_keys=["latent", "action"]``
    calls it). Reference: the paper's section 5 (a continuous morphism from actions to SO(d)).

    Args:
        latent_dim: L, the latent size: even (``L / 2`` planes) and a multiple of ``simnorm_dim``.
        action_dim: A, the action size.

    Keyword Args:
        simnorm_dim: the size of SimNorm's groups. Defaults to 8.
        angle_init: the standard deviation of the initial angle weights ``W`` times ``sqrt(A)``: an action of
            unit entries turns each plane by about this many radians at the start. Defaults to 0.1.
        device: where the parameters live.

    Examples:
        >>> import torch
        >>> from torchrl_sileo.agents import ActionRotationDynamics
        >>> dynamics = ActionRotationDynamics(16, 2)
        >>> z, a = torch.randn(4, 2, 8).softmax(-1).reshape(4, 16), torch.rand(4, 2) * 2 - 1
        >>> nxt = dynamics(torch.cat((z, a), -1))  # the MLP's call
        >>> nxt.shape, bool(torch.allclose(nxt.reshape(4, 2, 8).sum(-1), torch.ones(4, 2)))
        (torch.Size([4, 16]), True)
        >>> steps = torch.rand(3, 2) * 2 - 1  # a sequence of three actions: its rotation is one product
        >>> chained = torch.linalg.multi_dot([dynamics.rotation(s) for s in steps.flip(0)])
        >>> bool(torch.allclose(dynamics.sequence_rotation(steps), chained, atol=1e-5))
        True
    """

    def __init__(
        self,
        latent_dim: int,
        action_dim: int,
        *,
        simnorm_dim: int = 8,
        angle_init: float = 0.1,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__(latent_dim, action_dim, simnorm_dim)
        if latent_dim % 2:
            raise ValueError(
                f"latent_dim must be even (the rotation turns latent_dim / 2 planes), got {latent_dim}."
            )
        check_real("angle_init", angle_init, minimum=0.0)
        #: ``P``: the basis is the Cayley transform of the skew-symmetric ``P - P^T`` (0: the identity)
        self.skew = nn.Parameter(torch.zeros(latent_dim, latent_dim, device=device))
        #: ``W`` ``(L / 2, A)`` and ``b`` ``(L / 2,)``: the angles ``theta(a) = W a + b`` of the planes
        self.angle_weight = nn.Parameter(
            torch.randn(latent_dim // 2, action_dim, device=device) * (angle_init / action_dim**0.5)
        )
        self.angle_bias = nn.Parameter(torch.zeros(latent_dim // 2, device=device))
        self._basis_cache: tuple[tuple[int, int], torch.Tensor] | None = None

    def extra_repr(self) -> str:
        return f"latent_dim={self.latent_dim}, action_dim={self.action_dim}, simnorm_dim={self.sphere.simnorm_dim}"

    def basis(self) -> torch.Tensor:
        """``Q`` ``(L, L)``, orthogonal: the Cayley transform ``(I - A)^-1 (I + A)`` of ``A = P - P^T``.

        Without gradients it is computed once per value of ``P`` (keyed on the parameter's version counter,
        which every in-place update such as an optimiser step or ``load_state_dict`` advances)."""
        if torch.is_grad_enabled():
            return self._cayley()
        key = (self.skew._version, self.skew.data_ptr())
        if self._basis_cache is None or self._basis_cache[0] != key:
            self._basis_cache = (key, self._cayley())
        return self._basis_cache[1]

    def _cayley(self) -> torch.Tensor:
        skew = self.skew - self.skew.mT
        eye = torch.eye(self.latent_dim, dtype=skew.dtype, device=skew.device)
        return torch.linalg.solve(eye - skew, eye + skew)

    def angles(self, action: torch.Tensor) -> torch.Tensor:
        """The planes' angles ``theta(a) = W a + b``, ``(..., L / 2)``."""
        return nn.functional.linear(action, self.angle_weight, self.angle_bias)

    def rotation(self, action: torch.Tensor) -> torch.Tensor:
        """The rotations ``R(a) = Q^T B(theta(a)) Q`` of actions ``(..., A)``: ``(..., L, L)``."""
        return self._from_angles(self.angles(action))

    def sequence_rotation(self, actions: torch.Tensor) -> torch.Tensor:
        """The rotation of the action sequences ``(..., T, A)``, first step first: ``R(a_T) ... R(a_1)``, which
        is ``Q^T B(theta(a_1) + ... + theta(a_T)) Q`` (``(..., L, L)``)."""
        return self._from_angles(self.angles(actions).sum(-2))

    def _from_angles(self, theta: torch.Tensor) -> torch.Tensor:
        cos, sin = theta.cos(), theta.sin()
        even = torch.arange(0, self.latent_dim, 2, device=theta.device)
        b = theta.new_zeros(*theta.shape[:-1], self.latent_dim, self.latent_dim)
        b[..., even, even], b[..., even, even + 1] = cos, -sin  # the 2x2 blocks [[cos, -sin], [sin, cos]]
        b[..., even + 1, even], b[..., even + 1, even + 1] = sin, cos
        q = self.basis()
        return q.mT @ b @ q

    def rotate(self, points: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``R(a) u`` for points ``u`` ``(..., L)`` of the sphere and actions ``(..., A)``, without forming
        ``R(a)``: ``Q^T (B(theta(a)) (Q u))``."""
        q = self.basis()
        theta = self.angles(action)
        x, y = (points @ q.mT).unflatten(-1, (-1, 2)).unbind(-1)
        cos, sin = theta.cos(), theta.sin()
        turned = torch.stack((cos * x - sin * y, sin * x + cos * y), -1).flatten(-2)
        return turned @ q

    def move(self, points: torch.Tensor, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``R(a) u`` (:meth:`rotate`): the latent itself plays no part."""
        return self.rotate(points, action)


def with_rotation_dynamics(world_model: WorldModel, dynamics: SphereDynamics) -> WorldModel:
    """``world_model`` with ``dynamics`` in place of its dynamics module, on the same keys (its encoder and reward
    head are shared, not copied).

    Examples:
        >>> from torchrl_sileo.agents import ActionRotationDynamics, make_tdmpc2_modules
        >>> wm, _, _ = make_tdmpc2_modules(observation_dim=5, action_dim=2, latent_dim=16, enc_dim=16, mlp_dim=16,
        ...     num_q=2)
        >>> rotated = with_rotation_dynamics(wm, ActionRotationDynamics(16, 2))
        >>> rotated.dynamics.in_keys, rotated.dynamics.out_keys, rotated.encoder is wm.encoder
        (['latent', 'action'], [('next', 'latent')], True)
    """
    if not isinstance(dynamics, SphereDynamics):
        raise TypeError(
            "dynamics must be a SphereDynamics (an ActionRotationDynamics or a StateRotationDynamics), got "
            f"{type(dynamics).__name__}."
        )
    old = world_model.dynamics
    module = TensorDictModule(dynamics, in_keys=list(old.in_keys), out_keys=list(old.out_keys))
    return WorldModel(
        world_model.encoder,
        module,
        world_model.reward_head,
        done_head=world_model.done_head,
        decoder=world_model.decoder,
    )
