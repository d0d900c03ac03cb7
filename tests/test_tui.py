"""The operator's console: Textual Pilot tests on the real controller, a snapshot, and tmux.

Every app test runs the real session (simulated leader, replay policy) with the physics-free
follower, except one on the default MuJoCo follower. The controller starts in HOLD, as it always
does: the tests press ``g`` to resume into TELEOP before anything else.

Keys are sent with ``App.simulate_key`` and the tests wait for the effect they expect:
``Pilot.press`` waits for the process to go idle after each key, which a 1 kHz control loop never
does, so each press would cost two seconds. One test uses ``Pilot.press`` on purpose.
"""

from __future__ import annotations

import asyncio
import dataclasses
import html
import math
import re
import shutil
import subprocess
import sys
import time
import uuid
from collections.abc import Awaitable, Callable
from functools import partial
from pathlib import Path
from typing import Any

import pytest

from copilot.cli import build_parser
from copilot.config import CopilotConfig, FollowerConfig, TuiConfig, TuiKeys, config_from_dict
from copilot.errors import ConfigError, CopilotError
from copilot.messages import FinetuneStatus, Mode, OperatorAction, OperatorCommand, RecorderStatus, now_ns
from tui import app as tui_app
from tui.app import CopilotApp
from tui.dialogs import ConfirmQuit
from tui.view_model import ConsoleView, DeviceView, LoopView

SIZE = (120, 36)
KINEMATIC = CopilotConfig(follower=FollowerConfig(driver="kinematic"))


# ------------------------------------------------------------------------------------ helpers
async def wait_for(cond: Callable[[], bool], timeout_s: float = 10.0, what: str = "condition") -> None:
    """Poll ``cond`` on the running loop until it holds; fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


def run_app(body: Callable[[CopilotApp, Any], Awaitable[None]], cfg: CopilotConfig = KINEMATIC, **kwargs: Any) -> CopilotApp:
    """Run the console headless with the real controller, call ``body(app, pilot)``, return the app."""

    async def main() -> None:
        app = CopilotApp(cfg, **kwargs)
        async with app.run_test(size=SIZE) as pilot:
            await wait_for(lambda: app.status != "starting", 60.0, "the session to be built")
            connected = lambda: app.status != "running" or app.controller.bus.mode.latest() is not None  # noqa: E731
            await wait_for(connected, 30.0, "the devices to connect")
            assert app.status == "running", app.status
            await body(app, pilot)
        run_app.app = app  # type: ignore[attr-defined]

    asyncio.run(main())
    return run_app.app  # type: ignore[attr-defined]


async def key(app: CopilotApp, *keys: str) -> None:
    """Press keys as the terminal would deliver them (one loop turn each)."""
    for k in keys:
        app.simulate_key(k)
        await asyncio.sleep(0.02)


def bus_mode(app: CopilotApp) -> Mode:
    return app.controller.bus.mode.latest().mode


async def wait_mode(app: CopilotApp, mode: Mode, after: str, timeout_s: float = 10.0) -> None:
    """Wait for the bus to report ``mode``; on a timeout, say what the console logged."""
    try:
        await wait_for(lambda: bus_mode(app) is mode, timeout_s, f"{mode.name} after {after}")
    except AssertionError as err:
        raise AssertionError(f"{err}; events:\n" + "\n".join(app.dashboard.events.texts())) from None


def _refusals(app: CopilotApp) -> int:
    return sum("cannot resume" in t for t in app.dashboard.events.texts())


async def resume(app: CopilotApp, timeout_s: float = 10.0) -> None:
    """Press g until TELEOP, as a person would: a resume is refused while the devices' start-up
    data is stale (a physics process starved on a loaded machine), and the console says so."""
    deadline = time.monotonic() + timeout_s
    while True:
        refused = _refusals(app)
        await key(app, "g")
        try:
            await wait_for(
                partial(lambda before: bus_mode(app) is Mode.TELEOP or _refusals(app) > before, refused),
                max(0.1, deadline - time.monotonic()),
                "TELEOP after g",
            )
        except AssertionError as err:
            raise AssertionError(f"{err}; events:\n" + "\n".join(app.dashboard.events.texts())) from None
        if bus_mode(app) is Mode.TELEOP:
            return
        await asyncio.sleep(0.05)  # refused: the person sees why and presses again


async def shown(app: CopilotApp, part: str, text: str, timeout_s: float = 6.0) -> None:
    """Wait until the dashboard's ``part`` shows ``text``."""
    await wait_for(lambda: text in app.dashboard.section_text(part), timeout_s, f"{part!r} to show {text!r}")


TEXT = re.compile(
    r'<text class="[^"]*" x="([\d.]+)" y="[\d.]+" textLength="[\d.]+" clip-path="url\(#terminal-\d+-line-(\d+)\)">([^<]*)</text>'
)


def svg_text(svg: str, cell: float = 12.2) -> list[str]:
    """The screen's text from a Textual SVG screenshot (Rich writes one cell as 12.2 px)."""
    rows: dict[int, dict[int, str]] = {}
    for x, line, body in TEXT.findall(svg):
        col = round(float(x) / cell)
        row = rows.setdefault(int(line), {})
        for i, ch in enumerate(html.unescape(body).replace("\xa0", " ")):
            row[col + i] = ch
    out = []
    for n in range(max(rows) + 1 if rows else 0):
        r = rows.get(n, {})
        out.append("".join(r.get(i, " ") for i in range(max(r) + 1 if r else 0)).rstrip())
    return out


# -------------------------------------------------------------------------------- the keys
def test_space_puts_the_bus_and_the_screen_in_teleop() -> None:
    async def body(app: CopilotApp, pilot: Any) -> None:
        hand = app.session.hand
        assert bus_mode(app) is Mode.HOLD
        await shown(app, "banner", "nobody is in control")
        await key(app, "space")  # in HOLD the space bar is refused: only resume leaves HOLD
        await wait_for(lambda: "take over ignored in HOLD" in "\n".join(app.dashboard.events.texts()), what="refusal")
        assert bus_mode(app) is Mode.HOLD
        await resume(app)
        await shown(app, "banner", "the person is in control")
        assert hand.engaged
        await asyncio.sleep(0.3)  # a teleop segment for the replay policy
        await key(app, "space")
        await wait_mode(app, Mode.POLICY, "space")
        await shown(app, "banner", "the policy is in control")
        assert not hand.engaged  # the simulated person lets go; the leader mirrors the arm
        await asyncio.sleep(app.cfg.safety.blend_s + 0.1)  # let the switch's blend window end
        await key(app, "space")
        await wait_mode(app, Mode.TELEOP, "space")
        await shown(app, "banner", "the person is in control")
        assert hand.engaged
        await pilot.pause()
        screen = "\n".join(svg_text(app.export_screenshot()))
        assert "the person is in control" in screen and "█▀▀" in screen
        events = "\n".join(app.dashboard.events.texts())
        assert "TELEOP → POLICY: hand back (tui)" in events and "POLICY → TELEOP: take over (tui)" in events
        switches = [(s.previous, s.mode) for s in app.controller.metrics.switches]
        assert (Mode.HOLD, Mode.TELEOP) in switches and (Mode.TELEOP, Mode.POLICY) in switches

    run_app(body)


def test_alpha_keys_change_alpha_without_a_jump() -> None:
    async def body(app: CopilotApp, pilot: Any) -> None:
        c = app.controller
        await resume(app)
        step = app.cfg.map.alpha_step
        for k, want in (("plus", 2.0 * step), ("minus", 2.0), ("2", 0.5), ("minus", 0.5 / step), ("1", 2.0)):
            await key(app, k)
            await wait_for(lambda want=want: math.isclose(c.bus.map_state.latest().alpha, want), what=f"alpha {want} after {k}")
        await shown(app, "map", "alpha   2.000")
        assert [round(a.alpha, 6) for a in c.metrics.alpha_changes] == [round(x, 6) for x in (2.5, 2.0, 0.5, 0.4, 2.0)]
        assert all(a.target_jump_mm <= 0.1 for a in c.metrics.alpha_changes)
        assert c.mode is Mode.TELEOP
        # The log says each change, from -> to.
        await shown(app, "log", "alpha 0.4 → 2")
        alphas = [t.split("alpha ", 1)[1] for t in app.dashboard.events.texts() if " alpha " in t]
        assert alphas[-5:] == ["2 → 2.5", "2.5 → 2", "2 → 0.5", "0.5 → 0.4", "0.4 → 2"]

    run_app(body)


class Sent:
    """Every operator command published from now on."""

    def __init__(self, app: CopilotApp) -> None:
        self._sub = app.controller.bus.operator.subscribe()
        self.commands: list[OperatorCommand] = []

    def actions(self) -> list[OperatorAction]:
        self.commands += self._sub.drain()
        return [op.action for op in self.commands]

    def clear(self) -> None:
        self.actions()
        self.commands.clear()


def test_finetune_key_sends_the_command_or_says_not_available(monkeypatch: pytest.MonkeyPatch) -> None:
    async def body(app: CopilotApp, pilot: Any) -> None:
        sent = Sent(app)
        # The replay policy does not learn: the key says why and sends nothing.
        await key(app, "f")
        await shown(app, "log", "fine-tune: the replay policy does not learn")
        assert sent.actions() == []
        # A fine-tunable policy gets the command.
        monkeypatch.setattr(type(app.controller.runner.policy), "fine_tunable", True)
        await key(app, "f")
        action = tui_app.operator_action(*tui_app.FINETUNE)
        if action is not None:
            await wait_for(lambda: action in sent.actions(), what="FINETUNE on the bus")
            assert sent.commands[-1].origin == "tui"
            await shown(app, "log", "fine-tune: requested")
        # A build without the fine-tuner: the key says so and sends nothing.
        monkeypatch.setattr(tui_app, "FINETUNE", ("NO_SUCH_ACTION",))
        sent.clear()
        await key(app, "f")
        await shown(app, "log", "fine-tune: not available")
        assert sent.actions() == []
        assert app.controller.mode is Mode.HOLD  # neither key moved the arm

    run_app(body)


def test_record_key_without_a_recorder_says_how_to_start_one() -> None:
    async def body(app: CopilotApp, pilot: Any) -> None:
        sent = Sent(app)
        await key(app, "r")
        await shown(app, "log", "copilot tui --record DIR")
        assert not any(a.name.startswith("RECORD") for a in sent.actions())

    run_app(body)


def test_record_key_records_a_demo_with_the_recorder_running(tmp_path: Path) -> None:
    from copilot.recording.dataset import verify

    async def body(app: CopilotApp, pilot: Any) -> None:
        await shown(app, "recorder", "idle", 30.0)
        await shown(app, "recorder", "since fine-tune 0/10")
        await resume(app)
        expected = tui_app.operator_action(*tui_app.RECORD_TOGGLE) or tui_app.operator_action(*tui_app.RECORD_START)
        assert expected is not None
        await key(app, "r")
        await shown(app, "recorder", "● REC demo", 10.0)
        await asyncio.sleep(1.0)  # a second of teleoperation
        await key(app, "r")
        await shown(app, "recorder", "demos   1", 10.0)
        await key(app, "q")
        await wait_for(lambda: not app.controller.follower.connected, 20.0, "the devices to close")

    run_app(body, record=tmp_path)
    files, problems, incomplete = verify(tmp_path)
    assert len(files) == 1 and not problems and not incomplete, (files, problems, incomplete)


def test_hold_and_escape_stop_and_g_resumes() -> None:
    async def body(app: CopilotApp, pilot: Any) -> None:
        await resume(app)
        await key(app, "h")
        await wait_mode(app, Mode.HOLD, "h")
        assert app.controller.bus.holds.latest().reason == "operator stop (tui)"
        await shown(app, "banner", "nobody is in control")
        await shown(app, "log", "operator stop (tui)")
        await resume(app)
        await key(app, "escape")
        await wait_mode(app, Mode.HOLD, "escape")

    run_app(body)


def test_keys_come_from_the_config() -> None:
    cfg = CopilotConfig(follower=FollowerConfig(driver="kinematic"), tui=TuiConfig(keys=TuiKeys(toggle="t", resume="u")))

    async def body(app: CopilotApp, pilot: Any) -> None:
        await key(app, "g")  # no longer bound
        await asyncio.sleep(0.1)
        assert bus_mode(app) is Mode.HOLD
        await key(app, "u")
        await wait_mode(app, Mode.TELEOP, "u")
        await asyncio.sleep(0.2)
        await key(app, "t")
        await wait_mode(app, Mode.POLICY, "t")
        await pilot.pause()
        screen = svg_text(app.export_screenshot())
        assert "t switch" in screen[-1] and "u resume" in screen[-1] and "+ α×" in screen[-1]
        # The texts name the configured keys, not the defaults.
        assert "t takes over" in "\n".join(screen)
        assert "press u to resume into TELEOP" in "\n".join(app.dashboard.events.texts())

    run_app(body, cfg)


def test_tui_keys_config_is_validated() -> None:
    cfg = config_from_dict({"tui": {"refresh_hz": 20, "keys": {"toggle": "t", "presets": ["a", "b"]}}}, "x.toml")
    assert cfg.tui.refresh_hz == 20.0 and cfg.tui.keys.toggle == "t" and cfg.tui.keys.presets == ("a", "b")
    assert ("preset_2", "b") in cfg.tui.keys.bindings()
    with pytest.raises(ConfigError, match=r"\[tui\] keys.nope: unknown key; valid keys: toggle"):
        config_from_dict({"tui": {"keys": {"nope": "x"}}}, "x.toml")
    with pytest.raises(ConfigError, match="already bound to"):
        config_from_dict({"tui": {"keys": {"toggle": "q"}}}, "x.toml")
    with pytest.raises(ConfigError, match="refresh_hz"):
        config_from_dict({"tui": {"refresh_hz": 0}}, "x.toml")


# -------------------------------------------------------------------------------- the panels
def test_panels_light_up_when_their_topics_get_data() -> None:
    async def body(app: CopilotApp, pilot: Any) -> None:
        bus = app.controller.bus
        await shown(app, "recorder", "recorder not running")
        await shown(app, "policy", "fine-tune not running")
        await shown(app, "loops", "control")
        await shown(app, "devices", "● connected")
        await resume(app)
        await wait_for(lambda: "—" not in app.dashboard.section_text("tracking").splitlines()[2], what="arm position")
        bus.recorder.publish(RecorderStatus(now_ns(), recording=True, kind="demo", demos=2, clips=5, clips_since_finetune=3))
        await shown(app, "recorder", "● REC demo")
        await shown(app, "recorder", "clips   5  since fine-tune 3/10")
        bus.finetune.publish(
            FinetuneStatus(now_ns(), "running", step=40, total=200, loss=0.0123, eta_s=31.0, policy_version="act-7")
        )
        await shown(app, "policy", "fine-tune running  40/200")
        await shown(app, "policy", "loss 0.0123  ETA 31 s")
        await shown(app, "policy", "version act-7")
        bus.finetune.publish(FinetuneStatus(now_ns(), "failed", message="out of memory"))
        await shown(app, "policy", "out of memory")
        tracking = app.dashboard.section_text("tracking")
        assert "error" in tracking and "gap" in tracking and "rad" in tracking  # in TELEOP the gap shows
        # The controller's own figure, within a refresh of the latest value.
        assert app.view.tracking_m == pytest.approx(app.controller.metrics.tracking_now_m, abs=0.05)

    run_app(body)


def test_loop_and_device_figures_on_the_default_mujoco_follower() -> None:
    async def body(app: CopilotApp, pilot: Any) -> None:
        await resume(app)
        await wait_for(lambda: any(lp.name == "control" and lp.hz > 0 for lp in app.view.loops), 10.0, "the loop rate")
        await shown(app, "devices", "mujoco_follower")
        await key(app, "space")
        await wait_mode(app, Mode.POLICY, "space")
        await key(app, "space")
        await wait_mode(app, Mode.TELEOP, "space")
        await wait_for(lambda: app.dashboard.updates["tracking"] >= 5, what="tracking updates")
        await key(app, "q")
        await wait_for(lambda: not app.controller.follower.connected, 10.0, "the follower to close")

    app = run_app(body, CopilotConfig())
    assert app.controller.mode is Mode.HOLD and not app.controller.leader.connected


def test_quit_holds_and_closes_the_devices() -> None:
    async def body(app: CopilotApp, pilot: Any) -> None:
        await resume(app)
        await pilot.press("q")  # a real key press through the Pilot
        await wait_for(lambda: not app.controller.follower.connected, 5.0, "the devices to close")

    app = run_app(body)
    c = app.controller
    assert c.mode is Mode.HOLD
    assert not c.leader.connected and not c.follower.connected
    assert any(reason == "operator stop (tui quit)" for reason, _ in c.metrics.holds)
    assert app.return_code == 0
    assert c.bus.operator.subscribers == 1  # the console let go of its subscriptions; the controller's stays


def test_quit_asks_first_while_a_recording_is_open() -> None:
    async def body(app: CopilotApp, pilot: Any) -> None:
        c = app.controller
        sent = Sent(app)
        c.bus.recorder.publish(RecorderStatus(now_ns(), recording=True, kind="demo"))
        await key(app, "q")
        await wait_for(lambda: isinstance(app.screen, ConfirmQuit), what="the question")
        await key(app, "n")
        await wait_for(lambda: not isinstance(app.screen, ConfirmQuit), what="the answer")
        assert c.follower.connected and app.status == "running"
        await key(app, "q")
        await wait_for(lambda: isinstance(app.screen, ConfirmQuit), what="the question again")
        await key(app, "y")
        await wait_for(lambda: not c.follower.connected, 5.0, "the devices to close")
        actions = sent.actions()
        assert OperatorAction.HOLD in actions
        stop = tui_app.operator_action(*tui_app.RECORD_STOP)
        assert stop is None or stop in actions

    app = run_app(body)
    assert app.controller.mode is Mode.HOLD and app.return_code == 0


# ------------------------------------------------------------------------------ the snapshot
FIXED = ConsoleView(
    status="running",
    t_s=12.5,
    mode=Mode.TELEOP,
    mode_reason="take over (tui)",
    alpha=0.5,
    presets=(2.0, 0.5),
    alpha_step=1.25,
    c_t=(0.5123, -0.0042, 0.5301),
    drift_m=0.0421,
    recorder=RecorderStatus(0, recording=True, kind="clip", demos=1, clips=4, clips_since_finetune=2, queue_depth=3),
    finetune=FinetuneStatus(0, "running", step=120, total=500, loss=0.0314, eta_s=42.0, policy_version="act-3"),
    policy_name="act",
    policy_version="act-2",
    policy_queries=1234,
    policy_errors=0,
    loops=(
        LoopView("control", 1000.0, 999.8, 1.212, 0.212, 3, 0.35),
        LoopView("policy", 100.0, 100.0, 10.4, 0.4, 0, 0.35),
    ),
    devices=(
        DeviceView("leader", "sim-leader", True, ()),
        DeviceView("follower", "kinematic-follower", True, (("commands", 12345), ("frames_bad_crc", 2))),
    ),
    leader_ee=(0.2001, 0.0102, 0.2803),
    follower_ee=(0.5297, 0.0013, 0.5299),
    tracking_m=0.00052,
    policy_gap_rad=0.0871,
)

SNAPSHOT = """\
  ▀█▀ █▀▀ █   █▀▀ █▀█ █▀█    the person is in control (leader → follower)
   █  █▀  █   █▀  █ █ █▀▀    last switch: take over (tui)
   ▀  ▀▀▀ ▀▀▀ ▀▀▀ ▀▀▀ ▀      space hands back to the policy; h or esc holds
╭─ map ────────────────────────────────╮╭─ recording ──────────────────────────╮╭─ policy & fine-tune ─────────────────╮
│ alpha   0.500  +/- x1.25             ││ state   ● REC clip                   ││ policy  act                          │
│ presets 1:2 2:0.5                    ││ clips   4  since fine-tune 2         ││ version act-3                        │
│ c_t   512.3   -4.2  530.1 mm         ││ demos   1  queue 3                   ││ queries 1234  errors 0               │
│ drift   42.1 mm from config          ││                                      ││ fine-tune running  120/500           │
│                                      ││                                      ││ loss 0.0314  ETA 42 s                │
│                                      ││                                      ││                                      │
╰──────────────────────────────────────╯╰──────────────────────────────────────╯╰──────────────────────────────────────╯
╭─ loops ──────────────────────────────╮╭─ devices ────────────────────────────╮╭─ tracking (mm) ──────────────────────╮
│ loop        Hz  jitter overrun       ││ leader   ● connected sim-leader      ││              x      y      z         │
│ control  999.8  +0.212       3       ││ follower ● connected kinematic-follo ││ handle  200.1   10.2  280.3          │
│ policy   100.0  +0.400       0       ││   commands 12345 frames_bad_crc 2    ││ arm     529.7    1.3  529.9          │
│ jitter: p99 period - nominal         ││                                      ││ error  0.52  gap 0.087 rad           │
│ work p99 0.350  (ms)                 ││                                      ││ handle: leader frame                 │
│                                      ││                                      ││ arm, error: follower frame           │
╰──────────────────────────────────────╯╰──────────────────────────────────────╯╰──────────────────────────────────────╯
╭─ events ─────────────────────────────────────────────────────────────────────────────────────────────────────────────╮
│     0.000 s  info  controller stopped: no devices in the snapshot                                                    │
│    11.000 s  mode  POLICY → TELEOP: take over (tui)                                                                  │
│    12.000 s  fault [operator] hand back ignored in HOLD                                                              │
│                                                                                                                      │
│                                                                                                                      │
│                                                                                                                      │
│                                                                                                                      │
│                                                                                                                      │
│                                                                                                                      │
│                                                                                                                      │
│                                                                                                                      │
│                                                                                                                      │
│                                                                                                                      │
│                                                                                                                      │
╰──────────────────────────────────────────────────────────────────────────────────────────────────────────────────────╯
 q quit  h HOLD  g resume  space switch  + α×  - α÷  r record  f fine-tune"""


def test_snapshot_of_the_main_screen(tmp_path: Path) -> None:
    """The main screen for a fixed view: text cell by cell, and the banner in the mode's colour."""

    def no_devices(cfg: CopilotConfig) -> Any:
        raise CopilotError("no devices in the snapshot")

    async def main() -> tuple[str, str]:
        app = CopilotApp(KINEMATIC, session_factory=no_devices)
        async with app.run_test(size=SIZE) as pilot:
            await wait_for(lambda: app.status.startswith("stopped"), 10.0, "the failed start")
            await pilot.pause()
            app.dashboard.show(FIXED)
            app.dashboard.add_event(11.0, "mode", "POLICY → TELEOP: take over (tui)", "bold green")
            app.dashboard.add_event(12.0, "fault", "[operator] hand back ignored in HOLD", "bold yellow")
            await pilot.pause()
            path = Path(app.save_screenshot(path=str(tmp_path), filename="main.svg"))
            app.dashboard.show(dataclasses.replace(FIXED, mode=Mode.HOLD))
            await pilot.pause()
            held = app.export_screenshot()
            await key(app, "q")
            await wait_for(lambda: app.return_code is not None, 5.0, "the quit")
        assert app.return_code == 1  # the start failed: quitting says so
        return path.read_text(), held

    svg, held = asyncio.run(main())
    (tmp_path / "main.txt").write_text("\n".join(svg_text(svg)))
    assert "\n".join(svg_text(svg)) == SNAPSHOT
    # The banner's colours: green for the person in control, red for HOLD.
    assert "#005f00" in svg and "#005f00" not in held and "#d70000" in held


# ------------------------------------------------------------------------------- the command
def test_cli_registers_tui_and_its_bench() -> None:
    parser = build_parser()
    args = parser.parse_args(["tui", "--config", "x.toml"])
    assert args.config == "x.toml" and callable(args.func)
    args = parser.parse_args(["bench", "tui", "--json", "--duration", "2"])
    assert args.json and args.duration == 2.0


def test_bench_tui_measures_both_phases() -> None:
    """... and the third: the console with its view column on (a pattern camera, the plots)."""
    from copilot.config import CameraConfig, RecordingConfig
    from tui.cli import run_tui_bench

    cfg = dataclasses.replace(KINEMATIC, recording=RecordingConfig(cameras=(CameraConfig(name="front", source="pattern"),)))
    result = run_tui_bench(duration_s=1.0, warmup_s=0.5, cfg=cfg, rounds=1)
    for phase in ("headless", "tui", "tui_view"):
        assert result[phase]["ticks"] > 300 and result[phase]["period_ms_p99"] > 0.9
        assert result["runs"][phase][0]["mode"] == "TELEOP"
    ui = result["runs"]["tui"][0]
    assert ui["screen_frames_hz"] > 5 and result["figures_update_hz"] > 5 and ui["refresh_hz"] > 5
    assert result["p99_ratio"] == pytest.approx(result["tui"]["period_ms_p99"] / result["headless"]["period_ms_p99"], rel=1e-2)
    view = result["runs"]["tui_view"][0]
    assert not ui["view_shown"] and view["view_shown"] and view["camera"] == "front"
    assert view["camera_frames_drawn"] >= 1 and view["plots_drawn"] >= 1 and view["view_error"] == ""
    assert result["view_p99_ratio"] == pytest.approx(
        result["tui_view"]["period_ms_p99"] / result["tui"]["period_ms_p99"], rel=1e-2
    )


def _tmux(socket: str, *args: str) -> str:
    """Run tmux on a private server (``-L``), so that no other tmux user's sizes or keys interfere."""
    return subprocess.run(["tmux", "-L", socket, *args], check=True, capture_output=True, text=True, timeout=10).stdout


@pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed (scripts/setup.sh installs it as root)")
def test_copilot_tui_in_tmux_as_a_person_would(tmp_path: Path) -> None:
    cfg = tmp_path / "setup.toml"
    cfg.write_text('[follower]\ndriver = "kinematic"\n')
    socket = session = f"copilot-test-{uuid.uuid4().hex[:8]}"
    # tmux may export a default LINES/COLUMNS (80x24) that would override the pane's real size.
    cmd = f"env -u LINES -u COLUMNS {sys.executable} -m copilot.cli tui --config {cfg}; echo EXIT=$?; sleep 30"
    _tmux(socket, "new-session", "-d", "-s", session, "-x", "120", "-y", "36", cmd)

    def pane() -> str:
        return _tmux(socket, "capture-pane", "-p", "-t", session)

    def until(text: str, timeout_s: float = 20.0) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            screen = pane()
            if text in screen:
                return screen
            time.sleep(0.1)
        raise AssertionError(f"{text!r} never appeared; the pane shows:\n{pane()}")

    try:
        for text in ("nobody is in control", "press g to resume", "recorder not running", "q quit"):
            until(text)  # the first frames arrive in pieces
        _tmux(socket, "send-keys", "-t", session, "g")
        until("the person is in control")
        time.sleep(0.3)
        _tmux(socket, "send-keys", "-t", session, "Space")
        screen = until("the policy is in control")
        assert "TELEOP → POLICY: hand back (tui)" in screen
        _tmux(socket, "send-keys", "-t", session, "+")
        until("alpha   2.500")
        _tmux(socket, "send-keys", "-t", session, "q")
        until("EXIT=0")
    finally:
        subprocess.run(["tmux", "-L", socket, "kill-server"], capture_output=True, timeout=10)


def test_fine_tune_and_policy_swap_are_logged_in_time_order() -> None:
    async def body(app: CopilotApp, pilot: Any) -> None:
        bus = app.controller.bus
        v0 = str(app.controller.runner.policy.version)
        t = now_ns()
        bus.finetune.publish(FinetuneStatus(t, "running", step=0, total=40, policy_version=v0))
        bus.finetune.publish(FinetuneStatus(t + 1, "running", step=10, total=40, policy_version=v0))
        bus.finetune.publish(
            FinetuneStatus(
                t + 2, "done", step=40, total=40, message="ft.ckpt in use; val 0.0123 (was 0.0456); 3 s", policy_version="ft-1"
            )
        )
        bus.finetune.publish(FinetuneStatus(t + 3, "failed", message="validation loss 0.9 is worse", policy_version="ft-1"))
        await shown(app, "log", "fine-tune failed: validation loss 0.9 is worse")
        texts = app.dashboard.events.texts()
        tune = [x.split("  tune  ", 1)[1] for x in texts if "  tune  " in x]
        assert tune == [
            "fine-tune started (40 steps)",
            "fine-tune finished: ft.ckpt in use; val 0.0123 (was 0.0456); 3 s",
            "fine-tune failed: validation loss 0.9 is worse",
        ]
        assert any(f"policy swapped: version {v0} → ft-1" in x for x in texts)
        times = [float(x.split(" s ", 1)[0]) for x in texts]
        assert times == sorted(times)

    run_app(body)


def test_event_log_keeps_time_order_when_events_arrive_late() -> None:
    from tui.sections import EventLog

    log = EventLog(keep=3)
    for t, text in ((0.005, "b"), (0.0, "a"), (0.2, "d"), (0.1, "c")):
        log.add(t, "info", text)
    assert [x.rsplit(" ", 1)[-1] for x in log.texts()] == ["b", "c", "d"]  # oldest dropped, in order
    log.add(0.001, "info", "too old")  # older than every kept event: not kept
    assert [x.rsplit(" ", 1)[-1] for x in log.texts()] == ["b", "c", "d"]


def test_footer_shows_quit_at_80x24() -> None:
    async def body(app: CopilotApp, pilot: Any) -> None:
        await pilot.pause()
        assert svg_text(app.export_screenshot())[-1].lstrip().startswith("q quit  h HOLD  g resume")

    async def main() -> None:
        app = CopilotApp(KINEMATIC)
        async with app.run_test(size=(80, 24)) as pilot:
            await wait_for(lambda: app.status == "running", 60.0, "the controller")
            await body(app, pilot)
            await app.quit_safely()

    asyncio.run(main())


def test_config_error_before_the_console_opens_is_on_stderr_with_exit_2(tmp_path: Path, capsys) -> None:
    from copilot.cli import main

    cfg = tmp_path / "bad.toml"
    cfg.write_text('[follower]\ndriver = "kinematic"\nurdf = "no/such/robot.urdf"\n')
    assert main(["tui", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "no/such/robot.urdf" in err and "Traceback" not in err
