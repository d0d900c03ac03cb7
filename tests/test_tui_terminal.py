"""The console's output when its terminal vanishes: writes are dropped, the loss is told once."""

from __future__ import annotations

import asyncio
import io
import threading

from textual.drivers.headless_driver import HeadlessDriver
from textual.drivers.linux_driver import LinuxDriver

from tui.terminal import TerminalOutput, hangup_safe


class _Terminal(io.StringIO):
    """A terminal that hangs up after ``ok`` writes, as a pty's slave does when its master closes."""

    def __init__(self, ok: int) -> None:
        super().__init__()
        self.ok = ok

    def write(self, text: str) -> int:
        if self.ok <= 0:
            raise OSError(5, "Input/output error")
        self.ok -= 1
        return super().write(text)


def test_writes_reach_the_terminal_until_it_hangs_up_then_are_dropped_and_told_once() -> None:
    term = _Terminal(ok=2)
    lost: list[str] = []
    out = TerminalOutput(term, lambda: lost.append(threading.current_thread().name))
    out.write("a")
    out.write("b")
    assert not out.lost and term.getvalue() == "ab"
    for text in ("c", "d", "e"):
        assert out.write(text) == 1  # as if written: Textual's writer thread must not die
    out.flush()
    assert out.lost and term.getvalue() == "ab"
    assert lost == [threading.current_thread().name]


def test_a_failed_flush_is_a_loss_too() -> None:
    class Unflushable(io.StringIO):
        def flush(self) -> None:
            raise OSError(5, "Input/output error")

    lost: list[int] = []
    out = TerminalOutput(Unflushable(), lambda: lost.append(1))
    out.write("x")
    out.flush()
    out.flush()
    assert out.lost and lost == [1]


def test_the_terminal_driver_is_guarded_and_the_headless_one_is_left_alone() -> None:
    """(The terminal driver writing through the guard to a vanished pty is in test_cli_signals.)"""
    guarded = hangup_safe(LinuxDriver, lambda: None)
    assert issubclass(guarded, LinuxDriver) and guarded.__name__ == "HangupSafeLinuxDriver"

    class App:  # what a driver's constructor reads of its app
        _driver = None

    async def build() -> object:
        return hangup_safe(HeadlessDriver, lambda: None)(App(), size=(80, 24))  # type: ignore[arg-type]

    headless = asyncio.run(build())
    assert not isinstance(getattr(headless, "_file", None), TerminalOutput)
