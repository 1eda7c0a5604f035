"""benchmarks/fidelity_official.py against a checkout of the official TD-MPC2 (set ``TDMPC2_OFFICIAL``).

Skipped without the checkout (``git clone https://github.com/nicklashansen/tdmpc2 && git checkout e9f5932``).
The script runs in a subprocess: it imports the official top-level modules (``common``, ``envs``, ``trainer``).
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
OFFICIAL = os.environ.get("TDMPC2_OFFICIAL")


@pytest.mark.skipif(not OFFICIAL, reason="TDMPC2_OFFICIAL (a checkout of nicklashansen/tdmpc2) is not set")
def test_official_fidelity_1m(tmp_path):
    out = tmp_path / "official.md"
    result = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "fidelity_official.py"), "--tdmpc2", OFFICIAL,
         "--sizes", "1M", "--repeats", "1", "--no-loop", "--out", str(out)],
        capture_output=True, text=True, timeout=280, env={**os.environ, "PYTHONPATH": str(REPO)},
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    table = out.read_text()
    assert "| pass |" in table
    assert "FAIL" not in table and "DIFFERENT" not in table


def test_refuses_other_commit(tmp_path):
    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
    subprocess.run(
        ["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q",
         "--allow-empty", "-m", "x"],
        check=True,
    )  # fmt: skip
    result = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "fidelity_official.py"), "--tdmpc2", str(tmp_path)],
        capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(REPO)},
    )  # fmt: skip
    assert result.returncode != 0
    assert "e9f5932" in result.stderr
