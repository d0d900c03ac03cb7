"""What every device child process (MuJoCo physics, render cameras, the Franka RT loop and Hand)
shares with its owner: errors sent back over the pipe, and the stop request.

A child reports its start-up failure by sending the exception itself, so the owner re-raises the
very ``DeviceError`` (or ``ConnectionLost``, ...) the in-process driver would; an exception that
does not pickle (a binding's own type) travels as a ``DeviceError`` with its text.

The owner ends a child by sending ``"shutdown"``; the pipe's end-of-file (the owner died) means
the same, so a child never outlives its owner running an arm.
"""

from __future__ import annotations

import asyncio
import multiprocessing as mp
import pickle
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any, Protocol

from copilot.errors import DeviceError, DeviceTimeout

__all__ = [
    "portable",
    "listen_for_shutdown",
    "Opened",
    "serve_child",
    "answer_request",
    "await_start",
    "await_reply",
    "end_process",
    "start_off_loop",
    "shut_down",
]


def portable(err: BaseException) -> BaseException:
    """``err`` if it survives pickling (the pipe to the owner), else a DeviceError with its text."""
    try:
        pickle.loads(pickle.dumps(err))
        return err
    except Exception:  # noqa: BLE001 - any failure to round-trip means "send the text"
        return DeviceError(f"{type(err).__name__}: {err}")


def _listen(conn: Connection, on_stop: Callable[[], None]) -> None:
    try:
        while conn.recv() != "shutdown":
            pass
    except (EOFError, OSError):
        pass
    on_stop()


def listen_for_shutdown(conn: Connection, on_stop: Callable[[], None], name: str) -> threading.Thread:
    """Start a daemon thread that blocks on ``conn`` until ``"shutdown"`` or end-of-file, then
    calls ``on_stop`` (which must only signal: it runs on that thread)."""
    t = threading.Thread(target=_listen, args=(conn, on_stop), name=name, daemon=True)
    t.start()
    return t


class _Closable(Protocol):
    def close(self) -> None: ...


@dataclass(frozen=True)
class Opened:
    """What a child's set-up hands :func:`serve_child`.

    Attributes:
        value: sent to the owner with ``"opened"`` (what its :func:`await_start` returns).
        stop: asks the work to end; called on the listener thread, so it must only signal.
        run: the work, until ``stop`` took effect; what it returns goes back with ``"closed"``.
    """

    value: Any
    stop: Callable[[], None]
    run: Callable[[], Any]


def serve_child(conn: Connection, name: str, open_: Callable[[list[_Closable]], Opened]) -> None:
    """The life of a device child that works until told to stop (the Franka RT loop, the Hand).

    ``open_`` sets up (connects the device) and appends whatever must be closed at the end
    (shared-memory blocks) to the list it is given, as it makes them: a set-up that fails half
    way still closes what it made. Its failure, whatever it is, goes to the owner as
    ``("error", exc)``; otherwise the owner gets ``("opened", value)``, a listener thread waits
    for ``"shutdown"`` (or the owner's death) to call ``stop``, and ``run``'s result goes back as
    ``("closed", result)`` if the owner is still there.
    """
    # Ctrl-C reaches the whole process group; the owner decides when the device stops.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    made: list[_Closable] = []
    try:
        try:
            opened = open_(made)
        except BaseException as err:  # noqa: BLE001 - the owner must learn why, whatever it was
            conn.send(("error", portable(err)))
            return
        listen_for_shutdown(conn, opened.stop, f"{name}-listener")
        conn.send(("opened", opened.value))
        result = opened.run()
        try:
            conn.send(("closed", result))
        except OSError:
            pass  # the owner is gone
    finally:
        for thing in made:
            thing.close()
        conn.close()


def answer_request(conn: Connection, handle: Callable[[str, tuple[Any, ...]], Any]) -> str | None:
    """Answer one ``(rid, op, args)`` request on ``conn`` with ``(rid, "ok", handle(op, args))``,
    or ``(rid, "error", exc)`` when ``handle`` raises (the caller re-raises it).

    Returns the request's ``op``, or None when the owner is gone (its end of the pipe closed).
    """
    try:
        rid, op, args = conn.recv()
    except (EOFError, OSError):
        return None
    try:
        reply: tuple[str, Any] = ("ok", handle(op, args))
    except Exception as err:  # noqa: BLE001 - every failure goes back to the caller
        reply = ("error", portable(err))
    try:
        conn.send((rid, *reply))
    except (OSError, ValueError):
        return None
    return str(op)


def await_start(
    conn: Connection, proc: mp.process.BaseProcess, what: str, *, timeout: float, join_s: float, doing: str = "start"
) -> Any:
    """The child's start-up reply: the value of its ``(status, value)`` message, after which the
    owner may use it; an ``("error", exc)`` message re-raises ``exc``.

    Args:
        what: the child in messages ("franka: the RT process").
        doing: what the timeout message says it did not do ("start", "connect", ...).

    Raises:
        DeviceTimeout: no reply within ``timeout`` [s].
        DeviceError: the child exited before replying (joined for ``join_s`` [s] for its code).
    """
    if not conn.poll(timeout):
        raise DeviceTimeout(f"{what} did not {doing} within {timeout} s")
    try:
        status, value = conn.recv()
    except EOFError:
        proc.join(join_s)
        raise DeviceError(f"{what} exited (code {proc.exitcode}) during start-up") from None
    if status == "error":
        raise value
    return value


def await_reply(conn: Connection, status: str, timeout: float) -> tuple[bool, Any]:
    """Wait up to ``timeout`` [s] for a ``(status, value)`` message, skipping others.

    Returns (True, value), or (False, None) when none came in time or the child died meanwhile.
    """
    deadline = time.monotonic() + timeout
    try:
        while (left := deadline - time.monotonic()) > 0 and conn.poll(left):
            got, value = conn.recv()
            if got == status:
                return True, value
    except (EOFError, OSError):
        pass  # it died meanwhile: the owner's join decides
    return False, None


def end_process(proc: mp.process.BaseProcess, join_s: float, kill_s: float) -> bool:
    """Join a child that was asked to stop for ``join_s`` [s]; one that will not go is terminated,
    then killed (``kill_s`` [s] each). Returns True when it had to be forced."""
    proc.join(join_s)
    if not proc.is_alive():
        return False
    proc.terminate()
    proc.join(kill_s)
    if proc.is_alive():
        proc.kill()
        proc.join()
    return True


async def start_off_loop(start: Callable[[], object], stop: Callable[[], object]) -> None:
    """Run a blocking ``start`` (which spawns a child and waits for it) on a worker thread; if it
    fails or the caller is cancelled meanwhile, ``stop`` ends whatever it started before the
    error propagates.

    A thread cannot be interrupted: on cancellation the start is left to finish (it is bounded by
    its own timeout), then stopped, so a cancelled ``connect()`` never leaves a child behind.
    ``stop`` must be idempotent and safe after a failed or partial start.
    """
    loop = asyncio.get_running_loop()
    finished = threading.Event()

    def run() -> None:
        try:
            start()
        finally:
            finished.set()

    def stop_when_finished() -> None:
        finished.wait()
        stop()

    try:
        await asyncio.shield(loop.run_in_executor(None, run))
    except BaseException:
        await asyncio.shield(loop.run_in_executor(None, stop_when_finished))
        raise


def shut_down(conn: Connection | None, proc: mp.process.BaseProcess | None, join_s: float) -> bool:
    """Ask a child to stop (``"shutdown"`` on its pipe), join it (terminated, then killed, if it
    will not go: :func:`end_process`), and close the pipe. Either may be None (never started or
    already gone). Returns True when the child had to be forced."""
    if conn is not None:
        try:
            conn.send("shutdown")
        except (OSError, ValueError):
            pass  # it is gone, or the pipe is closed: the join decides
    forced = end_process(proc, join_s, join_s) if proc is not None else False
    if conn is not None:
        conn.close()
    return forced
