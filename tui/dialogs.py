"""The console's dialogs: the quit confirmation."""

from __future__ import annotations

from typing import ClassVar

from textual.app import ComposeResult
from textual.containers import Vertical
from textual.screen import ModalScreen
from textual.widgets import Button, Label

__all__ = ["ConfirmQuit"]


class ConfirmQuit(ModalScreen[bool]):
    """Asks before quitting while a recording is open; dismisses with True to quit."""

    DEFAULT_CSS = """
    ConfirmQuit { align: center middle; }
    ConfirmQuit > Vertical { width: 64; height: auto; border: thick $error; background: $surface; padding: 1 2; }
    ConfirmQuit Label { width: 100%; margin-bottom: 1; }
    ConfirmQuit Button { margin-right: 2; }
    """
    BINDINGS: ClassVar = [("y", "answer(True)", "quit"), ("n,escape", "answer(False)", "stay")]

    def __init__(self, kind: str = "recording") -> None:
        super().__init__()
        self.kind = kind

    def compose(self) -> ComposeResult:
        with Vertical():
            yield Label(f"A {self.kind} is being recorded. Quit anyway? The open file is closed and the arm holds.")
            yield Button("Quit (y)", variant="error", id="yes")
            yield Button("Stay (n)", variant="primary", id="no")

    def on_button_pressed(self, event: Button.Pressed) -> None:
        """A click on one of the two buttons answers."""
        self.dismiss(event.button.id == "yes")

    def action_answer(self, quit_: bool) -> None:
        """The y / n keys answer."""
        self.dismiss(quit_)
