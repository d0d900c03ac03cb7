"""The console's camera panel: the latest frame of one camera, drawn with ``textual-image``.

Frames come from ``bus.camera`` exactly as the recorder gets them (the MuJoCo render cameras in
simulation, OpenCV cameras on hardware). The panel draws the selected camera's newest frame a few
times a second: Kitty's graphics protocol or Sixel where the terminal answers for them, half-cell
blocks (two pixels a cell) otherwise.

Drawing shares the event loop with the 1 kHz control loop, and a half-cell image costs Textual
one styled segment per cell. So the frame is shrunk to the panel's cells first (OpenCV, a few
microseconds) and the image is drawn as horizontal bands of :data:`BAND_ROWS` rows, each its own
``textual-image`` widget, one band per slot of the console's view timer: each piece fits in the
gap after a control tick, and a whole frame is on screen about a tenth of a second after it came.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
from PIL import Image as PILImage
from rich.segment import Segment
from rich.style import Style
from textual.containers import Vertical
from textual.strip import Strip
from textual.widget import Widget

# Imported before the app starts: textual-image asks the terminal what it supports (and the
# size of a cell) on import, which it cannot do once Textual reads the terminal.
import textual_image.renderable as _renderable
from textual_image._terminal import get_cell_size
from textual_image.widget import HalfcellImage
from textual_image.widget import Image as AutoImage

from copilot.messages import CameraFrame

__all__ = [
    "CAMERA_HZ",
    "IMAGE_ROWS",
    "BAND_ROWS",
    "image_kind",
    "TextLine",
    "CameraPanel",
]

CAMERA_HZ = 4.0  # frames drawn per second, at most [Hz]
IMAGE_ROWS = 12  # the image's height [cells]
BAND_ROWS = 2  # rows of each band widget [cells]


def image_kind() -> str:
    """How this terminal draws images: "tgp" (Kitty), "sixel", or "halfcell" (any colour terminal)."""
    chosen = _renderable.Image
    if chosen is _renderable.TGPImage:
        return "tgp"
    if chosen is _renderable.SixelImage:
        return "sixel"
    return "halfcell"  # also where stdout is no terminal (tests, the bench): the blocks render anywhere


class TextLine(Widget):
    """One row of styled text (a panel's title), repainted only when it changes."""

    DEFAULT_CSS = """
    TextLine { height: 1; }
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._runs: tuple[tuple[str, str], ...] = ()

    def set(self, *runs: tuple[str, str]) -> None:
        """Show ``runs`` of (text, style)."""
        if runs != self._runs:
            self._runs = runs
            self.refresh()

    @property
    def text(self) -> str:
        """The plain text shown."""
        return "".join(t for t, _ in self._runs)

    def render_line(self, y: int) -> Strip:
        """Textual's line API."""
        segs = [Segment(t, Style.parse(s) if s else Style.null()) for t, s in self._runs]
        return Strip(segs).adjust_cell_length(self.size.width)


class CameraPanel(Vertical):
    """The selected camera's newest frame, drawn band by band.

    Args:
        cameras: the configured cameras' names (others are added when their frames arrive).
        kind: "halfcell", "tgp" or "sixel"; default :func:`image_kind`.

    Attributes:
        names: the cameras the panel cycles through, in order.
        selected: index into ``names`` of the camera shown, or -1 when the panel is hidden.
        shown_seq: the frame counter of the frame on screen (every band drawn), by camera.
        bands_drawn: band widgets updated since start.
        frames_drawn: whole frames on screen since start.
    """

    DEFAULT_CSS = """
    CameraPanel { height: auto; }
    CameraPanel > .band { height: 2; width: auto; }
    """

    def __init__(self, cameras: tuple[str, ...] = (), kind: str | None = None, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.kind = kind or image_kind()
        self.names: list[str] = list(dict.fromkeys(cameras))
        self.selected = 0
        self.latest: dict[str, CameraFrame] = {}
        self.shown_seq: dict[str, int] = {}
        self.bands_drawn = 0
        self.frames_drawn = 0
        self.faults: dict[str, str] = {}
        self.title = TextLine(classes="camera-title")
        cls = HalfcellImage if self.kind == "halfcell" else AutoImage
        self.bands = [cls(classes="band") for _ in range(IMAGE_ROWS // BAND_ROWS)]
        self._pending: list[tuple[int, PILImage.Image]] = []
        self._pending_for: tuple[str, int] | None = None
        self._last_draw_s = -math.inf
        self._cols = 0
        self._widths = [0] * len(self.bands)

    def compose(self) -> Any:
        yield self.title
        yield from self.bands

    # --------------------------------------------------------------------------- frames in
    def offer(self, frame: CameraFrame) -> None:
        """Keep ``frame`` as its camera's newest (a field write; drawing happens in :meth:`step`)."""
        self.latest[frame.camera] = frame
        if frame.camera not in self.names:
            self.names.append(frame.camera)

    @property
    def camera(self) -> str | None:
        """The camera shown, or None (hidden, or no camera yet)."""
        if 0 <= self.selected < len(self.names):
            return self.names[self.selected]
        return None

    def cycle(self) -> str | None:
        """Show the next camera; after the last one the panel hides; from hidden, the first."""
        if self.selected < 0:
            self.selected = 0
        elif self.selected + 1 < len(self.names):
            self.selected += 1
        else:
            self.selected = -1
        self.display = self.selected >= 0
        self._pending.clear()
        self._pending_for = None
        self._last_draw_s = -math.inf
        self.update_title()
        return self.camera

    # ----------------------------------------------------------------------------- drawing
    def update_title(self, extra: str = "") -> None:
        """The title row: the camera, which of how many, the key."""
        cam = self.camera
        if cam is None:
            self.title.set(("camera: ", "bold"), ("none configured, no frames on the bus yet" if self.selected >= 0 else "hidden", "dim"))
            return
        frame = self.latest.get(cam)
        n = f" ({self.selected + 1}/{len(self.names)})"
        if frame is None:
            why = self.faults.get(cam, "waiting for its first frame")
            self.title.set(("camera: ", "bold"), (cam, "bold cyan"), (n, ""), (f"  {why}", "dim"))
            return
        h, w = frame.image.shape[:2]
        self.title.set(("camera: ", "bold"), (cam, "bold cyan"), (n, ""), (f"  {w}x{h} #{frame.seq}{extra}", "dim"))

    def _split(self, frame: CameraFrame) -> list[tuple[int, PILImage.Image]]:
        """The frame shrunk to the panel's cells, cut into one image per band."""
        img = np.asarray(frame.image)
        h, w = img.shape[:2]
        rows = (len(self.bands)) * BAND_ROWS
        avail = max(4, self.size.width or 32)
        cols = max(4, min(avail, round(rows * 2 * w / max(1, h))))  # a cell is two pixels high
        if self.kind == "halfcell":
            px_w, px_h = cols, rows * 2
        else:
            cell = get_cell_size()
            px_w, px_h = cols * cell.width, rows * cell.height
        small = cv2.resize(img, (px_w, px_h), interpolation=cv2.INTER_AREA)
        self._cols = cols
        per = px_h // len(self.bands)
        return [(i, PILImage.fromarray(np.ascontiguousarray(small[i * per:(i + 1) * per]))) for i in range(len(self.bands))]

    def step(self, now_s: float) -> bool:
        """Do at most one piece of drawing: the next band of the frame being drawn, else cut the
        selected camera's newest frame into bands when one is due. True when it drew or cut."""
        if self._pending:
            i, band = self._pending.pop(0)
            widget = self.bands[i]
            if self._widths[i] != self._cols:
                widget.styles.width = self._widths[i] = self._cols
            widget.image = band
            self.bands_drawn += 1
            if not self._pending and self._pending_for is not None:
                cam, seq = self._pending_for
                self.shown_seq[cam] = seq
                self.frames_drawn += 1
                self._pending_for = None
            return True
        cam = self.camera
        if cam is None or not self.display:
            return False
        frame = self.latest.get(cam)
        if frame is None or self.shown_seq.get(cam) == frame.seq or now_s - self._last_draw_s < 1.0 / CAMERA_HZ:
            return False
        self._last_draw_s = now_s
        self._pending = self._split(frame)
        self._pending_for = (cam, frame.seq)
        self.update_title()
        return True
