"""Progress of a long run on stderr: a rich bar on a terminal, plain lines everywhere else.

A run under ``nohup``, in CI or with stderr sent to a file cannot show a bar (rich then writes
nothing until the end), so there it prints one line when a phase starts, one per episode, one when
a phase ends, and a heartbeat line at least every ``heartbeat_s`` naming what is running, so that
a log never goes quiet for longer than that.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import IO, Any

__all__ = ["Progress", "HEARTBEAT_S"]

HEARTBEAT_S = 30.0  # at most this long without a line in plain mode [s]


class Progress:
    """Phases of a run, each with a count of items (episodes, training jobs).

    Args:
        enabled: False prints nothing at all.
        stream: where to write (stderr by default).
        plain: plain lines instead of a bar; None decides by whether ``stream`` is a terminal.
        heartbeat_s: the longest silence in plain mode [s].
    """

    def __init__(
        self, enabled: bool, *, stream: IO[str] | None = None, plain: bool | None = None, heartbeat_s: float = HEARTBEAT_S
    ) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.plain = (not _is_terminal(self.stream)) if plain is None else plain
        self.heartbeat_s = heartbeat_s
        self.totals: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self.texts: dict[str, str] = {}
        self.active: dict[str, float] = {}  # key -> when it started [s, monotonic]
        self._t0 = time.monotonic()
        self._last_line = self._t0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._beat: threading.Thread | None = None
        self.bar: Any = None
        self.ids: dict[str, Any] = {}
        if enabled and not self.plain:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn
            from rich.progress import Progress as Bar

            self.bar = Bar(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[info]}"),
                TimeElapsedColumn(),
                console=Console(file=self.stream),
            )

    # ------------------------------------------------------------------------- lifetime
    def __enter__(self) -> Progress:
        if self.bar is not None:
            self.bar.__enter__()
        elif self.enabled and self.plain:
            self._beat = threading.Thread(target=self._heartbeat, name="progress-heartbeat", daemon=True)
            self._beat.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._beat is not None:
            self._beat.join()
        if self.bar is not None:
            self.bar.__exit__(*exc)

    # ----------------------------------------------------------------------------- phases
    def add(self, key: str, text: str, total: int) -> None:
        """Declare a phase (not started yet)."""
        self.totals[key], self.counts[key], self.texts[key] = total, 0, text
        if self.bar is not None:
            self.ids[key] = self.bar.add_task(text, total=total, info="")

    def start(self, key: str, info: str = "") -> None:
        """The phase begins (plain mode prints it)."""
        with self._lock:
            self.active.setdefault(key, time.monotonic())
        self._line(f"{self.texts[key]}: started ({self.counts[key]}/{self.totals[key]})" + (f", {info}" if info else ""))

    def advance(self, key: str, n: int = 1, info: str = "") -> None:
        """``n`` more items of the phase are done (0: an attempt that did not count)."""
        with self._lock:
            self.active.setdefault(key, time.monotonic())
            self.counts[key] += n
        if self.bar is not None:
            self.bar.update(self.ids[key], advance=n, info=info)
        self._line(f"{self.texts[key]}: {self.counts[key]}/{self.totals[key]}" + (f" ({info})" if info else ""))

    def done(self, key: str, info: str = "") -> None:
        """The phase is over."""
        with self._lock:
            started = self.active.pop(key, None)
            self.counts[key] = self.totals[key]
        if self.bar is not None:
            self.bar.update(self.ids[key], completed=self.totals[key], info=info)
        took = f" in {time.monotonic() - started:.0f} s" if started is not None else ""
        self._line(f"{self.texts[key]}: done{took}" + (f", {info}" if info else ""))

    # ----------------------------------------------------------------------------- output
    def _line(self, text: str) -> None:
        if not (self.enabled and self.plain):
            return
        with self._lock:
            now = time.monotonic()
            self._last_line = now
            self.stream.write(f"[{now - self._t0:7.1f} s] {text}\n")
            self.stream.flush()

    def _heartbeat(self) -> None:
        while not self._stop.wait(min(1.0, self.heartbeat_s)):
            with self._lock:
                quiet = time.monotonic() - self._last_line
                running = [
                    f"{self.texts[k]} {self.counts[k]}/{self.totals[k]} for {time.monotonic() - t:.0f} s"
                    for k, t in self.active.items()
                ]
            if quiet >= self.heartbeat_s:
                self._line("working: " + ("; ".join(running) if running else "between phases"))


def _is_terminal(stream: IO[str]) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False
