"""The writer thread: one file per demo or clip, written behind a bounded queue.

The recorder (on the event loop) only hands :class:`~copilot.recording.episode.Step` values to
:class:`WriterThread`, which never blocks: a full queue drops the step and counts it. Everything
slow happens on the writer's thread: forward kinematics for the poses, deflating the images, HDF5
calls, ``fsync``; the file itself is :class:`~copilot.recording.h5file.EpisodeFile`.
"""

from __future__ import annotations

import os
import threading
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from copilot.errors import RecordingError
from copilot.recording.episode import EpisodeMeta, Kinematics, Step
from copilot.recording.h5file import DiskFull, EpisodeFile, error_reason
from copilot.recording.schema import (
    KIND_DIRS,
    episode_name,
    episode_number,
)
from copilot.recording.space import RESERVE_BYTES, Reserve, free_bytes

__all__ = ["WriterThread", "WriterEvent"]

WRITER_NICE = 10  # the writer thread's nice value: the control loop gets a busy CPU first


def _lower_priority(nice: int) -> None:
    """Give the calling thread a lower CPU priority (Linux: a thread has its own nice value).

    On a busy machine the control loop then gets the CPU first; the writer has its queue's worth
    of time to catch up, and most of its CPU time (deflating) is spent without the GIL.
    """
    if nice <= 0 or not hasattr(os, "setpriority") or not hasattr(threading, "get_native_id"):
        return
    try:
        tid = threading.get_native_id()
        # Relative to the process's own nice level (a run started with `nice -n 10` keeps the gap).
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
    except OSError:
        pass  # not permitted here: the writer runs at the process's priority


def _full(folder: Path) -> bool:
    """Whether the disk under ``folder`` has less room than the reserve (else a reserve that could
    not be made failed for another reason, which opening the episode will name)."""
    try:
        return free_bytes(folder) < RESERVE_BYTES
    except OSError:
        return False


@dataclass(frozen=True, slots=True)
class WriterEvent:
    """What the writer thread reports back to the recorder.

    Attributes:
        episode: the episode's id (given by the recorder at open).
        kind: "demo" or "clip".
        what: "closed" (``path`` is final), "discarded" (nothing worth keeping), or "failed".
        path: the final path ("closed"), else the path it would have had (or None if unknown).
        steps: steps written.
        error: the reason of a failure, or of a file closed by a full disk.
        disk_full: "closed" early because the disk is full (the file is valid and ``truncated``).
    """

    episode: int
    kind: str
    what: str
    path: Path | None = None
    steps: int = 0
    error: str = ""
    disk_full: bool = False


@dataclass(frozen=True, slots=True)
class _Open:
    episode: int
    root: Path
    meta: EpisodeMeta
    pre: tuple[Step, ...]


@dataclass(frozen=True, slots=True)
class _Append:
    step: Step
    episodes: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class _Close:
    episode: int
    reason: str
    dropped: int
    keep_empty: bool


_STOP = object()


class _Inbox:
    """A FIFO whose steps are bounded (control items never are): ``put`` never blocks."""

    def __init__(self, max_steps: int) -> None:
        self._items: deque[Any] = deque()
        self._cond = threading.Condition()
        self.max_steps = max_steps
        self.steps = 0
        self.peak = 0

    def put(self, item: Any, *, bounded: bool) -> bool:
        with self._cond:
            if bounded:
                if self.steps >= self.max_steps:
                    return False
                self.steps += 1
                self.peak = max(self.peak, self.steps)
            self._items.append(item)
            self._cond.notify()
        return True

    def get(self) -> Any:
        with self._cond:
            while not self._items:
                self._cond.wait()
            item = self._items.popleft()
            if isinstance(item, _Append):
                self.steps -= 1
            return item


class WriterThread:
    """Owns the open files and writes them on its own thread.

    Args:
        kin: the pose computations (used on the writer thread only).
        queue_size: steps the writer may fall behind before ``append`` drops steps.
        nice: the thread's nice value (Linux; 0 keeps the process's priority).

    Every method but :meth:`join` returns at once and may be called from the event loop.
    """

    def __init__(self, kin: Kinematics, *, queue_size: int = 256, nice: int = WRITER_NICE) -> None:
        self.kin = kin
        self.nice = nice
        self._inbox = _Inbox(queue_size)
        self._events: deque[WriterEvent] = deque()
        self._files: dict[int, EpisodeFile] = {}
        self._numbers: dict[Path, int] = {}
        self._reserves: dict[Path, Reserve] = {}
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self.dropped = 0
        self.written = 0

    @property
    def depth(self) -> int:
        """Steps waiting to be written."""
        return self._inbox.steps

    @property
    def peak_depth(self) -> int:
        """The largest number of steps that ever waited."""
        return self._inbox.peak

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def start(self) -> None:
        self._thread.start()

    def open(self, episode: int, root: Path, meta: EpisodeMeta, pre: Sequence[Step] = ()) -> None:
        """Open a file for ``episode`` under ``root/<demos|clips>``, starting with the ``pre`` steps."""
        self._inbox.put(_Open(episode, root, meta, tuple(pre)), bounded=False)

    def append(self, step: Step, episodes: tuple[int, ...]) -> bool:
        """Queue ``step`` for the open ``episodes``; False when the queue was full (the step is dropped)."""
        if self._inbox.put(_Append(step, episodes), bounded=True):
            return True
        self.dropped += 1
        return False

    def close(self, episode: int, *, reason: str, dropped: int = 0, keep_empty: bool = False) -> None:
        """Close ``episode``; a file without a step of its own (only pre steps) is discarded."""
        self._inbox.put(_Close(episode, reason, dropped, keep_empty), bounded=False)

    def stop(self) -> None:
        """Finish everything queued, then end the thread (open files are closed as "shutdown")."""
        self._inbox.put(_STOP, bounded=False)

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the thread to end (blocking: call it from a worker thread); True if it did."""
        if self._thread.is_alive():
            self._thread.join(timeout)
        return not self._thread.is_alive()

    def events(self) -> list[WriterEvent]:
        """Events since the last call (deque pops are atomic across threads)."""
        out = []
        while self._events:
            out.append(self._events.popleft())
        return out

    # ------------------------------------------------------------------ writer thread
    def _run(self) -> None:
        _lower_priority(self.nice)
        while True:
            item = self._inbox.get()
            if item is _STOP:
                break
            try:
                self._handle(item)
            except Exception as err:  # noqa: BLE001 - a dying writer must report, never vanish
                self._fail_all(f"writer thread error: {type(err).__name__}: {err}")
        for episode in list(self._files):
            self._close(_Close(episode, "shutdown", 0, False))
        for reserve in self._reserves.values():
            reserve.release()  # the session is over: nothing is left to close

    def _handle(self, item: Any) -> None:
        if isinstance(item, _Append):
            for episode in item.episodes:
                f = self._files.get(episode)
                if f is not None:
                    self._guard(episode, lambda f=f: f.append(item.step))
            self.written += 1
        elif isinstance(item, _Open):
            self._open(item)
        elif isinstance(item, _Close):
            self._close(item)

    def _open(self, item: _Open) -> None:
        kind = item.meta.kind
        # The room to close a file on a full disk: held beside the episodes, freed when a write
        # meets ENOSPC (copilot.recording.space).
        reserve = self._reserves.setdefault(item.root, Reserve(item.root))
        if not reserve.ensure() and _full(item.root):
            err = f"{item.root}: disk full: no room for the {reserve.size // 1024} KiB a recording keeps in reserve"
            self._events.append(WriterEvent(item.episode, kind, "failed", error=err))
            return
        try:
            folder = item.root / KIND_DIRS[kind]
            path = folder / episode_name(kind, self._next_number(folder))
            f = EpisodeFile(path, item.meta, self.kin, on_full=reserve.release)
            f.open()
            self._files[item.episode] = f
            for step in item.pre:
                f.append(step, pre=True)
        except DiskFull as err:
            self._disk_full(item.episode, str(err))
        except RecordingError as err:
            self._files.pop(item.episode, None)
            self._events.append(WriterEvent(item.episode, kind, "failed", error=str(err)))

    def _next_number(self, folder: Path) -> int:
        """1 + the largest number in ``folder`` (closed or ``.tmp``), scanned once per folder."""
        if folder not in self._numbers:
            try:
                names = os.listdir(folder)
            except FileNotFoundError:
                names = []
            except OSError as err:
                raise RecordingError(f"{folder}: cannot list the recording directory: {error_reason(err)}") from err
            numbers = [episode_number(name) for name in names]
            self._numbers[folder] = max([k for k in numbers if k is not None], default=0)
        self._numbers[folder] += 1
        return self._numbers[folder]

    def _close(self, item: _Close) -> None:
        f = self._files.pop(item.episode, None)
        if f is None:
            return  # it failed earlier, and that was reported
        kind = f.meta.kind
        if not item.keep_empty and f.steps == f.pre_steps:
            f.abort()
            self._events.append(WriterEvent(item.episode, kind, "discarded", f.path, f.steps))
            return
        try:
            path = f.close(reason=item.reason, dropped=item.dropped)
        except RecordingError as err:
            self._events.append(WriterEvent(item.episode, kind, "failed", f.path, f.steps, str(err)))
            return
        self._events.append(WriterEvent(item.episode, kind, "closed", path, f.steps))

    def _guard(self, episode: int, action: Any) -> None:
        try:
            action()
        except DiskFull as err:
            self._disk_full(episode, str(err))
        except RecordingError as err:
            f = self._files.pop(episode)
            f.abort()
            self._events.append(WriterEvent(episode, f.meta.kind, "failed", f.path, f.steps, str(err)))

    def _disk_full(self, episode: int, error: str) -> None:
        """The disk is full: close ``episode`` with its steps so far, then every other open file
        (they share the disk), each marked ``truncated``; the recorder stops on the events."""
        order = [episode] + [e for e in self._files if e != episode]
        for e in order:
            f = self._files.pop(e, None)
            if f is None:
                continue
            why = error if e == episode else f"{f.path}: closed early: {error}"
            try:
                path = f.close(reason="disk full", truncated=True)
            except RecordingError as err:
                self._events.append(WriterEvent(e, f.meta.kind, "failed", f.path, f.steps, f"{why}; then {err}"))
                continue
            self._events.append(WriterEvent(e, f.meta.kind, "closed", path, f.steps, why, disk_full=True))

    def _fail_all(self, error: str) -> None:
        for episode, f in list(self._files.items()):
            f.abort()
            self._events.append(WriterEvent(episode, f.meta.kind, "failed", f.path, f.steps, error))
        self._files.clear()
