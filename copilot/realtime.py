"""How the OS schedules the control loop, the physics beside it, and the work that must yield.

A 1 kHz loop on a general-purpose kernel keeps its period only while nothing else wants its core.
A live fine-tune (or any CPU hog) at the same priority takes its fair share of every core, and
the loop then misses ticks by whole scheduler slices (milliseconds). Three things keep it whole:

- **SCHED_FIFO** for the control loop's thread (:func:`request_realtime`, from ``[loops]
  realtime``, ``priority``) and the simulated physics process it reads: an RT thread runs as soon
  as it wakes, before every normal task. The request carries ``SCHED_RESET_ON_FORK``: threads and
  processes started from the loop's thread afterwards (executor threads, spawned children) start
  at normal priority and ask for their own, so nothing inherits a priority by accident.
  Where it is not permitted (no root, no CAP_SYS_NICE, no ``rtprio`` limit) ``"auto"`` carries on
  with one warning line naming the fix, ``"required"`` raises :class:`RealtimeRefused`.
- **Background work yields** (:func:`yield_background`): the fine-tune process and the inference
  workers run at ``SCHED_BATCH`` (or ``SCHED_IDLE``) plus a niceness, with
  :func:`background_threads` torch threads, so a core is left for the loop.
- **No collector pauses inside a tick** (:class:`SlackCollector`): the start-up heap is frozen,
  automatic collection is off while the loop runs, and the generations are collected in the slack
  after a tick's work when the next deadline is far enough away.

Everything here is Linux system calls through :mod:`os` (and ``mlockall`` through ctypes); on other
systems the requests report themselves refused.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from copilot.errors import ConfigError

__all__ = [
    "RealtimeStatus",
    "RealtimeRefused",
    "RealtimeSection",
    "request_realtime",
    "restore",
    "yield_background",
    "background_threads",
    "cpu_plan",
    "CpuPlan",
    "SlackCollector",
    "HOW_TO_GRANT",
    "current_policy",
    "refusal_text",
    "warn_refused",
    "helper_thread",
    "as_helper",
]

HOW_TO_GRANT = (
    "run as root, or grant CAP_SYS_NICE (setcap cap_sys_nice+ep on the python binary), or add "
    "'@realtime - rtprio 99' and '@realtime - memlock unlimited' to /etc/security/limits.conf and "
    "join the realtime group (docs/hardware.md, 'Real-time scheduling')"
)
MODES = ("auto", "off", "required")
_MCL_CURRENT, _MCL_FUTURE = 1, 2
_POLICY_NAMES = {
    getattr(os, "SCHED_OTHER", 0): "other",
    getattr(os, "SCHED_FIFO", 1): "fifo",
    getattr(os, "SCHED_RR", 2): "rr",
    getattr(os, "SCHED_BATCH", 3): "batch",
    getattr(os, "SCHED_IDLE", 5): "idle",
}


class RealtimeRefused(ConfigError):
    """``realtime = "required"`` (or ``mlockall``) and the system refused; the message says how to grant it."""


@dataclass(frozen=True, slots=True)
class RealtimeStatus:
    """What a thread got from :func:`request_realtime`.

    Attributes:
        realtime: True when the thread runs SCHED_FIFO.
        policy: the thread's scheduling policy afterwards ("fifo", "other", ...).
        priority: its RT priority [1-99]; 0 for a normal policy.
        cpus: the CPUs the thread may run on afterwards (sorted ids; empty where unknown).
        mlocked: True when the process's memory is locked (``mlockall``).
        reason: why realtime is off ("off" by configuration, or the refusal); None when granted.
    """

    realtime: bool
    policy: str
    priority: int
    cpus: tuple[int, ...] = ()
    mlocked: bool = False
    reason: str | None = None

    def as_dict(self) -> dict[str, object]:
        return {
            "realtime": self.realtime,
            "policy": self.policy,
            "priority": self.priority,
            "cpus": list(self.cpus),
            "mlocked": self.mlocked,
            "reason": self.reason,
        }


@dataclass(frozen=True, slots=True)
class CpuPlan:
    """Which CPUs each part may use (empty tuple: not pinned).

    Attributes:
        control: CPUs of the control loop's thread (CPU ids).
        physics: CPUs of the physics process (CPU ids).
        background: CPUs of the fine-tune and inference processes (CPU ids).
    """

    control: tuple[int, ...] = ()
    physics: tuple[int, ...] = ()
    background: tuple[int, ...] = ()


def _available_cpus() -> tuple[int, ...]:
    try:
        return tuple(sorted(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return ()


def cpu_plan(affinity: str = "auto", cpus: tuple[int, ...] | None = None) -> CpuPlan:
    """The pinning ``affinity`` gives on ``cpus`` (default: the CPUs this process may use).

    With 4 or more CPUs the control loop gets the last one, the physics the one before and the
    background work the rest; with fewer there is no core to spare and nothing is pinned (the RT
    policy alone lets the loop preempt whatever runs where it wakes).
    """
    if affinity not in ("auto", "off"):
        raise ConfigError(f"affinity: must be auto or off, got {affinity!r}")
    cpus = _available_cpus() if cpus is None else tuple(sorted(cpus))
    if affinity == "off" or len(cpus) < 4:
        return CpuPlan()
    return CpuPlan(control=(cpus[-1],), physics=(cpus[-2],), background=cpus[:-2])


def current_policy() -> tuple[str, int]:
    """The calling thread's scheduling policy name and RT priority."""
    try:
        pol = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
        prio = os.sched_getparam(0).sched_priority
    except (AttributeError, OSError):
        return "other", 0
    return _POLICY_NAMES.get(pol, str(pol)), prio


def _libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    except OSError:
        return None


def _mlockall() -> str | None:
    """Lock the process's pages; None on success, else the reason."""
    lib = _libc()
    if lib is None or not hasattr(lib, "mlockall"):
        return "mlockall is not available on this system"
    if lib.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        return f"mlockall refused: {os.strerror(err)}"
    return None


def _munlockall() -> None:
    lib = _libc()
    if lib is not None and hasattr(lib, "munlockall"):
        lib.munlockall()


def _warn(line: str) -> None:
    print(f"copilot: warning: {line}", file=sys.stderr, flush=True)


@dataclass(frozen=True, slots=True)
class _Saved:
    policy: int
    priority: int
    cpus: tuple[int, ...]
    mlocked: bool


def _save() -> _Saved | None:
    try:
        return _Saved(os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, _available_cpus(), False)
    except (AttributeError, OSError):
        return None


def request_realtime(
    mode: str = "auto",
    priority: int = 50,
    *,
    mlock: bool = False,
    cpus: tuple[int, ...] = (),
    what: str = "control loop",
    warn: Callable[[str], None] | None = _warn,
) -> RealtimeStatus:
    """Ask for SCHED_FIFO at ``priority`` for the calling thread (and ``mlockall``, and pin it to
    ``cpus`` when given).

    ``mode`` "off" asks for nothing; "auto" reports a refusal through ``warn`` (one line naming
    ``what`` and how to grant it; None: silent) and returns ``realtime=False``; "required" raises.

    Raises:
        RealtimeRefused: ``mode="required"`` and SCHED_FIFO or the memory lock was refused.
        ConfigError: ``mode`` or ``priority`` is not valid.
    """
    if mode not in MODES:
        raise ConfigError(f"realtime: must be auto, off or required, got {mode!r}")
    if isinstance(priority, bool) or not isinstance(priority, int) or not 1 <= priority <= 99:
        raise ConfigError(f"priority: must be an integer in [1, 99], got {priority!r}")
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
        except (AttributeError, OSError, ValueError) as err:
            if warn is not None:
                _warn_once(warn, f"{what}: CPU affinity {list(cpus)} refused ({err}); not pinned")
    if mode == "off":
        pol, prio = current_policy()
        return RealtimeStatus(pol == "fifo", pol, prio, _available_cpus(), False, "off")
    reason: str | None = None
    try:
        flags = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
        os.sched_setscheduler(0, flags, os.sched_param(priority))
    except PermissionError as err:
        reason = f"SCHED_FIFO refused ({os.strerror(err.errno or 1)})"
    except AttributeError:
        reason = "SCHED_FIFO is not available on this system"
    except OSError as err:
        reason = f"SCHED_FIFO refused ({err})"
    mlocked = False
    if reason is None and mlock:
        why = _mlockall()
        if why is not None:
            reason = why
        else:
            mlocked = True
    pol, prio = current_policy()
    if reason is not None:
        if mode == "required":
            raise RealtimeRefused(f'[loops] realtime = "required": {refusal_text(what, reason)}')
        if warn is not None:
            _warn_once(warn, refusal_text(what, reason))
    return RealtimeStatus(pol == "fifo", pol, prio, _available_cpus(), mlocked, reason)


def refusal_text(what: str, reason: str) -> str:
    """The one warning line for a refused request."""
    if reason.startswith("mlockall"):
        effect = "its memory is not locked (a page fault can stall a tick)"
    else:
        effect = "it runs at normal priority and may miss ticks under load"
    return f"{what}: {reason}; {effect}. To grant it: {HOW_TO_GRANT}"


def warn_refused(status: RealtimeStatus, what: str, warn: Callable[[str], None] = _warn) -> None:
    """Print the warning line for ``status`` (a child's, reported back) unless it was granted or
    turned off; once per distinct line and process."""
    if status.reason is not None and status.reason != "off":
        _warn_once(warn, refusal_text(what, status.reason))


_WARNED: set[str] = set()


def _warn_once(warn: Callable[[str], None], text: str) -> None:
    """One line per distinct refusal and process: a second controller in a process repeats nothing."""
    if text not in _WARNED:
        _WARNED.add(text)
        warn(text)


def restore(saved: object) -> None:
    """Put back what :class:`RealtimeSection` saved (lowering a priority is always permitted)."""
    if not isinstance(saved, _Saved):
        return
    try:
        os.sched_setscheduler(0, saved.policy, os.sched_param(saved.priority))
    except (AttributeError, OSError):
        pass
    if saved.cpus:
        try:
            os.sched_setaffinity(0, saved.cpus)
        except (AttributeError, OSError):
            pass


# Threads of this process that the control loop waits on within a tick (a device's reader thread
# that takes the GIL to publish a state). A normal-priority thread holding the GIL while a busy
# machine keeps it off the CPU stalls the SCHED_FIFO loop behind it (a priority inversion): while a
# section is active, these run SCHED_FIFO one priority below the loop. native thread id -> saved.
_HELPERS: dict[int, tuple[int, int] | None] = {}
_ACTIVE: list[int] = []  # the priorities of the sections active in this process, innermost last


def _raise_helper(tid: int, priority: int) -> tuple[int, int] | None:
    try:
        saved = (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority)
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(max(1, priority - 1)))
        return saved
    except (AttributeError, OSError):
        return None


def _lower_helper(tid: int, saved: tuple[int, int] | None) -> None:
    if saved is None:
        return
    try:
        os.sched_setscheduler(tid, saved[0], os.sched_param(saved[1]))
    except (AttributeError, OSError):
        pass  # the thread has ended


class helper_thread:
    """``with helper_thread():`` around the body of a thread the control loop waits on (a device
    reader): while the loop runs SCHED_FIFO (a :class:`RealtimeSection` is active, now or later)
    the thread runs SCHED_FIFO one priority below it, and back at its own policy afterwards."""

    def __enter__(self) -> helper_thread:
        import threading

        self._tid = threading.get_native_id()
        _HELPERS[self._tid] = _raise_helper(self._tid, _ACTIVE[-1]) if _ACTIVE else None
        return self

    def __exit__(self, *exc: object) -> None:
        saved = _HELPERS.pop(self._tid, None)
        _lower_helper(self._tid, saved)


def as_helper(fn: Callable[[], None]) -> Callable[[], None]:
    """``fn`` run inside :class:`helper_thread` (a thread target the control loop waits on)."""

    def run() -> None:
        with helper_thread():
            fn()

    return run


class RealtimeSection:
    """``with RealtimeSection(...) as status:`` requests realtime for the calling thread and
    restores its previous policy, priority, CPU set (and unlocks memory it locked) on exit: a
    controller run inside a longer-lived process (the console, a test) leaves it as it was.

    The arguments are :func:`request_realtime`'s.
    """

    def __init__(self, mode: str = "auto", priority: int = 50, **kwargs: object) -> None:
        self._args = (mode, priority)
        self._kwargs = kwargs
        self._saved: _Saved | None = None
        self.status: RealtimeStatus | None = None

    def __enter__(self) -> RealtimeStatus:
        self._saved = _save()
        self.status = request_realtime(*self._args, **self._kwargs)  # type: ignore[arg-type]
        self._raised = self.status.realtime and not _ACTIVE
        if self.status.realtime:
            _ACTIVE.append(self.status.priority)
            if self._raised:
                for tid in list(_HELPERS):
                    _HELPERS[tid] = _raise_helper(tid, self.status.priority)
        return self.status

    def __exit__(self, *exc: object) -> None:
        if self.status is not None and self.status.realtime:
            _ACTIVE.pop()
            if self._raised:
                for tid, saved in list(_HELPERS.items()):
                    _lower_helper(tid, saved)
                    _HELPERS[tid] = None
        if self.status is not None and self.status.mlocked:
            _munlockall()
        restore(self._saved)


def yield_background(nice: int = 10, *, policy: str = "batch", cpus: tuple[int, ...] = ()) -> dict[str, object]:
    """Make this process yield to the loop, all its threads: drop any RT policy, take ``policy``
    ("batch", "idle" or "other"), ``nice`` more niceness than now, and ``cpus`` when given. A
    part the system refuses is skipped (each is permitted without privileges); returns what the
    calling thread got (``policy``, ``nice``: its niceness now, ``cpus``).

    Raises:
        ConfigError: ``policy`` is not one of the three.
    """
    names = {
        "batch": getattr(os, "SCHED_BATCH", None),
        "idle": getattr(os, "SCHED_IDLE", None),
        "other": getattr(os, "SCHED_OTHER", None),
    }
    if policy not in names:
        raise ConfigError(f"policy: must be batch, idle or other, got {policy!r}")
    got: dict[str, object] = {"policy": "other", "nice": 0}
    pol = names[policy]
    try:
        base = os.getpriority(os.PRIO_PROCESS, 0)
    except (AttributeError, OSError):
        base = 0
    target = min(19, base + max(0, nice))
    # Every thread of the process: on Linux the policy, the niceness and the CPU set are per
    # thread, and a library may have started threads already (torch's pool, a queue's feeder).
    for tid in _threads():
        if pol is not None:
            try:
                os.sched_setscheduler(tid, pol, os.sched_param(0))
            except (AttributeError, OSError):
                pass
        try:
            os.setpriority(os.PRIO_PROCESS, tid, target)
        except (AttributeError, OSError):
            pass
        if cpus:
            try:
                os.sched_setaffinity(tid, cpus)
            except (AttributeError, OSError, ValueError):
                pass
    try:
        got["nice"] = os.getpriority(os.PRIO_PROCESS, 0)
    except (AttributeError, OSError):
        pass
    got["policy"] = current_policy()[0]
    got["cpus"] = list(_available_cpus())
    return got


def _threads() -> list[int]:
    """This process's thread ids (the calling thread's first; 0 where /proc is not there)."""
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except (OSError, ValueError):
        return [0]
    import threading

    me = threading.get_native_id()
    return [me] + [t for t in tids if t != me]


def background_threads(requested: int | None = None, *, keep: int = 1) -> int:
    """Threads a background process should give torch: ``requested`` at most, and never more than
    the CPUs it may use minus ``keep`` (the loop's core), at least 1."""
    n = len(_available_cpus()) or (os.cpu_count() or 1)
    limit = max(1, n - keep)
    return limit if requested is None else max(1, min(int(requested), limit))


@dataclass
class SlackCollector:
    """The garbage collector run only in a loop's slack.

    ``start()`` freezes the heap allocated so far (it is never scanned again) and disables
    automatic collection; after each tick's work the loop calls ``after(now_ns, deadline_ns)``,
    which collects the youngest generation that is due (by the collector's own thresholds) when at
    least ``margin_ns`` remain before the next deadline, and otherwise leaves it for a later
    tick; ``stop()`` restores automatic collection (and unfreezes). A generation that stays due
    for ``force_after`` ticks without slack is collected anyway: memory stays bounded.

    Attributes:
        margin_ns: the least time before the next deadline for a collection [ns].
        force_after: ticks a due collection may wait for slack [ticks].
        collections: collections made, per generation [-].
        forced: collections made without the margin [-].
        max_ns: the longest collection [ns].
    """

    margin_ns: int = 300_000
    force_after: int = 10_000
    collections: list[int] = field(default_factory=lambda: [0, 0, 0])
    forced: int = 0
    max_ns: int = 0
    _was_enabled: bool = False
    _due_since: int = 0
    _active: bool = False

    def start(self) -> None:
        if self._active:
            return
        self._was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        self._active = True

    def stop(self) -> None:
        if not self._active:
            return
        self._active = False
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()

    def after(self, now_ns: int, deadline_ns: int) -> int:
        """Collect if due and there is slack; returns the generation collected, or -1."""
        c0, c1, c2 = gc.get_count()
        t0, t1, t2 = gc.get_threshold()
        if c2 > t2 > 0:
            gen = 2
        elif c1 > t1 > 0:
            gen = 1
        elif c0 > t0 > 0:
            gen = 0
        else:
            self._due_since = 0
            return -1
        if deadline_ns - now_ns < self.margin_ns:
            self._due_since += 1
            if self._due_since < self.force_after:
                return -1
            self.forced += 1
        self._due_since = 0
        start = time.perf_counter_ns()
        gc.collect(gen)
        took = time.perf_counter_ns() - start
        if took > self.max_ns:
            self.max_ns = took
        self.collections[gen] += 1
        return gen

    def as_dict(self) -> dict[str, object]:
        return {"collections": list(self.collections), "forced": self.forced, "max_us": round(self.max_ns / 1e3, 1)}
