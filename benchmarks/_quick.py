"""The ``--quick`` mode shared by the benchmark scripts (imported as ``from _quick import ...``: scripts run from
here): tiny sizes through the same code, and a fresh temporary folder for whatever a quick run writes."""

from __future__ import annotations

import argparse
import atexit
import functools
import shutil
import tempfile
from pathlib import Path


@functools.cache
def quick_dir() -> Path:
    """A fresh temporary folder for this process's quick run, removed at exit: a quick run reads and writes
    nothing of the repository (no committed figure or report, nothing under ``benchmarks/.cache``)."""
    path = Path(tempfile.mkdtemp(prefix="sileo-quick-"))
    atexit.register(shutil.rmtree, path, ignore_errors=True)
    return path


def parse_args(
    parser: argparse.ArgumentParser, quick: dict[str, object], argv: list[str] | None = None
) -> argparse.Namespace:
    """``parser``'s arguments with a ``--quick`` flag, which makes ``quick`` (argument name: value) the defaults:
    arguments given explicitly still win."""
    shown = " ".join(
        f"--{name.replace('_', '-')}"
        + ("" if v is True else " " + " ".join(map(str, v if isinstance(v, list) else [v])))
        for name, v in quick.items()
    )
    parser.add_argument(
        "--quick", action="store_true", help=f"tiny sizes, seconds, the same code (defaults: {shown})"
    )
    args = parser.parse_args(argv)
    if args.quick:
        parser.set_defaults(**quick)
        args = parser.parse_args(argv)
    return args
