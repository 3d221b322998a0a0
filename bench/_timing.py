"""Shared timing helper of the bench scripts (run as ``python bench/<script>.py``)."""
from __future__ import annotations

import time


def median_ms(fn, reps: int, warmup: int = 20) -> float:
    """Median wall time of ``fn()`` in milliseconds over ``reps`` calls, after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    times.sort()
    return 1e3 * times[len(times) // 2]
