"""The console's panels and the view they render.

Panels never touch the controller: the app samples the controller and the bus into one frozen
:class:`ConsoleView` per refresh, and each section turns its part of the view into lines of text.

The whole console (the mode banner, six panels and the event log) is one widget on Textual's line
API. Textual renders every widget under a repainted line on each frame, so one widget instead of a
dozen keeps a frame cheap; and a section whose text changed marks only its changed screen lines
for repainting. The control loop shares the event loop: a screen update of a few milliseconds
would show as late ticks. Tests render fixed views.
"""

from __future__ import annotations

import bisect
import functools
import math
from collections import deque
from dataclasses import dataclass
from typing import Any, ClassVar

from rich.cells import cell_len
from rich.segment import Segment
from rich.style import Style
from textual.app import ComposeResult
from textual.containers import Vertical
from textual.geometry import Region
from textual.screen import ModalScreen
from textual.strip import Strip
from textual.widget import Widget
from textual.widgets import Button, Label

from copilot.messages import FinetuneStatus, Mode, RecorderStatus

__all__ = [
    "LoopView",
    "DeviceView",
    "ConsoleView",
    "Line",
    "Part",
    "plain",
    "strip_of",
    "big_text",
    "Section",
    "Banner",
    "MapSection",
    "RecorderSection",
    "PolicySection",
    "LoopsSection",
    "DevicesSection",
    "TrackingSection",
    "EventLog",
    "SECTIONS",
    "Dashboard",
    "Frame",
    "ConfirmQuit",
]

XYZ = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class LoopView:
    """One loop's latest statistics.

    Attributes:
        name: loop name ("control", "policy").
        target_hz: configured rate [Hz].
        hz: achieved rate over the recent window [Hz].
        period_ms_p99: 99th percentile period [ms].
        jitter_ms_p99: ``period_ms_p99`` minus the nominal period [ms].
        overruns: missed ticks since start.
        work_ms_p99: 99th percentile of the tick's own run time [ms].
    """

    name: str
    target_hz: float
    hz: float
    period_ms_p99: float
    jitter_ms_p99: float
    overruns: int
    work_ms_p99: float


@dataclass(frozen=True, slots=True)
class DeviceView:
    """One device as the console shows it.

    Attributes:
        role: "leader" or "follower".
        name: the driver's name.
        connected: whether the device is connected.
        counters: (name, value) error and traffic counters.
    """

    role: str
    name: str
    connected: bool
    counters: tuple[tuple[str, int], ...] = ()


@dataclass(frozen=True, slots=True)
class ConsoleView:
    """Everything the screen shows, sampled once per refresh.

    Attributes:
        status: "starting", "running" or "stopped: <why>" (the controller's life).
        t_s: controller time [s].
        mode: the arbiter's mode; None before the controller published one.
        mode_reason: why the last switch happened.
        mode_since_s: controller time of the last switch [s].
        alpha: current scale [-]; presets: the configured presets [-]; alpha_step: factor per key [-].
        c_t: (3,) task-workspace centre [m]; drift_m: its distance from the configured centre [m].
        recorder: the recorder's last status, None while no recorder runs.
        finetune: the last fine-tune status, None while no fine-tuner runs.
        finetune_k: clips that start a fine-tune (K of Algorithm 1; 0: only on command).
        policy_name, policy_version: the policy serving the policy channel.
        policy_queries, policy_errors: queries answered and failed.
        loops: every loop's statistics.
        devices: the leader and the follower.
        leader_ee: (3,) handle position in the leader base frame [m].
        follower_ee: (3,) follower end-effector position in its base frame [m].
        tracking_m: distance from the follower end effector to the teleop target [m].
        policy_gap_rad: largest joint gap between the policy's proposal and the command [rad],
            meaningful while the person drives (TELEOP).
    """

    status: str = "starting"
    t_s: float = 0.0
    mode: Mode | None = None
    mode_reason: str = ""
    mode_since_s: float = 0.0
    alpha: float = math.nan
    presets: tuple[float, ...] = ()
    alpha_step: float = math.nan
    c_t: XYZ | None = None
    drift_m: float = math.nan
    recorder: RecorderStatus | None = None
    finetune: FinetuneStatus | None = None
    finetune_k: int = 0
    policy_name: str = ""
    policy_version: str = ""
    policy_queries: int = 0
    policy_errors: int = 0
    loops: tuple[LoopView, ...] = ()
    devices: tuple[DeviceView, ...] = ()
    leader_ee: XYZ | None = None
    follower_ee: XYZ | None = None
    tracking_m: float = math.nan
    policy_gap_rad: float = math.nan


# ---------------------------------------------------------------------------------------- text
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


def _num(v: float | None, fmt: str, none: str = "—") -> str:
    return none if v is None or not math.isfinite(v) else format(v, fmt)


def _mm(p: XYZ | None) -> str:
    if p is None:
        return "     —      —      —"
    return " ".join(f"{1e3 * c:6.1f}" for c in p)


# ------------------------------------------------------------------------------------ sections
class Section:
    """One panel of the console: a title and the lines it shows for a view.

    Attributes:
        name: short key ("map", "tracking", ...): the bench and the tests refer to it.
        title: shown in the panel's border.
    """

    name = "section"
    title = ""

    def lines(self, view: ConsoleView) -> list[Line]:
        """The panel's lines for ``view`` (at most :attr:`Dashboard.PANEL_ROWS`)."""
        raise NotImplementedError


_MODE_STYLE: dict[Mode | None, str] = {
    Mode.TELEOP: "bold white on dark_green",
    Mode.POLICY: "bold white on blue3",
    Mode.HOLD: "bold white on red3",
    None: "bold white on grey23",
}
_IN_CONTROL = {
    Mode.TELEOP: "the person is in control (leader → follower)",
    Mode.POLICY: "the policy is in control; the leader mirrors the arm",
    Mode.HOLD: "nobody is in control: the arm holds its pose",
}


class Banner(Section):
    """The mode in large coloured letters, who is in control and why (three full-width rows).

    Args:
        keys: the key shown for "resume", "toggle" and "hold" (the configured keymap's first key
            of each; the defaults are those of :class:`~copilot.config.TuiKeys`).
    """

    name = "banner"

    def __init__(self, keys: dict[str, str] | None = None) -> None:
        self.keys = {"resume": "g", "toggle": "space", "hold": "h or esc", **(keys or {})}

    @staticmethod
    def style(view: ConsoleView) -> str:
        """The banner's colours for the view's mode."""
        return _MODE_STYLE[view.mode]

    def lines(self, view: ConsoleView) -> list[Line]:
        mode = view.mode
        rows = big_text(mode.name if mode is not None else "START")
        if mode is None:
            info = [view.status, "", ""]
        else:
            info = [_IN_CONTROL[mode], f"last switch: {view.mode_reason}", ""]
            k = self.keys
            if mode is Mode.HOLD:
                info[2] = f"press {k['resume']} to resume (TELEOP)"
            elif mode is Mode.POLICY:
                info[2] = f"policy: {view.policy_name}; {k['toggle']} takes over"
            else:
                info[2] = f"{k['toggle']} hands back to the policy; {k['hold']} holds"
        if view.status.startswith("stopped"):
            info[2] = view.status
        width = max(len(r) for r in rows)
        return [(f"  {row.ljust(width)}   ", text) for row, text in zip(rows, info)]


class MapSection(Section):
    """alpha, its presets and the drift of the task-workspace centre."""

    name, title = "map", "map"

    def lines(self, view: ConsoleView) -> list[Line]:
        if not math.isfinite(view.alpha):
            return [("waiting for the map…",)]
        presets: list[Part] = []
        for i, a in enumerate(view.presets):
            on = abs(a - view.alpha) < 1e-9
            presets += [f"{i + 1}:", (f"{a:g}", "bold reverse" if on else ""), " "]
        drift_mm = 1e3 * view.drift_m
        return [
            ("alpha   ", (f"{view.alpha:.3f}", "bold"), f"  +/- x{_num(view.alpha_step, '.2f')}"),
            ("presets ", *presets),
            ("c_t  ", _mm(view.c_t), " mm"),
            ("drift   ", (f"{_num(drift_mm, '.1f')} mm", "bold yellow" if drift_mm > 1.0 else ""), " from config"),
        ]


class RecorderSection(Section):
    """Clip counts and the recording state."""

    name, title = "recorder", "recording"

    @staticmethod
    def _since(n: int, k: int) -> str:
        """Clips since the last fine-tune, out of the K that start the next one (none: on command only)."""
        return f"{n}/{k}" if k > 0 else str(n)

    def lines(self, view: ConsoleView) -> list[Line]:
        st = view.recorder
        if st is None:
            return [(("recorder not running", "dim"),), ("no demos or clips are saved",)]
        state: Part = (f"● REC {st.kind}", "bold red") if st.recording else ("idle", "")
        out: list[Line] = [
            ("state   ", state),
            ("clips   ", (str(st.clips), "bold"), f"  since fine-tune {self._since(st.clips_since_finetune, view.finetune_k)}"),
            ("demos   ", str(st.demos), f"  queue {st.queue_depth}"),
        ]
        if st.dropped:
            out.append((("dropped ", "bold red"), (str(st.dropped), "bold red")))
        if st.error:
            out.append((("error ", "bold red"), st.error))
        return out


class PolicySection(Section):
    """The policy in use, its version, and the fine-tune status."""

    name, title = "policy", "policy & fine-tune"

    def lines(self, view: ConsoleView) -> list[Line]:
        ft = view.finetune
        version = (ft.policy_version if ft is not None and ft.policy_version else view.policy_version) or "—"
        errors: Part = (str(view.policy_errors), "bold red" if view.policy_errors else "")
        out: list[Line] = [
            ("policy  ", (view.policy_name or "—", "bold")),
            ("version ", version),
            ("queries ", f"{view.policy_queries}", "  errors ", errors),
        ]
        if ft is None:
            out.append((("fine-tune not running", "dim"),))
        elif ft.state == "running":
            out.append((("fine-tune running", "bold yellow"), f"  {ft.step}/{ft.total}"))
            out.append((f"loss {_num(ft.loss, '.4f')}  ETA {_num(ft.eta_s, '.0f')} s",))
        else:
            style = "bold red" if ft.state == "failed" else ("green" if ft.state == "done" else "")
            out.append(("fine-tune ", (ft.state, style)))
            if ft.message:
                out.append((ft.message,))
        return out


class LoopsSection(Section):
    """Each loop's rate and p99 jitter."""

    name, title = "loops", "loops"

    def lines(self, view: ConsoleView) -> list[Line]:
        if not view.loops:
            return [("waiting for loop statistics…",)]
        out: list[Line] = [(("loop        Hz  jitter overrun", "dim"),)]
        for lp in view.loops:
            slow = lp.target_hz > 0 and lp.hz < 0.95 * lp.target_hz
            out.append(
                (
                    f"{lp.name:<7}",
                    (f"{lp.hz:7.1f}", "bold red" if slow else ""),
                    f"{lp.jitter_ms_p99:+8.3f}",
                    f"{lp.overruns:8d}",
                )
            )
        worst = max(lp.work_ms_p99 for lp in view.loops)
        out.append((("jitter: p99 period - nominal", "dim"),))
        out.append(("work p99 ", f"{worst:.3f}", ("  (ms)", "dim")))
        return out


_ERRORISH = ("err", "bad", "drop", "timeout", "reconnect", "lost", "fault", "overrun")


class DevicesSection(Section):
    """Each device's connection state and error counters."""

    name, title = "devices", "devices"

    def lines(self, view: ConsoleView) -> list[Line]:
        if not view.devices:
            return [("connecting…",)]
        out: list[Line] = []
        for dev in view.devices:
            dot: Part = ("● connected", "bold green") if dev.connected else ("○ closed", "bold red")
            out.append((f"{dev.role:<9}", dot, (f" {dev.name}", "dim")))
            counters: list[Part] = ["  "]
            for name, value in dev.counters[:3]:
                bad = value and any(w in name for w in _ERRORISH)
                counters += [f"{name} ", (str(value), "bold red" if bad else ""), " "]
            if len(counters) > 1:
                out.append(tuple(counters))
        return out


class TrackingSection(Section):
    """End-effector positions, the tracking error and (in TELEOP) the policy's disagreement.

    Three lines move while the arm moves (handle, arm, error): each moving line costs a repaint.
    """

    name, title = "tracking", "tracking (mm)"

    def lines(self, view: ConsoleView) -> list[Line]:
        err = 1e3 * view.tracking_m
        gap: Part = ("—", "dim")
        if view.mode is Mode.TELEOP and math.isfinite(view.policy_gap_rad):
            gap = (f"{view.policy_gap_rad:.3f} rad", "bold yellow" if view.policy_gap_rad > 0.2 else "")
        return [
            (("             x      y      z", "dim"),),
            ("handle ", _mm(view.leader_ee)),
            ("arm    ", _mm(view.follower_ee)),
            ("error  ", (f"{_num(err, '.2f')}", "bold red" if err > 10.0 else "bold"), "  gap ", gap),
            (("handle: leader frame", "dim"),),
            (("arm, error: follower frame", "dim"),),
        ]


class EventLog:
    """Faults, holds, mode changes and the console's own notices, oldest first.

    Args:
        keep: events kept (the console shows as many of the newest as fit).
    """

    def __init__(self, keep: int = 200) -> None:
        self.keep = keep
        self.events: deque[Line] = deque(maxlen=keep)
        self._times: list[float] = []

    def add(self, t_s: float, kind: str, text: str, style: str = "") -> None:
        """Add one event (``kind``: "mode", "hold", "fault", "info", ...) in time order: one that
        arrives late (through another relay) goes before the later ones already shown."""
        line: Line = ((f"{t_s:9.3f} s  ", "dim"), (f"{kind:<6}", style or "bold"), text)
        at = bisect.bisect_right(self._times, t_s)
        self._times.insert(at, t_s)
        if len(self.events) < self.keep:
            self.events.insert(at, line)
        else:
            self._insert_full(at, line)

    def _insert_full(self, at: int, line: Line) -> None:
        # Full: the oldest event goes; an event older than every kept one is not kept.
        if at == 0:
            self._times.pop(0)
            return
        self.events.popleft()
        self._times.pop(0)
        self.events.insert(at - 1, line)

    def tail(self, n: int) -> list[Line]:
        """The ``n`` newest events, oldest first."""
        return list(self.events)[-n:] if n > 0 else []

    def texts(self) -> list[str]:
        """Every kept event as text, oldest first."""
        return [plain(line) for line in self.events]


SECTIONS: tuple[type[Section], ...] = (
    MapSection,
    RecorderSection,
    PolicySection,
    LoopsSection,
    DevicesSection,
    TrackingSection,
)


# ------------------------------------------------------------------------------------- console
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
