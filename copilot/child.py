"""What every device child process (MuJoCo physics, render cameras, the Franka RT loop and Hand)
shares with its owner: errors sent back over the pipe, and the stop request.

A child reports its start-up failure by sending the exception itself, so the owner re-raises the
very ``DeviceError`` (or ``ConnectionLost``, ...) the in-process driver would; an exception that
does not pickle (a binding's own type) travels as a ``DeviceError`` with its text.

The owner ends a child by sending ``"shutdown"``; the pipe's end-of-file (the owner died) means
the same, so a child never outlives its owner running an arm.
"""

from __future__ import annotations

import pickle
import threading
from multiprocessing.connection import Connection
from typing import Callable

from copilot.errors import DeviceError

__all__ = ["portable", "listen_for_shutdown"]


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
