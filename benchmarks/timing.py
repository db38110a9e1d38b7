"""Timing shared by the benchmarks (run as scripts: ``python benchmarks/bench_*.py``)."""

import time


def best_of(fn, n: int, repeats: int = 5) -> float:
    """Seconds per iteration of ``fn(n)`` (which runs ``n`` iterations), best of ``repeats``:
    the least disturbed run on a shared machine."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(n)
        best = min(best, (time.perf_counter() - t0) / n)
    return best
