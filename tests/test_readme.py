"""Every ```python block of the README and of the documentation's pages runs as written and prints what it shows.

The pages are ``README.md`` and the Markdown pages of ``docs/`` (the components, the agents, ...), where the
README's longer examples live. A ``print(...)  # shown`` line must print exactly ``shown`` (the text after
``# ``); every ``print`` of a block shows its output so.
"""

import inspect
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
BLOCKS = [
    (page.relative_to(ROOT).as_posix(), code)
    for page in PAGES
    for code in re.findall(r"```python\n(.*?)```", page.read_text(), re.S)
]


def _shown(code: str) -> dict[int, str]:
    """``{line number: the output shown in its comment}`` for the ``print(...)`` lines of a block."""
    shown = {}
    for number, line in enumerate(code.splitlines(), start=1):
        if re.match(r"\s*print\(", line):
            match = re.search(r"\)\s+# (.*)$", line)
            assert match, f"line {line!r} prints without showing what it prints (a `# output` comment)"
            shown[number] = match.group(1).rstrip()
    return shown


def test_readme_and_docs_have_examples():
    readme = [code for page, code in BLOCKS if page == "README.md"]
    assert readme and any(_shown(code) for code in readme)
    assert {page for page, _ in BLOCKS} >= {"README.md", "docs/components.md", "docs/agents.md"}


@pytest.mark.parametrize(
    ("page", "code"),
    BLOCKS,
    ids=[f"{page}-block{sum(p == page for p, _ in BLOCKS[:i])}" for i, (page, _) in enumerate(BLOCKS)],
)
def test_example_runs_and_prints_what_it_shows(page, code, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    printed: dict[int, str] = {}

    def record(*args, sep=" ", end="\n", **kwargs):
        line = inspect.currentframe().f_back.f_lineno
        printed[line] = sep.join(str(a) for a in args)

    exec(compile(code, page, "exec"), {"__name__": "__readme__", "print": record})
    shown = _shown(code)
    assert printed.keys() == shown.keys(), "every print of the block ran once"
    for line, text in shown.items():
        assert printed[line] == text, f"{page} line {line} printed {printed[line]!r}, the page shows {text!r}"
