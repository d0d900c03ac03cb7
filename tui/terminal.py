"""The console's terminal, which can vanish under it: a closed window, a dropped ssh session.

Textual writes the screen from a thread of its own through a queue of 30 writes. When the terminal
is gone every write fails with EIO; the thread dies of the first one, the queue fills, and the
next write the app makes (the safe quit's last screen, the reset that leaves the alternate screen)
waits on it forever: the arm is held, the files are closed, but the process never exits.

:func:`hangup_safe` gives a driver an output that swallows writes to a terminal that is gone and
says so once, so the console can quit safely as on SIGHUP, whether or not that signal ever comes
(a process outside the terminal's foreground group does not get it).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import IO, Any

from textual.driver import Driver

__all__ = ["TerminalOutput", "hangup_safe"]


class TerminalOutput:
    """A text stream that writes to ``file`` until the first OSError, then drops everything.

    ``on_lost`` is called once, from the thread whose write failed.
    """

    def __init__(self, file: IO[str], on_lost: Callable[[], None]) -> None:
        self._file = file
        self._on_lost = on_lost
        self._lock = threading.Lock()
        self.lost = False

    def write(self, text: str) -> int:
        if not self.lost:
            try:
                return self._file.write(text)
            except OSError:  # EIO after a hangup, EPIPE, ENXIO: the terminal will not come back
                self._lose()
        return len(text)

    def flush(self) -> None:
        if not self.lost:
            try:
                self._file.flush()
            except OSError:
                self._lose()

    def fileno(self) -> int:
        return self._file.fileno()

    def isatty(self) -> bool:
        return True

    def _lose(self) -> None:
        with self._lock:
            if self.lost:
                return
            self.lost = True
        self._on_lost()


def hangup_safe(base: type[Driver], on_lost: Callable[[], None]) -> type[Driver]:
    """``base`` with its output (the ``_file`` that Textual's terminal drivers write the screen
    to) behind a :class:`TerminalOutput`; a driver without one (the headless driver of tests)
    is returned as it is."""

    class HangupSafeDriver(base):  # type: ignore[valid-type,misc]
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            file = getattr(self, "_file", None)
            if file is not None:
                self._file = TerminalOutput(file, on_lost)

    HangupSafeDriver.__name__ = HangupSafeDriver.__qualname__ = f"HangupSafe{base.__name__}"
    return HangupSafeDriver
