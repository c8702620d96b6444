"""What the benchmarks share: wall times of repeated calls (the scripts run as `python bench/NAME.py`, so
this module is importable beside them)."""

from __future__ import annotations

import time


def timed(fn, repeat: int) -> list[float]:
    """Wall time of each of `repeat` calls of fn(), s."""
    out = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        out.append(time.perf_counter() - start)
    return out
