"""The operator's line protocol of a headless run on real devices (``copilot run --commands stdin``).

One command per line, as a person types them or a script sends them; blank lines and ``#``
comments are skipped. Each maps to an :class:`~copilot.messages.OperatorAction`:

    resume | takeover | handback | toggle | hold | recentre | alpha <value>
    record start | record stop | record | quit

``quit`` stops the run the safe way, as a signal does (HOLD, the open files closed, the devices
stopped); the end of the input only ends the commands, and the run goes on until a signal or its
``--duration``. A line that is not a command is answered with a clear error (on stderr) and
skipped: a typo never moves or stops the arm.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import IO

from copilot.errors import ConfigError
from copilot.messages import OperatorAction

__all__ = ["Command", "parse_command", "read_commands", "COMMANDS"]

# word(s) -> action; "alpha" takes a value
COMMANDS: dict[str, OperatorAction] = {
    "resume": OperatorAction.RESUME,
    "takeover": OperatorAction.TAKE_OVER,
    "handback": OperatorAction.HAND_BACK,
    "toggle": OperatorAction.TOGGLE,
    "hold": OperatorAction.HOLD,
    "stop": OperatorAction.HOLD,
    "recentre": OperatorAction.RECENTRE,
    "alpha": OperatorAction.SET_ALPHA,
    "record start": OperatorAction.RECORD_START,
    "record stop": OperatorAction.RECORD_STOP,
    "record": OperatorAction.RECORD_TOGGLE,
}


@dataclass(frozen=True)
class Command:
    """One parsed line.

    Attributes:
        action: what the operator asks; None for ``quit``.
        value: the new alpha for ``alpha`` [-]; None otherwise.
    """

    action: OperatorAction | None
    value: float | None = None


def parse_command(line: str) -> Command | None:
    """The command on ``line``; None for a blank line or a comment.

    Raises:
        ConfigError: not a command, or ``alpha`` without a positive number; the message lists the commands.
    """
    text = line.split("#", 1)[0].strip().lower()
    if not text:
        return None
    if text in ("quit", "exit"):
        return Command(None)
    words = text.split()
    if words[0] == "alpha":
        if len(words) != 2:
            raise ConfigError(f"{line.strip()!r}: alpha takes one value (alpha 0.5)")
        try:
            value = float(words[1])
        except ValueError:
            raise ConfigError(f"{line.strip()!r}: alpha takes a number (alpha 0.5)") from None
        if not value > 0.0 or value == float("inf"):
            raise ConfigError(f"{line.strip()!r}: alpha must be a positive finite number")
        return Command(OperatorAction.SET_ALPHA, value)
    action = COMMANDS.get(" ".join(words))
    if action is None or action is OperatorAction.SET_ALPHA:
        known = ", ".join([*sorted(k for k in COMMANDS if k != "alpha"), "alpha <value>", "quit"])
        raise ConfigError(f"{line.strip()!r}: not a command; commands: {known}")
    return Command(action)


def read_commands(
    stream: IO[str],
    loop: asyncio.AbstractEventLoop,
    on_command: Callable[[Command], None],
    on_error: Callable[[str], None],
    on_quit: Callable[[], None],
) -> threading.Thread:
    """Read ``stream`` line by line on a daemon thread (a blocking read never touches the event
    loop) and hand each command to ``on_command`` on ``loop``; ``on_quit`` runs there on ``quit``,
    and the thread ends there or at the end of the input. Returns the started thread.
    """

    def post(fn: Callable[..., None], *args: object) -> None:
        try:
            loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:  # the loop closed: the run is over
            pass

    def reader() -> None:
        for line in stream:
            try:
                cmd = parse_command(line)
            except ConfigError as err:
                post(on_error, str(err))
                continue
            if cmd is None:
                continue
            if cmd.action is None:
                post(on_quit)
                return
            post(on_command, cmd)

    thread = threading.Thread(target=reader, name="operator-commands", daemon=True)
    thread.start()
    return thread
