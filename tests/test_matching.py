import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_sileo.geometry import match_skills, pairwise_geodesic_distance, random_rotation, task_distance


def _blocking_pairs(dist: np.ndarray, pairs: np.ndarray) -> list[tuple[int, int]]:
    """Pairs (i, j), unmatched to each other, where both prefer each other to their partners (or j is free)."""
    m, k = dist.shape
    partner_a = dict(pairs.tolist())
    partner_b = {j: i for i, j in pairs.tolist()}
    blocking = []
    for i in range(m):
        for j in range(k):
            if partner_a.get(i) == j:
                continue
            a_prefers = i not in partner_a or dist[i, j] < dist[i, partner_a[i]]
            b_prefers = j not in partner_b or dist[i, j] < dist[partner_b[j], j]
            if a_prefers and b_prefers:
                blocking.append((i, j))
    return blocking


@settings(max_examples=20, deadline=None)
@given(st.integers(1, 7), st.integers(1, 7), st.integers(0, 10_000))
def test_gale_shapley_is_stable_and_optimal_is_no_worse(m, k, seed):
    g = torch.Generator().manual_seed(seed)
    a = random_rotation(4, (m,), generator=g, dtype=torch.float64)
    b = random_rotation(4, (k,), generator=g, dtype=torch.float64)
    dist = pairwise_geodesic_distance(a, b).numpy()
    stable = match_skills(a, b)
    pairs = stable.pairs.numpy()
    assert len(pairs) == min(m, k)
    smaller_side = pairs[:, 0] if m <= k else pairs[:, 1]
    assert len(set(smaller_side.tolist())) == min(m, k)  # the smaller set is matched fully
    assert len(set(pairs[:, 0].tolist())) == len(pairs) and len(set(pairs[:, 1].tolist())) == len(pairs)
    assert _blocking_pairs(dist, pairs) == []
    np.testing.assert_allclose(stable.distances.numpy(), dist[pairs[:, 0], pairs[:, 1]])
    optimal = match_skills(a, b, method="optimal")
    assert optimal.distances.sum() <= stable.distances.sum() + 1e-9
    # brute force for the optimum on small sets
    if max(m, k) <= 5:
        import itertools

        small, large = (m, k) if m <= k else (k, m)
        cost = dist if m <= k else dist.T
        best = min(
            sum(cost[i, p[i]] for i in range(small)) for p in itertools.permutations(range(large), small)
        )
        assert float(optimal.distances.sum()) == pytest.approx(best)


def test_planted_permutation_and_noise_recovered():
    g = torch.Generator().manual_seed(0)
    a = random_rotation(6, (9,), generator=g, dtype=torch.float64)
    perm = torch.randperm(9, generator=g)
    noise = random_rotation(6, (9,), generator=g, dtype=torch.float64)
    # b[j] = a[perm[j]] nudged by a small rotation
    k = torch.randn(9, 6, 6, generator=g, dtype=torch.float64) * 0.01
    b = a[perm] @ torch.linalg.matrix_exp(k - k.mT)
    for method in ["gale_shapley", "optimal"]:
        pairs = match_skills(a, b, method).pairs
        inverse = torch.argsort(perm)
        assert pairs[:, 1].tolist() == inverse.tolist()
    mean, std = task_distance(a, b)
    assert 0 < float(mean) < 0.2 and float(std) >= 0
    assert float(task_distance(a, noise)[0]) > float(mean)


def test_bad_input():
    a = random_rotation(3, (2,))
    with pytest.raises(ValueError, match="Unknown matching method 'greedy'"):
        match_skills(a, a, method="greedy")
    with pytest.raises(ValueError, match="non-empty"):
        match_skills(a, a[:0])
