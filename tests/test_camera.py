"""Cameras behind the Camera interface: one contract run on the generated pattern and on OpenCV
reading a video file that the test writes itself (no real device), plus the camera feed."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from copilot.bus import Bus
from copilot.config import CameraConfig
from copilot.devices import Camera
from copilot.errors import ConfigError, ConnectionLost, DeviceError
from copilot.recording.recorder import CameraFeed, make_camera
from drivers.camera import OpenCVCamera, PatternCamera, pattern_seq

W, H = 64, 48


def write_video(path: Path, frames: int = 20, size: tuple[int, int] = (W, H), fps: float = 30.0) -> Path:
    """An MJPG video whose frame k is a solid colour: red in RGB, with k in the green channel."""
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert out.isOpened()
    for k in range(frames):
        bgr = np.zeros((size[1], size[0], 3), np.uint8)
        bgr[..., 2] = 230  # red, in OpenCV's BGR order
        bgr[..., 1] = 10 * k
        out.write(bgr)
    out.release()
    return path


@pytest.fixture(params=["pattern", "opencv-file"])
def camera(request: pytest.FixtureRequest, tmp_path: Path) -> Camera:
    if request.param == "pattern":
        return PatternCamera("cam", width=W, height=H, fps=60.0)
    return OpenCVCamera("cam", str(write_video(tmp_path / "v.avi")), width=W, height=H, fps=60.0)


def run(coro_fn: Callable[[], object]) -> object:
    return asyncio.run(coro_fn())  # type: ignore[arg-type]


class TestCameraContract:
    def test_read_needs_connect_and_a_camera_takes_no_command(self, camera: Camera) -> None:
        async def go() -> None:
            with pytest.raises(DeviceError):
                await camera.read()
            await camera.connect()
            with pytest.raises(NotImplementedError):
                await camera.command(None)
            await camera.close()
            await camera.close()  # idempotent

        run(go)

    def test_frames_are_stamped_on_arrival_read_only_rgb_and_at_the_rate(self, camera: Camera) -> None:
        async def go() -> list:
            async with camera:
                frames = []
                t0 = time.monotonic()
                while time.monotonic() - t0 < 0.5:
                    frames.append(await camera.read())
                    await asyncio.sleep(0.002)
                return frames

        frames = run(go)
        first = frames[0]
        assert first.camera == "cam" and first.image.shape == (H, W, 3) and first.image.dtype == np.uint8
        assert not first.image.flags.writeable
        seqs = sorted({f.seq for f in frames})
        stamps = {f.seq: f.t_ns for f in frames}
        assert all(stamps[a] < stamps[b] for a, b in zip(seqs, seqs[1:]))  # each frame has its own arrival time
        assert 18 <= len(seqs) <= 36  # 60 Hz for 0.5 s, give or take the machine
        rate = (len(seqs) - 1) / ((stamps[seqs[-1]] - stamps[seqs[0]]) * 1e-9)
        assert 40 < rate < 75


def test_pattern_frames_carry_their_number_and_move() -> None:
    cam = PatternCamera("p", width=W, height=H, fps=100.0, noise=0)

    async def go() -> list:
        async with cam:
            out = []
            for _ in range(5):
                out.append(await cam.read())
                await asyncio.sleep(0.03)
            return out

    frames = run(go)
    assert all(pattern_seq(f.image) == f.seq for f in frames)
    assert not np.array_equal(frames[0].image[1:], frames[-1].image[1:])


def test_opencv_file_is_converted_to_rgb_resized_and_looped(tmp_path: Path) -> None:
    video = write_video(tmp_path / "big.avi", frames=5, size=(2 * W, 2 * H))
    cam = OpenCVCamera("c", str(video), width=W, height=H, fps=100.0)

    async def go() -> tuple:
        async with cam:
            await asyncio.sleep(0.2)  # 20 frames at 100 Hz: the 5-frame video has looped
            return await cam.read(), cam.counters

    frame, counters = run(go)
    assert frame.image.shape == (H, W, 3)
    r, g, b = (float(frame.image[..., i].mean()) for i in range(3))
    assert r > 200 and b < 30  # red stays red: BGR was converted
    assert counters["frames"] > 5


def test_opencv_file_without_loop_ends_as_a_lost_connection(tmp_path: Path) -> None:
    cam = OpenCVCamera("c", str(write_video(tmp_path / "short.avi", frames=3)), width=W, height=H, fps=200.0, loop=False)

    async def go() -> None:
        await cam.connect()
        await asyncio.sleep(0.2)
        with pytest.raises(ConnectionLost, match="end of the video"):
            await cam.read()
        await cam.close()

    run(go)


def test_opencv_missing_sources_fail_clearly(tmp_path: Path) -> None:
    async def go(source: str) -> None:
        await OpenCVCamera("c", source, width=W, height=H).connect()

    with pytest.raises(ConnectionLost, match="no such video file: .*nothing.avi"):
        asyncio.run(go(str(tmp_path / "nothing.avi")))
    with pytest.raises(ConnectionLost, match="cannot open 97"):
        asyncio.run(go("97"))  # a device index that does not exist


def test_make_camera_reads_the_source_scheme(tmp_path: Path) -> None:
    video = str(write_video(tmp_path / "v.avi"))
    cam = make_camera(CameraConfig(name="a", source="pattern:0", width=W, height=H))
    assert isinstance(cam, PatternCamera) and cam.noise == 0 and (cam.width, cam.height) == (W, H)
    for source in (f"opencv:{video}", video, "opencv:2"):
        assert isinstance(make_camera(CameraConfig(name="a", source=source)), OpenCVCamera)
    assert make_camera(CameraConfig(name="a", source="3")).source == 3
    with pytest.raises(ConfigError, match="give it the follower"):
        make_camera(CameraConfig(name="agentview", source="mujoco:agentview"))
    with pytest.raises(ConfigError, match="named after the scene's camera"):
        make_camera(CameraConfig(name="front", source="mujoco:agentview"))


def test_the_feed_publishes_new_frames_and_reports_a_dead_camera(tmp_path: Path) -> None:
    bus = Bus()
    good = PatternCamera("good", width=W, height=H, fps=50.0)
    bad = OpenCVCamera("bad", str(tmp_path / "missing.avi"), width=W, height=H)
    feed = CameraFeed(bus, [good, bad])
    frames = bus.camera.subscribe()
    faults = bus.faults.subscribe()

    async def go() -> None:
        task = asyncio.create_task(feed.run())
        await asyncio.sleep(0.4)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)

    run(go)
    got = frames.drain()
    seqs = [f.seq for f in got]
    assert {f.camera for f in got} == {"good"} and seqs == sorted(set(seqs))  # each frame once, in order
    assert 10 <= len(got) <= 25 and feed.published["good"] == len(got)
    (fault,) = faults.drain()
    assert fault.source == "camera:bad" and "missing.avi" in fault.reason
    assert not good.connected  # the feed closes what it opened
