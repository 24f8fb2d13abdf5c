"""Timing helpers shared by the numba benchmarks (import as ``from _timing import ...`` when a
script runs as ``python benchmarks/<name>.py``)."""

from __future__ import annotations

import statistics
import time

import numba


def median_ms(fn, runs: int) -> float:
    """Median wall time of ``runs`` calls in ms, after one warm-up call (which also compiles)."""
    fn()
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def one_and_all_threads(fn, runs: int) -> tuple[float, float]:
    """``median_ms`` with one numba thread, then with every numba thread."""
    cores = numba.config.NUMBA_NUM_THREADS
    numba.set_num_threads(1)
    one = median_ms(fn, runs)
    numba.set_num_threads(cores)
    return one, median_ms(fn, runs)
