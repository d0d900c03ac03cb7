"""The console's live plots: the last 10 s of the handle and the arm from above, and the control
loop's period, drawn with plotext (through ``textual_plotext``) in a separate process.

Plotext builds a plot in pure Python: about 7 ms for a 44 x 10 plot on an idle core, three times
that on a loaded one, and parsing its ANSI text back into styled runs costs as much again. On the
event loop that the 1 kHz control loop shares, each plot would be 10 to 30 late ticks. So
:class:`PlotSampler` only collects the figures (cheap reads of what the console already sampled),
:class:`DrawProcess` sends them to a child process that builds the plots and returns each screen
row as (text, style) runs, and :class:`PlotPanel` turns those into strips with a style cache (a
few hundred small objects, well under a millisecond) in the control loop's idle time.

``p`` switches the panel between the plots and the same figures as numbers.
"""

from __future__ import annotations

import functools
import math
import multiprocessing as mp
import os
import signal
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
from rich.segment import Segment
from rich.style import Style
from textual.strip import Strip
from textual.widget import Widget

from copilot.child import shut_down
from copilot.errors import DeviceError
from copilot.messages import Mode, ModeChange

__all__ = [
    "WINDOW_S",
    "PlotSample",
    "PlotFigures",
    "PlotSampler",
    "draw_plots",
    "DrawProcess",
    "PlotPanel",
    "Rows",
    "numbers_rows",
    "strip_of_runs",
]

WINDOW_S = 10.0  # what the plots show: the last ten seconds [s]
_START_TIMEOUT_S = 30.0  # the draw process's spawn and imports [s]
_JOIN_S = 2.0

Rows = list[list[tuple[str, str]]]  # screen rows, each a list of (text, style) runs


@dataclass(frozen=True, slots=True)
class PlotSample:
    """One sample of what the plots show.

    Attributes:
        t_s: controller time [s].
        handle_xy: handle position in the leader base frame, x and y [mm], or None.
        arm_xy: end-effector position in the follower base frame, x and y [mm], or None.
        period_ms_max: the control loop's longest period since the previous sample [ms].
        period_ms_p50: its median period since the previous sample [ms].
    """

    t_s: float
    handle_xy: tuple[float, float] | None
    arm_xy: tuple[float, float] | None
    period_ms_max: float
    period_ms_p50: float


@dataclass(frozen=True, slots=True)
class PlotFigures:
    """The last ``WINDOW_S`` of samples and takeovers, as the draw process gets them.

    Attributes:
        now_s: controller time of the newest sample [s].
        samples: the samples, oldest first.
        takeovers: (time [s], arm x, arm y [mm] or None) of each POLICY -> TELEOP switch.
        nominal_ms: the control loop's nominal period [ms].
    """

    now_s: float
    samples: tuple[PlotSample, ...]
    takeovers: tuple[tuple[float, tuple[float, float] | None], ...]
    nominal_ms: float


class PlotSampler:
    """Keeps the last ``WINDOW_S`` of plot samples and takeovers.

    Args:
        nominal_ms: the control loop's nominal period [ms].
    """

    def __init__(self, nominal_ms: float) -> None:
        self.nominal_ms = nominal_ms
        self.samples: deque[PlotSample] = deque()
        self.takeovers: deque[tuple[float, tuple[float, float] | None]] = deque()
        self.version = 0  # bumped on every change (the panel redraws only then)

    def add(self, sample: PlotSample) -> None:
        """Append a sample; samples older than the window go."""
        self.samples.append(sample)
        self._trim(sample.t_s)
        self.version += 1

    def add_mode(self, mc: ModeChange, t_s: float) -> None:
        """Mark a takeover (a POLICY -> TELEOP switch) at the arm's latest position."""
        if mc.previous is Mode.POLICY and mc.mode is Mode.TELEOP:
            arm = next((s.arm_xy for s in reversed(self.samples) if s.arm_xy is not None), None)
            self.takeovers.append((t_s, arm))
            self.version += 1

    def _trim(self, now_s: float) -> None:
        while self.samples and self.samples[0].t_s < now_s - WINDOW_S:
            self.samples.popleft()
        while self.takeovers and self.takeovers[0][0] < now_s - WINDOW_S:
            self.takeovers.popleft()

    def figures(self) -> PlotFigures:
        """What the plots show now."""
        now = self.samples[-1].t_s if self.samples else 0.0
        return PlotFigures(now, tuple(self.samples), tuple(self.takeovers), self.nominal_ms)


# ------------------------------------------------------------------------------- drawing
def _rows_of(ansi: str, width: int) -> Rows:
    from rich.console import Console
    from rich.text import Text

    console = Console(width=width, color_system="truecolor", force_terminal=True, legacy_windows=False)
    rows: Rows = []
    for line in Text.from_ansi(ansi).split("\n", allow_blank=True):
        runs: list[tuple[str, str]] = []
        for seg in line.render(console):
            if seg.text:
                style = str(seg.style) if seg.style else ""
                if runs and runs[-1][1] == style:
                    runs[-1] = (runs[-1][0] + seg.text, style)
                else:
                    runs.append((seg.text, style))
        rows.append(runs)
    return rows


def _xy_plot(fig: PlotFigures, width: int, height: int) -> str:
    from textual_plotext.plot import Plot

    p = Plot()
    p.theme("clear")
    p.plotsize(width, height)
    p.title("from above: x-y [mm], last 10 s")
    for name, color, pick in (("handle", "cyan", lambda s: s.handle_xy), ("arm", "green", lambda s: s.arm_xy)):
        pts = [xy for xy in (pick(s) for s in fig.samples) if xy is not None and all(map(math.isfinite, xy))]
        if pts:
            p.plot([x for x, _ in pts], [y for _, y in pts], marker="braille", color=color, label=name)
    marks = [xy for _, xy in fig.takeovers if xy is not None]
    if marks:
        p.scatter([x for x, _ in marks], [y for _, y in marks], marker="x", color="red", label="takeover")
    seen = [xy for s in fig.samples for xy in (s.handle_xy, s.arm_xy) if xy is not None and all(map(math.isfinite, xy))]
    seen += [xy for xy in marks if all(map(math.isfinite, xy))]
    if seen:  # an arm holding still spans nothing: plotext would label its axes with float noise
        p.xlim(*_span([x for x, _ in seen]))
        p.ylim(*_span([y for _, y in seen]))
    return p.build()


MIN_SPAN_MM = 20.0  # the x-y plot shows at least this much of each axis [mm]


def _span(values: list[float]) -> tuple[float, float]:
    """Axis limits covering ``values``, at least :data:`MIN_SPAN_MM` wide, centred on them."""
    lo, hi = min(values), max(values)
    if hi - lo >= MIN_SPAN_MM:
        return lo, hi
    mid = 0.5 * (lo + hi)
    return mid - 0.5 * MIN_SPAN_MM, mid + 0.5 * MIN_SPAN_MM


def _period_plot(fig: PlotFigures, width: int, height: int) -> str:
    from textual_plotext.plot import Plot

    p = Plot()
    p.theme("clear")
    p.plotsize(width, height)
    p.title("control loop period [ms]")
    got = [s for s in fig.samples if math.isfinite(s.period_ms_max) and math.isfinite(s.period_ms_p50)]
    t = [s.t_s - fig.now_s for s in got]
    if t:
        p.plot(t, [s.period_ms_max for s in got], marker="braille", color="yellow", label="max")
        p.plot(t, [s.period_ms_p50 for s in got], marker="braille", color="cyan", label="median")
        p.horizontal_line(fig.nominal_ms, color="green")
    p.xlim(-WINDOW_S, 0.0)
    for t_s, _ in fig.takeovers:
        p.vertical_line(t_s - fig.now_s, color="red")
    return p.build()


def draw_plots(fig: PlotFigures, sizes: dict[str, tuple[int, int]]) -> dict[str, Rows]:
    """Each named plot ("xy", "period") of ``fig`` at its (width, height) in cells, as rows of
    (text, style) runs. Runs in the draw process (or anywhere off the event loop)."""
    builders = {"xy": _xy_plot, "period": _period_plot}
    out: dict[str, Rows] = {}
    for name, (w, h) in sizes.items():
        if w >= 10 and h >= 4:
            out[name] = _rows_of(builders[name](fig, w, h), w)[:h]
    return out


def _draw_main(conn: Connection) -> None:
    """The draw process: answers each ("draw", seq, figures, sizes) with ("rows", seq, rows)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the console decides when it ends
    try:
        os.nice(10)  # best effort: a plot is never worth a control tick
    except OSError:
        pass
    conn.send(("ready", os.getpid()))
    try:
        while True:
            msg = conn.recv()
            if msg == "shutdown":
                break
            _, seq, fig, sizes = msg
            try:
                conn.send(("rows", seq, draw_plots(fig, sizes)))
            except Exception as err:  # noqa: BLE001 - a plot that fails is reported, the process lives on
                conn.send(("error", seq, f"{type(err).__name__}: {err}"))
    except (EOFError, OSError, KeyboardInterrupt):
        pass  # the console went away
    finally:
        conn.close()


class DrawProcess:
    """The parent's side of the plot-drawing process.

    ``start`` and ``close`` block (a process start, a join): call them off the event loop.
    ``send`` and ``poll`` never wait.

    Attributes:
        pid: the child's process id, once started.
        error: the last drawing error the child reported, or "".
    """

    def __init__(self) -> None:
        self._proc: mp.process.BaseProcess | None = None
        self._conn: Connection | None = None
        self.pid = 0
        self.error = ""
        self.in_flight = False
        self.closed = False
        self.ready = False  # started and answered: from then on the loop sends and polls

    def start(self) -> None:
        """Spawn the process and wait for it to answer.

        Raises:
            DeviceError: it did not start.
        """
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_draw_main, args=(child,), name="copilot-tui-plots", daemon=True)
        proc.start()
        child.close()
        self._proc, self._conn = proc, parent
        if self.closed:  # closed while it was being spawned (the console quit at once)
            self.close()
            return
        if not parent.poll(_START_TIMEOUT_S):
            self.close()
            raise DeviceError(f"the plot process did not start within {_START_TIMEOUT_S} s")
        try:
            _, self.pid = parent.recv()
        except (EOFError, OSError) as err:
            self.close()
            raise DeviceError(f"the plot process exited at start ({err})") from err
        if self.closed:
            self.close()
        else:
            self.ready = True

    @property
    def alive(self) -> bool:
        """Whether the process runs."""
        return self.ready and self._proc is not None and self._proc.exitcode is None and self._conn is not None

    def fileno(self) -> int:
        """The pipe's descriptor (readable when an answer waits)."""
        if self._conn is None:
            raise DeviceError("the plot process is not running")
        return self._conn.fileno()

    def send(self, seq: int, fig: PlotFigures, sizes: dict[str, tuple[int, int]]) -> bool:
        """Ask for the plots (one request at a time); False while one is in flight or closed."""
        if self.in_flight or not self.alive:
            return False
        try:
            self._conn.send(("draw", seq, fig, sizes))  # type: ignore[union-attr]
        except (OSError, ValueError):
            return False
        self.in_flight = True
        return True

    def poll(self) -> tuple[int, dict[str, Rows]] | None:
        """The answer that waits, or None."""
        conn = self._conn
        if not self.ready or conn is None or not conn.poll(0):
            return None
        try:
            kind, seq, value = conn.recv()
        except (EOFError, OSError):
            self.in_flight = False
            return None
        self.in_flight = False
        if kind == "error":
            self.error = value
            return None
        return seq, value

    def close(self) -> None:
        """Ask the process to end, and wait for it (killed if it does not)."""
        self.closed = True
        self.ready = False
        conn, proc = self._conn, self._proc
        self._conn, self._proc = None, None
        shut_down(conn, proc, _JOIN_S)


# ------------------------------------------------------------------------------- the panel
_MARGIN = Segment(" ")


@functools.lru_cache(maxsize=1024)
def _style(spec: str) -> Style:
    return Style.parse(spec) if spec else Style.null()


def strip_of_runs(runs: Sequence[tuple[str, str]], width: int) -> Strip:
    """One screen row from (text, style) runs after a one-cell margin, cropped or padded to
    ``width`` cells."""
    return Strip([_MARGIN] + [Segment(text, _style(style)) for text, style in runs]).adjust_cell_length(width)


def numbers_rows(fig: PlotFigures) -> Rows:
    """The plotted figures as text: the latest positions, the period's worst and median."""

    def xy(v: tuple[float, float] | None) -> str:
        return "—" if v is None else f"x {v[0]:8.1f}  y {v[1]:8.1f} mm"

    last = fig.samples[-1] if fig.samples else None
    periods = np.array([s.period_ms_max for s in fig.samples if math.isfinite(s.period_ms_max)])
    medians = np.array([s.period_ms_p50 for s in fig.samples if math.isfinite(s.period_ms_p50)])
    rows: Rows = [
        [("last 10 s, as numbers", "bold")],
        [("handle ", "cyan"), (xy(last.handle_xy if last else None), "")],
        [("arm    ", "green"), (xy(last.arm_xy if last else None), "")],
        [("takeovers ", "red"), (str(len(fig.takeovers)), "")],
        [],
        [("control loop period", "bold")],
        [("  nominal ", "green"), (f"{fig.nominal_ms:.3f} ms", "")],
        [("  median  ", "cyan"), (f"{float(np.median(medians)):.3f} ms" if medians.size else "—", "")],
        [("  worst   ", "yellow"), (f"{float(periods.max()):.3f} ms" if periods.size else "—", "")],
    ]
    return rows


class PlotPanel(Widget):
    """The plots (or their figures as numbers), drawn from rows the draw process built.

    Line API: each row is a cached strip; :meth:`show` replaces the rows and repaints only the
    rows that changed.

    Attributes:
        mode: "plots" or "numbers".
        drawn: times the plots' rows were shown.
        sizes: the plots' sizes in cells, by name, for the panel's current size.
    """

    DEFAULT_CSS = """
    PlotPanel { height: 1fr; }
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.mode = "plots"
        self.drawn = 0
        self._rows: list[Strip | None] = []
        self._source: list[list[tuple[str, str]]] = []
        # Laid out by prepare_plots, shown by commit: ((rows, strips, changed rows), plots or numbers).
        self._pending: tuple[tuple[Rows, list[Strip | None], list[int]], bool] | None = None

    @property
    def sizes(self) -> dict[str, tuple[int, int]]:
        """(width, height) of each plot: the xy plot above, the period below, a row between."""
        w, h = self.size.width - 1, self.size.height  # a cell of margin on the left
        top = max(0, (h - 1) * 3 // 5)
        return {"xy": (w, top), "period": (w, max(0, h - 1 - top))}

    def show_plots(self, plots: dict[str, Rows]) -> None:
        """Show the plots' rows (from :func:`draw_plots`): :meth:`prepare_plots`, then :meth:`commit`."""
        self.prepare_plots(plots)
        self.commit()

    def prepare_plots(self, plots: dict[str, Rows]) -> None:
        """Lay the plots' rows out and find the rows that changed (the costly part), to show at
        the next :meth:`commit`."""
        sizes = self.sizes
        rows: Rows = []
        for name in ("xy", "period"):
            got = plots.get(name, [])
            rows += got + [[]] * max(0, sizes[name][1] - len(got))
            if name == "xy":
                rows.append([])
        self._pending = (self._diff(rows), True)

    def commit(self) -> bool:
        """Show what :meth:`prepare_plots` laid out: a swap of rows and a repaint of those that
        changed. True when there was something to show."""
        pending, self._pending = self._pending, None
        if pending is None:
            return False
        (rows, strips, changed), plotted = pending
        self._source, self._rows = rows, strips
        if changed:
            from textual.geometry import Region

            self.refresh(*(Region(0, y, self.size.width, 1) for y in changed))
        if plotted:
            self.drawn += 1
        return True

    def show_numbers(self, fig: PlotFigures) -> None:
        """Show the figures as numbers: :meth:`prepare_numbers`, then :meth:`commit`."""
        self.prepare_numbers(fig)
        self.commit()

    def prepare_numbers(self, fig: PlotFigures) -> None:
        """Lay the figures out as numbers, to show at the next :meth:`commit`."""
        self._pending = (self._diff(numbers_rows(fig)), False)

    def _diff(self, rows: Rows) -> tuple[Rows, list[Strip | None], list[int]]:
        """(rows, the strips kept for the rows that did not change, the rows that changed)."""
        old, strips = self._source, self._rows
        changed = [
            y
            for y in range(max(len(old), len(rows)))
            if (old[y] if y < len(old) else None) != (rows[y] if y < len(rows) else None)
        ]
        # Only the rows that changed are built again (when Textual asks for them).
        keep = set(range(len(rows))) - set(changed)
        return rows, [strips[y] if y in keep and y < len(strips) else None for y in range(len(rows))], changed

    def text(self) -> str:
        """The panel's text as drawn (for tests)."""
        return "\n".join("".join(t for t, _ in runs).rstrip() for runs in self._source)

    def styles_used(self) -> set[str]:
        """Every style of the drawn runs (for tests)."""
        return {s for runs in self._source for _, s in runs}

    def render_line(self, y: int) -> Strip:
        """Textual's line API."""
        width = self.size.width
        if len(self._rows) != len(self._source):
            self._rows = [None] * len(self._source)
        if y >= len(self._rows):
            return Strip.blank(width)
        strip = self._rows[y]
        if strip is None or strip.cell_length != width:
            strip = self._rows[y] = strip_of_runs(self._source[y], width)
        return strip

    def on_resize(self) -> None:
        """Rebuild the rows at the new width."""
        self._rows = []
        self.refresh()
