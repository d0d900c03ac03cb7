"""Periodic timers on absolute deadlines, and the statistics a loop keeps about itself.

asyncio's own timers wake through ``epoll_wait``, whose timeout has a resolution of one millisecond:
a 1 kHz loop built on ``asyncio.sleep`` cannot keep its period. On Linux a periodic ``timerfd``
(CLOCK_MONOTONIC, absolute start, fixed interval) fires on the kernel's schedule: it never drifts,
its file descriptor wakes the event loop within microseconds, and a read returns how many periods
elapsed, which counts overruns exactly. The same timer serves threads with a blocking ``wait``.
Elsewhere a fallback sleeps towards the same absolute deadlines.
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import math
import os
import struct
import sys
import threading
from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from copilot.messages import LoopStats, now_ns

__all__ = ["PeriodicTimer", "LoopMeter", "Ring", "timerfd_available"]

_CLOCK_MONOTONIC = 1
_TFD_NONBLOCK = 0o4000
_TFD_CLOEXEC = 0o2000000
_TFD_TIMER_ABSTIME = 1


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


def _libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        lib = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        lib.timerfd_create.argtypes = [ctypes.c_int, ctypes.c_int]
        lib.timerfd_settime.argtypes = [
            ctypes.c_int,
            ctypes.c_int,
            ctypes.POINTER(_Itimerspec),
            ctypes.POINTER(_Itimerspec),
        ]
        return lib
    except (OSError, AttributeError):
        return None


_LIBC = _libc()


def timerfd_available() -> bool:
    """Whether precise kernel timers are available (Linux)."""
    return _LIBC is not None


def _timespec(ns: int) -> _Timespec:
    return _Timespec(ns // 1_000_000_000, ns % 1_000_000_000)


class PeriodicTimer:
    """A fixed-rate timer whose k-th tick is due at ``start_ns + k * period_ns``.

    Args:
        period_s: period [s].
        start_ns: monotonic time of tick 0 [ns]; default: the next multiple of the period (plus
            ``phase`` periods) at least one period from now.
        phase: offset of the default start on the grid of multiples of the period, in periods
            [0, 1). Loops that share the interpreter (a control loop and a physics thread) are put
            on different phases so that their ticks do not wake at the same instant and queue for
            the GIL behind each other.

    ``wait()`` blocks a thread until the next tick; ``await tick()`` does the same on an asyncio
    loop without blocking it. Both return the number of periods that elapsed since the previous
    return: 1 on time, more when ticks were missed (overruns).
    """

    def __init__(self, period_s: float, start_ns: int | None = None, phase: float = 0.0) -> None:
        if not (period_s > 0.0 and math.isfinite(period_s)):
            raise ValueError(f"period must be a finite number of seconds > 0, got {period_s}")
        if not 0.0 <= phase < 1.0:
            raise ValueError(f"phase must be in [0, 1), got {phase}")
        self.period_ns = p = int(round(period_s * 1e9))
        if start_ns is None:
            start_ns = ((now_ns() + p) // p + 1) * p + int(phase * p)
        self.start_ns = start_ns
        self._next_ns = self.start_ns  # fallback path only
        self._fd = -1
        self._closed = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._waiter: asyncio.Future[None] | None = None
        self._pending = 0
        if _LIBC is not None:
            fd = _LIBC.timerfd_create(_CLOCK_MONOTONIC, _TFD_NONBLOCK | _TFD_CLOEXEC)
            if fd < 0:
                raise OSError(ctypes.get_errno(), "timerfd_create failed")
            spec = _Itimerspec(_timespec(self.period_ns), _timespec(self.start_ns))
            if _LIBC.timerfd_settime(fd, _TFD_TIMER_ABSTIME, ctypes.byref(spec), None) != 0:
                os.close(fd)
                raise OSError(ctypes.get_errno(), "timerfd_settime failed")
            self._fd = fd

    def _read(self) -> int:
        try:
            return cast(int, struct.unpack("=Q", os.read(self._fd, 8))[0])  # "=Q": one unsigned int
        except BlockingIOError:
            return 0

    def wait(self) -> int:
        """Block the calling thread until the next tick; returns the periods elapsed (>= 1)."""
        if self._fd >= 0:
            import select

            while True:
                n = self._read()
                if n:
                    return n
                select.select([self._fd], [], [], self.period_ns * 4e-9)
                if self._closed:
                    return 1
        return self._fallback_wait()

    def _fallback_wait(self) -> int:
        # Sleep towards the absolute deadline; the last stretch is re-checked so the wake is close.
        while True:
            delay = (self._next_ns - now_ns()) * 1e-9
            if delay <= 0:
                break
            threading.Event().wait(delay)
        now = now_ns()
        elapsed = 1 + max(0, (now - self._next_ns) // self.period_ns)
        self._next_ns += elapsed * self.period_ns
        return int(elapsed)

    async def tick(self) -> int:
        """Await the next tick on the running event loop; returns the periods elapsed (>= 1)."""
        if self._fd < 0:
            delay = (self._next_ns - now_ns()) * 1e-9
            if delay > 0:
                await asyncio.sleep(delay)
            return self._fallback_wait()
        n = self._pending + self._read()
        self._pending = 0
        if n:
            return n
        loop = asyncio.get_running_loop()
        if self._loop is not loop:
            # Registered once: re-registering the reader every tick costs more than the tick.
            if self._loop is not None:
                self._loop.remove_reader(self._fd)
            loop.add_reader(self._fd, self._on_ready)
            self._loop = loop
        self._waiter = loop.create_future()
        await self._waiter
        n = self._pending + self._read()
        self._pending = 0
        return max(1, n)

    def _on_ready(self) -> None:
        # Consume the expirations here (epoll is level-triggered) and wake the waiter only for a
        # real expiration: a stale readiness event must not count as a tick.
        n = self._read()
        if n == 0:
            return
        self._pending += n
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    def close(self) -> None:
        """Release the kernel timer. Idempotent."""
        self._closed = True
        if self._loop is not None and self._fd >= 0 and not self._loop.is_closed():
            self._loop.remove_reader(self._fd)
        self._loop = None
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> PeriodicTimer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Ring:
    """A fixed-size ring of numeric samples (no per-sample allocation at 1 kHz)."""

    def __init__(self, size: int, dtype: type = np.int64) -> None:
        self._buf: np.ndarray[Any, np.dtype[Any]] = np.zeros(max(1, size), dtype=dtype)
        self._n = 0

    def append(self, v: float) -> None:
        self._buf[self._n % self._buf.size] = v
        self._n += 1

    def values(self, last: int | None = None) -> np.ndarray:
        """The stored samples (the ``last`` most recent only, when given), in no particular order."""
        n = min(self._n, self._buf.size)
        if last is None or last >= n:
            return self._buf[:n].copy()
        end = self._n % self._buf.size
        if end >= last:
            return self._buf[end - last : end].copy()
        return np.concatenate((self._buf[n - (last - end) : n], self._buf[:end]))

    def __len__(self) -> int:
        return min(self._n, self._buf.size)


@dataclass
class LoopMeter:
    """Measures a loop's periods, work times and overruns over a sliding window.

    Args:
        name: loop name for the published statistics.
        target_hz: configured rate [Hz].
        window: number of recent periods kept for the percentiles.
    """

    name: str
    target_hz: float
    window: int = 20_000

    def __post_init__(self) -> None:
        self._periods = Ring(self.window)
        self._work = Ring(self.window)
        self._last_ns: int | None = None
        self.first_ns: int | None = None
        self.overruns = 0
        self.ticks = 0

    def tick(self, t_ns: int, elapsed_periods: int = 1) -> None:
        """Record a tick that started at ``t_ns``; ``elapsed_periods`` > 1 counts missed ticks."""
        if self._last_ns is not None:
            self._periods.append(t_ns - self._last_ns)
        else:
            self.first_ns = t_ns
        self._last_ns = t_ns
        self.ticks += 1
        self.overruns += max(0, elapsed_periods - 1)

    def work(self, duration_ns: int) -> None:
        """Record how long the tick's own work took [ns]."""
        self._work.append(duration_ns)

    def periods_ms(self, last: int | None = None) -> np.ndarray:
        """The recorded periods [ms] (the ``last`` most recent only, when given)."""
        return self._periods.values(last) * 1e-6

    def stats(self, last: int | None = None) -> LoopStats:
        """The loop's statistics over the window, or over its ``last`` most recent ticks.

        Live publishing asks for a short recent window: percentiles over a long history cost
        milliseconds, which a loop sharing the event loop would feel as jitter.
        """
        p = self.periods_ms(last)
        w = self._work.values(last) * 1e-6
        if p.size:
            p50, p99, pmax = (float(v) for v in np.percentile(p, [50, 99, 100]))
            hz = 1e3 / float(p.mean())
        else:
            p50 = p99 = pmax = hz = 0.0
        w99 = float(np.percentile(w, 99)) if w.size else 0.0
        return LoopStats(
            t_ns=now_ns(),
            name=self.name,
            target_hz=self.target_hz,
            hz=hz,
            period_ms_p50=p50,
            period_ms_p99=p99,
            period_ms_max=pmax,
            overruns=self.overruns,
            ticks=self.ticks,
            work_ms_p99=w99,
        )

    def rate_since_start(self) -> float:
        """Ticks per second since the first tick [Hz] (the drift-free long-run rate)."""
        if self.first_ns is None or self._last_ns is None or self._last_ns == self.first_ns:
            return 0.0
        return (self.ticks - 1) / ((self._last_ns - self.first_ns) * 1e-9)
