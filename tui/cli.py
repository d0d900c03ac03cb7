"""``copilot tui`` and ``copilot bench tui``: parsers here, implementations imported when they run.

``copilot bench tui --json`` measures, in one process, the control loop's period p99 running
headless, with the console on the same event loop, and with the console's view column on (the
camera panel drawing the simulation's render cameras, and the live plots), alternating the three
``--rounds`` times, and how often the console's figures, camera frames and plots reach the screen. The console renders through a driver that
builds every frame's terminal output exactly as on a real terminal (Textual's headless driver
skips that step) and counts it instead of writing it, so Textual's whole rendering cost is in the
figure. Other busy processes on the machine blur both phases alike; ``chrt -r 10 copilot bench
tui`` (as root) takes them out of the comparison.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import sys
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np

from copilot.cliargs import counted, non_negative_float, positive_float, positive_int, writable_dir
from copilot.jsonio import dumps

__all__ = ["register", "run_tui_bench"]


def _tui(args: argparse.Namespace) -> int:
    from copilot.app.session import build_session, session_config
    from copilot.config import load_config
    from copilot.shutdown import SHUTDOWN, signal_name

    cfg = session_config(load_config(args.config), record=args.record, policy=args.policy, task=args.task)
    if args.record:
        writable_dir(args.record, "--record")
    # Built before the console opens: a configuration the devices or the policy refuse (a missing
    # URDF, an unknown driver, a checkpoint that is missing or does not fit) is an error on stderr
    # with exit status 2, not a console stuck at "connecting".
    if not _ik_cached():
        _say("copilot tui: first start: compiling the inverse kinematics (20-60 s; later starts load it)")
    session = build_session(cfg, recording=bool(args.record), task=args.task)
    from tui.app import CopilotApp

    app = CopilotApp(cfg, record=args.record, task=args.task, session_factory=lambda _cfg: session)
    if args.viewer:
        from tui.viewer import display_missing

        missing = display_missing()
        if missing is not None:
            print(f"copilot tui {missing}", file=sys.stderr)  # one line; the console still opens
        app.view_column.viewer_wanted = True  # the console logs why it did not open, or that it did
    remove = SHUTDOWN.on_force(_terminal_restorer())
    try:
        app.run()
    finally:
        remove()
    rec = app.recording
    if rec is not None:
        k = rec.recorder.counters
        _say(
            f"recorded {counted(k.demos, 'demo')}, {counted(k.clips, 'clip')} under {rec.recorder.root}"
            + (f"; error: {rec.recorder.error}" if rec.recorder.error else "")
        )
    if SHUTDOWN.signum is not None:
        _say(f"copilot tui: stopped by {signal_name(SHUTDOWN.signum)}")
    code = int(app.return_code or 0)
    if code == 0 and rec is not None and rec.recorder.error:
        code = 1
    return code


def _ik_cached() -> bool:
    """Whether numba's on-disk cache holds the compiled IK (``copilot.ik_compiled``)."""
    import importlib.util
    import os
    from pathlib import Path

    env = os.environ.get("NUMBA_CACHE_DIR")
    spec = importlib.util.find_spec("copilot.ik_compiled")  # found, not imported (that is the compile)
    source = spec.origin if spec is not None else None
    if not env and source is None:
        return True  # nowhere to look: say nothing
    root = Path(env) if env else Path(str(source)).parent / "__pycache__"
    return root.is_dir() and any(root.rglob("ik_compiled*.nbi"))


def _task_names() -> tuple[str, ...]:
    from sim.tasks import TASKS  # names only: a task's module is imported when it is made

    return tuple(TASKS)


def _say(line: str) -> None:
    """One line on stderr, if the terminal is still there: after a hangup it is not, and the
    exit status (129) and the files already say what happened."""
    try:
        print(line, file=sys.stderr, flush=True)
    except OSError:
        pass


def _terminal_restorer() -> Callable[[], None]:
    """What puts the terminal back when a second signal forces the exit (Textual cannot then):
    the line discipline saved now, and the alternate screen, mouse modes and cursor left."""
    import os
    import termios

    saved: dict[int, Any] = {}
    for fd in (0, 1, 2):
        try:
            saved[fd] = termios.tcgetattr(fd)
        except (termios.error, OSError):
            pass

    def restore() -> None:
        for fd, attrs in saved.items():
            try:
                termios.tcsetattr(fd, termios.TCSANOW, attrs)
            except (termios.error, OSError):
                pass
        reset = b"\x1b[?1000l\x1b[?1002l\x1b[?1003l\x1b[?1006l\x1b[?1015l\x1b[?2004l\x1b[?25h\x1b[?1049l"
        for fd in saved:
            if fd != 0 and os.isatty(fd):
                try:
                    os.write(fd, reset)
                except OSError:
                    pass
                break

    return restore


def _bench_tui(args: argparse.Namespace) -> int:
    from copilot.config import load_config

    result = run_tui_bench(args.duration, args.warmup, load_config(args.config), rounds=args.rounds)
    print(dumps(result) if args.json else dumps(result, indent=2))
    return 0


def register(sub: argparse._SubParsersAction, bench: argparse._SubParsersAction) -> None:
    """Add ``copilot tui`` and ``copilot bench tui``."""
    tui = sub.add_parser("tui", help="the operator's console (the controller runs inside it)")
    tui.add_argument("--config", default=None, help="TOML configuration (default: the simulated setup)")
    tui.add_argument(
        "--record",
        metavar="DIR",
        default=None,
        help="record demos (the record key) and takeover clips under DIR (created; default: no recording)",
    )
    tui.add_argument(
        "--policy",
        metavar="CHECKPOINT",
        default=None,
        help="an ACT policy from this checkpoint (.safetensors, from copilot train or copilot experiment; "
        "default: the config's [policy], else replay)",
    )
    tui.add_argument(
        "--task",
        choices=_task_names(),
        default=None,
        help="put a task's objects on the table (the experiment's scene and scripted operator as the person in TELEOP; "
        "n: a new layout; default: the empty table)",
    )
    tui.add_argument(
        "--viewer", action="store_true", help="also open MuJoCo's passive viewer window (needs a display; default: off)"
    )
    tui.set_defaults(func=_tui)

    bt = bench.add_parser(
        "tui", help="control-loop p99 headless vs with the console vs with its camera panel and plots; update rates"
    )
    bt.add_argument("--duration", type=positive_float, default=5.0, help="measured seconds of each phase")
    bt.add_argument("--warmup", type=non_negative_float, default=2.0, help="seconds before measuring in each phase")
    bt.add_argument("--rounds", type=positive_int, default=2, help="alternations of the two phases")
    bt.add_argument("--config", default=None, help="TOML configuration (default: the simulated setup)")
    bt.add_argument("--json", action="store_true", help="print compact JSON on one line")
    bt.set_defaults(func=_bench_tui)


# ------------------------------------------------------------------------------------ the bench
def _window(meter: Any, ticks_before: int) -> np.ndarray:
    """The control loop's periods [ms] over the ticks since ``ticks_before``."""
    return meter.periods_ms(last=max(1, meter.ticks - ticks_before - 1))


def _summary(periods: np.ndarray, duration_s: float) -> dict[str, float]:
    if periods.size == 0:  # the loop did not run (a device failed to start)
        return {"period_ms_p50": 0.0, "period_ms_p99": 0.0, "period_ms_max": 0.0, "hz": 0.0, "ticks": 0}
    return {
        "period_ms_p50": round(float(np.percentile(periods, 50)), 4),
        "period_ms_p99": round(float(np.percentile(periods, 99)), 4),
        "period_ms_max": round(float(periods.max()), 4),
        "hz": round((periods.size + 1) / duration_s, 2),
        "ticks": int(periods.size + 1),
    }


async def _headless_phase(cfg: Any, duration_s: float, warmup_s: float) -> tuple[dict[str, Any], np.ndarray]:
    """The controller alone on the loop, in TELEOP, as ``copilot run --headless`` runs it."""
    from copilot.app.session import build_session
    from copilot.messages import OperatorAction

    window = int(cfg.loops.control_hz * (duration_s + warmup_s + 5))
    session = build_session(cfg, stats_window=window)
    c = session.controller
    gc.collect()
    gc.freeze()
    try:
        c.send(OperatorAction.RESUME, origin="bench")
        task = asyncio.create_task(c.run())
        await asyncio.sleep(warmup_s)
        meter = c.meters["control"]
        before, overruns, cpu = meter.ticks, meter.overruns, time.thread_time()
        await asyncio.sleep(duration_s)
        periods = _window(meter, before)
        out: dict[str, Any] = {**_summary(periods, duration_s), "overruns": meter.overruns - overruns, "mode": c.mode.name}
        out["loop_cpu_ms_per_s"] = round((time.thread_time() - cpu) * 1e3 / duration_s, 1)
        out["holds"] = [reason for reason, _ in c.metrics.holds]
        c.stop()
        await task
    finally:
        gc.unfreeze()
    return out, periods


def _sink_driver() -> type[Any]:  # a HeadlessDriver subclass with the class counters frames, bytes
    """A driver that renders every frame as for a terminal and counts it instead of writing it."""
    from textual.drivers.headless_driver import HeadlessDriver

    class SinkDriver(HeadlessDriver):
        """Counts the frames and bytes Textual would send to the terminal."""

        frames = 0
        bytes = 0

        @property
        def is_headless(self) -> bool:
            return False  # so that the app builds the terminal output of every frame

        def write(self, data: str) -> None:
            SinkDriver.frames += 1
            SinkDriver.bytes += len(data)

    return SinkDriver


_VIEW_READY_S = 60.0  # longest wait for the first camera frame and plot of the view phase [s]


async def _ui_phase(
    cfg: Any, duration_s: float, warmup_s: float, size: tuple[int, int], view: bool = False
) -> tuple[dict[str, Any], np.ndarray]:
    """The console with the controller on its loop; resumes into TELEOP with its own key (g).

    With ``view``, the camera key then shows the view column (the camera panel and the plots),
    and the warm-up starts once a camera frame and the plots are on screen (the render and draw
    processes take seconds to start on a loaded machine)."""
    from copilot.app.session import build_session
    from tui.app import CopilotApp

    window = int(cfg.loops.control_hz * (duration_s + warmup_s + 5))
    driver = _sink_driver()
    app = CopilotApp(cfg, session_factory=partial(build_session, stats_window=window), driver_class=driver)
    out: dict[str, Any] = {}
    got: list[np.ndarray] = []

    async def pilot(_: Any) -> None:
        while app.status == "starting":
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.5)  # as a person would: the first frames are drawn before the first key
        app.simulate_key(cfg.tui.keys.resume.split(",")[0].strip())
        col = app.view_column
        if view:
            app.simulate_key(cfg.tui.keys.camera.split(",")[0].strip())
            deadline = time.monotonic() + _VIEW_READY_S

            def ready() -> bool:  # a frame from each configured camera's first, and the plots
                cams = col.camera_panel
                return (cams.frames_drawn >= 1 or not cams.names) and col.plots.drawn >= 1

            while not ready() and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
        await asyncio.sleep(warmup_s)
        c = app.controller
        assert c is not None
        meter, board = c.meters["control"], app.dashboard
        shown = (col.camera_panel.frames_drawn, col.camera_panel.bands_drawn, col.plots.drawn, col.slots, col.busy)
        before = (meter.ticks, meter.overruns, app.refreshes, driver.frames, driver.bytes)
        updates, cpu = dict(board.updates), time.thread_time()
        await asyncio.sleep(duration_s)
        cpu = time.thread_time() - cpu
        periods = _window(meter, before[0])
        got.append(periods)
        took = app.refresh_took_ns.values(last=app.refreshes - before[2]) * 1e-6
        out.update(_summary(periods, duration_s))
        out.update(
            {
                "overruns": meter.overruns - before[1],
                "mode": c.mode.name,
                "holds": [reason for reason, _ in c.metrics.holds],
                "loop_cpu_ms_per_s": round(cpu * 1e3 / duration_s, 1),
                "refresh_hz": round((app.refreshes - before[2]) / duration_s, 2),
                "refresh_ms_p50": round(float(np.percentile(took, 50)), 4) if took.size else 0.0,
                "refresh_ms_p99": round(float(np.percentile(took, 99)), 4) if took.size else 0.0,
                "screen_frames_hz": round((driver.frames - before[3]) / duration_s, 2),
                "screen_kib_per_s": round((driver.bytes - before[4]) / duration_s / 1024, 1),
                "part_updates_hz": {k: round((n - updates[k]) / duration_s, 2) for k, n in board.updates.items()},
                "view_shown": bool(col.display),
                "camera": col.camera_panel.camera if col.display else None,
                "camera_frames_hz": round((col.camera_panel.frames_drawn - shown[0]) / duration_s, 2),
                "camera_bands_hz": round((col.camera_panel.bands_drawn - shown[1]) / duration_s, 2),
                "plots_hz": round((col.plots.drawn - shown[2]) / duration_s, 2),
                "view_slots_hz": round((col.slots - shown[3]) / duration_s, 2),
                "view_busy_slots_hz": round((col.busy - shown[4]) / duration_s, 2),
                "view_error": col.draw_error,
                "camera_frames_drawn": col.camera_panel.frames_drawn,  # since the phase began (it waits for the first)
                "plots_drawn": col.plots.drawn,
            }
        )
        await app.quit_safely()

    await app.run_async(headless=False, size=size, auto_pilot=pilot)
    return out, got[0] if got else np.zeros(1)


def run_tui_bench(
    duration_s: float = 5.0,
    warmup_s: float = 2.0,
    cfg: Any = None,
    size: tuple[int, int] = (120, 36),
    rounds: int = 2,
) -> dict[str, Any]:
    """Control-loop period p99 headless, with the console, and with the console's view column
    on (camera panel and plots), and the console's update rates.

    The three phases run the same configuration in TELEOP (the scripted hand moving the leader)
    in this process, alternating (headless, console, console with the view) ``rounds`` times so
    that a change in the machine's load hits them alike; each phase is measured over
    ``duration_s`` after ``warmup_s``. The p99 figures pool every round's periods.
    """
    from copilot.config import CopilotConfig

    cfg = cfg or CopilotConfig()
    names = ("headless", "tui", "tui_view")
    runs: dict[str, list[dict[str, Any]]] = {n: [] for n in names}
    pooled: dict[str, list[np.ndarray]] = {n: [] for n in names}
    phases = (
        ("headless", _headless_phase),
        ("tui", partial(_ui_phase, size=size)),
        ("tui_view", partial(_ui_phase, size=size, view=True)),
    )
    for _ in range(max(1, rounds)):
        for name, phase in phases:
            out, periods = asyncio.run(phase(cfg, duration_s, warmup_s))
            runs[name].append(out)
            pooled[name].append(periods)
    total_s = duration_s * max(1, rounds)
    headless = _summary(np.concatenate(pooled["headless"]), total_s)
    tui = _summary(np.concatenate(pooled["tui"]), total_s)
    tui_view = _summary(np.concatenate(pooled["tui_view"]), total_s)
    for name, summary in (("headless", headless), ("tui", tui), ("tui_view", tui_view)):
        summary["loop_cpu_ms_per_s"] = round(float(np.mean([r["loop_cpu_ms_per_s"] for r in runs[name]])), 1)
    ratio = tui["period_ms_p99"] / headless["period_ms_p99"] if headless["period_ms_p99"] > 0 else float("inf")
    view_ratio = tui_view["period_ms_p99"] / tui["period_ms_p99"] if tui["period_ms_p99"] > 0 else float("inf")
    # Frames that reached the terminal: one per refresh whose figures changed (the loop figures
    # change at 10 Hz, the positions on every refresh while the arm moves).
    figures_hz = min(r["screen_frames_hz"] for r in runs["tui"])
    tracking_hz = min(r["part_updates_hz"].get("tracking", 0.0) for r in runs["tui"])
    return {
        "duration_s": duration_s,
        "rounds": max(1, rounds),
        "control_hz": cfg.loops.control_hz,
        "refresh_hz": cfg.tui.refresh_hz,
        "follower": cfg.follower.driver,
        "headless": headless,
        "tui": tui,
        "tui_view": tui_view,
        "p99_ratio": round(ratio, 3),
        "p99_within_20pct": bool(ratio <= 1.2),
        "view_p99_ratio": round(view_ratio, 3),
        "view_within_10pct": bool(view_ratio <= 1.1),
        "camera_frames_hz": min(r["camera_frames_hz"] for r in runs["tui_view"]),
        "plots_hz": min(r["plots_hz"] for r in runs["tui_view"]),
        "figures_update_hz": figures_hz,
        "figures_at_least_10hz": bool(figures_hz >= 10.0),
        "tracking_repaint_hz": tracking_hz,
        "runs": runs,
        "terminal": f"{size[0]}x{size[1]}",
        "python": sys.version.split()[0],
    }
