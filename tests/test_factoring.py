import itertools

import pytest
import torch
from tensordict import TensorDict

from torchrl_sileo import RotationWorldModel
from torchrl_sileo.factoring import factor_rotation, fit_target_rotation, matched_windows, sequence_rotation
from torchrl_sileo.geometry import geodesic_distance, random_rotation, to_sphere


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
    with pytest.raises(ValueError, match="max_length must be a positive integer"):
        factor_rotation(torch.eye(3), skills, max_length=0)
    with pytest.raises(ValueError, match=r"skills must have shape \(K, 3, 3\)"):
        factor_rotation(torch.eye(3), random_rotation(4, (2,)))
    with pytest.raises(ValueError, match="mask allows no skill"):
        factor_rotation(torch.eye(3), skills, mask=torch.zeros(2, dtype=torch.bool))
    with pytest.raises(ValueError, match="target is not a rotation"):
        factor_rotation(2 * torch.eye(3), skills)


def test_sequence_rotation_is_the_product_first_skill_first():
    g = torch.Generator().manual_seed(3)
    skills = random_rotation(5, (4,), generator=g, dtype=torch.float64)
    for sequence in ([], [2], [0, 3, 3, 1]):
        torch.testing.assert_close(sequence_rotation(skills, sequence), _product(skills, sequence))
    x = torch.randn(5, generator=g, dtype=torch.float64)
    torch.testing.assert_close(
        sequence_rotation(skills, torch.tensor([1, 2])) @ x, skills[2] @ (skills[1] @ x)
    )
    with pytest.raises(ValueError, match=r"sequence must hold skill indices in \[0, 4\), got \[1, 4\]"):
        sequence_rotation(skills, [1, 4])
    with pytest.raises(ValueError, match=r"skills must have shape \(K, n, n\), got \(5, 5\)"):
        sequence_rotation(skills[0], [0])


def test_fitted_target_is_the_planted_product_in_the_models_embedding():
    g = torch.Generator().manual_seed(4)
    model = RotationWorldModel(6, max_skills=5, normalization="fixed", dtype=torch.float64)
    model.fit_normalization(torch.randn(256, 6, generator=g, dtype=torch.float64) * 7 + 3)
    skills = _small_skills(5, 7, 0.3, g)
    for k in range(5):
        model.set_rotation(k, skills[k])
    planted = [4, 0, 0, 2]
    start = torch.randn(12, 6, generator=g, dtype=torch.float64) * 7 + 3
    goal = start
    for k in planted:  # the world model's own 4-step prediction: goal observations in observation space
        goal = model.predict(goal, torch.full((12,), k))
    target, unique = fit_target_rotation(start, goal, model)
    assert bool(unique)
    torch.testing.assert_close(target, _product(skills, planted), atol=1e-9, rtol=0)
    assert factor_rotation(target, skills, max_length=4, beam_width=125).sequence == planted
    # without an embedding the inputs are sphere points; mapped without the model's normalisation, they give
    # another (wrong) rotation
    unnormalised, _ = fit_target_rotation(to_sphere(start), to_sphere(goal))
    assert float(geodesic_distance(unnormalised, target)) > 0.1
    on_sphere, _ = fit_target_rotation(model.embed(start), model.embed(goal))
    torch.testing.assert_close(on_sphere, target)


def test_fitted_target_needs_enough_pairs_and_matching_shapes():
    g = torch.Generator().manual_seed(5)
    r = random_rotation(5, generator=g, dtype=torch.float64)
    points = to_sphere(torch.randn(3, 4, generator=g, dtype=torch.float64))  # 3 directions of R^5: rank 3 < 4
    _, unique = fit_target_rotation(points, points @ r.mT)
    assert not bool(unique)
    with pytest.raises(
        ValueError, match=r"start and goal must both have shape \(N, d\), got \(3, 5\) and \(2, 5\)"
    ):
        fit_target_rotation(points, points[:2])
    with pytest.raises(ValueError, match=r"start and goal must both have shape \(N, d\), got \(5,\)"):
        fit_target_rotation(points[0], points[0])


def test_hill_climber_finds_planted_length_one_and_never_beats_the_exhaustive_beam():
    g = torch.Generator().manual_seed(0)
    skills = _small_skills(5, 6, 0.3, g)
    result = factor_rotation(skills[3], skills, max_length=1, search="hill_climb", restarts=1, generator=g)
    assert result.sequence == [3] and result.distance < 1e-9 and result.scored in (1 + 5, 1 + 5 * 2)
    for _ in range(3):
        target = sequence_rotation(skills, torch.randint(5, (3,), generator=g))
        climbed = factor_rotation(target, skills, max_length=3, search="hill_climb", restarts=2, generator=g)
        assert (
            climbed.distance >= factor_rotation(target, skills, max_length=3, beam_width=25).distance - 1e-12
        )
        assert climbed.distance == pytest.approx(
            float(geodesic_distance(_product(skills, climbed.sequence), target))
        )


def test_random_search_scores_its_samples_and_respects_the_mask():
    g = torch.Generator().manual_seed(5)
    skills = _small_skills(4, 5, 0.3, g)
    target = _product(skills, [1, 2])
    mask = torch.tensor([True, True, True, False])
    result = factor_rotation(
        target, skills, max_length=2, search="random", samples=200, mask=mask, generator=g
    )
    assert result.scored == 200 and len(result.sequence) == 2 and 3 not in result.sequence
    # 9 allowed sequences of length 2, 200 draws: the planted one is among them with near certainty
    assert result.sequence == [1, 2] and result.distance < 1e-9


def test_point_score_recovers_a_sequence_from_matched_points():
    g = torch.Generator().manual_seed(6)
    skills = _small_skills(6, 5, 0.4, g)
    start = to_sphere(torch.randn(40, 4, generator=g, dtype=torch.float64))
    goal = start @ _product(skills, [4, 0]).mT
    result = factor_rotation(torch.eye(5, dtype=torch.float64), skills, max_length=2, beam_width=36,
                             score="points", points=(start, goal))  # fmt: skip
    assert result.sequence == [4, 0]
    # Wahba's cost, up to the constant sum |start|^2 + |goal|^2 = 80: -<R, B> = -sum goal_i . R start_i = -40
    assert result.distance == pytest.approx(-40.0)
    with pytest.raises(ValueError, match="points"):
        factor_rotation(torch.eye(5, dtype=torch.float64), skills, score="points")


def test_matched_windows_pair_observations_of_one_episode_length_steps_apart():
    # two episodes of 6 steps, observation t of episode e is (e, t); the next observation is (e, t + 1)
    obs = torch.tensor([[e, t] for e in range(2) for t in range(6)], dtype=torch.float32)
    data = TensorDict(
        {"observation": obs, "episode": obs[:, 0].long(), "primitive": torch.arange(12),
         ("next", "observation"): obs + torch.tensor([0.0, 1.0])},
        [12],
    )  # fmt: skip
    windows = matched_windows(data, 3, 2)
    # starts 0..3 of each episode chain three transitions; windows of 2 consecutive starts: 2 per episode
    assert len(windows) == 4
    torch.testing.assert_close(windows[1]["start"], torch.tensor([[0.0, 2.0], [0.0, 3.0]]))
    torch.testing.assert_close(windows[1]["goal"], torch.tensor([[0.0, 5.0], [0.0, 6.0]]))
    assert windows[2]["primitive"].tolist() == [[6, 7, 8], [7, 8, 9]]
    assert len(matched_windows(data, 6, 1)) == 2 and matched_windows(data, 7, 1) == []
