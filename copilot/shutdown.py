"""One shutdown path for every stop: SIGINT, SIGTERM and SIGHUP.

``copilot`` installs :data:`SHUTDOWN` for the whole life of a command (:func:`copilot.cli.main`).
What the first signal does depends on what the command said it can do:

- a command running an event loop (``copilot run``, the console) registers a *stop* callback
  with :meth:`Shutdown.stopping_with`: the first signal calls it on that loop's thread, and the
  command then does what its quit does (HOLD, close every open file, stop the devices, write its
  figures) and returns; its exit status becomes 128 + the signal number;
- a command that only defers (:meth:`Shutdown.deferring`, e.g. while it writes its figures after
  the run) notes the signal and carries on to its end;
- any other command (training, an export) is interrupted where it is: :class:`Interrupted` is
  raised in the main thread, unwinding through every ``finally`` (files written to a temporary
  name and renamed only when whole are left as temporaries, never under their final name).

A second signal during that shutdown forces a fast exit: the registered force hooks run (restore
the terminal), child processes are killed, and the process ends at once with 128 + the signal
number. Files that are written under a temporary name and renamed when whole (recordings,
checkpoints, statistics) are therefore never left looking valid when they are not.
"""

from __future__ import annotations

import asyncio
import contextlib
import multiprocessing
import os
import signal
import threading
from collections.abc import Callable, Iterator, Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from _typeshed import ConvertibleToInt

__all__ = [
    "SIGNALS",
    "TERMINAL_SIGNALS",
    "Interrupted",
    "Shutdown",
    "SHUTDOWN",
    "exit_code",
    "shield_children",
    "signal_name",
    "unshield_children",
]

SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def signal_name(signum: int) -> str:
    """``SIGTERM`` for 15 (the number as text for an unknown one)."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return str(signum)


def exit_code(signum: int) -> int:
    """The exit status of a process ended by ``signum``, as the shell reports it: 128 + signum."""
    return 128 + int(signum)


class Interrupted(KeyboardInterrupt):
    """A stop request by signal, raised where a command that cannot stop gracefully was.

    Not an error, so not a :class:`~copilot.errors.CopilotError`: like Ctrl-C's
    ``KeyboardInterrupt`` (which it extends) it must pass every ``except Exception`` on its way
    out, so that nothing mistakes a stop for a failure and carries on.
    """

    def __init__(self, signum: int) -> None:
        self.signum = int(signum)
        super().__init__(signal_name(signum))


class Shutdown:
    """The process's signal handling (one instance, :data:`SHUTDOWN`).

    Attributes:
        signum: the first signal received (None while none came).
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        self._stop: Callable[[int], None] | None = None
        self._defer = 0
        self._force_hooks: list[Callable[[], None]] = []
        self._previous: dict[int, object] = {}

    # ------------------------------------------------------------------ life
    def install(self) -> None:
        """Take over SIGINT, SIGTERM and SIGHUP (main thread only; a no-op elsewhere), and shield
        the child processes started from now on from the terminal's signals (:func:`shield_children`)."""
        if threading.current_thread() is not threading.main_thread():
            return
        shield_children()
        self.signum = None
        for s in SIGNALS:
            self._previous[s] = signal.getsignal(s)
            signal.signal(s, self._handle)

    def uninstall(self) -> None:
        """Give the signals back to their previous handlers."""
        for s, h in self._previous.items():
            signal.signal(s, h)  # type: ignore[arg-type]
        self._previous.clear()
        unshield_children()
        self.signum = None
        self._stop = None
        self._defer = 0
        self._force_hooks.clear()

    @contextlib.contextmanager
    def installed(self) -> Iterator[Shutdown]:
        """:meth:`install` for the block, :meth:`uninstall` after it."""
        self.install()
        try:
            yield self
        finally:
            self.uninstall()

    # ------------------------------------------------------------------ what a command can do
    def set_stop(self, stop: Callable[[int], None], loop: asyncio.AbstractEventLoop | None = None) -> Callable[[], None]:
        """From now on the first signal calls ``stop(signum)`` (on ``loop``'s thread when given,
        through ``call_soon_threadsafe``) instead of interrupting; returns the remover.

        A signal that came before (during start-up) calls ``stop`` at once.
        """

        def call(signum: int) -> None:
            if loop is None:
                stop(signum)
                return
            try:
                loop.call_soon_threadsafe(stop, signum)
            except RuntimeError:  # the loop has closed: the command is past its run
                pass

        previous = self._stop
        self._stop = call

        def remove() -> None:
            if self._stop is call:
                self._stop = previous

        if self.signum is not None:
            call(self.signum)
        return remove

    @contextlib.contextmanager
    def stopping_with(self, stop: Callable[[int], None], loop: asyncio.AbstractEventLoop | None = None) -> Iterator[None]:
        """:meth:`set_stop` for the duration of the block."""
        remove = self.set_stop(stop, loop)
        try:
            yield
        finally:
            remove()

    @contextlib.contextmanager
    def deferring(self) -> Iterator[None]:
        """While the block runs, a first signal is only noted (the command finishes its block and
        then reports it with :meth:`exit_code`)."""
        self._defer += 1
        try:
            yield
        finally:
            self._defer -= 1

    def on_force(self, hook: Callable[[], None]) -> Callable[[], None]:
        """Run ``hook`` before a forced exit (restore the terminal); returns a remover."""
        self._force_hooks.append(hook)

        def remove() -> None:
            with contextlib.suppress(ValueError):
                self._force_hooks.remove(hook)

        return remove

    def exit_code(self, code: int) -> int:
        """``code``, or 128 + the signal number when a signal stopped the command."""
        return exit_code(self.signum) if self.signum is not None else code

    # ------------------------------------------------------------------ the handler
    def _handle(self, signum: int, frame: object) -> None:
        if self.signum is not None:
            self.force(signum)
        self.signum = signum
        if self._stop is not None:
            self._stop(signum)
        elif self._defer == 0:
            raise Interrupted(signum)

    def force(self, signum: int) -> None:
        """The fast exit: force hooks, children killed, ``os._exit(128 + signum)``."""
        with contextlib.suppress(Exception):
            os.write(2, f"copilot: second {signal_name(signum)}: forced exit (open files stay .tmp)\n".encode())
        for hook in reversed(self._force_hooks):
            with contextlib.suppress(Exception):
                hook()
        for pid in _children():
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
        os._exit(exit_code(signum))


TERMINAL_SIGNALS = frozenset({signal.SIGINT, signal.SIGHUP})


def shield_children() -> None:
    """Child processes that multiprocessing starts (spawn, forkserver; the resource tracker too)
    start with SIGINT and SIGHUP blocked.

    A terminal sends Ctrl-C's SIGINT, and SIGHUP when it closes, to the whole foreground process
    group: a MuJoCo or camera child would die of it mid-start (a traceback, a hung start-up) or
    mid-run, while its owner's safe shutdown still needs it. The owner stops its children through
    their pipe (:mod:`copilot.child`), so they need neither signal. A blocked mask is inherited
    through fork and exec; the owner's thread blocks them only while it starts the child (a signal
    meanwhile goes to another thread, or waits the few milliseconds).
    """
    from multiprocessing import util

    if getattr(util.spawnv_passfds, "copilot_shielded", False):
        return
    original = util.spawnv_passfds

    # The signature typeshed gives multiprocessing.util.spawnv_passfds, which this wraps.
    def spawnv_passfds(path: bytes, args: Sequence[ConvertibleToInt], passfds: Sequence[int]) -> int:
        old = signal.pthread_sigmask(signal.SIG_BLOCK, TERMINAL_SIGNALS)
        try:
            return original(path, args, passfds)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)

    spawnv_passfds.copilot_shielded = True  # type: ignore[attr-defined]
    spawnv_passfds.original = original  # type: ignore[attr-defined]
    util.spawnv_passfds = spawnv_passfds


def unshield_children() -> None:
    """Undo :func:`shield_children` (when ``copilot.cli.main`` returns inside a longer process)."""
    from multiprocessing import util

    original = getattr(util.spawnv_passfds, "original", None)
    if original is not None:
        util.spawnv_passfds = original


def _children() -> set[int]:
    """This process's child processes (one being spawned included), less multiprocessing's
    resource tracker: it outlives us to unlink the shared memory that the children held."""
    pids = {p.pid for p in multiprocessing.active_children() if p.pid is not None}
    with contextlib.suppress(OSError):
        for task in os.scandir(f"/proc/{os.getpid()}/task"):
            with contextlib.suppress(OSError), open(os.path.join(task.path, "children")) as f:
                pids.update(int(p) for p in f.read().split())
    with contextlib.suppress(Exception):
        from multiprocessing import resource_tracker

        pids.discard(resource_tracker._resource_tracker._pid)  # type: ignore[attr-defined]
    return pids


SHUTDOWN = Shutdown()
