"""Build the wheel from a clean copy of the checkout, check what it holds, install it outside the repository and use it.

Run by ``make wheel-check`` (and so by CI). Every step happens in a fresh temporary folder outside the
repository:

1. the files git knows (tracked, and untracked but not ignored) are copied to ``src/`` and the wheel is built
   there with ``python -m build --wheel`` (an isolated build: the build-system requirements of pyproject.toml
   alone), so nothing built or generated in the checkout can slip in;
2. the wheel must hold every module of ``torchrl_sileo``, its package data (``torchrl_sileo/data/...``) and
   ``py.typed``, and nothing of ``tests/``, ``benchmarks/``, ``recipes/``, ``configs/`` or ``docs/``; its
   metadata version is ``torchrl_sileo.__version__``;
3. it is installed with ``pip install --no-deps --target site/`` and imported from there, with the working
   directory outside the repository: ``torchrl_sileo.__file__`` must lie in ``site/``, the packaged published
   curves must load, and the README's first example must print what the README shows.

Exits non-zero with a message naming what is wrong.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXCLUDED_TOP_LEVEL = ("tests/", "benchmarks/", "recipes/", "configs/", "docs/")

# Runs inside the installed copy: imports it, checks where it came from, runs the README example given as argv[2]
# and compares each `print(...)  # shown` line with what it printed.
INSTALLED_CHECK = r"""
import inspect, re, sys
from pathlib import Path

site, example = Path(sys.argv[1]).resolve(), Path(sys.argv[2]).read_text()
import torchrl_sileo
where = Path(torchrl_sileo.__file__).resolve()
assert site in where.parents, f"torchrl_sileo imported from {where}, not from the installed wheel in {site}"
from torchrl_sileo.plotting import read_reference
assert len(read_reference("walker-walk")) == 3, "the packaged published curves do not load"

printed = {}
def record(*args, sep=" ", end="\n", **kwargs):
    printed[inspect.currentframe().f_back.f_lineno] = sep.join(str(a) for a in args)
exec(compile(example, "README.md", "exec"), {"__name__": "__readme__", "print": record})
shown = {}
for number, line in enumerate(example.splitlines(), start=1):
    if re.match(r"\s*print\(", line):
        shown[number] = re.search(r"\)\s+# (.*)$", line).group(1).rstrip()
assert shown and printed == shown, f"the README example printed {printed}, the README shows {shown}"
print(f"torchrl_sileo {torchrl_sileo.__version__} from {where.parent}: README example printed what it shows")
"""


def fail(message: str) -> None:
    sys.exit(f"wheel check: {message}")


def run(command: list[str], **kwargs) -> subprocess.CompletedProcess:
    out = subprocess.run(command, capture_output=True, text=True, **kwargs)
    if out.returncode != 0:
        fail(f"{' '.join(command)} failed ({out.returncode}):\n{out.stdout}\n{out.stderr}")
    return out


def copy_checkout(dest: Path) -> list[str]:
    files = run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"], cwd=ROOT
    ).stdout.split("\0")
    files = [f for f in files if f and (ROOT / f).is_file() and not (ROOT / f).is_symlink()]
    for name in files:
        (dest / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / name, dest / name)
    return files


def check_contents(wheel: Path, files: list[str]) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    package_files = [f for f in files if f.startswith("torchrl_sileo/") and "__pycache__" not in f]
    expected = [f for f in package_files if f.endswith(".py") or f.startswith("torchrl_sileo/data/")]
    expected.append("torchrl_sileo/py.typed")
    missing = sorted(set(expected) - names)
    if missing:
        fail(f"the wheel lacks {missing}")
    if not any(n.startswith("torchrl_sileo/data/tdmpc2_results/") and n.endswith(".csv") for n in names):
        fail("the wheel holds no published curves under torchrl_sileo/data/tdmpc2_results/")
    stray = sorted(n for n in names if n.startswith(EXCLUDED_TOP_LEVEL))
    if stray:
        fail(f"the wheel holds files outside the package: {stray[:10]}")
    top = {n.split("/")[0] for n in names}
    if top - {"torchrl_sileo"} - {n for n in top if n.endswith(".dist-info")}:
        fail(f"the wheel installs top-level names other than torchrl_sileo: {sorted(top)}")
    metadata = next(n for n in names if n.endswith(".dist-info/METADATA"))
    version = re.search(r"^Version: (.+)$", zipfile.ZipFile(wheel).read(metadata).decode(), re.M).group(1)
    init = (ROOT / "torchrl_sileo" / "__init__.py").read_text()
    source_version = re.search(r'^__version__ = "(.+)"$', init, re.M).group(1)
    if version != source_version:
        fail(f"the wheel's version is {version}, torchrl_sileo.__version__ is {source_version}")
    print(f"{wheel.name}: {len(names)} files, version {version}, package data and py.typed present")


def readme_example() -> str:
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    if not blocks:
        fail("the README has no python example")
    return blocks[0]


def main() -> None:
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="sileo-wheel-") as tmp:
        tmp = Path(tmp).resolve()
        if tmp == ROOT or ROOT in tmp.parents:
            fail(f"the temporary folder {tmp} lies inside the repository")
        src, dist, site = tmp / "src", tmp / "dist", tmp / "site"
        files = copy_checkout(src)
        run([sys.executable, "-m", "build", "--wheel", "--outdir", str(dist), str(src)])
        wheels = sorted(dist.glob("torchrl_sileo-*.whl"))
        if len(wheels) != 1:
            fail(f"expected one wheel, found {[w.name for w in wheels]}")
        check_contents(wheels[0], files)
        run(
            [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheels[0])]
        )
        (tmp / "example.py").write_text(readme_example())
        (tmp / "check_installed.py").write_text(INSTALLED_CHECK)
        env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(site), "OMP_NUM_THREADS": "1", "HOME": str(tmp)}
        out = run(
            [sys.executable, str(tmp / "check_installed.py"), str(site), str(tmp / "example.py")],
            cwd=tmp,
            env=env,
        )
        print(out.stdout.strip())
    print(f"wheel check passed in {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
