"""TD-MPC2's loss, evaluating only the Q-functions that its value rules use."""

from __future__ import annotations

from typing import Literal

import torch
from torchrl.modules.models.tdmpc2 import symlog_two_hot_decode
from torchrl.objectives import TdMpc2Loss


class SampledPairTdMpc2Loss(TdMpc2Loss):
    """:class:`~torchrl.objectives.TdMpc2Loss` whose TD targets and policy objective run two Q-functions, not all.

    TD-MPC2 reduces its ensemble by drawing two Q-functions at random and taking their minimum (TD target) or
    mean (policy objective). torchrl's ensemble runs every Q-function, forward and backward, and then keeps the
    two drawn ones; this subclass draws the pair first and runs only those two. The value loss still trains all
    Q-functions. Same objective and gradients for the same pair (the test replaces the draw to check it); with
    5 Q-functions (the 5M and larger models) it removes about a quarter of an update's work.

    Examples:
        >>> from torchrl_sileo.agents.tdmpc2 import make_tdmpc2_modules
        >>> loss = SampledPairTdMpc2Loss(*make_tdmpc2_modules(observation_dim=5, action_dim=2, latent_dim=16,
        ...     enc_dim=16, mlp_dim=16, num_q=5))
        >>> loss.q_ensemble.num_q
        5
    """

    def _q_value(
        self,
        latent: torch.Tensor,
        action: torch.Tensor,
        *,
        reduction: Literal["min", "avg"],
        source: Literal["online", "detached", "target"],
    ) -> torch.Tensor:
        q = self.q_ensemble
        if q.num_q == 2:
            return super()._q_value(latent, action, reduction=reduction, source=source)
        params, module = q._source(source)
        pair = torch.randperm(q.num_q, device=latent.device)[:2]
        logits = torch.vmap(q._call, in_dims=(0, None, None), randomness="different")(
            params[pair], module, torch.cat((latent, action), dim=-1)
        )
        values = symlog_two_hot_decode(logits, q.vmin, q.vmax, q.num_bins)
        return values.min(dim=0).values if reduction == "min" else values.sum(dim=0) / 2
