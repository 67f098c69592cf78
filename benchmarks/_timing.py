"""Timing helper shared by the benchmark scripts (run as `python benchmarks/NAME.py`, so this
directory is on sys.path)."""
from __future__ import annotations

import statistics
import time

import jax


def median_ms(fn, args, reps: int) -> float:
    """Median milliseconds of `reps` calls of fn(*args) to completion, after one warm-up call
    (which compiles)."""
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e3
