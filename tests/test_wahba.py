import subprocess
import sys

import numpy as np
import pytest
import torch
from scipy.linalg import orthogonal_procrustes
from scipy.spatial.transform import Rotation

from torchrl_sileo.geometry import RotationAccumulator, random_rotation, solve_wahba, wahba
from torchrl_sileo.geometry._checks import orthogonal_det


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize("n", [2, 3, 25, 68, 224])
def test_planted_rotation_recovered_float32(n):
    g = _gen(n)
    r = random_rotation(n, generator=g, dtype=torch.float64)
    before = torch.randn(2 * n, n, generator=g, dtype=torch.float64)
    after = before @ r.mT
    r_hat, unique = wahba(before.float(), after.float(), return_unique=True)
    assert r_hat.dtype == torch.float32
    assert bool(unique)
    assert torch.linalg.matrix_norm(r_hat.double() - r) < 1e-3


def test_batched_shapes_and_weights():
    g = _gen(1)
    r = random_rotation(4, (2, 3), generator=g, dtype=torch.float64)
    before = torch.randn(2, 3, 10, 4, generator=g, dtype=torch.float64)
    after = (r[..., None, :, :] @ before[..., None]).squeeze(-1)
    w = torch.rand(2, 3, 10, generator=g, dtype=torch.float64)
    r_hat = wahba(before, after, w)
    assert r_hat.shape == (2, 3, 4, 4)
    torch.testing.assert_close(r_hat, r)


def test_least_squares_optimum_matches_scipy_align_vectors():
    g = _gen(2)
    r = random_rotation(3, generator=g, dtype=torch.float64)
    before = torch.randn(40, 3, generator=g, dtype=torch.float64)
    after = before @ r.mT + 0.3 * torch.randn(40, 3, generator=g, dtype=torch.float64)
    w = torch.rand(40, generator=g, dtype=torch.float64)
    ref, _ = Rotation.align_vectors(after.numpy(), before.numpy(), weights=w.numpy())
    torch.testing.assert_close(wahba(before, after, w), torch.as_tensor(ref.as_matrix()))


def test_least_squares_optimum_high_dim_against_procrustes_and_perturbations():
    g = _gen(3)
    n = 12
    r = random_rotation(n, generator=g, dtype=torch.float64)
    before = torch.randn(60, n, generator=g, dtype=torch.float64)
    after = before @ r.mT + 0.5 * torch.randn(60, n, generator=g, dtype=torch.float64)
    r_hat = wahba(before, after)

    def cost(q):
        return float(((after - before @ q.mT) ** 2).sum())

    # scipy's orthogonal Procrustes minimises |before Q - after| over O(n); here det(Q) = +1, so R = Q^T
    q, _ = orthogonal_procrustes(before.numpy(), after.numpy())
    assert np.linalg.det(q) > 0
    torch.testing.assert_close(r_hat, torch.as_tensor(q).T)
    base = cost(r_hat)
    for _ in range(20):
        k = torch.randn(n, n, generator=g, dtype=torch.float64) * 1e-3
        assert cost(torch.linalg.matrix_exp(k - k.T) @ r_hat) >= base


def test_reflection_data_gives_det_plus_one_and_best_rotation():
    g = _gen(4)
    n = 5
    reflection = torch.eye(n, dtype=torch.float64)
    reflection[0, 0] = -1
    before = torch.randn(30, n, generator=g, dtype=torch.float64)
    after = before @ reflection.T
    r_hat = wahba(before, after)
    assert torch.linalg.det(r_hat) == pytest.approx(1.0)
    # the optimum over SO(n): brute-force check against the orthogonal optimum with its last direction flipped
    b = after.T @ before
    u, s, vh = torch.linalg.svd(b)
    d = torch.ones(n, dtype=torch.float64)
    d[-1] = torch.sign(torch.linalg.det(u @ vh))
    torch.testing.assert_close(r_hat, u @ torch.diag(d) @ vh)
    cost = float(((after - before @ r_hat.T) ** 2).sum())
    for _ in range(30):
        other = random_rotation(n, generator=g, dtype=torch.float64)
        assert float(((after - before @ other.T) ** 2).sum()) >= cost


def test_rank_deficient_data_flagged():
    g = _gen(5)
    n = 6
    r = random_rotation(n, generator=g, dtype=torch.float64)
    for count, expected in [(n - 2, False), (n - 1, True), (2 * n, True)]:
        before = torch.randn(count, n, generator=g, dtype=torch.float64)
        _, unique = wahba(before, before @ r.T, return_unique=True)
        assert bool(unique) is expected, count
    # no data at all: identity, not unique
    r0, unique = solve_wahba(torch.zeros(3, 3))
    torch.testing.assert_close(r0, torch.eye(3))
    assert not bool(unique)


def test_rank_n_minus_1_with_reflection_is_not_unique():
    # the best orthogonal map is a reflection, so the determinant correction flips the weakest direction:
    # with the two smallest singular values tied, either could be flipped (not unique); untied, it is unique.
    b = torch.diag(torch.tensor([3.0, 2.0, 1.0, 1.0], dtype=torch.float64))
    b[0, 0] = -3.0  # det(U V^T) = -1 with the two smallest singular values equal
    _, unique = solve_wahba(b)
    assert not bool(unique)
    b[3, 3] = 0.5
    _, unique = solve_wahba(b)
    assert bool(unique)


def test_bad_input():
    x = torch.randn(5, 3)
    with pytest.raises(ValueError, match="same shape"):
        wahba(x, torch.randn(5, 4))
    with pytest.raises(ValueError, match="n must be >= 2"):
        wahba(torch.randn(5, 1), torch.randn(5, 1))
    with pytest.raises(ValueError, match="after holds 1 non-finite"):
        y = x.clone()
        y[0, 0] = float("inf")
        wahba(x, y)
    with pytest.raises(ValueError, match="non-negative"):
        wahba(x, x, -torch.ones(5))
    with pytest.raises(ValueError, match=r"weights must have shape \(5,\)"):
        wahba(x, x, torch.ones(4))


class TestRotationAccumulator:
    def test_matches_batch_wahba_and_is_order_free_without_forgetting(self):
        g = _gen(6)
        n, k = 7, 5
        rots = random_rotation(n, (k,), generator=g, dtype=torch.float64)
        actions = torch.randint(0, k, (300,), generator=g)
        actions[:5] = 0  # unbalanced: exercises multi-chunk grouping
        actions[:120] = 0
        before = torch.randn(300, n, generator=g, dtype=torch.float64)
        after = (rots[actions] @ before[..., None]).squeeze(-1) + 0.05 * torch.randn(300, n, generator=g)
        w = torch.rand(300, generator=g, dtype=torch.float64)
        acc = RotationAccumulator(k, n, dtype=torch.float64)
        acc.add(actions[:100], before[:100], after[:100], w[:100])
        acc.add(actions[100:], before[100:], after[100:], w[100:])
        r_hat, unique = acc.solve()
        assert unique.all()
        for a in range(k):
            sel = actions == a
            torch.testing.assert_close(r_hat[a], wahba(before[sel], after[sel], w[sel]))
            torch.testing.assert_close(acc.count[a], w[sel].sum())
        b_ref = torch.zeros(k, n, n, dtype=torch.float64)
        b_ref.index_add_(0, actions, (w[:, None, None] * after[:, :, None] * before[:, None, :]))
        torch.testing.assert_close(acc.B, b_ref)

    def test_forgetting_is_exponential_per_transition(self):
        g = _gen(7)
        n, lam = 4, 0.9
        actions = torch.tensor([1, 0, 1, 1, 0, 2])
        before = torch.randn(6, n, generator=g, dtype=torch.float64)
        after = torch.randn(6, n, generator=g, dtype=torch.float64)
        acc = RotationAccumulator(3, n, forgetting=lam, dtype=torch.float64)
        acc.add(actions[:2], before[:2], after[:2])
        acc.add(actions[2:], before[2:], after[2:])
        # sequential reference: B <- lam B + y x^T for each transition of the action
        b_ref = torch.zeros(3, n, n, dtype=torch.float64)
        c_ref = torch.zeros(3, dtype=torch.float64)
        for a, x, y in zip(actions.tolist(), before, after, strict=True):
            b_ref[a] = lam * b_ref[a] + torch.outer(y, x)
            c_ref[a] = lam * c_ref[a] + 1
        torch.testing.assert_close(acc.B, b_ref)
        torch.testing.assert_close(acc.count, c_ref)

    def test_unique_flags_too_few_transitions_and_reset(self):
        g = _gen(8)
        n = 6
        acc = RotationAccumulator(2, n, dtype=torch.float64)
        acc.add(
            torch.tensor([0] * 3 + [1] * 12), torch.randn(15, n, generator=g), torch.randn(15, n, generator=g)
        )
        _, unique = acc.solve()
        assert unique.tolist() == [False, True]
        acc.reset(torch.tensor([1]))
        assert acc.count[1] == 0 and acc.B[1].abs().sum() == 0
        _, unique = acc.solve(torch.tensor([1]))
        assert unique.tolist() == [False]

    def test_bad_input_changes_nothing(self):
        acc = RotationAccumulator(3, 4)
        acc.add(torch.tensor([0, 1]), torch.randn(2, 4), torch.randn(2, 4))
        state = {k: v.clone() for k, v in acc.state_dict().items()}
        bad = torch.randn(2, 4)
        bad[1, 2] = float("nan")
        with pytest.raises(ValueError, match="non-finite"):
            acc.add(torch.tensor([0, 1]), torch.randn(2, 4), bad)
        with pytest.raises(ValueError, match=r"must lie in \[0, 3\)"):
            acc.add(torch.tensor([0, 3]), torch.randn(2, 4), torch.randn(2, 4))
        with pytest.raises(ValueError, match=r"shape \(N, 4\)"):
            acc.add(torch.tensor([0, 1]), torch.randn(2, 5), torch.randn(2, 5))
        with pytest.raises(ValueError, match=r"forgetting must be a finite number in \(0.0, 1.0\]"):
            RotationAccumulator(3, 4, forgetting=1.5)
        for k, v in acc.state_dict().items():
            torch.testing.assert_close(v, state[k])

    def test_state_dict_round_trip(self):
        acc = RotationAccumulator(3, 4, forgetting=0.99)
        acc.add(torch.tensor([0, 2, 2]), torch.randn(3, 4), torch.randn(3, 4))
        other = RotationAccumulator(3, 4, forgetting=0.99)
        other.load_state_dict(acc.state_dict())
        torch.testing.assert_close(other.B, acc.B)
        torch.testing.assert_close(other.count, acc.count)


_THREAD_CHANGE_SCRIPT = """
import torch
from tensordict import TensorDict
from torchrl_sileo import RotationWorldModel
from torchrl_sileo.geometry import geodesic_distance, random_rotation, solve_wahba, wahba
from torchrl_sileo.geometry._checks import check_rotation

torch.set_num_threads(2)
torch.set_num_threads(1)
torch.set_num_threads(2)
g = torch.Generator().manual_seed(9)
n = 224
r = random_rotation(n, (4,), generator=g, dtype=torch.float64)
before = torch.randn(4, 2 * n, n, generator=g, dtype=torch.float64)
after = before @ r.mT
r_hat = wahba(before, after)
assert float((r_hat - r).abs().max()) < 1e-8, "wahba"
r_hat, unique = solve_wahba(after.mT @ before)
assert float((r_hat - r).abs().max()) < 1e-8 and bool(unique.all()), "solve_wahba"
assert check_rotation(r_hat, "r_hat") == n
reflection = r_hat.clone()
reflection[1, :, 0] *= -1
try:
    check_rotation(reflection, "reflection")
    raise AssertionError("check_rotation accepted a reflection")
except ValueError as err:
    assert "reflection" in str(err)
model = RotationWorldModel(n - 1, 4, normalization="none", dtype=torch.float64, identity_prior=0.0)
x = torch.randn(4 * 2 * n, n - 1, generator=g, dtype=torch.float64) / n**0.5
skill = torch.arange(4).repeat_interleave(2 * n)
y = model.embed(x)
target = model.unembed((r[skill] @ y[..., None]).squeeze(-1))
model.observe(TensorDict({"observation": x, "skill": skill, ("next", "observation"): target}, [x.shape[0]]))
model.solve()
assert float((model.rotations - r).abs().max()) < 1e-6, "RotationWorldModel.solve"
assert float(geodesic_distance(r, r).max()) < 1e-6
print("ok")
"""


def test_no_livelock_after_a_thread_count_change():
    # torch 2.13.0+cpu with MKL: batched LU (det, slogdet, solve, inv) of matrices of size ~200 and more
    # livelocks once set_num_threads has been called. Everything here must finish, in a fresh process (a hang
    # cannot be interrupted in-process), within the timeout: a hang is a failure, not a stuck suite.
    result = subprocess.run(
        [sys.executable, "-c", _THREAD_CHANGE_SCRIPT], capture_output=True, text=True, timeout=240
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.strip().endswith("ok")


def test_orthogonal_det_matches_lu_and_flags_reflections():
    g = _gen(10)
    for n in (2, 3, 25, 68):
        q = random_rotation(n, (6,), generator=g, dtype=torch.float64)
        q[::2, :, 0] *= -1  # every other one a reflection
        expected = torch.stack([torch.linalg.det(m) for m in q]).round()
        torch.testing.assert_close(orthogonal_det(q), expected)
        torch.testing.assert_close(orthogonal_det(q.float()), expected.float())
