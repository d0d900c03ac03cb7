"""The console's panels: each turns its part of a :class:`~tui.view_model.ConsoleView` into lines, and the event log."""

from __future__ import annotations

import bisect
import math
from collections import deque

from copilot.messages import Mode
from tui.text import Line, Part, big_text, mm_text, num_text, plain
from tui.view_model import ConsoleView

__all__ = [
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
]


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
            ("alpha   ", (f"{view.alpha:.3f}", "bold"), f"  +/- x{num_text(view.alpha_step, '.2f')}"),
            ("presets ", *presets),
            ("c_t  ", mm_text(view.c_t), " mm"),
            ("drift   ", (f"{num_text(drift_mm, '.1f')} mm", "bold yellow" if drift_mm > 1.0 else ""), " from config"),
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
            out.append((f"loss {num_text(ft.loss, '.4f')}  ETA {num_text(ft.eta_s, '.0f')} s",))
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
            ("handle ", mm_text(view.leader_ee)),
            ("arm    ", mm_text(view.follower_ee)),
            ("error  ", (f"{num_text(err, '.2f')}", "bold red" if err > 10.0 else "bold"), "  gap ", gap),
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
        line: Line = ((f"{t_s:9.3f} s  ", "dim"), (f"{kind:<5} ", style or "bold"), text)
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
