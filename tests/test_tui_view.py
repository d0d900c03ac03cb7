"""The console's view column: the camera panel, the live plots, their keys, the viewer's display
check, and the README's screenshot.

The app runs the real session; the camera frames of most tests are a synthetic pattern published
on ``bus.camera`` (as a recorder's camera feed publishes them), so what is on screen can be
checked pixel by pixel. One test runs the default MuJoCo follower: its render cameras feed the
panel without ``--record``. Every wait has a deadline.

``COPILOT_WRITE_DOCS=1`` also writes that test's screenshot to ``docs/console.svg`` (the README's).
"""

from __future__ import annotations

import asyncio
import os
import re
import shutil
import time
import types
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from copilot.config import CameraConfig, CopilotConfig, FollowerConfig, RecordingConfig, TuiConfig, TuiKeys
from copilot.errors import CopilotError
from copilot.messages import CameraFrame, Mode, now_ns
from tests.test_tui import resume
from tui.app import CopilotApp
from tui.plots import PlotFigures, PlotSample, PlotSampler, draw_plots
from tui.view import AUTO_MIN_WIDTH, COLUMN_WIDTH
from tui.viewer import ViewerProcess, display_missing

WIDE = (160, 44)
KINEMATIC = CopilotConfig(follower=FollowerConfig(driver="kinematic"))
DOCS = Path(__file__).resolve().parents[1] / "docs"

# The synthetic frame's quadrants: top-left, top-right, bottom-left, bottom-right (RGB). Each
# channel is one of the half-cell blocks' 32 levels (round(level * 255 / 31)), so it is drawn exactly.
QUADRANTS = ((255, 0, 132), (0, 197, 255), (230, 230, 33), (33, 33, 197))


def pattern(h: int = 120, w: int = 160) -> np.ndarray:
    img = np.zeros((h, w, 3), np.uint8)
    (tl, tr), (bl, br) = QUADRANTS[:2], QUADRANTS[2:]
    img[: h // 2, : w // 2], img[: h // 2, w // 2 :] = tl, tr
    img[h // 2 :, : w // 2], img[h // 2 :, w // 2 :] = bl, br
    return img


def hexcolor(rgb: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


async def wait_for(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


def run_app(
    body: Callable[[CopilotApp, Any], Awaitable[None]], cfg: CopilotConfig = KINEMATIC, size: tuple[int, int] = WIDE
) -> None:
    async def main() -> None:
        app = CopilotApp(cfg)
        async with app.run_test(size=size) as pilot:
            await wait_for(lambda: app.status != "starting", 60.0, "the session to be built")
            await wait_for(
                lambda: app.status != "running" or app.controller.bus.mode.latest() is not None, 30.0, "the devices to connect"
            )
            assert app.status == "running", app.status
            await body(app, pilot)
            await app.quit_safely()

    asyncio.run(main())


async def key(app: CopilotApp, *keys: str) -> None:
    for k in keys:
        app.simulate_key(k)
        await asyncio.sleep(0.02)


RECT = re.compile(r'<rect fill="(#[0-9a-f]{6})" x="([\d.]+)" y="([\d.]+)" width="([\d.]+)"')
CELL_W = 12.2  # Rich draws a cell 12.2 px wide


def fills(svg: str) -> dict[str, list[tuple[float, float]]]:
    """Background colour -> the (x, y) of every cell drawn in it, from a Textual SVG screenshot
    (a rectangle spans a run of cells of one colour)."""
    out: dict[str, list[tuple[float, float]]] = {}
    for color, x, y, w in RECT.findall(svg):
        cells = out.setdefault(color, [])
        cells += [(float(x) + k * CELL_W, float(y)) for k in range(max(1, round(float(w) / CELL_W)))]
    return out


# ------------------------------------------------------------------ the camera panel and keys
def test_camera_panel_draws_a_bus_frame_plots_update_and_the_keys_work(tmp_path: Path) -> None:
    async def body(app: CopilotApp, pilot: Any) -> None:
        col, panel = app.view_column, app.view_column.camera_panel
        assert col.display  # a wide terminal shows the column by itself
        await resume(app)
        bus = app.controller.bus
        img = pattern()
        for seq in (1, 2):  # as a camera feed publishes: the panel draws the newest
            bus.camera.publish(CameraFrame(now_ns(), "front", img, seq))
        await wait_for(lambda: panel.shown_seq.get("front") == 2, 10.0, "the frame to be drawn")
        assert panel.camera == "front" and "front" in panel.title.text and "160x120" in panel.title.text
        await pilot.pause()
        svg = Path(app.save_screenshot(path=str(tmp_path), filename="frame.svg")).read_text()
        cells = fills(svg)
        # Half-cell blocks: each quadrant's colour fills cells, in the quadrant's place.
        at = {q: cells.get(hexcolor(q), []) for q in QUADRANTS}
        assert all(len(v) >= 10 for v in at.values()), {hexcolor(q): len(v) for q, v in at.items()}
        mean = {q: np.mean(v, axis=0) for q, v in at.items()}
        tl, tr, bl, br = (mean[q] for q in QUADRANTS)
        assert tl[0] < tr[0] and bl[0] < br[0] and tl[1] < bl[1] and tr[1] < br[1]
        column_x = (WIDE[0] - COLUMN_WIDTH) * CELL_W - 0.5
        assert all(x >= column_x for v in at.values() for x, _ in v)  # in the view column, right of the dashboard

        # The plots update: new rows from the draw process while the arm moves.
        plots = col.plots
        await wait_for(lambda: plots.drawn >= 1, 20.0, "the first plots")
        first, drawn = plots.text(), plots.drawn
        await wait_for(lambda: plots.drawn > drawn and plots.text() != first, 10.0, "the plots to change")
        text = plots.text()
        assert "from above: x-y [mm]" in text and "control loop period [ms]" in text
        assert "handle" in text and "arm" in text

        # A takeover (hand back, then take over) is marked on both plots.
        await key(app, "space")
        await wait_for(lambda: app.controller.bus.mode.latest().mode is Mode.POLICY, 10.0, "POLICY")
        await key(app, "space")
        await wait_for(lambda: app.controller.bus.mode.latest().mode is Mode.TELEOP, 10.0, "TELEOP again")
        await wait_for(lambda: len(col.sampler.takeovers) == 1, 5.0, "the takeover to be sampled")
        await wait_for(lambda: "takeover" in plots.text(), 10.0, "the takeover on the plot")

        # p: the same figures as numbers, and back.
        await key(app, "p")
        await wait_for(lambda: "as numbers" in plots.text(), 5.0, "the numbers")
        assert "takeovers 1" in plots.text() and "worst" in plots.text() and "p: plots" in col.plots_title.text
        await key(app, "p")
        await wait_for(lambda: "from above" in plots.text(), 10.0, "the plots again")

        # c: the next camera (a second one appears on the bus), then hidden, then the first.
        bus.camera.publish(CameraFrame(now_ns(), "wrist", img[::-1].copy(), 1))
        await wait_for(lambda: "wrist" in panel.names, 5.0, "the second camera")
        await key(app, "c")
        assert panel.camera == "wrist"
        await wait_for(lambda: panel.shown_seq.get("wrist") == 1, 10.0, "the wrist frame")
        assert "(2/2)" in panel.title.text
        await key(app, "c")
        assert panel.camera is None and not panel.display and col.display  # the plots stay
        await key(app, "c")
        assert panel.camera == "front" and panel.display

    run_app(body)


def test_the_column_hides_on_a_narrow_terminal_until_a_key_shows_it() -> None:
    """... and then feeds the configured camera itself (no --record: no recorder publishes)."""
    cfg = CopilotConfig(
        follower=FollowerConfig(driver="kinematic"),
        tui=TuiConfig(keys=TuiKeys(camera="v", plots="o")),
        recording=RecordingConfig(cameras=(CameraConfig(name="front", source="pattern"),)),
    )

    async def body(app: CopilotApp, pilot: Any) -> None:
        col = app.view_column
        assert app.size.width < AUTO_MIN_WIDTH and not col.display and not col.started
        await key(app, "c")  # not the camera key in this configuration
        await asyncio.sleep(0.1)
        assert not col.display
        await key(app, "v")
        assert col.display and col.forced
        await wait_for(lambda: col.started, 5.0, "the column to start")
        assert "o: numbers" in col.plots_title.text and "v: next camera" in col.plots_title.text
        assert col.camera_panel.camera == "front" and app.recording is None
        await wait_for(lambda: col.camera_panel.frames_drawn >= 1, 20.0, "the configured camera's frame")
        assert col.feed is not None and col.feed.published["front"] >= 1
        await wait_for(lambda: col.plots.drawn >= 1, 20.0, "the plots")
        await key(app, "o")
        await wait_for(lambda: "as numbers" in col.plots.text(), 5.0, "the numbers")

    run_app(body, cfg, size=(120, 36))


# --------------------------------------------------------- the simulation's render cameras
def test_mujoco_cameras_feed_the_panel_without_record_and_the_screenshot(tmp_path: Path) -> None:
    """The default MuJoCo follower: its agentview camera renders for the panel (no recorder),
    and the screenshot with the camera and the plots is the README's."""

    async def body(app: CopilotApp, pilot: Any) -> None:
        col, panel = app.view_column, app.view_column.camera_panel
        assert app.recording is None
        await resume(app)
        await wait_for(lambda: panel.frames_drawn >= 1, 60.0, "a rendered frame drawn")
        assert panel.camera == "agentview" and panel.names[:2] == ["agentview", "wrist"]
        await wait_for(lambda: col.plots.drawn >= 2, 20.0, "the plots")
        frame = panel.latest["agentview"]
        assert frame.image.shape[2] == 3 and frame.image.std() > 5  # a scene, not a blank image
        await asyncio.sleep(1.0)
        await pilot.pause()
        path = Path(app.save_screenshot(path=str(tmp_path), filename="console.svg"))
        svg = path.read_text()
        assert "agentview" in svg and "from" in svg and len(fills(svg)) > 40  # many image colours
        if os.environ.get("COPILOT_WRITE_DOCS") == "1":
            DOCS.mkdir(exist_ok=True)
            shutil.copyfile(path, DOCS / "console.svg")
        # Only the camera shown renders; the camera key moves the feed, hiding the panel stops it.
        assert [cam.name for cam in col.feed.cameras] == ["agentview"]
        await key(app, "c")
        assert panel.camera == "wrist"
        await wait_for(lambda: "wrist" in panel.shown_seq, 30.0, "the wrist camera's frame")
        assert [cam.name for cam in col.feed.cameras] == ["wrist"]
        await key(app, "c")
        assert panel.camera is None and col.feed is None
        await key(app, "c")
        seen = panel.shown_seq["agentview"]
        await wait_for(lambda: panel.shown_seq["agentview"] > seen, 30.0, "agentview again, reopened")
        assert [cam.name for cam in col.feed.cameras] == ["agentview"]

    run_app(body, CopilotConfig())


# ------------------------------------------------------------------------------ pieces
def test_plots_are_drawn_with_takeovers_and_without_data() -> None:
    s = PlotSampler(1.0)
    assert set(draw_plots(s.figures(), {"xy": (40, 10), "period": (40, 8)})) == {"xy", "period"}
    for i in range(50):
        t = i * 0.1
        s.add(PlotSample(t, (200 + 20 * np.cos(t), 20 * np.sin(t)), (500 + 40 * np.cos(t), 40 * np.sin(t)), 1.0 + (i == 30), 1.0))
    s.takeovers.append((3.0, (520.0, 0.0)))
    rows = draw_plots(s.figures(), {"xy": (44, 12), "period": (44, 8)})
    assert len(rows["xy"]) == 12 and len(rows["period"]) == 8
    text = "\n".join("".join(t for t, _ in r) for r in rows["xy"])
    assert "takeover" in text and "handle" in text
    assert any("1" in style for r in rows["xy"] for t, style in r if "x" in t)  # the red mark (ANSI colour 1)
    s.add(PlotSample(20.0, None, None, float("nan"), float("nan")))  # the window moves on
    assert len(s.figures().samples) == 1 and not s.figures().takeovers
    assert isinstance(s.figures(), PlotFigures)
    # An arm holding still: the axes span a readable 20 mm, not float noise around one value.
    still = PlotSampler(1.0)
    for i in range(10):
        still.add(PlotSample(0.1 * i, (191.3, 0.0), (473.7, -1e-14), 1.0, 1.0))
    text = "\n".join("".join(t for t, _ in r) for r in draw_plots(still.figures(), {"xy": (44, 12), "period": (44, 8)})["xy"])
    assert "0.0000000" not in text and ("-10" in text or "10.0" in text), text


def test_viewer_says_plainly_when_there_is_no_display() -> None:
    line = display_missing({})
    assert line is not None and "\n" not in line and "DISPLAY" in line and "console runs" in line
    assert display_missing({"DISPLAY": ":0"}) is None and display_missing({"WAYLAND_DISPLAY": "wayland-0"}) is None
    with pytest.raises(CopilotError, match="not one"):  # a follower that is not simulated: said, no process started
        ViewerProcess(types.SimpleNamespace(name="kinematic_follower", realtime=False)).start()


def test_tui_viewer_without_a_display_logs_one_line_and_the_console_runs(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)

    async def main() -> None:
        app = CopilotApp(KINEMATIC)
        app.view_column.viewer_wanted = True
        async with app.run_test(size=(120, 36)):
            await wait_for(lambda: app.status == "running", 60.0, "the console")
            await wait_for(lambda: any("no display" in t for t in app.dashboard.events.texts()), 5.0, "the line")
            assert sum("--viewer" in t for t in app.dashboard.events.texts()) == 1
            assert app.status == "running" and app.view_column.viewer is None
            await app.quit_safely()

    asyncio.run(main())


@pytest.mark.parametrize("kind", ["tgp", "sixel"])
def test_terminal_graphics_bands_get_the_frame_at_the_cells_pixel_size(kind: str) -> None:
    """Kitty's protocol and Sixel (textual-image's widgets): each band gets its part of the frame
    at the terminal's pixel size of its cells, and the screen renders with it."""
    from textual.app import App
    from textual_image._terminal import get_cell_size

    from tui.camera_panel import BAND_ROWS, CameraPanel

    panel = CameraPanel(("front",), kind=kind)

    class One(App[None]):
        def compose(self) -> Any:
            yield panel

    async def main() -> None:
        app = One()
        async with app.run_test(size=(60, 20)) as pilot:
            await pilot.pause()
            panel.offer(CameraFrame(now_ns(), "front", pattern(), 7))
            assert panel.step(time.monotonic()) and panel.shown_seq["front"] == 7
            cell = get_cell_size()
            cols = panel._cols
            assert cols == 32  # 12 rows of a 4:3 frame, a cell two pixels high
            for band in panel.bands:
                assert band.image.size == (cols * cell.width, BAND_ROWS * cell.height)
            top = np.asarray(panel.bands[0].image)
            assert tuple(top[2, 2]) == QUADRANTS[0] and tuple(top[2, -3]) == QUADRANTS[1]
            await pilot.pause()
            app.export_screenshot()  # the frame renders with the new images
            assert not panel.step(time.monotonic())  # the same frame is not drawn twice

    asyncio.run(main())


def test_a_frame_made_ready_in_the_work_slot_shows_only_at_the_commit() -> None:
    """The costly part of a frame (shrinking, the bands' rows) and of the plots (layout, changed
    rows) is done by prepare; nothing on screen changes until commit, which only swaps it in."""
    from textual.app import App
    from textual.containers import Vertical

    from tui.camera_panel import CameraPanel
    from tui.plots import PlotPanel

    panel, plots = CameraPanel(("front",), kind="halfcell"), PlotPanel()

    class Two(App[None]):
        def compose(self) -> Any:
            with Vertical():
                yield panel
                yield plots

    async def main() -> None:
        app = Two()
        async with app.run_test(size=(60, 40)) as pilot:
            await pilot.pause()
            panel.offer(CameraFrame(now_ns(), "front", pattern(), 3))
            assert panel.prepare(time.monotonic()) and not panel.prepare(time.monotonic())  # one ready at a time
            assert "front" not in panel.shown_seq and panel.bands[0].image is None and panel.frames_drawn == 0
            assert panel.commit() and panel.shown_seq["front"] == 3 and panel.frames_drawn == 1
            assert panel.bands[0].image is not None and not panel.commit()  # shown once
            panel.offer(CameraFrame(now_ns(), "front", pattern(), 4))
            panel._last_draw_s = -1e9  # due at once (the panel draws a few frames a second)
            assert panel.prepare(time.monotonic())
            panel.cycle()  # the camera changed meanwhile: the prepared frame is dropped
            assert not panel.commit() and panel.shown_seq["front"] == 3
            sampler = PlotSampler(10.0)
            for k in range(30):
                sampler.add(PlotSample(0.1 * k, (10.0 * k, 5.0), (10.0 * k, 6.0), 1.2, 1.0))
            plots.prepare_plots(draw_plots(sampler.figures(), plots.sizes))
            assert plots.drawn == 0 and plots.text().strip() == ""
            assert plots.commit() and plots.drawn == 1 and plots.text().strip() != "" and not plots.commit()

    asyncio.run(main())


def test_half_cell_rows_merge_equal_neighbours_and_draw_every_cell_as_before(rng: np.random.Generator) -> None:
    """One segment per run of equal (upper, lower) colours; cell by cell the same blocks and colours."""
    from tui.camera_panel import _HalfcellBand

    flat = np.zeros((2, 12, 3), np.uint8)
    flat[:, :5] = (200, 40, 40)  # a red run of 5, then a black run of 7
    (strip,) = _HalfcellBand.strips_of(flat)
    assert [(seg.text, seg.style.bgcolor.triplet.hex) for seg in strip] == [("▀" * 5, "#ce2929"), ("▀" * 7, "#000000")]
    noisy = rng.integers(0, 256, (4, 9, 3), dtype=np.uint8)
    noisy[:, 3:7] = noisy[:, 3:4]  # a run of four inside noise
    for strip, upper, lower in zip(_HalfcellBand.strips_of(noisy), noisy[0::2], noisy[1::2]):
        cells = [(ch, seg.style) for seg in strip for ch in seg.text]
        assert strip.cell_length == 9 and len(cells) == 9 and all(ch == "▀" for ch, _ in cells)
        q = lambda px: tuple(int(round((int(v) >> 3) * 255 / 31)) for v in px)  # noqa: E731 - 5 bits a channel
        assert [(s.color.triplet, s.bgcolor.triplet) for _, s in cells] == [(q(u), q(lo)) for u, lo in zip(upper, lower)]
        assert len(list(strip)) <= 6  # cells 3..6 share one segment
