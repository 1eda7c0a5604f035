"""Every ```python block of the README runs as written and prints what the README shows.

A ``print(...)  # shown`` line must print exactly ``shown`` (the text after ``# ``); every ``print`` of a block
shows its output so.
"""

import inspect
import re
from pathlib import Path

import pytest

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()
BLOCKS = re.findall(r"```python\n(.*?)```", README, re.S)


def _shown(code: str) -> dict[int, str]:
    """``{line number: the output shown in its comment}`` for the ``print(...)`` lines of a block."""
    shown = {}
    for number, line in enumerate(code.splitlines(), start=1):
        if re.match(r"\s*print\(", line):
            match = re.search(r"\)\s+# (.*)$", line)
            assert match, f"README line {line!r} prints without showing what it prints (a `# output` comment)"
            shown[number] = match.group(1).rstrip()
    return shown


def test_readme_has_examples():
    assert BLOCKS and any(_shown(code) for code in BLOCKS)


@pytest.mark.parametrize("code", BLOCKS, ids=[f"block{i}" for i in range(len(BLOCKS))])
def test_readme_example_runs_and_prints_what_it_shows(code, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    printed: dict[int, str] = {}

    def record(*args, sep=" ", end="\n", **kwargs):
        line = inspect.currentframe().f_back.f_lineno
        printed[line] = sep.join(str(a) for a in args)

    exec(compile(code, "README.md", "exec"), {"__name__": "__readme__", "print": record})
    shown = _shown(code)
    assert printed.keys() == shown.keys(), "every print of the block ran once"
    for line, text in shown.items():
        assert printed[line] == text, f"line {line} printed {printed[line]!r}, the README shows {text!r}"
