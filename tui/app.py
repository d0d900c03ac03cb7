"""``copilot tui``: the operator's console, and the controller, on one asyncio loop.

Textual runs on asyncio, so the console starts the very controller that ``copilot run --headless``
runs (:func:`copilot.app.session.build_session`, :meth:`Controller.run`) as a worker on Textual's loop.
Building the session (URDFs, the MuJoCo scene) blocks, so it runs in a thread first.

The console only reads the bus's latest values, ``tui.refresh_hz`` times a second, and sends
operator commands through :meth:`Controller.send`; events (mode changes, holds, faults) arrive
through bus subscriptions relayed as Textual messages. Everything the screen shows is sampled once
per refresh into a :class:`~tui.view_model.ConsoleView` (two small forward-kinematics calls, a few
field reads), and only the screen lines whose text changed are repainted. The 1 kHz control loop
shares this loop, so the refresh wakes on a kernel timer locked to the control loop's deadlines,
just after a tick, and Textual renders the frame in the same gap: a refresh that landed on a
deadline would show as a late tick.

The controller starts in HOLD, as it always does: ``g`` (resume) enters TELEOP, then the space bar
hands control to the policy and back. On the simulated leader a scripted hand plays the person: it
grabs the handle whenever the mode is TELEOP and lets go otherwise, so the leader mirrors the arm.
"""

from __future__ import annotations

import asyncio
import gc
import math
import signal
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from textual import on
from textual.app import App, ComposeResult
from textual.driver import Driver
from textual.filter import ANSIToTruecolor, LineFilter
from textual.message import Message
from textual.widgets import Footer
from textual.worker import Worker, WorkerState

from copilot.app.recording import SessionRecording
from copilot.app.session import Session, build_session, session_config
from copilot.bus import Subscription
from copilot.config import CopilotConfig
from copilot.controller import Controller
from copilot.errors import CopilotError
from copilot.messages import Fault, FinetuneStatus, Hold, LoopStats, MapState, Mode, ModeChange, OperatorAction
from copilot.shutdown import SHUTDOWN, exit_code, signal_name
from copilot.timing import PeriodicTimer, Ring
from tui.dashboard import Dashboard
from tui.dialogs import ConfirmQuit
from tui.terminal import hangup_safe
from tui.view import ConsoleBody, ViewColumn
from tui.view_model import ConsoleView, DeviceView, LoopView

__all__ = [
    "CopilotApp",
    "ViewSampler",
    "ControllerReady",
    "ControllerStopped",
    "BusEvent",
    "RECORD_TOGGLE",
    "RECORD_START",
    "RECORD_STOP",
    "FINETUNE",
    "operator_action",
    "start_resource_tracker",
]

# Operator actions of the recorder and the fine-tuner, looked up by name at run time: a build
# without those subsystems has no such actions, and its keys then say "not available".
RECORD_TOGGLE = ("RECORD_TOGGLE",)
RECORD_START = ("RECORD_START",)
RECORD_STOP = ("RECORD_STOP",)
FINETUNE = ("FINETUNE",)
_QUIT_HOLD_WAIT_S = 0.5  # longest wait for the HOLD to take effect before stopping [s]
_QUIT_STOP_WAIT_S = (
    35.0  # longest wait for the controller to close the devices and the recorder its files (its writer gets 30 s) [s]
)
POLICY_ERRORS_EVERY_S = 5.0  # the policy's failed queries are logged at most this often, unless their reason changes [s]
_KEY_DISPLAY = {"plus": "+", "minus": "-", "space": "space", "escape": "esc", "equals_sign": "="}


def start_resource_tracker() -> None:
    """Start multiprocessing's resource tracker now, while ``sys.stderr`` is the real one.

    While the app runs, Textual replaces ``sys.stderr`` with an object whose ``fileno()`` is -1,
    and the tracker, started lazily by the first process a driver spawns (the MuJoCo physics
    process), passes that descriptor to its child and fails. Started once here, it is reused.
    """
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()


def operator_action(*names: str) -> OperatorAction | None:
    """The first of ``names`` that OperatorAction defines, or None."""
    for name in names:
        action = getattr(OperatorAction, name, None)
        if isinstance(action, OperatorAction):
            return action
    return None


# ------------------------------------------------------------------------------------ messages
@dataclass
class ControllerReady(Message):
    """The session is built and the controller is running."""


@dataclass
class ControllerStopped(Message):
    """The controller's worker ended.

    Attributes:
        reason: "stopped" after a clean stop, else the error.
    """

    reason: str


@dataclass
class BusEvent(Message):
    """An event for the log, from a bus subscription or from the console itself.

    Attributes:
        t_s: controller time [s].
        kind: "mode", "hold", "fault" or "info".
        text: what happened.
        style: how the kind is shown.
    """

    t_s: float
    kind: str
    text: str
    style: str = ""


# ------------------------------------------------------------------------------------- sampler
def _xyz(p: np.ndarray) -> tuple[float, float, float]:
    return (float(p[0]), float(p[1]), float(p[2]))


def _finite(a: np.ndarray | None) -> bool:
    return a is not None and math.isfinite(float(a.sum()))


class ViewSampler:
    """Samples the controller and the bus into a :class:`ConsoleView`, cheaply, at the UI rate.

    It owns copies of the two kinematic models (the controller's own buffers stay untouched) and a
    subscription to the loop statistics, so each loop's latest figures are kept by name.

    Args:
        controller: the running controller.
    """

    COUNTERS_EVERY_S = 0.5  # traffic and error counters change on every tick: sample them at 2 Hz

    def __init__(self, controller: Controller) -> None:
        self.controller = controller
        self._leader = controller.pipeline.leader.copy()
        self._follower = controller.pipeline.follower.copy()
        self._stats: Subscription[LoopStats] = controller.bus.loop_stats.subscribe(maxsize=64)
        self._loops: dict[str, LoopView] = {}
        self._counters: dict[str, Any] = {}
        self._counters_at = -math.inf

    def close(self) -> None:
        """Stop receiving loop statistics."""
        self._stats.close()

    def _loop_views(self) -> tuple[LoopView, ...]:
        for st in self._stats.drain():
            nominal = 1e3 / st.target_hz if st.target_hz > 0 else 0.0
            self._loops[st.name] = LoopView(
                st.name, st.target_hz, st.hz, st.period_ms_p99, st.period_ms_p99 - nominal, st.overruns, st.work_ms_p99
            )
        return tuple(self._loops.values())

    def _slow_figures(self) -> dict[str, Any]:
        """Device counters and policy query counts, refreshed every ``COUNTERS_EVERY_S``.

        Each of them changes on every tick, so each would repaint its line on every refresh.
        """
        now = time.monotonic()
        if now - self._counters_at >= self.COUNTERS_EVERY_S:
            c = self.controller
            self._counters_at = now
            self._counters = {
                "leader": tuple((str(k), int(v)) for k, v in c.leader.counters.items()),
                "follower": tuple((str(k), int(v)) for k, v in c.follower.counters.items()),
                "policy_queries": c.runner.queries,
                "policy_errors": c.runner.errors,
            }
        return self._counters

    def _devices(self, counters: dict[str, Any]) -> tuple[DeviceView, ...]:
        c = self.controller
        return tuple(
            DeviceView(role, dev.name, dev.connected, counters[role])
            for role, dev in (("leader", c.leader), ("follower", c.follower))
        )

    def _positions(self) -> dict[str, Any]:
        c = self.controller
        ls, fs = c.bus.leader_state.latest(), c.bus.follower_state.latest()
        out: dict[str, Any] = {}
        if ls is not None and _finite(ls.q):
            out["leader_ee"] = _xyz(self._leader.fk(ls.q).position)
        if fs is not None and _finite(fs.q):
            out["follower_ee"] = _xyz(self._follower.fk(fs.q).position)
        return out

    def sample(self, status: str) -> ConsoleView:
        """The view now; ``status`` is the controller's life ("running", "stopped: ...")."""
        c = self.controller
        bus = c.bus
        mc, ms = bus.mode.latest(), bus.map_state.latest()
        policy = c.runner.policy
        slow = self._slow_figures()
        return ConsoleView(
            status=status,
            t_s=c.t_s(),
            mode=mc.mode if mc is not None else None,
            mode_reason=mc.reason if mc is not None else "",
            mode_since_s=c.t_s(mc.t_ns) if mc is not None else 0.0,
            alpha=ms.alpha if ms is not None else math.nan,
            presets=tuple(c.cfg.map.presets),
            alpha_step=c.cfg.map.alpha_step,
            c_t=_xyz(ms.c_t) if ms is not None else None,
            drift_m=ms.drift if ms is not None else math.nan,
            recorder=bus.recorder.latest(),
            finetune=bus.finetune.latest(),
            finetune_k=c.cfg.policy.finetune_k,
            policy_name=policy.name,
            policy_version=str(policy.version),
            policy_queries=slow["policy_queries"],
            policy_errors=slow["policy_errors"],
            loops=self._loop_views(),
            devices=self._devices(slow),
            tracking_m=c.metrics.tracking_now_m,
            policy_gap_rad=c.metrics.policy_gap_rad,
            **self._positions(),
        )


# ------------------------------------------------------------------------------------------ app
class CopilotApp(App[int]):
    """The operator's console over one controller.

    Args:
        cfg: the configuration (the simulated setup by default).
        session_factory: builds the session from ``cfg`` (blocking; run in a thread).
        driver_class: Textual driver (the benchmark passes one that renders into a sink).
        record: a directory to record demos and takeover clips under (the recorder and its
            cameras run next to the controller, and the record key opens and closes demos);
            None: no recorder (the record key says how to start one).

    Attributes:
        session: the running session, once built.
        dashboard: the widget that draws the banner, the panels and the event log.
        refreshes: figure refreshes done (every panel sampled and redrawn where it changed).
        refresh_ns: total time spent in them [ns].
        refresh_took_ns: the most recent refreshes' durations [ns].
    """

    CSS = """
    Screen { layout: vertical; }
    """
    ENABLE_COMMAND_PALETTE = False
    TITLE = "copilot"

    def __init__(
        self,
        cfg: CopilotConfig | None = None,
        *,
        session_factory: Callable[[CopilotConfig], Session] = build_session,
        driver_class: Any = None,
        record: str | Path | None = None,
        task: str | None = None,
    ) -> None:
        super().__init__(driver_class=driver_class)
        self._task_name = task
        start_resource_tracker()
        # With a recorder, the fine-tune trains on what it records (and finetune_data).
        self.cfg = session_config(cfg or CopilotConfig(), record=record, task=task)
        if session_factory is build_session and (record is not None or task is not None):
            # A policy may see the recorder's cameras; a task's scene is on the table.
            session_factory = partial(build_session, recording=record is not None, task=task)
        self._factory = session_factory
        self._record = record
        self.recording: SessionRecording | None = None
        self.session: Session | None = None
        self.sampler: ViewSampler | None = None
        self.status = "starting"
        self.refreshes = 0
        self.refresh_ns = 0
        self.refresh_took_ns = Ring(4096)
        self.view = ConsoleView()
        self._worker: Worker[None] | None = None
        self._figures_worker: Worker[None] | None = None
        self._subs: list[Subscription[Any]] = []
        self._quitting = False
        self._signal_code: int | None = None
        self._unsignal: Callable[[], None] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.terminal_gone = False
        self.dashboard = Dashboard(keep=self.cfg.tui.log_lines, keys=self._key_names(), id="dashboard")
        self.view_column = ViewColumn(tuple(c.name for c in self.cfg.recording.cameras), id="view")
        self._alpha: float | None = None
        self._finetune_state = ""
        self._policy_version = ""
        self._errors_said, self._error_said, self._error_said_at = 0, "", -math.inf
        self._bind_keys()

    # -------------------------------------------------------------------- set-up
    def key_name(self, action: str) -> str:
        """The first configured key of ``action`` as the footer shows it ("g", "space", "esc")."""
        spec = dict(self.cfg.tui.keys.bindings()).get(action, "")
        first = spec.split(",")[0].strip()
        return _KEY_DISPLAY.get(first, first)

    def _key_names(self) -> dict[str, str]:
        keys = self.cfg.tui.keys
        holds = [k.strip() for k in keys.hold.split(",") if k.strip()]
        return {
            "resume": self.key_name("resume"),
            "toggle": self.key_name("toggle"),
            "hold": " or ".join(_KEY_DISPLAY.get(k, k) for k in holds[:2]),
        }

    def _bind_keys(self) -> None:
        """Bindings from ``cfg.tui.keys`` (only the first key of an action shows in the footer)."""
        presets = self.cfg.map.presets
        labels = {
            # Short: the whole footer fits 80 columns (the banner and the map panel say more).
            "toggle": ("switch", "switch"),
            "alpha_up": ("alpha(1)", "α×"),
            "alpha_down": ("alpha(-1)", "α÷"),
            "record": ("record", "record"),
            "finetune": ("finetune", "fine-tune"),
            "hold": ("hold", "HOLD"),
            "resume": ("resume", "resume"),
            "quit": ("quit", "quit"),
        }
        for i, a in enumerate(presets):
            labels[f"preset_{i + 1}"] = (f"preset({i})", f"α {a:g}")
        if self._task_name is not None:
            labels["reset"] = ("reset_task", "reset")
        # The stop, the quit and the resume first: on an 80-column terminal the footer cuts off
        # the end of the line, and those must always be on screen.
        first = ("quit", "hold", "resume")
        ordered = sorted(self.cfg.tui.keys.bindings(), key=lambda nb: first.index(nb[0]) if nb[0] in first else len(first))
        for name, spec in ordered:
            if name not in labels:
                continue  # a preset key beyond the configured presets
            action, description = labels[name]
            # The presets are named in the map panel ("presets 1:2 2:0.5"): left out of the
            # footer, it fits an 80-column terminal.
            shown = not name.startswith("preset_")
            for j, key in enumerate(k.strip() for k in spec.split(",")):
                # Per-instance bindings: Textual's BINDINGS are per class, and its keymap can only
                # re-key bindings that exist, while these (and their labels) come from the config.
                self._bindings.bind(key, action, description, show=shown and j == 0, key_display=_KEY_DISPLAY.get(key))
        # The view column's keys are named in its own titles, not in the (full) footer.
        keys = self.cfg.tui.keys
        for spec, action, description in ((keys.camera, "view_camera", "camera"), (keys.plots, "view_plots", "plots")):
            for key in (k.strip() for k in spec.split(",")):
                self._bindings.bind(key, action, description, show=False)

    def compose(self) -> ComposeResult:
        """The console (banner, panels, event log) and the footer with the keys."""
        yield ConsoleBody(self.dashboard, self.view_column)
        yield Footer()

    def on_mount(self) -> None:
        """Start the controller; draw the starting screen; SIGINT, SIGTERM and SIGHUP quit safely."""
        self._loop = asyncio.get_running_loop()
        self._unsignal = SHUTDOWN.set_stop(self.quit_by_signal, self._loop)
        self._refresh_now()
        self._worker = self.run_worker(self._run_controller(), name="controller", group="controller", exit_on_error=False)

    async def _run_controller(self) -> None:
        """Build the session off the loop, then run the controller on it until stopped."""
        session = await asyncio.to_thread(self._factory, self.cfg)
        self.session = session
        self.sampler = ViewSampler(session.controller)
        self._start_relays(session)
        tasks: list[asyncio.Task[None]] = []
        if self._record is not None:
            self.recording = SessionRecording(session, self.cfg, self._record, self.notice)
            tasks = self.recording.tasks()
        self.post_message(ControllerReady())
        try:
            await session.controller.run()
        finally:
            # The recorder samples until cancelled, then closes the open files (its writer
            # finishes its queue); wait for that so that quitting never leaves a clip half written.
            for t in tasks:
                t.cancel()
            if tasks:
                await asyncio.gather(*tasks, return_exceptions=True)

    def _start_relays(self, session: Session) -> None:
        bus = session.controller.bus
        self._alpha = session.controller.mapping.position.alpha
        self._policy_version = str(session.controller.runner.policy.version)
        relays = (
            (bus.mode, self._fmt_mode),
            (bus.holds, self._fmt_hold),
            (bus.faults, self._fmt_fault),
            (bus.map_state, self._fmt_map),
            (bus.finetune, self._fmt_finetune),
        )
        for topic, fmt in relays:
            sub = topic.subscribe(maxsize=256)
            self._subs.append(sub)
            self.run_worker(self._relay(sub, fmt), group="relays", exit_on_error=False)

    async def _relay(self, sub: Subscription[Any], fmt: Callable[[Any], BusEvent | None]) -> None:
        async for msg in sub:
            event = fmt(msg)
            if event is not None:
                self.post_message(event)

    # ------------------------------------------------------------------ events in
    def _ctl_t(self, t_ns: int) -> float:
        c = self.controller
        return c.t_s(t_ns) if c is not None else 0.0

    def _fmt_mode(self, mc: ModeChange) -> BusEvent:
        hand = self.session.hand if self.session is not None else None
        if hand is not None:
            hand.engage(mc.mode is Mode.TELEOP)  # the simulated person grabs the handle in TELEOP only
        if mc.previous is mc.mode:
            return BusEvent(self._ctl_t(mc.t_ns), "mode", f"{mc.mode.name} ({mc.reason})", "bold")
        style = {Mode.TELEOP: "bold green", Mode.POLICY: "bold blue", Mode.HOLD: "bold red"}[mc.mode]
        return BusEvent(self._ctl_t(mc.t_ns), "mode", f"{mc.previous.name} → {mc.mode.name}: {mc.reason}", style)

    def _fmt_hold(self, h: Hold) -> BusEvent:
        return BusEvent(self._ctl_t(h.t_ns), "hold", h.reason, "bold red")

    def _fmt_fault(self, f: Fault) -> BusEvent:
        return BusEvent(self._ctl_t(f.t_ns), "fault", f"[{f.source}] {f.reason}", "bold yellow")

    def _fmt_map(self, m: MapState) -> BusEvent | None:
        """An alpha change, from -> to (the map is also published for a re-centring)."""
        before, self._alpha = self._alpha, m.alpha
        if before is None or math.isclose(before, m.alpha, rel_tol=1e-9):
            return None
        return BusEvent(self._ctl_t(m.t_ns), "alpha", f"{before:.3g} → {m.alpha:.3g}", "bold magenta")

    def _fmt_finetune(self, st: FinetuneStatus) -> BusEvent | None:
        """Fine-tune started / finished (with its validation loss) / failed, and a policy swap."""
        t = self._ctl_t(st.t_ns)
        before_state, self._finetune_state = self._finetune_state, st.state
        before_version, self._policy_version = self._policy_version, st.policy_version
        if before_version and st.policy_version != before_version:
            self.post_message(BusEvent(t, "swap", f"policy swapped: version {before_version} → {st.policy_version}", "bold blue"))
        if st.state == "failed":  # every failure says why, even right after another
            return BusEvent(t, "tune", f"fine-tune failed: {st.message}", "bold red")
        if st.state == before_state:
            return None
        if st.state == "running":
            return BusEvent(t, "tune", f"fine-tune started ({st.total} steps)", "bold cyan")
        if st.state == "done":
            return BusEvent(t, "tune", f"fine-tune finished: {st.message}", "bold green")
        return None

    @on(BusEvent)
    def _handle_bus_event(self, event: BusEvent) -> None:
        self.dashboard.add_event(event.t_s, event.kind, event.text, event.style)

    def notice(self, text: str, style: str = "cyan") -> None:
        """Log one of the console's own notices."""
        c = self.controller
        self.post_message(BusEvent(c.t_s() if c is not None else 0.0, "info", text, style))

    @on(ControllerReady)
    def _handle_ready(self, _: ControllerReady) -> None:
        self.status = "running"
        self._figures_worker = self.run_worker(self._figures(), name="figures", group="figures")
        self.notice(f"controller running in HOLD: press {self.key_name('resume')} to resume into TELEOP")
        # Freeze what set-up allocated: the collector's full passes are the largest pauses the
        # control loop would otherwise see (as in the headless run).
        gc.collect()
        gc.freeze()

    @on(Worker.StateChanged)
    def _handle_worker(self, event: Worker.StateChanged) -> None:
        ended = (WorkerState.SUCCESS, WorkerState.ERROR, WorkerState.CANCELLED)
        if event.worker is not self._worker or event.state not in ended:
            return
        err = event.worker.error
        # copilot's own errors say what went wrong in words; anything else also names its type.
        why = "stopped" if err is None else str(err) if isinstance(err, CopilotError) else f"{type(err).__name__}: {err}"
        self.post_message(ControllerStopped(why))

    @on(ControllerStopped)
    def _handle_stopped(self, event: ControllerStopped) -> None:
        self.status = f"stopped: {event.reason}"
        if self._figures_worker is not None:
            self._figures_worker.cancel()
        self.notice(f"controller {self.status}", "bold red" if event.reason != "stopped" else "cyan")
        self._refresh_now()

    # -------------------------------------------------------------------- refresh
    def _sample(self) -> ConsoleView:
        view = self.sampler.sample(self.status) if self.sampler is not None else ConsoleView(status=self.status)
        self.view = view
        return view

    def _refresh_now(self) -> None:
        """Sample the view and show every part at once (start-up, stop, tests)."""
        self.dashboard.show(self._sample())

    async def _figures(self) -> None:
        """Refresh the figures at ``refresh_hz`` in the control loop's idle time (a worker).

        The control loop ticks on a kernel timer at absolute multiples of its period. This worker
        wakes on a kernel timer locked to the same grid, a quarter of a control period after a
        deadline, when the tick has run: it samples the view, turns it into text and marks the
        changed lines, all in the gap before the next tick. Textual renders those lines a few
        loop turns later; a frame takes longer than the gap on a slow machine, and it then
        mostly runs right after the next tick, delaying the one after by a fraction of a period.
        """
        control_ns = round(1e9 / self.cfg.loops.control_hz)
        period_ns = max(2, round(1e9 / self.cfg.tui.refresh_hz / control_ns)) * control_ns
        with PeriodicTimer(period_ns * 1e-9, phase=(control_ns // 4) / period_ns) as timer:
            while True:
                await timer.tick()
                t0 = time.perf_counter_ns()
                self.dashboard.apply(self.dashboard.text_of(self._sample()))
                self._say_policy_errors()
                self._count_refresh(time.perf_counter_ns() - t0)

    def _say_policy_errors(self) -> None:
        """Log the policy's failed queries and the last one's reason: at once for a new reason,
        else at most every ``POLICY_ERRORS_EVERY_S`` (a policy that fails on every query would
        otherwise fill the log)."""
        c = self.controller
        if c is None or c.runner.errors == self._errors_said:
            return
        r, now = c.runner, time.monotonic()
        if r.last_error == self._error_said and now - self._error_said_at < POLICY_ERRORS_EVERY_S:
            return
        n = r.errors - self._errors_said
        self._errors_said, self._error_said, self._error_said_at = r.errors, r.last_error, now
        failed = "1 failed query" if n == 1 else f"{n} failed queries"
        self.notice(f"policy {r.policy.name}: {failed} ({r.queries} answered in all); last error: {r.last_error}", "bold red")

    def get_line_filters(self) -> Sequence[LineFilter]:
        """Textual's line filters, less the ANSI-to-truecolor one.

        That filter runs on every line of every widget a frame touches, about a fifth of the cost
        of a frame; without it the terminal shows the 16 ANSI colours in its own palette.
        """
        return [f for f in super().get_line_filters() if not isinstance(f, ANSIToTruecolor)]

    def _count_refresh(self, took_ns: int) -> None:
        self.refreshes += 1
        self.refresh_ns += took_ns
        self.refresh_took_ns.append(took_ns)

    # ---------------------------------------------------------------- commands out
    @property
    def controller(self) -> Controller | None:
        """The controller, once the session is built."""
        return self.session.controller if self.session is not None else None

    def _live_controller(self) -> Controller | None:
        c = self.controller
        if c is None or self.status != "running":
            self.notice(f"controller not running ({self.status})", "yellow")
            return None
        return c

    def _send_op(self, action: OperatorAction, value: float | None = None) -> bool:
        c = self._live_controller()
        if c is None:
            return False
        c.send(action, value, origin="tui")
        return True

    def action_view_camera(self) -> None:
        """Show the next camera in the view column, then hide the camera panel."""
        self.view_column.cycle_camera()

    def action_view_plots(self) -> None:
        """Switch the view column between the plots and their figures as numbers."""
        self.view_column.toggle_plots()

    def action_switch(self) -> None:
        """Take over (POLICY -> TELEOP) or hand back (TELEOP -> POLICY)."""
        self._send_op(OperatorAction.TOGGLE)

    def action_alpha(self, direction: int) -> None:
        """Multiply (direction 1) or divide (-1) alpha by ``map.alpha_step``."""
        c = self._live_controller()
        if c is None:
            return
        alpha = c.mapping.position.alpha * self.cfg.map.alpha_step ** int(direction)
        c.send(OperatorAction.SET_ALPHA, alpha, origin="tui")

    def action_preset(self, index: int) -> None:
        """Pick the preset alpha number ``index`` (0-based)."""
        presets = self.cfg.map.presets
        if 0 <= index < len(presets):
            self._send_op(OperatorAction.SET_ALPHA, float(presets[index]))

    def action_hold(self) -> None:
        """The stop."""
        self._send_op(OperatorAction.HOLD)

    def action_resume(self) -> None:
        """Leave HOLD into TELEOP."""
        self._send_op(OperatorAction.RESUME)

    def _recording(self) -> bool:
        c = self.controller
        st = c.bus.recorder.latest() if c is not None else None
        return bool(st is not None and st.recording)

    def action_record(self) -> None:
        """Start or stop a demo recording (through the recorder's operator actions)."""
        if self._record is None:
            self.notice("record: no recorder runs; start the console with copilot tui --record DIR", "yellow")
            return
        # The key opens and closes a demo; a takeover's clip is the recorder's own (it closes at
        # the hand-back), so what is open decides the words, not "recording" alone.
        demo = self._demo_open()
        action = operator_action(*RECORD_TOGGLE) or operator_action(*(RECORD_STOP if demo else RECORD_START))
        if action is None:
            self.notice("record: not available (no recording actions in this build)", "yellow")
        elif self._send_op(action):
            clip = " (the takeover's clip records on; it closes at the hand-back)" if self._clip_open() else ""
            self.notice(("record: stopping the demo" if demo else "record: starting a demo") + clip)

    def _recorder_kinds(self) -> set[str]:
        c = self.controller
        st = c.bus.recorder.latest() if c is not None else None
        return set(st.kind.split("+")) if st is not None and st.recording else set()

    def _demo_open(self) -> bool:
        return "demo" in self._recorder_kinds()

    def _clip_open(self) -> bool:
        return "clip" in self._recorder_kinds()

    def action_reset_task(self) -> None:
        """HOLD, and the task's objects at the next layout (off the loop: a round trip to the
        physics process)."""
        scene = self.session.task if self.session is not None else None
        if scene is None or self._live_controller() is None:
            return
        self.run_worker(self._reset_task(scene), group="reset", exclusive=True, exit_on_error=False)

    async def _reset_task(self, scene: Any) -> None:
        try:
            self.notice(await asyncio.to_thread(scene.reset))
        except CopilotError as err:
            self.notice(f"reset: {err}", "yellow")

    def action_finetune(self) -> None:
        """Trigger a fine-tune (through the fine-tuner's operator action)."""
        action = operator_action(*FINETUNE)
        c = self.controller
        if action is None:
            self.notice("fine-tune: not available (no fine-tune action in this build)", "yellow")
        elif c is not None and not c.runner.policy.fine_tunable:
            # Nothing would answer the command: say why instead of sending it.
            self.notice(
                f"fine-tune: the {c.runner.policy.name} policy does not learn; "
                'fine-tuning needs a learned one ([policy] kind = "act")',
                "yellow",
            )
        elif self._send_op(action):
            self.notice("fine-tune: requested (it starts once the fine-tuner takes it)")

    # ----------------------------------------------------------------------- quit
    async def action_quit(self) -> None:
        """Quit safely; asks first while a recording is open."""
        if self._quitting or isinstance(self.screen, ConfirmQuit):
            return
        kind = self._open_file()
        if kind:
            self.push_screen(ConfirmQuit(kind), self._quit_answer)
            return
        await self.quit_safely()

    def _open_file(self) -> str:
        """What a quit now would cut short: "demo", "clip", "demo+clip", or "" for nothing.

        The recorder itself is asked, not its last status (published at its own rate, up to a
        step late); and right after a takeover the clip counts as open before the recorder's next
        step opens it, so a ``q`` pressed in between still asks."""
        rec, c = self.recording, self.controller
        if rec is None or c is None:
            st = c.bus.recorder.latest() if c is not None else None
            return (st.kind or "recording") if st is not None and st.recording else ""
        kinds = [k for k in rec.recorder.status().kind.split("+") if k]
        mc = c.bus.mode.latest()
        if "clip" not in kinds and mc is not None and mc.previous is Mode.POLICY and mc.mode is Mode.TELEOP:
            kinds.append("clip")
        return "+".join(kinds)

    def _quit_answer(self, yes: bool | None) -> None:
        if yes:
            self.run_worker(self.quit_safely(), group="quit", exclusive=True)
        else:
            self.notice("quit cancelled")

    def get_driver_class(self) -> type[Driver]:
        """Textual's driver for this terminal, with an output that tells when the terminal is gone."""
        return hangup_safe(super().get_driver_class(), self._terminal_lost_in_thread)

    def _terminal_lost_in_thread(self) -> None:
        loop = self._loop
        if loop is None:
            return
        try:
            loop.call_soon_threadsafe(self.terminal_lost)
        except RuntimeError:  # the loop has closed: the console has finished already
            pass

    def terminal_lost(self) -> None:
        """The terminal is gone (its writes fail): nobody sees the console or can press a key, so
        it quits safely as on SIGHUP, exit status 129, whether or not that signal comes."""
        if self.terminal_gone:
            return
        self.terminal_gone = True
        self.quit_by_signal(signal.SIGHUP)

    def quit_by_signal(self, signum: int) -> None:
        """What ``q`` does, without asking, for SIGINT, SIGTERM or SIGHUP; the exit status is
        128 + ``signum``. (A second signal forces the exit: :mod:`copilot.shutdown`.)"""
        self._signal_code = exit_code(signum)
        if self._quitting:
            return  # a quit is under way: it ends with the signal's status
        self.notice(f"{signal_name(signum)}: quitting safely (a second signal forces the exit)", "bold yellow")
        if isinstance(self.screen, ConfirmQuit):
            self.pop_screen()
        self._quitting = True
        self.run_worker(self.quit_safely(), group="quit", exclusive=True)

    async def quit_safely(self) -> None:
        """HOLD, close the open clip and demo, stop the devices, then leave."""
        self._quitting = True
        c = self.controller
        if c is not None and self.status == "running":
            self.notice("quitting: HOLD, closing the open clip, stopping the devices")
            c.send(OperatorAction.HOLD, origin="tui quit")
            stop = operator_action(*RECORD_STOP)
            if stop is not None and self._recording():
                c.send(stop, origin="tui quit")
            await self._wait(lambda: c.mode is Mode.HOLD, _QUIT_HOLD_WAIT_S)
            c.stop()
        if self._worker is not None and not self._worker.is_finished:
            await self._wait(lambda: self._worker is not None and self._worker.is_finished, _QUIT_STOP_WAIT_S)
        code = 1 if self._worker is not None and self._worker.error is not None else 0
        if self._signal_code is not None:
            code = self._signal_code
        self.exit(code, return_code=code)

    @staticmethod
    async def _wait(done: Callable[[], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not done():
            if time.monotonic() > deadline:
                return False
            await asyncio.sleep(0.005)
        return True

    def on_unmount(self) -> None:
        """Release the subscriptions and the frozen heap (tests run many apps in one process)."""
        if self._unsignal is not None:
            self._unsignal()
        for sub in self._subs:
            sub.close()
        if self.sampler is not None:
            self.sampler.close()
        c = self.controller
        if c is not None:
            c.stop()  # the worker is cancelled too; Controller.run's finally closes the devices
        gc.unfreeze()
