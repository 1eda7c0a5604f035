import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_demo_runs_small_and_reports_three_models(tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            str(ROOT / "recipes" / "demo_rotations.py"),
            "episodes=3",
            "held_out_episodes=1",
            "episode_steps=250",
            f"hydra.run.dir={tmp_path}",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    rows = {
        m.group(1).strip(): float(m.group(2))
        for m in re.finditer(
            r"^(rotation \(SILEO\)|no change|least-squares affine)\s+([0-9.]+)", out.stdout, re.M
        )
    }
    assert set(rows) == {"rotation (SILEO)", "no change", "least-squares affine"}
    assert all(v > 0 for v in rows.values())
    # the affine map is fitted by least squares on the training episodes: on held-out data it beats no change
    assert rows["least-squares affine"] < rows["no change"]
    assert "unique rotations 8/8" in out.stdout
    assert (tmp_path / "demo_rotations.png").stat().st_size > 0
