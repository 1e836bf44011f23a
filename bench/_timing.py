"""The timing rule of the benchmarks: the best of a few passes, after a warm-up."""

from __future__ import annotations

import time
from collections.abc import Callable


def best_seconds(run: Callable[[], object], repeats: int) -> float:
    """Wall seconds of the fastest of ``repeats`` calls of ``run``, after one untimed call."""
    run()  # warm-up
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - start)
    return best
