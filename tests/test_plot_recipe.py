"""recipes/plot.py: mean and spread over seeds, the packaged published curves, a PNG."""

from __future__ import annotations

import numpy as np
import pytest

from torchrl_sileo.plotting import curve, plot_learning_curves, read_reference


def test_curve_mean_and_spread_over_common_steps():
    steps, mean, low, high = curve({"a": {0: 1.0, 10: 3.0, 20: 5.0}, "b": {0: 3.0, 10: 5.0}})
    np.testing.assert_array_equal(steps, [0, 10])
    np.testing.assert_allclose(mean, [2.0, 4.0])
    np.testing.assert_allclose(low, [1.0, 3.0])
    np.testing.assert_allclose(high, [3.0, 5.0])


@pytest.mark.parametrize("task", ["walker-walk", "dog-run", "dog-walk", "humanoid-run", "humanoid-walk"])
def test_published_curves_are_packaged(task):
    seeds = read_reference(task)
    assert len(seeds) == 3
    steps, mean, _, _ = curve(seeds)
    assert steps[0] == 0 and steps[1] == 100_000  # env steps, one point per 100k
    if task == "walker-walk":
        assert mean[1] == pytest.approx(961.9, abs=0.1)  # the README's quick figure


def test_plot_writes_a_png(tmp_path):
    for seed, last in ((1, 300.0), (2, 500.0)):
        run = tmp_path / f"seed{seed}"
        run.mkdir()
        (run / "eval.csv").write_text(f"step,reward,seed\n0,30.0,{seed}\n10000,{last},{seed}\n")
    out = tmp_path / "curves.png"
    plot_learning_curves("walker-walk", {"ours": str(tmp_path / "seed*")}, out, random=45.0)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="task must be one of"):
        plot_learning_curves("cheetah-fly", {"ours": str(tmp_path / "seed*")}, out)
