"""Where skills occur in a buffer of trajectories (Algorithm 1's GET OCCURRENCES), as small pure functions.

A buffer's transitions are labelled with their nearest primitive; a skill *occurs* at a transition where its
primitive sequence starts within one trajectory, less the positions its composites claim (a composite
``c = a then b`` claims the occurrences of ``a`` that ``b`` follows; older composites claim first).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_sileo.skills.library import SkillLibrary

__all__ = [
    "APART",
    "Occurrences",
    "continues",
    "label",
    "matches",
    "occurrences",
    "overuse_threshold",
    "windows",
]

_MATCH_CHUNK = 4096
#: The label of a transition set apart (nearest to a candidate medoid), which no skill sequence matches.
APART = -3


def continues(td: TensorDictBase, done_key: NestedKey = "done") -> tuple[TensorDictBase, torch.Tensor]:
    """Flatten ``(..., T)`` transitions to ``(N,)`` and say which transition continues the one before it.

    A transition continues its predecessor unless it starts a row of the batch, follows a ``("next",
    done_key)`` flag, or belongs to another ``("collector", "traj_ids")`` trajectory.
    """
    time = td.batch_size[-1]
    flat = td.reshape(-1)
    n = flat.shape[0]
    follows = torch.ones(n, dtype=torch.bool, device=flat.device)
    follows[torch.arange(0, n, time, device=flat.device)] = False
    done = flat.get(("next", done_key), None)
    if done is not None:
        follows[1:] &= ~done.reshape(n, -1).any(-1)[:-1]
    traj = flat.get(("collector", "traj_ids"), None)
    if traj is not None:
        traj = traj.reshape(n)
        follows[1:] &= traj[1:] == traj[:-1]
    return flat, follows


def label(
    library: SkillLibrary, actions: torch.Tensor, candidates: torch.Tensor | None = None
) -> torch.Tensor:
    """The nearest live primitive of each action ``(N, A)``: active, or retired but executed by an active composite.

    With ``candidates`` (medoids not added yet), actions nearest to a candidate get :data:`APART`.
    """
    ids = library.live_primitives()
    reference = library.primitive_action[ids]
    if candidates is not None:
        reference = torch.cat([reference, candidates])
    apart = torch.full((actions.shape[0],), APART, dtype=torch.long, device=actions.device)
    if reference.shape[0] == 0 or ids.numel() == 0:
        return apart
    nearest = torch.cdist(actions, reference).argmin(1)
    return torch.where(nearest < ids.numel(), ids[nearest.clamp(max=ids.numel() - 1)], apart)


def windows(labels: torch.Tensor, follows: torch.Tensor, length: int) -> torch.Tensor:
    """``(N, length)`` primitive ids of the windows starting at each transition, ``-2`` where invalid."""
    n = labels.shape[0]
    idx = torch.arange(n, device=labels.device).unsqueeze(1) + torch.arange(length, device=labels.device)
    inside = idx < n
    idx = idx.clamp(max=n - 1)
    win = labels[idx]
    # A window is valid when each of its later transitions continues the previous one.
    ok = inside.clone()
    ok[:, 1:] &= follows[idx[:, 1:]]
    ok = ok.cumprod(1).bool()
    return torch.where(ok, win, torch.full_like(win, -2))


def matches(wins: dict[int, torch.Tensor], sequences: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """``(S, N)`` bool: skill ``s`` (primitive sequence, ``-1`` padded) starts at transition ``t``."""
    n = next(iter(wins.values())).shape[0]
    out = torch.zeros(sequences.shape[0], n, dtype=torch.bool, device=sequences.device)
    for length in lengths.unique().tolist():
        rows = (lengths == length).nonzero().squeeze(-1)
        seqs = sequences[rows, :length]
        win = wins[length]
        for start in range(0, n, _MATCH_CHUNK):
            chunk = win[start : start + _MATCH_CHUNK]
            out[rows, start : start + _MATCH_CHUNK] = (chunk.unsqueeze(0) == seqs.unsqueeze(1)).all(-1)
    return out


class Occurrences:
    """Where each skill occurs: ``windows[L]`` ``(N, L)``, ``positions`` ``(max_skills, N)`` bool and the
    ``counts`` ``(max_skills,)`` (float64)."""

    def __init__(self, wins: dict[int, torch.Tensor], positions: torch.Tensor) -> None:
        self.windows = wins
        self.positions = positions
        self.counts = positions.sum(1).double()


def occurrences(library: SkillLibrary, labels: torch.Tensor, follows: torch.Tensor) -> Occurrences:
    """Where each active skill occurs in the labelled trajectories (see the module docstring)."""
    n = labels.shape[0]
    wins = {length: windows(labels, follows, length) for length in range(1, library.max_length + 1)}
    # Retired skills still referenced by active composites are counted too: they are those composites' parents.
    active = library.active_ids()
    live = (library.active | library.referenced()).nonzero().squeeze(-1)
    positions = torch.zeros(library.max_skills, n, dtype=torch.bool, device=labels.device)
    positions[live] = matches(wins, library.sequence[live], library.length[live])
    composites = active[library.parent[active] >= 0]
    for c in composites[library.created_step[composites].argsort(stable=True)].tolist():
        parent = int(library.parent[c])
        positions[c] &= positions[parent]
        positions[parent] &= ~positions[c]
    return Occurrences(wins, positions)


def overuse_threshold(occ: torch.Tensor, rule: str, deviation: float) -> float:
    """The overuse threshold of Algorithm 1: ``mean + deviation * std`` (``"mean_std"``, the paper's) or
    ``median + deviation * MAD`` (``"median_mad"``) of the occurrence counts ``occ``."""
    occ = occ.double()
    if rule == "mean_std":
        return float(occ.mean() + deviation * occ.std(unbiased=False))
    median = occ.median()
    return float(median + deviation * (occ - median).abs().median())
