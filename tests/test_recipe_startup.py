"""Every recipe starts quietly: composing its config (``--cfg job``) prints no warning.

A config file named like a schema that hydra or a plugin registers (``hydra/launcher/basic``) makes hydra
validate ours against it, with a deprecation warning at every start; the recipes' config names avoid that.
``recipes/plot.py`` is not a hydra app: its ``--help`` is its start.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HYDRA_RECIPES = ("train", "demo", "transfer", "factoring")
ENV = {
    **{k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"},
    "PYTHONPATH": str(ROOT),
    "OMP_NUM_THREADS": "1",
    "WANDB_MODE": "offline",
    "MUJOCO_GL": "egl",
}
_WARNING = re.compile(r"warn", re.IGNORECASE)


def _start(recipe: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "recipes" / f"{recipe}.py"), *args],
        cwd=cwd,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=240,
    )


@pytest.mark.parametrize("recipe", HYDRA_RECIPES)
def test_hydra_recipe_starts_without_warning(recipe, tmp_path):
    out = _start(recipe, "--cfg", "job", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip(), "--cfg job prints the composed config"
    printed = (out.stdout + out.stderr).splitlines()
    assert [line for line in printed if _WARNING.search(line)] == []
    assert not list(tmp_path.iterdir()), "--cfg job writes nothing"


def test_plot_recipe_starts_without_warning(tmp_path):
    out = _start("plot", "--help", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "curves" in out.stdout
    assert [line for line in (out.stdout + out.stderr).splitlines() if _WARNING.search(line)] == []


def test_no_config_shadows_a_hydra_launcher_schema():
    from hydra.core.config_store import ConfigStore
    from hydra.core.plugins import Plugins

    Plugins.instance()
    registered = set(ConfigStore.instance().repo.get("hydra", {}).get("launcher", {}))
    ours = {p.name for p in (ROOT / "configs" / "hydra" / "launcher").glob("*.yaml")}
    assert "basic.yaml" in registered, "hydra registers its basic launcher's schema"
    assert "local.yaml" in ours and "basic.yaml" not in ours
