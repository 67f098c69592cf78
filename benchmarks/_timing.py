"""Timing helpers shared by the benchmark scripts (run as `python benchmarks/NAME.py`, so this
directory is on sys.path)."""
from __future__ import annotations

import statistics
import time

import jax


def times_s(fn, reps: int) -> list[float]:
    """Wall seconds of each of `reps` calls of fn() (no warm-up; fn waits for its own results)."""
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return ts


def median_ms(fn, args, reps: int) -> float:
    """Median milliseconds of `reps` calls of fn(*args) to completion, after one warm-up call
    (which compiles)."""
    jax.block_until_ready(fn(*args))
    return statistics.median(times_s(lambda: jax.block_until_ready(fn(*args)), reps)) * 1e3
