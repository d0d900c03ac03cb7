"""Lines of styled text for the console's line API: parts, strips, the banner's big letters, number formats."""

from __future__ import annotations

import functools
import math

from rich.cells import cell_len
from rich.segment import Segment
from rich.style import Style
from textual.strip import Strip

from tui.view_model import XYZ

__all__ = ["Line", "Part", "plain", "strip_of", "big_text", "num_text", "mm_text"]

Part = tuple[str, str] | str  # text, or (text, Rich style spec)


Line = tuple[Part, ...]


@functools.lru_cache(maxsize=256)
def _style(spec: str) -> Style:
    """A parsed Rich style, parsed once per spec."""
    return Style.parse(spec) if spec else Style.null()


def plain(line: Line) -> str:
    """The text of a line without its styles."""
    return "".join(p if isinstance(p, str) else p[0] for p in line)


@functools.lru_cache(maxsize=1024)
def _combined(base: str, spec: str) -> Style:
    return _style(base) + _style(spec)


def strip_of(line: Line, width: int, base: str = "") -> Strip:
    """A line as a Strip exactly ``width`` cells wide (cropped or padded in ``base`` style)."""
    segments = [Segment(p, _style(base)) if isinstance(p, str) else Segment(p[0], _combined(base, p[1])) for p in line]
    used = sum(cell_len(seg.text) for seg in segments)
    if used > width:
        return Strip(segments, used).crop(0, width)
    if used < width:
        segments.append(Segment(" " * (width - used), _style(base)))
    return Strip(segments, width)


# A 3-row block font for the mode names: a glyph is three strings of equal width.
_GLYPHS: dict[str, tuple[str, str, str]] = {
    "T": ("▀█▀", " █ ", " ▀ "),
    "E": ("█▀▀", "█▀ ", "▀▀▀"),
    "L": ("█  ", "█  ", "▀▀▀"),
    "O": ("█▀█", "█ █", "▀▀▀"),
    "P": ("█▀█", "█▀▀", "▀  "),
    "I": ("▀█▀", " █ ", "▀▀▀"),
    "C": ("█▀▀", "█  ", "▀▀▀"),
    "Y": ("█ █", "▀█▀", " ▀ "),
    "H": ("█ █", "█▀█", "▀ ▀"),
    "D": ("█▀▄", "█ █", "▀▀ "),
    "N": ("█▀█", "█ █", "▀ ▀"),
    "S": ("█▀▀", "▀▀█", "▀▀▀"),
    "A": ("█▀█", "█▀█", "▀ ▀"),
    "R": ("█▀█", "█▀▄", "▀ ▀"),
    "G": ("█▀▀", "█ █", "▀▀▀"),
    " ": ("  ", "  ", "  "),
}


def big_text(word: str) -> tuple[str, str, str]:
    """``word`` in the 3-row block font (unknown letters print as blanks)."""
    rows = ["", "", ""]
    for ch in word.upper():
        glyph = _GLYPHS.get(ch, _GLYPHS[" "])
        for i in range(3):
            rows[i] += glyph[i] + " "
    return rows[0], rows[1], rows[2]


def num_text(v: float | None, fmt: str, none: str = "—") -> str:
    """``v`` in ``fmt``; ``none`` for a missing or non-finite figure."""
    return none if v is None or not math.isfinite(v) else format(v, fmt)


def mm_text(p: XYZ | None) -> str:
    """A position [m] as millimetres, x y z."""
    if p is None:
        return "     —      —      —"
    return " ".join(f"{1e3 * c:6.1f}" for c in p)
