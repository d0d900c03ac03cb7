"""What every ``copilot`` command shares about its arguments: ranges, writable outputs, the parser.

- Range types for ``add_argument(type=...)``: :func:`positive_int`, :func:`non_negative_int`,
  :func:`positive_float`, :func:`non_negative_float`, :func:`fraction`, :func:`int_range`. A bad
  value is refused while parsing, before any work, in one line naming the option and the value.
- :func:`writable_file` and :func:`writable_dir` check an output path before a run starts (a
  real probe: a file is created there and removed), so a run never ends by losing its figures.
- :func:`counted`: a count and its noun for the summaries ("1 demo", "2 switches").
- :class:`Parser`: errors in one line (``copilot run: error: argument --duration: ...``, exit 2,
  no usage block) and every option's help shows its default.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn, TypeVar

from copilot.errors import ConfigError

__all__ = [
    "counted",
    "Parser",
    "positive_int",
    "non_negative_int",
    "positive_float",
    "non_negative_float",
    "fraction",
    "float_in",
    "int_range",
    "writable_file",
    "writable_dir",
]


# ----------------------------------------------------------------------------------- ranges
_Number = TypeVar("_Number", int, float)


def _number(text: str, kind: type[_Number]) -> _Number:
    try:
        return kind(text)
    except ValueError:
        what = "an integer" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None


def positive_int(text: str) -> int:
    """An integer >= 1 (a count)."""
    v = _number(text, int)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return v


def non_negative_int(text: str) -> int:
    """An integer >= 0 (a seed, an optional count)."""
    v = _number(text, int)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}")
    return v


def int_range(lo: int, hi: int) -> Callable[[str], int]:
    """An integer in [lo, hi]."""

    def parse(text: str) -> int:
        v = _number(text, int)
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be an integer in [{lo}, {hi}], got {text!r}")
        return v

    parse.__name__ = f"int in [{lo}, {hi}]"
    return parse


def positive_float(text: str) -> float:
    """A finite number > 0 (a duration [s], a rate [Hz])."""
    v = _number(text, float)
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return v


def non_negative_float(text: str) -> float:
    """A finite number >= 0 (0 usually meaning "off" or "no limit")."""
    v = _number(text, float)
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return v


def fraction(text: str) -> float:
    """A number in [0, 1] (a share, a probability)."""
    v = _number(text, float)
    if not (math.isfinite(v) and 0.0 <= v <= 1.0):
        raise argparse.ArgumentTypeError(f"must be a number in [0, 1], got {text!r}")
    return v


def float_in(lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False) -> Callable[[str], float]:
    """A finite number in the interval from ``lo`` to ``hi`` (each end closed unless open)."""
    text_range = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"

    def parse(text: str) -> float:
        v = _number(text, float)
        ok = math.isfinite(v) and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
        if not ok:
            raise argparse.ArgumentTypeError(f"must be a number in {text_range}, got {text!r}")
        return v

    parse.__name__ = f"number in {text_range}"
    return parse


# ----------------------------------------------------------------------------------- outputs
def _probe(folder: Path) -> str | None:
    """None when a file can be created in ``folder``, else why not."""
    try:
        fd, name = tempfile.mkstemp(prefix=".copilot-probe-", dir=folder)
    except OSError as err:
        return err.strerror or str(err)
    os.close(fd)
    os.unlink(name)
    return None


def writable_file(path: str | os.PathLike[str], option: str, *, overwrite: bool = True, parents: bool = False) -> Path:
    """Check that ``path`` can be written (its folder exists and takes a new file).

    Args:
        option: the option's name for the message (``--stats-json``).
        overwrite: False refuses an existing file (the caller offers ``--force``).
        parents: create the missing folders (for a command that would create them anyway).

    Raises:
        ConfigError: one line naming the option, the value and the reason.
    """
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{option} {str(path)!r}: is a directory, not a file")
    if p.exists() and not overwrite:
        raise ConfigError(f"{option} {str(path)!r}: exists (add --force to overwrite it)")
    folder = p.parent if str(p.parent) else Path(".")
    if parents and not folder.exists():
        try:
            folder.mkdir(parents=True)
        except OSError as err:
            raise ConfigError(f"{option} {str(path)!r}: cannot create {str(folder)!r}: {err.strerror or err}") from None
    if not folder.is_dir():
        raise ConfigError(f"{option} {str(path)!r}: directory {str(folder)!r} does not exist")
    why = _probe(folder)
    if why is not None:
        raise ConfigError(f"{option} {str(path)!r}: cannot write in {str(folder)!r}: {why}")
    return p


def writable_dir(path: str | os.PathLike[str], option: str, *, create: bool = True) -> Path:
    """Check that ``path`` is, or can become, a directory that takes a new file.

    Args:
        create: make the missing directories now (False: only check that the nearest existing
            one above takes a new file, and leave creating them to the command).

    Raises:
        ConfigError: one line naming the option, the value and the reason.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{option} {str(path)!r}: is a file, not a directory")
    if not create and not p.exists():
        above = p.absolute().parent
        while not above.exists():
            above = above.parent
        if not above.is_dir():
            raise ConfigError(f"{option} {str(path)!r}: {str(above)!r} is a file, not a directory")
        why = _probe(above)
        if why is not None:
            raise ConfigError(f"{option} {str(path)!r}: cannot create it in {str(above)!r}: {why}")
        return p
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"{option} {str(path)!r}: cannot create it: {err.strerror or err}") from None
    why = _probe(p)
    if why is not None:
        raise ConfigError(f"{option} {str(path)!r}: cannot write in it: {why}")
    return p


# ----------------------------------------------------------------------------------- parser
class _Formatter(argparse.HelpFormatter):
    """Appends ``(default: X)`` to an option's help unless the help already says its default,
    or the option has none to show (a flag, None)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        d = action.default
        if (
            not action.option_strings
            or d is None
            or d is False
            or d is argparse.SUPPRESS
            or "default" in text.lower()
            or isinstance(action, argparse._HelpAction)
        ):
            return text
        shown = " ".join(map(str, d)) if isinstance(d, (list, tuple)) else "%(default)s"
        return f"{text} (default: {shown})" if text else f"default: {shown}"


class Parser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose errors are one line and whose help shows defaults.

    Sub-parsers made through ``add_subparsers`` are of this class too.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", _Formatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        """One line on stderr, exit status 2 (no usage block: ``--help`` has it)."""
        line = " ".join(message.split())
        sys.stderr.write(f"{self.prog}: error: {line} (see {self.prog} --help)\n")
        sys.exit(2)


def counted(n: int, one: str, many: str = "") -> str:
    """``n`` and the noun, singular or plural ("1 demo", "3 demos", "1 switch", "2 switches")."""
    return f"{n} {one if n == 1 else many or one + 's'}"
