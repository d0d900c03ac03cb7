"""The console's view column: the camera panel above the live plots, right of the dashboard.

:class:`ViewColumn` runs one worker with two slots per refresh period, on kernel timers locked to
the control loop's deadlines. The commit slot is on the dashboard's refresh grid: it lands in the
same gap after a tick as a refresh and only swaps in what is ready (a camera frame's bands, the
plots' rows), so Textual draws them in the refresh's own frame and the column adds no frame and no
length to the refresh's slot. The work slot, half a period later, in a gap with no refresh and no
frame, does the rest: draining the camera and mode subscriptions, one plot sample every
:data:`SAMPLE_S` from what the dashboard already sampled (no forward kinematics of its own) and the
control loop's periods since the last sample, and making at most one piece of drawing ready (the
next camera frame shrunk and cut into rows, or the plots' rows). The plots are built in a separate process
(:mod:`tui.plots`); the cameras render in the simulation's render process (:mod:`sim.mujoco_camera`)
or their own drivers.

Without ``--record`` no recorder publishes frames, so the column runs a :class:`CameraFeed` of its
own for the configured cameras (``[[recording.cameras]]``), or the scene's agent and wrist cameras
on the MuJoCo follower, and closes it before the controller closes the follower. That feed runs
only the camera the panel shows, at the rate the panel draws it: rendering the others (a
simulated camera costs 15-20 ms of a core a frame on this CPU) would be work nobody sees, on the
cores the control loop and the physics share. The camera key moves the feed to the next camera;
hiding the panel or the column stops it.

The column shows on a terminal at least :data:`AUTO_MIN_WIDTH` columns wide (the dashboard keeps
its three panels readable); the camera and plot keys show it on a narrower one.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import time
from typing import TYPE_CHECKING, Any, Protocol, cast

import numpy as np
from textual.containers import Horizontal, Vertical
from textual.events import Resize
from textual.widget import Widget

from copilot.bus import Subscription
from copilot.errors import CopilotError
from copilot.messages import CameraFrame, Fault, ModeChange
from copilot.timing import PeriodicTimer
from tui.camera_panel import CAMERA_HZ, CameraPanel, TextLine
from tui.plots import DrawProcess, PlotPanel, PlotSample, PlotSampler

if TYPE_CHECKING:
    from copilot.app.recording import SessionRecording
    from copilot.app.session import Session
    from copilot.config import CopilotConfig
    from copilot.controller import Controller
    from tui.view_model import ConsoleView


class ConsoleHost(Protocol):
    """What the view column reads of the app that hosts it (:class:`tui.app.CopilotApp`): the
    session once it runs, its status, its configuration and latest view, and its notices."""

    cfg: CopilotConfig
    session: Session | None
    recording: SessionRecording | None
    status: str
    view: ConsoleView

    @property
    def controller(self) -> Controller | None: ...

    def notice(self, text: str, style: str = ...) -> None: ...

    def key_name(self, action: str) -> str: ...


__all__ = ["SAMPLE_S", "PLOT_HZ", "AUTO_MIN_WIDTH", "COLUMN_WIDTH", "panel_cameras", "ViewColumn", "ConsoleBody"]

SAMPLE_S = 0.1  # plot sample interval [s]
PLOT_HZ = 1.0  # plot redraws per second [Hz]
FEED_FPS = CAMERA_HZ  # the rate the column's own camera feed asks of the camera it shows (what it draws) [Hz]
AUTO_MIN_WIDTH = 150  # the column shows by itself from this terminal width [cells]
COLUMN_WIDTH = 46  # [cells]


def panel_cameras(cfg: Any, follower: Any) -> tuple[Any, ...]:
    """The cameras the panel feeds itself without a recorder: the configured ones, else the
    scene's agent and wrist render cameras on a realtime MuJoCo follower, else none."""
    from copilot.config import CameraConfig

    if cfg.recording.cameras:
        return tuple(cfg.recording.cameras)
    if type(follower).__name__ == "MujocoFollower" and getattr(follower, "realtime", False):
        return tuple(CameraConfig(name=n, source=f"mujoco:{n}") for n in ("agentview", "wrist"))
    return ()


class ViewColumn(Vertical):
    """The camera panel and the plots, fed from the app's controller once it runs.

    Args:
        cameras: the camera names to offer before any frame arrives.

    Attributes:
        camera_panel: the camera panel.
        plots: the plot panel.
        sampler: the plots' figures.
        forced: None while the column shows by the terminal's width; True / False once a key
            showed or hid it.
        started: whether the column has shown, and its camera feed and draw process started.
        feed: the camera feed the column runs itself (no recorder) for the camera shown, once started.
        viewer_wanted: open MuJoCo's viewer too (``copilot tui --viewer``); viewer: it, once open.
        slots: work slots run; busy: commit slots that showed something.
    """

    DEFAULT_CSS = f"""
    ViewColumn {{ width: {COLUMN_WIDTH}; height: 1fr; }}
    ViewColumn > .plots-title {{ margin-top: 1; }}
    """

    def __init__(self, cameras: tuple[str, ...] = (), **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.camera_panel = CameraPanel(cameras)
        self.plots_title = TextLine(classes="plots-title")
        self.plots = PlotPanel()
        self.sampler = PlotSampler(1.0)
        self.forced: bool | None = None
        self.slots = 0
        self.busy = 0
        self._draw = DrawProcess()
        self._draw_seq = 0
        self._last_sample_s = -math.inf
        self._last_plot_s = -math.inf
        self._plot_version = -1
        self._ticks_seen = 0
        self._subs: list[Subscription[Any]] = []
        self._feed_task: asyncio.Task[None] | None = None
        self._feed_cams: dict[str, Any] = {}  # the cameras the column may feed itself, by name
        self._draw_start: asyncio.Task[None] | None = None
        self.feed: Any = None  # the camera feed the column runs without a recorder
        self.started = False
        self.viewer_wanted = False  # copilot tui --viewer
        self.viewer: Any = None
        self._viewer_task: asyncio.Task[None] | None = None
        self.draw_error = ""

    def compose(self) -> Any:
        yield self.camera_panel
        yield self.plots_title
        yield self.plots

    def on_mount(self) -> None:
        """Start the worker; the titles say what the keys do."""
        self._titles()
        self.camera_panel.update_title()
        self.run_worker(self._run(), name="view", group="view", exit_on_error=False)

    @property
    def _app(self) -> ConsoleHost:
        return cast(ConsoleHost, self.app)  # mounted only in CopilotApp

    def _key(self, action: str, default: str) -> str:
        try:
            return self._app.key_name(action) or default
        except AttributeError:
            return default

    def _titles(self) -> None:
        other = "numbers" if self.plots.mode == "plots" else "plots"
        self.plots_title.set(
            ("last 10 s", "bold"),
            (f"  {self._key('plots', 'p')}: {other}", "dim"),
            (f"  {self._key('camera', 'c')}: next camera / hide", "dim"),
        )

    # ----------------------------------------------------------------------------- keys
    def cycle_camera(self) -> str:
        """The camera key: show the column, then the next camera, then hide the camera panel (the
        plots stay); then the first camera again, except on a terminal too narrow for the column
        to show by itself, where the key hides the whole column (and gives the panels their room back)."""
        if not self.display:
            self.show(True)
            if self.camera_panel.selected < 0:
                self.camera_panel.cycle()
        elif self.camera_panel.selected < 0 and self.app.size.width < AUTO_MIN_WIDTH:
            self.show(False)
            return "column hidden"
        else:
            self.camera_panel.cycle()
        self._follow_camera()
        return self.camera_panel.camera or "hidden"

    def toggle_plots(self) -> str:
        """The plots key: switch between the plots and the same figures as numbers."""
        if not self.display:
            self.show(True)
        else:
            self.plots.mode = "numbers" if self.plots.mode == "plots" else "plots"
        self._titles()
        self._plot_version = -1  # redraw now in the new mode
        self._last_plot_s = -math.inf
        return self.plots.mode

    def show(self, on: bool) -> None:
        """Show or hide the column (a key's choice: the terminal's width no longer decides)."""
        self.forced = on
        self.display = on
        self._follow_camera()

    def fit(self, width: int) -> None:
        """Show the column when the terminal is wide enough, unless a key decided."""
        if self.forced is None:
            self.display = width >= AUTO_MIN_WIDTH
            self._follow_camera()

    # ----------------------------------------------------------------------------- worker
    async def _run(self) -> None:
        app = self._app
        while app.session is None or app.status == "starting":
            if app.status.startswith("stopped"):
                return
            await asyncio.sleep(0.05)
        c = app.controller
        assert c is not None
        self.sampler.nominal_ms = 1e3 / c.cfg.loops.control_hz
        frames: Subscription[CameraFrame] = c.bus.camera.subscribe(maxsize=16)
        modes: Subscription[ModeChange] = c.bus.mode.subscribe(maxsize=64)
        faults: Subscription[Fault] = c.bus.faults.subscribe(maxsize=64)
        self._subs += [frames, modes, faults]
        if self.viewer_wanted:
            self._viewer_task = asyncio.create_task(self._run_viewer(app))
        # Two slots per refresh period. The commit slot is on the dashboard's refresh grid exactly
        # (tui.app.CopilotApp._figures): it lands in the same gap after a control tick as a
        # refresh, and Textual draws what it shows in the refresh's own frame, so the column adds
        # no frame of its own; it only swaps in what is ready, so the refresh's slot gets no
        # longer. The work slot, half a period later (a gap with no refresh and no frame), does
        # the bookkeeping and makes the next camera frame or plot ready.
        control_ns = round(1e9 / c.cfg.loops.control_hz)
        period_ns = max(2, round(1e9 / c.cfg.tui.refresh_hz / control_ns)) * control_ns
        commit_phase = (control_ns // 4) / period_ns
        work_phase = ((period_ns // 2 // control_ns) * control_ns + control_ns // 4) / period_ns

        async def commit_slots() -> None:
            with PeriodicTimer(period_ns * 1e-9, phase=commit_phase) as timer:
                while not c.stopping.is_set():
                    await timer.tick()
                    if self.display and not self.started:
                        self._start(app)
                    self._commit()

        async def work_slots() -> None:
            with PeriodicTimer(period_ns * 1e-9, phase=work_phase) as timer:
                while not c.stopping.is_set():
                    await timer.tick()
                    self._slot(c, frames, modes, faults)

        try:
            await asyncio.gather(commit_slots(), work_slots())
        finally:
            self.close()

    def _start(self, app: ConsoleHost) -> None:
        """What the column costs starts the first time it shows: its own camera feed (without a
        recorder, whose feed already publishes) and the draw process (in the background: the
        camera panel draws meanwhile)."""
        self.started = True
        if app.recording is None:
            self._start_feed(app)
        self._draw_start = asyncio.create_task(self._start_draw())

    async def _run_viewer(self, app: ConsoleHost) -> None:
        """Open MuJoCo's viewer once the follower is connected (or say why not); close it when
        the controller stops, before the follower closes."""
        from tui.viewer import ViewerProcess, display_missing

        c = app.controller
        assert c is not None
        missing = display_missing()
        if missing is not None:
            app.notice(missing, "yellow")
            return
        while not c.follower.connected and not c.stopping.is_set():
            await asyncio.sleep(0.05)
        viewer = ViewerProcess(c.follower)
        try:
            await asyncio.to_thread(viewer.start)
        except CopilotError as err:
            app.notice(f"--viewer: {err}", "yellow")
            return
        self.viewer = viewer
        app.notice("--viewer: MuJoCo's viewer is open (closing its window leaves the console running)")
        try:
            await c.stopping.wait()
        finally:
            await asyncio.shield(asyncio.to_thread(viewer.close))

    async def _start_draw(self) -> None:
        try:
            await asyncio.to_thread(self._draw.start)
        except CopilotError as err:
            self.draw_error = str(err)

    def _start_feed(self, app: ConsoleHost) -> None:
        c = app.controller
        assert c is not None
        # Only for the screen: frames at the rate the panel draws them, each read once.
        cams = tuple(dataclasses.replace(cam, fps=min(cam.fps, FEED_FPS)) for cam in panel_cameras(app.cfg, c.follower))
        for cam in cams:
            if cam.name not in self.camera_panel.names:
                self.camera_panel.names.append(cam.name)
        self.camera_panel.update_title()
        self._feed_cams = {cam.name: cam for cam in cams}
        self._follow_camera()

    def _follow_camera(self) -> None:
        """Run the column's own feed for the camera the panel shows, and for no other: a new
        feed when the shown camera changed (it starts once the old one has closed its camera),
        none while the panel or the column is hidden."""
        if not self._feed_cams:  # not started, or a recorder's feed publishes the frames
            return
        from copilot.recording.recorder import CameraFeed, make_camera

        app = self._app
        c = app.controller
        if c is None:
            return
        shown = self.camera_panel.camera if self.display and self.camera_panel.display else None
        wanted = shown if shown in self._feed_cams else None
        if wanted == (self.feed.cameras[0].name if self.feed is not None else None):
            return
        previous, self._feed_task, self.feed = self._feed_task, None, None
        if previous is not None:
            previous.cancel()
        if wanted is None:
            return
        try:
            feed = CameraFeed(c.bus, [make_camera(self._feed_cams[wanted], follower=c.follower)], poll_factor=1.0)
        except CopilotError as err:
            app.notice(f"camera panel: {err}", "yellow")
            return
        self.feed = feed
        self._feed_task = asyncio.create_task(self._feed(c, feed, previous))

    @staticmethod
    async def _feed(c: Any, feed: Any, previous: asyncio.Task[None] | None = None) -> None:
        if previous is not None:  # its camera closed first: the same camera may be opened again
            await asyncio.gather(previous, return_exceptions=True)
        while not c.follower.connected and not c.stopping.is_set():  # render cameras need the scene
            await asyncio.sleep(0.01)
        run = asyncio.create_task(feed.run())
        stopping = asyncio.create_task(c.stopping.wait())
        try:
            # The cameras close as soon as the controller stops, before it closes the follower.
            await asyncio.wait({run, stopping}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in (run, stopping):
                t.cancel()
            await asyncio.gather(run, stopping, return_exceptions=True)

    def _commit(self) -> None:
        """The commit slot: show what the work slot made ready (reference swaps and repaints)."""
        if self.camera_panel.commit() | self.plots.commit():
            self.busy += 1

    def _slot(
        self, c: Any, frames: Subscription[CameraFrame], modes: Subscription[ModeChange], faults: Subscription[Fault]
    ) -> None:
        """One work slot: the cheap bookkeeping, then at most one piece of drawing made ready."""
        self.slots += 1
        panel = self.camera_panel
        for frame in frames.drain():
            panel.offer(frame)
        for f in faults.drain():
            if f.source.startswith("camera:"):
                panel.faults[f.source.split(":", 1)[1]] = f.reason
                panel.update_title()
        for mc in modes.drain():
            self.sampler.add_mode(mc, c.t_s(mc.t_ns))
        now = time.monotonic()
        if now - self._last_sample_s >= SAMPLE_S:
            self._last_sample_s = now
            self._sample(c)
        if not self._plot_step(now):
            panel.prepare(now)

    def _sample(self, c: Any) -> None:
        view = self._app.view
        meter = c.meters["control"]
        new = meter.ticks - self._ticks_seen
        self._ticks_seen = meter.ticks
        periods = meter.periods_ms(last=max(1, min(new, 4096))) if new > 1 else np.zeros(0)

        def xy(p: Any) -> tuple[float, float] | None:
            return None if p is None else (p[0] * 1e3, p[1] * 1e3)

        self.sampler.add(
            PlotSample(
                c.t_s(),
                xy(view.leader_ee),
                xy(view.follower_ee),
                float(periods.max()) if periods.size else math.nan,
                float(np.median(periods)) if periods.size else math.nan,
            )
        )

    def _plot_step(self, now: float) -> bool:
        """Show the plots' rows that came back, else ask for new ones when due (one request in
        flight); numbers mode shows the figures directly."""
        if not self.display:
            return False
        if self.plots.mode == "numbers":
            if now - self._last_plot_s >= 1.0 / PLOT_HZ and self.sampler.version != self._plot_version:
                self._last_plot_s, self._plot_version = now, self.sampler.version
                self.plots.prepare_numbers(self.sampler.figures())
                return True
            return False
        got = self._draw.poll()
        if got is not None:
            seq, rows = got
            if seq == self._draw_seq and self.plots.mode == "plots":
                self.plots.prepare_plots(rows)
                return True
        if self._draw.error:
            self.draw_error, self._draw.error = self._draw.error, ""
        if now - self._last_plot_s >= 1.0 / PLOT_HZ and self.sampler.version != self._plot_version:
            self._draw_seq += 1
            if self._draw.send(self._draw_seq, self.sampler.figures(), self.plots.sizes):
                self._last_plot_s, self._plot_version = now, self.sampler.version
        return False

    def close(self) -> None:
        """Stop the subscriptions, the camera feed and the draw process."""
        for sub in self._subs:
            sub.close()
        self._subs.clear()
        if self._feed_task is not None:
            self._feed_task.cancel()
        if self.viewer is not None:
            self.viewer.close()
        self._draw.close()

    def on_unmount(self) -> None:
        """Nothing outlives the console."""
        self.close()


class ConsoleBody(Horizontal):
    """The dashboard and, right of it, the view column (shown by the terminal's width)."""

    DEFAULT_CSS = """
    ConsoleBody { height: 1fr; }
    ConsoleBody > Dashboard { width: 1fr; }
    """

    def __init__(self, dashboard: Widget, column: ViewColumn, **kwargs: Any) -> None:
        super().__init__(dashboard, column, **kwargs)
        self.column = column

    def on_resize(self, event: Resize) -> None:
        """The column shows when the terminal is wide enough (unless a key decided)."""
        self.column.fit(event.size.width)
