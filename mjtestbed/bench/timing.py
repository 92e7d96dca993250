"""The one timing helper of the benchmarks: a median over repeats (this machine is shared and noisy)."""

from __future__ import annotations

import time
from statistics import median
from typing import Callable


def median_ms(call: Callable[[], object], repeats: int, *, warm: bool = True) -> float:
    """Median wall time of ``call()`` in ms over ``repeats`` calls; ``warm`` makes one untimed call
    first (numba's first call compiles or loads its cache, a renderer sets its GL state up)."""
    if warm:
        call()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        call()
        times.append(time.perf_counter() - t0)
    return 1e3 * median(times)
