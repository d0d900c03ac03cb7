"""Benchmarks behind ``copilot bench ...``: each prints one JSON object (the contract other tools read).

Every benchmark runs the code path users run. Timings are medians and p99 over many samples in one
run, so that ratios between figures are measured under the same machine load.
"""

from __future__ import annotations

import numpy as np

__all__ = ["percentiles_us"]


def percentiles_us(seconds: list[float] | np.ndarray) -> tuple[float, float]:
    """(p50, p99) of durations given in seconds, in microseconds, rounded to 0.1 us."""
    a = np.asarray(seconds, dtype=np.float64) * 1e6
    p50, p99 = np.percentile(a, [50, 99])
    return round(float(p50), 1), round(float(p99), 1)
