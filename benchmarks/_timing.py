"""Timing shared by the benchmark scripts (imported as ``from _timing import race``: scripts run from here)."""

from __future__ import annotations

import time
from collections.abc import Callable


def race(ours: Callable[[], object], baseline: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Best-of-``repeats`` times of both, alternating them so a load from elsewhere hits both alike."""
    times: dict[int, list[float]] = {0: [], 1: []}
    for _ in range(repeats):
        for key, fn in enumerate((ours, baseline)):
            start = time.perf_counter()
            fn()
            times[key].append(time.perf_counter() - start)
    return min(times[0]), min(times[1])
