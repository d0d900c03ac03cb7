"""Clocks: the monotonic wall clock, and a simulated clock for lockstep runs.

Every component stamps messages through a clock it is given. Real runs use the monotonic clock;
a lockstep simulation (experiments faster than real time, deterministic tests) uses a
:class:`SimClock` that only moves when the simulation steps.
"""

from __future__ import annotations

import time
from typing import Protocol

__all__ = ["Clock", "MonotonicClock", "SimClock", "MONOTONIC"]


class Clock(Protocol):
    """Anything that tells the time in integer nanoseconds."""

    def now_ns(self) -> int: ...


class MonotonicClock:
    """``time.monotonic_ns``: the clock of real runs."""

    @staticmethod
    def now_ns() -> int:
        return time.monotonic_ns()

    @property
    def simulated(self) -> bool:
        return False


class SimClock:
    """Simulated time that advances only when told to.

    Args:
        start_ns: initial time [ns]; defaults to the monotonic clock now, so that simulated and
            real stamps are comparable in logs.
    """

    def __init__(self, start_ns: int | None = None) -> None:
        self._t = time.monotonic_ns() if start_ns is None else int(start_ns)

    def now_ns(self) -> int:
        return self._t

    def advance(self, seconds: float) -> int:
        """Move time forward by ``seconds`` (>= 0); returns the new time [ns]."""
        if seconds < 0:
            raise ValueError(f"time cannot go backwards ({seconds} s)")
        self._t += int(round(seconds * 1e9))
        return self._t

    @property
    def simulated(self) -> bool:
        return True


MONOTONIC = MonotonicClock()
