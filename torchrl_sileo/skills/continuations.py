"""The composite phase of Algorithm 1: split overused skills into their most rewarding continuations.

While a not yet split skill ``a`` occurs more than the overuse threshold, each continuation ``b`` (a skill
whose first primitive follows ``a`` somewhere) gives a candidate ``c = a then b``; candidates are ranked by
their estimated return ``sum_i gamma^i r_i + gamma^L V(s_L)`` over the buffer (with a value function) or by
frequency, and each that claims at least ``min_continuation_fraction`` of ``a``'s occurrences becomes a skill,
its occurrences subtracted from ``a``'s. Every skill is split at most once per call and the library has at most
``max_skills`` slots, so the loop ends.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from torchrl_sileo.skills.library import SkillLibrary
from torchrl_sileo.skills.occurrences import Occurrences, overuse_threshold

if TYPE_CHECKING:
    from torchrl_sileo.skills.pruning import PruningConfig

__all__ = ["Returns", "buffer_returns", "split_overused"]


class Returns(NamedTuple):
    """Per transition of the buffer: its reward ``(N,)`` and the value of its next observation ``(N,)``."""

    reward: torch.Tensor
    value: torch.Tensor


def buffer_returns(
    td: TensorDictBase,
    value: Callable[[TensorDictBase], TensorDictBase],
    observation_key: NestedKey,
    reward_key: NestedKey,
    value_key: NestedKey,
) -> Returns:
    """The rewards and next-observation values of the flat transitions ``td`` ``(N,)`` (float64)."""
    n = td.shape[0]
    reward = td.get(("next", reward_key), None)
    reward = torch.zeros(n) if reward is None else reward.reshape(n, -1).sum(-1)
    nxt = TensorDict({observation_key: td.get(("next", observation_key))}, batch_size=[n])
    with torch.no_grad():
        v = value(nxt).get(value_key).reshape(n, -1)[:, 0]
    return Returns(reward.double(), v.double())


def _estimated_return(starts: torch.Tensor, length: int, returns: Returns, discount: float) -> torch.Tensor:
    """Mean over the start indices ``starts`` of ``sum_i gamma^i r_{t+i} + gamma^L V(s_{t+L})``."""
    if starts.numel() == 0:
        return torch.tensor(float("-inf"), dtype=torch.float64)
    idx = starts.unsqueeze(1) + torch.arange(length, device=starts.device)
    disc = discount ** torch.arange(length, dtype=torch.float64, device=starts.device)
    return ((returns.reward[idx] * disc).sum(1) + discount**length * returns.value[idx[:, -1]]).mean()


def _candidates(
    library: SkillLibrary, a: int, active: torch.Tensor, wins: dict[int, torch.Tensor], pos: torch.Tensor
) -> tuple[list[int], torch.Tensor, torch.Tensor] | None:
    """Candidate composites ``a then b``: the ``b`` whose first primitive follows ``a`` somewhere, whose
    composite fits in ``max_length`` and does not exist yet. Returns the ``b`` ids, sequences and lengths."""
    la = int(library.length[a])
    if la >= library.max_length:
        return None
    followers = wins[la + 1][pos, -1]
    followers = followers[followers >= 0].unique()
    lengths = library.length[active]
    ok = (lengths + la <= library.max_length) & torch.isin(library.sequence[active, 0], followers)
    conts = active[ok]
    if conts.numel() == 0:
        return None
    existing = {
        tuple(row[:n]) for row, n in zip(library.sequence[active].tolist(), lengths.tolist(), strict=True)
    }
    seq_a = library.sequence[a, :la].tolist()
    rows, bs = [], []
    for b, seq_b, lb in zip(
        conts.tolist(), library.sequence[conts].tolist(), library.length[conts].tolist(), strict=True
    ):
        seq = seq_a + seq_b[:lb]
        if tuple(seq) not in existing:
            rows.append(seq + [-1] * (library.max_length - len(seq)))
            bs.append(b)
    if not bs:
        return None
    padded = torch.tensor(rows, dtype=torch.long, device=active.device)
    return bs, padded, (padded >= 0).sum(1)


def split_overused(
    library: SkillLibrary, occ: Occurrences, returns: Returns | None, config: PruningConfig, step: int
) -> tuple[list[int], float]:
    """Add composites to ``library`` for its overused skills (module docstring); returns them and the last
    threshold. ``occ`` is updated in place: the new composites' positions and counts, their parents' reduced."""
    composites: list[int] = []
    split: set[int] = set()
    counts, positions, wins = occ.counts, occ.positions, occ.windows
    discount = 0.99 if config.discount is None else config.discount
    while True:
        active = library.active_ids()
        threshold = overuse_threshold(counts[active], config.threshold, config.deviation)
        over = (counts[active] > threshold) & ~torch.isin(
            active, torch.tensor(sorted(split), dtype=torch.long)
        )
        if not bool(over.any()):
            return composites, threshold
        a = int(active[over][counts[active][over].argmax()])
        split.add(a)
        pos = positions[a].nonzero().squeeze(-1)  # a's unclaimed occurrences
        found = _candidates(library, a, active, wins, pos) if pos.numel() else None
        if found is None:
            continue
        bs, padded, lengths = found
        # hits[r, i]: candidate r occurs at a's occurrence pos[i].
        hits = torch.zeros(len(bs), pos.numel(), dtype=torch.bool, device=pos.device)
        for length in lengths.unique().tolist():
            rows = (lengths == length).nonzero().squeeze(-1)
            hits[rows] = (wins[length][pos].unsqueeze(0) == padded[rows, :length].unsqueeze(1)).all(-1)
        if returns is not None:
            score = torch.stack(
                [_estimated_return(pos[hits[r]], int(lengths[r]), returns, discount) for r in range(len(bs))]
            )
        else:
            score = hits.sum(1).double()
        minimum = max(config.min_continuation_fraction * float(counts[a]), 1.0)
        free = torch.ones_like(pos, dtype=torch.bool)
        made = 0
        for row in score.argsort(descending=True, stable=True).tolist():
            # Claims are exclusive: better ranked composites take their positions from a first.
            claim = hits[row] & free
            count = float(claim.sum())
            if count < minimum:
                continue
            if config.max_continuations is not None and made >= config.max_continuations:
                break
            if not library.has_free_slot():
                warnings.warn(
                    f"max_skills={library.max_skills} reached: composite search stopped.", stacklevel=4
                )
                return composites, threshold
            c = library.add_composite(a, bs[row], step)
            composites.append(c)
            made += 1
            free &= ~claim
            positions[c, pos[claim]] = True
            positions[a, pos[claim]] = False
            counts[c] = count
            counts[a] -= count
