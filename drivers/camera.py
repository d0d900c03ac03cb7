"""Cameras behind :class:`copilot.devices.Camera`: OpenCV capture, and a generated pattern.

Both capture on their own thread and keep only the latest frame, stamped with the monotonic clock
the moment it arrived; ``read`` returns that frame at once (the recorder and the policy judge its
age from ``t_ns``). ``connect`` waits, off the event loop, for the first frame, so a camera that is
connected always has one.

- :class:`OpenCVCamera`: a device index (``0``) or a video file / stream URL, at the resolution and
  rate from the configuration. A device paces itself (``read`` blocks until its next frame); a file
  is paced at ``fps`` on absolute deadlines and loops at its end. Frames are converted to RGB and
  resized when the device ignored the requested size.
- :class:`PatternCamera`: a moving pattern generated in memory, with the frame number written into
  its first pixel; a real camera for tests and benchmarks (``source = "pattern"``).
"""

from __future__ import annotations

import asyncio
import threading
import zlib
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from copilot.clock import MONOTONIC, Clock
from copilot.devices import Camera
from copilot.errors import ConfigError, ConnectionLost, DeviceError, DeviceTimeout
from copilot.messages import CameraFrame
from copilot.timing import PeriodicTimer

__all__ = ["OpenCVCamera", "PatternCamera", "pattern_seq"]

_FIRST_FRAME_TIMEOUT_S = 5.0  # connect() waits this long for the first frame [s]
_JOIN_TIMEOUT_S = 2.0
_MAX_FAILED_READS = 30  # consecutive failed reads of a device before it counts as lost


def _check_size(name: str, width: int, height: int, fps: float) -> None:
    if not (isinstance(width, int) and isinstance(height, int) and width > 0 and height > 0):
        raise ConfigError(f"{name}: width and height must be integers > 0 [px], got {width}x{height}")
    if not fps > 0:
        raise ConfigError(f"{name}: fps must be > 0 [Hz], got {fps}")


class _ThreadedCamera(Camera):
    """What both cameras share: the capture thread, the latest frame, the first-frame wait."""

    def __init__(self, name: str, width: int, height: int, fps: float, clock: Clock) -> None:
        super().__init__()
        _check_size(name, width, height, fps)
        self.name = name
        self.width, self.height, self.fps = width, height, float(fps)
        self.clock = clock
        self._latest: CameraFrame | None = None
        self._first = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: str | None = None
        self._seq = 0
        self.frames = 0
        self.failed_reads = 0
        self._failed_in_row = 0

    @property
    def counters(self) -> dict[str, int]:
        """frames: frames captured; failed_reads: reads that returned no frame."""
        return {"frames": self.frames, "failed_reads": self.failed_reads}

    async def _connect(self) -> None:
        await asyncio.to_thread(self._open)
        self._stop.clear()
        self._first.clear()
        self._thread = threading.Thread(target=self._capture_loop, name=f"camera-{self.name}", daemon=True)
        self._thread.start()
        if not await asyncio.to_thread(self._first.wait, _FIRST_FRAME_TIMEOUT_S):
            await self._close()
            raise DeviceTimeout(f"{self.name}: no frame within {_FIRST_FRAME_TIMEOUT_S:.0f} s of connecting")
        if self._error is not None:
            error = self._error
            await self._close()
            raise ConnectionLost(f"{self.name}: {error}")

    async def _close(self) -> None:
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            await asyncio.to_thread(thread.join, _JOIN_TIMEOUT_S)
        await asyncio.to_thread(self._release)

    async def _read(self) -> CameraFrame:
        if self._error is not None:
            raise ConnectionLost(f"{self.name}: {self._error}")
        frame = self._latest
        if frame is None:  # connect() waited for the first frame, so only after a reconnect race
            raise DeviceError(f"{self.name}: no frame yet")
        return frame

    def _deliver(self, image: NDArray[np.uint8], t_ns: int) -> None:
        """Publish one frame (capture thread): a read-only image, its arrival time, a counter."""
        image.setflags(write=False)
        self._seq += 1
        self.frames += 1
        self._latest = CameraFrame(t_ns=t_ns, camera=self.name, image=image, seq=self._seq)
        self._first.set()

    def _capture_loop(self) -> None:
        try:
            self._capture()
        except Exception as err:  # noqa: BLE001 - a dying thread must leave an error, not silence
            self._error = f"capture thread failed: {type(err).__name__}: {err}"
        finally:
            self._first.set()  # wake connect() whatever happened

    # For the implementations --------------------------------------------------
    def _open(self) -> None:
        """Open the source (runs on a worker thread)."""

    def _release(self) -> None:
        """Release the source (runs on a worker thread, after the capture thread ended)."""

    def _capture(self) -> None:  # pragma: no cover - abstract in effect
        raise NotImplementedError


class PatternCamera(_ThreadedCamera):
    """A camera whose frames are a moving pattern generated in memory.

    Args:
        name: the camera's name.
        width, height: image size [px].
        fps: frame rate [Hz].
        noise: amplitude of a fixed pixel noise carried with the pattern, 0..255 [-]; real images
            are noisy, and noise is what makes deflating them cost what it costs.
        clock: the time source of the stamps.

    Frame ``k`` (``seq``) has ``k`` written into its first pixel (:func:`pattern_seq` reads it).
    """

    def __init__(
        self,
        name: str = "pattern",
        *,
        width: int = 320,
        height: int = 240,
        fps: float = 30.0,
        noise: int = 8,
        clock: Clock = MONOTONIC,
    ) -> None:
        super().__init__(name, width, height, fps, clock)
        if not 0 <= noise <= 255:
            raise ConfigError(f"{name}: noise must be in [0, 255], got {noise}")
        self.noise = noise
        self._texture: NDArray[np.uint8] | None = None

    def _open(self) -> None:
        h, w = self.height, self.width
        y, x = np.mgrid[0:h, 0 : 2 * w].astype(np.float64)
        # Smooth bands plus a checker, periodic in x over the image width so it can scroll forever.
        phase = 2 * np.pi * x / w
        r = 128 + 100 * np.sin(phase + y / 40.0)
        g = 128 + 100 * np.sin(2 * phase - y / 25.0)
        b = np.where(((x // 16) + (y // 16)) % 2 == 0, 200.0, 60.0)
        tex = np.stack([r, g, b], axis=-1)
        if self.noise:
            rng = np.random.default_rng(zlib.crc32(self.name.encode()))  # the same noise every run
            tex += rng.integers(-self.noise, self.noise + 1, tex.shape)
        self._texture = np.clip(tex, 0, 255).astype(np.uint8)

    def _capture(self) -> None:
        tex = self._texture
        assert tex is not None
        step = max(1, self.width // 64)
        with PeriodicTimer(1.0 / self.fps) as timer:
            while not self._stop.is_set():
                t = self.clock.now_ns()
                off = (self._seq * step) % self.width
                image = np.ascontiguousarray(tex[:, off : off + self.width])
                k = self._seq + 1
                image[0, 0] = (k & 0xFF, (k >> 8) & 0xFF, (k >> 16) & 0xFF)
                self._deliver(image, t)
                timer.wait()


def pattern_seq(image: NDArray[np.uint8]) -> int:
    """The frame number a :class:`PatternCamera` wrote into ``image`` (modulo 2**24)."""
    p = image[0, 0].astype(np.int64)
    return int(p[0] | (p[1] << 8) | (p[2] << 16))


class OpenCVCamera(_ThreadedCamera):
    """An OpenCV capture device or video file.

    Args:
        name: the camera's name.
        source: a device index (``0``, ``"0"``) or a video file path / stream URL.
        width, height: the image size asked for and recorded [px] (frames of another size are
            resized).
        fps: the frame rate asked of a device, and the playback rate of a file [Hz].
        loop: start a video file over at its end (a device ignores this).
        clock: the time source of the stamps.
    """

    def __init__(
        self,
        name: str,
        source: int | str,
        *,
        width: int = 320,
        height: int = 240,
        fps: float = 30.0,
        loop: bool = True,
        clock: Clock = MONOTONIC,
    ) -> None:
        super().__init__(name, width, height, fps, clock)
        if isinstance(source, str) and source.strip().isdigit():
            source = int(source)
        self.source: int | str = source
        self.loop = loop
        self._cap: Any = None

    @property
    def is_file(self) -> bool:
        """True for a file path (paced at ``fps``), False for a device or a stream."""
        return isinstance(self.source, str) and "://" not in self.source

    def _open(self) -> None:
        import cv2  # only here: the core never pays for OpenCV

        if self.is_file and not Path(str(self.source)).is_file():
            raise ConnectionLost(f"{self.name}: no such video file: {self.source}")
        cap = cv2.VideoCapture(self.source)
        if not cap.isOpened():
            cap.release()
            raise ConnectionLost(f"{self.name}: OpenCV cannot open {self.source!r}")
        if not self.is_file:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
            cap.set(cv2.CAP_PROP_FPS, self.fps)
        self._cap = cap

    def _release(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            cap.release()

    def _capture(self) -> None:
        if self.is_file:
            with PeriodicTimer(1.0 / self.fps) as timer:
                while not self._stop.is_set() and self._grab():
                    timer.wait()
        else:
            while not self._stop.is_set() and self._grab():
                pass

    def _grab(self) -> bool:
        """Read and deliver one frame; False when the source is finished or lost."""
        import cv2

        ok, bgr = self._cap.read()  # OpenCV releases the GIL while it waits for the device
        t = self.clock.now_ns()
        if not ok:
            if self.is_file and self.loop and self.frames > 0:
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                return True
            self.failed_reads += 1
            self._failed_in_row += 1
            if self.is_file or self._failed_in_row >= _MAX_FAILED_READS:
                self._error = "end of the video" if self.is_file else f"{self._failed_in_row} reads failed in a row"
                return False
            return True
        self._failed_in_row = 0
        if bgr.shape[:2] != (self.height, self.width):
            bgr = cv2.resize(bgr, (self.width, self.height), interpolation=cv2.INTER_AREA)
        self._deliver(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), t)
        return True
