import itertools

import pytest
import torch

from torchrl_sileo.factoring import factor_rotation
from torchrl_sileo.geometry import geodesic_distance, random_rotation


def _small_skills(k: int, n: int, scale: float, g: torch.Generator) -> torch.Tensor:
    x = torch.randn(k, n, n, generator=g, dtype=torch.float64) * scale
    return torch.linalg.matrix_exp(x - x.mT)


def _product(skills: torch.Tensor, sequence) -> torch.Tensor:
    r = torch.eye(skills.shape[-1], dtype=skills.dtype)
    for s in sequence:
        r = skills[s] @ r
    return r


def test_exhaustive_beam_equals_brute_force():
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        skills = random_rotation(4, (4,), generator=g, dtype=torch.float64)
        target = random_rotation(4, generator=g, dtype=torch.float64)
        result = factor_rotation(target, skills, max_length=3, beam_width=16)  # 4 ** 2 = exhaustive
        brute = min(
            float(geodesic_distance(_product(skills, seq), target))
            for length in range(4)
            for seq in itertools.product(range(4), repeat=length)
        )
        assert result.distance == pytest.approx(brute, abs=1e-10)
        torch.testing.assert_close(
            geodesic_distance(_product(skills, result.sequence), target),
            torch.tensor(result.distance).double(),
        )


def test_planted_sequences_found_with_a_narrow_beam():
    g = torch.Generator().manual_seed(1)
    found = 0
    trials = 10
    for _ in range(trials):
        skills = _small_skills(12, 8, 0.15, g)
        planted = torch.randint(0, 12, (4,), generator=g).tolist()
        result = factor_rotation(_product(skills, planted), skills, max_length=4, beam_width=24)
        found += result.sequence == planted and result.distance < 1e-9
    assert found >= 0.9 * trials  # 24 of the 12 ** 3 = 1728 prefixes of length 3 are kept


def test_mask_is_respected_and_distances_decrease_towards_planted():
    g = torch.Generator().manual_seed(2)
    skills = _small_skills(6, 5, 0.2, g)
    planted = [0, 2, 2]
    target = _product(skills, planted)
    result = factor_rotation(target, skills, max_length=3)
    assert result.sequence == planted
    assert result.best_per_length[0] > result.best_per_length[3]
    mask = torch.ones(6, dtype=torch.bool)
    mask[2] = False
    masked = factor_rotation(target, skills, max_length=3, mask=mask)
    assert 2 not in masked.sequence and masked.distance > 1e-6


def test_bad_input():
    skills = random_rotation(3, (2,))
    with pytest.raises(ValueError, match="max_length must be >= 1"):
        factor_rotation(torch.eye(3), skills, max_length=0)
    with pytest.raises(ValueError, match=r"skills must have shape \(K, 3, 3\)"):
        factor_rotation(torch.eye(3), random_rotation(4, (2,)))
    with pytest.raises(ValueError, match="mask allows no skill"):
        factor_rotation(torch.eye(3), skills, mask=torch.zeros(2, dtype=torch.bool))
    with pytest.raises(ValueError, match="target is not a rotation"):
        factor_rotation(2 * torch.eye(3), skills)
