"""The whole console as one widget on Textual's line API: the mode banner, the panels, the event log.

Textual renders every widget under a repainted line on each frame, so one widget instead of a
dozen keeps a frame cheap; and a section whose text changed marks only its changed screen lines
for repainting. The control loop shares the event loop: a screen update of a few milliseconds
would show as late ticks.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

from textual.geometry import Region
from textual.strip import Strip
from textual.widget import Widget

from tui.sections import SECTIONS, Banner, EventLog, Section
from tui.text import Line, plain, strip_of
from tui.view_model import ConsoleView

__all__ = ["Dashboard", "Frame"]


@dataclass(frozen=True, slots=True)
class Frame:
    """The text of the banner and the panels for one view, computed before it is shown.

    Attributes:
        banner_style: the banner's colours.
        parts: (part name, lines) for the banner, then each panel row by row.
    """

    banner_style: str
    parts: tuple[tuple[str, tuple[Line, ...]], ...]


_BORDER = "grey50"


_TITLE = "bold"


@functools.lru_cache(maxsize=64)
def _box_top(title: str, width: int) -> Strip:
    label = f" {title} " if title else ""
    rest = max(0, width - 3 - len(label))
    return strip_of((("╭─", _BORDER), (label, _TITLE), ("─" * rest + "╮", _BORDER)), width)


@functools.lru_cache(maxsize=64)
def _box_bottom(width: int) -> Strip:
    return strip_of((("╰" + "─" * max(0, width - 2) + "╯", _BORDER),), width)


@functools.lru_cache(maxsize=4)
def _box_sides() -> tuple[Strip, Strip]:
    return strip_of((("│ ", _BORDER),), 2), strip_of(((" │", _BORDER),), 2)


def _box_row(line: Line, width: int) -> Strip:
    left, right = _box_sides()
    return Strip.join([left, strip_of(line, max(0, width - 4)), right])


class Dashboard(Widget):
    """The operator's console as one line-API widget: banner, 3 x 2 panels, event log.

    :meth:`text_of` turns a view into text; :meth:`apply` compares each part's new lines with the
    old ones and marks only the screen rows that changed for repainting (the two are separate so
    that the app can do them in two short pieces); :meth:`render_line` builds a row when Textual
    asks for it and caches it until it changes.

    Args:
        keep: events the log keeps.
        keys: the keys the banner names, by action (see :class:`Banner`).

    Attributes:
        sections: the six panels, row by row.
        events: the event log.
        updates: per part name ("banner", each section's name, "log"), how many times its text
            changed (the figure updates the bench counts).
    """

    DEFAULT_CSS = """
    Dashboard { height: 1fr; }
    """
    PANEL_ROWS = 6  # content lines of each panel
    BANNER_ROWS = 3

    def __init__(self, keep: int = 200, keys: dict[str, str] | None = None, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.banner = Banner(keys)
        self.sections: list[Section] = [cls() for cls in SECTIONS]
        self.events = EventLog(keep)
        self.updates: dict[str, int] = {s.name: 0 for s in (self.banner, *self.sections)}
        self.updates["log"] = 0
        self._parts: dict[str, list[Line]] = {}
        self._banner_style = ""
        self._rows: dict[int, Strip] = {}  # screen row -> strip
        self._cells: dict[tuple[str, int], Strip] = {}  # (part, line) -> boxed strip of that line
        self._width = -1

    # ----------------------------------------------------------------------- geometry
    @property
    def _grid_top(self) -> int:
        return self.BANNER_ROWS

    @property
    def _log_top(self) -> int:
        return self.BANNER_ROWS + 2 * (self.PANEL_ROWS + 2)

    def _log_rows(self) -> int:
        return max(0, self.size.height - self._log_top - 2)

    @staticmethod
    def _columns(width: int) -> tuple[int, int, int]:
        w = width // 3
        return (w, w, width - 2 * w)

    def _section_row(self, index: int, line: int) -> int:
        return self._grid_top + (index // 3) * (self.PANEL_ROWS + 2) + 1 + line

    # ------------------------------------------------------------------------- updates
    def _set(self, name: str, lines: list[Line], rows: list[int]) -> list[int]:
        """Store a part's lines; returns the screen rows (one per line) whose line changed."""
        old = self._parts.get(name, [])
        changed = [y for y in range(len(rows)) if (old[y] if y < len(old) else None) != (lines[y] if y < len(lines) else None)]
        self._parts[name] = lines
        if changed:
            self.updates[name] += 1
        for y in changed:
            self._cells.pop((name, y), None)
            self._rows.pop(rows[y], None)
        return [rows[y] for y in changed]

    def _repaint(self, rows: list[int], column: int | None = None) -> None:
        """Mark screen rows for repainting, in one call (each call costs as much as a few rows).

        With ``column`` (0..2), only that panel's cells of the rows: Textual then composes and
        sends only them, a third of the row.
        """
        if not rows:
            return
        width = max(1, self.size.width)
        x, w = 0, width
        if column is not None:
            widths = self._columns(width)
            x, w = sum(widths[:column]), widths[column]
        self.refresh(*(Region(x, y, w, 1) for y in rows))

    def text_of(self, view: ConsoleView) -> Frame:
        """The banner's and the panels' text for ``view``, not yet shown (see :meth:`apply`)."""
        parts = [(self.banner.name, tuple(self.banner.lines(view)))]
        parts += [(s.name, tuple(s.lines(view)[: self.PANEL_ROWS])) for s in self.sections]
        return Frame(self.banner.style(view), tuple(parts))

    def apply(self, frame: Frame) -> None:
        """Show ``frame``: only the screen rows whose line changed are marked for repainting."""
        if frame.banner_style != self._banner_style:
            self._banner_style = frame.banner_style
            self._parts.pop(self.banner.name, None)  # new colours: repaint all of the banner
        (name, lines), *panels = frame.parts
        self._repaint(self._set(name, list(lines), list(range(self.BANNER_ROWS))))
        for index, (name, lines) in enumerate(panels):
            rows = self._set(name, list(lines), [self._section_row(index, y) for y in range(self.PANEL_ROWS)])
            self._repaint(rows, column=index % 3)

    def show(self, view: ConsoleView) -> None:
        """Show ``view`` at once."""
        self.apply(self.text_of(view))

    def add_event(self, t_s: float, kind: str, text: str, style: str = "") -> None:
        """Log an event and show the newest events."""
        self.events.add(t_s, kind, text, style)
        self._show_log()

    def _show_log(self) -> None:
        n = self._log_rows()
        self._repaint(self._set("log", self.events.tail(n), [self._log_top + 1 + y for y in range(n)]))

    def on_resize(self) -> None:
        """Rebuild every row at the new size."""
        self._rows.clear()
        self._cells.clear()
        self._parts.pop("log", None)
        self._show_log()
        self.refresh()

    # ------------------------------------------------------------------------ rendering
    def render_line(self, y: int) -> Strip:
        """Textual's line API: screen row ``y``, built on demand and cached until it changes."""
        width = self.size.width
        if width != self._width:
            self._rows.clear()
            self._cells.clear()
            self._width = width
        strip = self._rows.get(y)
        if strip is None:
            strip = self._rows[y] = self._build_row(y, width)
        return strip

    def _build_row(self, y: int, width: int) -> Strip:
        if y < self.BANNER_ROWS:
            lines = self._parts.get("banner", [])
            return strip_of(lines[y] if y < len(lines) else (), width, self._banner_style)
        if y < self._log_top:
            return self._grid_row(y - self._grid_top, width)
        return self._log_row(y - self._log_top, width)

    def _grid_row(self, r: int, width: int) -> Strip:
        block, k = divmod(r, self.PANEL_ROWS + 2)
        strips = []
        for col, w in enumerate(self._columns(width)):
            section = self.sections[3 * block + col]
            if k == 0:
                strips.append(_box_top(section.title, w))
            elif k == self.PANEL_ROWS + 1:
                strips.append(_box_bottom(w))
            else:
                strips.append(self._cell(section.name, k - 1, w))
        return Strip.join(strips)

    def _cell(self, name: str, y: int, width: int) -> Strip:
        """Line ``y`` of part ``name`` inside its box borders, cached until the line changes."""
        strip = self._cells.get((name, y))
        if strip is None:
            lines = self._parts.get(name, [])
            strip = self._cells[(name, y)] = _box_row(lines[y] if y < len(lines) else (), width)
        return strip

    def _log_row(self, r: int, width: int) -> Strip:
        n = self._log_rows()
        if r == 0:
            return _box_top("events", width)
        if r == n + 1:
            return _box_bottom(width)
        if r > n + 1:
            return Strip.blank(width)
        return self._cell("log", r - 1, width)

    def text(self) -> str:
        """The console's text as it is drawn now (for tests and logs)."""
        width, height = self.size.width, self.size.height
        return "\n".join(self._build_row(y, width).text.rstrip() for y in range(height))

    def section_text(self, name: str) -> str:
        """One part's text ("banner", a section's name, or "log")."""
        return "\n".join(plain(line).rstrip() for line in self._parts.get(name, []))
