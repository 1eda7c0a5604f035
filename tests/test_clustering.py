"""Tests of the torch K-medoids against planted clusters, brute force and the ``kmedoids`` (FasterPAM) reference."""

from __future__ import annotations

import pytest
import torch

from torchrl_sileo.skills.clustering import kmedoids


def _planted(n_per: int, centres: torch.Tensor, noise: float, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    labels = torch.arange(centres.shape[0]).repeat_interleave(n_per)
    x = centres[labels] + noise * torch.randn(labels.shape[0], centres.shape[1], generator=g)
    return x, labels


def _mixture(n: int, d: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    centres = torch.rand(24, d, generator=g) * 2 - 1
    idx = torch.randint(24, (n,), generator=g)
    return (centres[idx] + 0.3 * torch.randn(n, d, generator=g)).clamp(-1, 1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_planted_centres_recovered(seed):
    g = torch.Generator().manual_seed(100 + seed)
    centres = torch.randn(6, 5, generator=g) * 4
    x, planted = _planted(80, centres, 0.1, seed)
    res = kmedoids(x, 6, generator=torch.Generator().manual_seed(seed))
    # Every planted centre has a medoid next to it, and the clusters are exactly the planted groups.
    assert torch.cdist(centres, res.medoids).min(1).values.max() < 0.3
    mapping = torch.cdist(centres, res.medoids).argmin(1)
    assert torch.equal(res.labels, mapping[planted])
    assert torch.equal(res.medoids, x[res.medoid_indices])


def test_result_is_consistent():
    x = _mixture(500, 7, 0)
    res = kmedoids(x, 5, generator=torch.Generator().manual_seed(0))
    d = torch.cdist(x, res.medoids, compute_mode="donot_use_mm_for_euclid_dist")
    assert torch.equal(res.labels, d.argmin(1))
    torch.testing.assert_close(res.loss, d.min(1).values.double().sum(), rtol=1e-5, atol=1e-4)
    assert res.medoid_indices.unique().numel() == 5


def test_one_medoid_is_the_brute_force_optimum():
    x = _mixture(300, 4, 1)
    d = torch.cdist(x.double(), x.double())
    best = d.sum(1).argmin()
    res = kmedoids(x, 1, generator=torch.Generator().manual_seed(3))
    assert int(res.medoid_indices[0]) == int(best)
    torch.testing.assert_close(res.loss, d.sum(1).min(), rtol=1e-5, atol=1e-3)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_loss_within_two_percent_of_fasterpam(seed):
    kmedoids_ref = pytest.importorskip("kmedoids")  # GPL-3 reference, a dev-only dependency
    x = _mixture(1000, 38, seed)
    diss = torch.cdist(x.double(), x.double()).numpy()
    ref = kmedoids_ref.fasterpam(diss, 16, random_state=seed)
    res = kmedoids(x, 16, generator=torch.Generator().manual_seed(seed))
    assert float(res.loss) <= 1.02 * float(ref.loss)


def test_sampled_mode_close_to_full():
    x = _mixture(2000, 38, 5)
    full = kmedoids(x, 16, generator=torch.Generator().manual_seed(0))
    sampled = kmedoids(x, 16, sample_size=500, num_samples=4, generator=torch.Generator().manual_seed(0))
    assert sampled.labels.shape == (2000,)
    assert float(sampled.loss) <= 1.03 * float(full.loss)
    d = torch.cdist(x, sampled.medoids)
    assert torch.equal(sampled.labels, d.argmin(1))


def test_auto_sampling_never_builds_full_matrix(monkeypatch):
    from torchrl_sileo.skills import clustering

    seen = []
    original = clustering._self_distances

    def spy(x):
        seen.append(x.shape[0])
        return original(x)

    monkeypatch.setattr(clustering, "_self_distances", spy)
    x = _mixture(2000, 3, 0)
    res = kmedoids(x, 4, max_full=500, num_samples=2, generator=torch.Generator().manual_seed(0))
    assert seen == [250, 250]
    assert res.labels.shape == (2000,)


def test_generator_makes_it_deterministic():
    x = _mixture(400, 6, 2)
    a = kmedoids(x, 5, generator=torch.Generator().manual_seed(7))
    b = kmedoids(x, 5, generator=torch.Generator().manual_seed(7))
    assert torch.equal(a.medoid_indices, b.medoid_indices)


def test_k_equals_n_and_duplicates():
    x = torch.tensor([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]])
    res = kmedoids(x, 3)
    assert float(res.loss) == 0.0
    res2 = kmedoids(torch.zeros(10, 2), 2)
    assert float(res2.loss) == 0.0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_runs_on_cuda():
    x = _mixture(2000, 38, 0)
    cpu = kmedoids(x, 8, generator=torch.Generator().manual_seed(0))
    gpu = kmedoids(x.cuda(), 8, generator=torch.Generator().manual_seed(0))
    assert gpu.labels.device.type == "cuda" and gpu.medoids.device.type == "cuda"
    assert float(gpu.loss) <= 1.02 * float(cpu.loss)


@pytest.mark.parametrize(
    "x, k, match",
    [
        (torch.zeros(5), 2, "2-D"),
        (torch.zeros(5, 2, 1), 2, "2-D"),
        (torch.zeros(5, 2, dtype=torch.long), 2, "floating"),
        (torch.zeros(0, 2), 1, "at least one"),
        (torch.zeros(5, 2), 6, "k must be"),
        (torch.zeros(5, 2), 0, "k must be"),
        (torch.tensor([[0.0, float("nan")], [1.0, 1.0]]), 1, "finite"),
        (torch.tensor([[0.0, float("inf")], [1.0, 1.0]]), 1, "finite"),
    ],
)
def test_bad_input(x, k, match):
    with pytest.raises(ValueError, match=match):
        kmedoids(x, k)


def test_bad_options():
    x = torch.zeros(10, 2)
    with pytest.raises(ValueError, match="sample_size"):
        kmedoids(x, 4, sample_size=3)
    with pytest.raises(ValueError, match="max_iter"):
        kmedoids(x, 4, max_iter=0)
    with pytest.raises(ValueError, match="num_samples"):
        kmedoids(x, 4, num_samples=0)


def test_swap_deltas_match_brute_force():
    from torchrl_sileo.skills.clustering import _nearest_two, _swap_deltas

    x = _mixture(60, 3, 4)
    dist = torch.cdist(x.double(), x.double())
    for k in (1, 2, 5):
        medoids = torch.arange(k) * 7
        dn, ds, near = _nearest_two(dist[:, medoids])
        onehot = (near.unsqueeze(1) == torch.arange(k)).double()
        removal = (ds - dn) @ onehot
        delta = _swap_deltas(dist, dn, ds, onehot, removal)  # every point as a candidate
        loss = dist[:, medoids].min(1).values.sum()
        brute = torch.empty(60, k, dtype=torch.float64)
        for c in range(60):
            for m in range(k):
                swapped = medoids.clone()
                swapped[m] = c
                brute[c, m] = dist[:, swapped].min(1).values.sum() - loss
        torch.testing.assert_close(delta, brute, rtol=0, atol=1e-9)
