"""`make demo` (recipes/demo.py) in its quick mode (``--config-name demo_quick``): it runs, prints its table and draws
its figure, and its claims that are claims hold (the rotation model beats "no change" in the planted rotation
world). The demo's quick run lives here, not in tests/test_quick_modes.py, which runs the other recipes'."""

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# the recipe imports this checkout's package, whichever checkout an editable install points to
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}


def test_demo_runs_small_prints_its_table_and_draws_its_figure(tmp_path):
    out = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "demo.py"), "--config-name", "demo_quick",
         f"hydra.run.dir={tmp_path}"],
        capture_output=True, text=True, timeout=300, check=True, env=ENV,
    )  # fmt: skip
    text = out.stdout
    planted = re.search(r"held-out 1-step error, rotation ([0-9.]+) vs no change ([0-9.]+)", text)
    assert planted and float(planted.group(1)) < 0.5 * float(
        planted.group(2)
    )  # rotations are rotations there
    rows = {
        m.group(1).strip(): [float(v) for v in m.group(2).split()]
        for m in re.finditer(
            r"^(rotation \(one per skill\)|affine \(one per skill\)|latent rotation \(learned\))\s+([0-9. ]+)$",
            text,
            re.M,
        )
    }
    assert set(rows) == {
        "rotation (one per skill)",
        "affine (one per skill)",
        "latent rotation (learned)",
    } and all(len(v) == 2 for v in rows.values())
    composite = re.search(r"composite \(product\) ([0-9.]+), primitives chained ([0-9.]+)", text)
    # a composite's rotation is its primitives' product: it predicts what they predict chained
    assert composite and abs(float(composite.group(1)) - float(composite.group(2))) < 1e-3 * float(
        composite.group(2)
    )
    for policy in ("planner", "random skills", "random actions", "planner, refitted online"):
        assert re.search(rf"^  {re.escape(policy)}\s+[0-9.]+ \+-", text, re.M), policy
    assert "learning curve of the recorded run benchmarks/fidelity/walker-walk-1M-seed1" in text
    assert (tmp_path / "demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "demo.txt").read_text().strip() in text


def test_demo_refuses_bad_settings(tmp_path):
    result = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "demo.py"), "held_out_episodes=5", "episodes=3",
         f"hydra.run.dir={tmp_path}"],
        capture_output=True, text=True, timeout=120, env=ENV,
    )  # fmt: skip
    assert result.returncode != 0 and "held_out_episodes must lie in (0, episodes=3), got 5" in result.stderr
