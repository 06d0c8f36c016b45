"""The benchmarks' one timer: best of a few runs (a shared, noisy machine's slowest runs measure the load)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any


def best_of(repeat: int, work: Callable[[], Any], warm_up: bool = False) -> tuple[float, Any]:
    """(the fastest of ``repeat`` runs of ``work`` in seconds, the last run's result); ``warm_up``: one untimed run
    first (kernels compile or load, caches fill)."""
    if warm_up:
        work()
    times, result = [], None
    for _ in range(repeat):
        started = time.perf_counter()
        result = work()
        times.append(time.perf_counter() - started)
    return min(times), result


def best(work: Callable[[], Any], repeat: int, warm_up: bool = False) -> float:
    """The fastest of ``repeat`` runs of ``work``, seconds."""
    return best_of(repeat, work, warm_up)[0]
