"""The console's camera panel: the latest frame of one camera, in terminal graphics or blocks.

Frames come from ``bus.camera`` exactly as the recorder gets them (the MuJoCo render cameras in
simulation, OpenCV cameras on hardware). The panel draws the selected camera's newest frame a few
times a second: through ``textual-image``'s widgets with Kitty's graphics protocol or Sixel where
the terminal answers for them (``textual-image`` asks it), half-cell blocks (two pixels a cell)
otherwise.

Drawing shares the event loop with the 1 kHz control loop, and a half-cell image costs one styled
segment per cell. So the frame is shrunk to the panel's cells first (OpenCV, a few microseconds),
the half-cell blocks reuse cached styles (:class:`_HalfcellBand`), and the image is drawn as
horizontal bands of :data:`BAND_ROWS` rows, each its own widget. A frame's costly part (shrinking
it, building each band's rows) runs in one slot of the console's view timer, half a refresh period
away from the dashboard's refresh (:meth:`CameraPanel.prepare`); showing it is a reference swap in
the slot on the dashboard's refresh grid (:meth:`CameraPanel.commit`), so that Textual draws it
in the refresh's own frame and the refresh's slot gets no longer (:mod:`tui.view`).
"""

from __future__ import annotations

import functools
import math
from typing import Any, ClassVar

import cv2
import numpy as np

# Imported before the app starts: textual-image asks the terminal what it supports (and the
# size of a cell) on import, which it cannot do once Textual reads the terminal.
import textual_image.renderable as _renderable
from PIL import Image as PILImage
from rich.color import Color
from rich.segment import Segment
from rich.style import Style
from textual.containers import Vertical
from textual.strip import Strip
from textual.widget import Widget
from textual_image._terminal import get_cell_size
from textual_image.widget import SixelImage, TGPImage

from copilot.errors import ConfigError
from copilot.messages import CameraFrame

__all__ = [
    "CAMERA_HZ",
    "IMAGE_ROWS",
    "BAND_ROWS",
    "image_kind",
    "TextLine",
    "CameraPanel",
]

CAMERA_HZ = 3.0  # frames drawn per second, at most [Hz]
IMAGE_ROWS = 12  # the image's height [cells]
BAND_ROWS = 6  # rows of each band widget [cells]


def image_kind() -> str:
    """How this terminal draws images: "tgp" (Kitty), "sixel", or "halfcell" (any colour terminal)."""
    chosen = _renderable.Image
    if chosen is _renderable.TGPImage:
        return "tgp"
    if chosen is _renderable.SixelImage:
        return "sixel"
    return "halfcell"  # also where stdout is no terminal (tests, the bench): the blocks render anywhere


@functools.lru_cache(maxsize=256)
def _parsed(spec: str) -> Style:
    return Style.parse(spec) if spec else Style.null()


class TextLine(Widget):
    """One row of styled text (a panel's title), repainted only when it changes."""

    DEFAULT_CSS = """
    TextLine { height: 1; }
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._runs: tuple[tuple[str, str], ...] = ()
        self._strip: Strip | None = None

    def set(self, *runs: tuple[str, str]) -> None:
        """Show ``runs`` of (text, style)."""
        if runs != self._runs:
            self._runs = runs
            self._strip = None
            self.refresh()

    @property
    def text(self) -> str:
        """The plain text shown."""
        return "".join(t for t, _ in self._runs)

    def render_line(self, y: int) -> Strip:
        """Textual's line API."""
        width = self.size.width
        if self._strip is None or self._strip.cell_length != width:
            segs = [Segment(" ")] + [Segment(t, _parsed(s)) for t, s in self._runs]  # a cell of margin
            self._strip = Strip(segs).adjust_cell_length(width)
        return self._strip


class _Band:
    """A band of the image whose size its styles fix: a new image repaints the band only.

    ``textual-image`` lays the whole screen out again for every new image (its size may have
    changed), and a layout repaints and re-sends every widget on the screen: about ten
    milliseconds of the shared loop per band. A band's width and height are set in cells
    (:meth:`CameraPanel.step` sets the width before the image when it changes), so the new image
    only needs its own cells drawn.
    """

    fixed = False

    def refresh(self, *regions: Any, repaint: bool = True, layout: bool = False, recompose: bool = False) -> Any:
        return super().refresh(*regions, repaint=repaint, layout=layout and not self.fixed, recompose=recompose)  # type: ignore[misc]


_LEVEL_BITS = 5  # colour bits per channel of the half-cell blocks (32 levels)
_CACHE_MAX = 32768  # cached (upper, lower) colour pairs


@functools.lru_cache(maxsize=1 << (3 * _LEVEL_BITS))
def _color(key: int) -> Color:
    """The colour of a quantised (r, g, b) key: each level scaled back to 0..255."""
    top = (1 << _LEVEL_BITS) - 1
    r, g, b = (key >> (2 * _LEVEL_BITS)) & top, (key >> _LEVEL_BITS) & top, key & top
    return Color.from_rgb(round(r * 255 / top), round(g * 255 / top), round(b * 255 / top))


class _HalfcellBand(Widget):
    """A band drawn in half-cell blocks: each cell an upper half block whose foreground is the
    upper pixel and whose background is the lower one, as ``textual-image``'s half-cell renderable
    draws them.

    That renderable makes a new colour for every pixel and a new style for every cell: about
    10 microseconds a cell here, 2 ms for a band, all of it on the loop the control loop shares.
    Here the colours are quantised to :data:`_LEVEL_BITS` bits a channel (numpy, for the whole band
    at once) and each (upper, lower) pair's segment is made once and cached, so a band of a camera
    looking at a scene costs a dictionary look-up a cell; its strips are cut when the image is set
    (in the view timer's slot) and the frame only copies them.
    """

    _segments: ClassVar[dict[int, Segment]] = {}  # one cache for every band: the segments are immutable

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._strips: list[Strip] = []
        self._padded: dict[tuple[int, int], Strip] = {}
        self.fixed = False

    @property
    def image(self) -> np.ndarray | None:
        """The band's pixels, (2 rows, cols, 3) uint8 (write: draw them)."""
        return self._pixels if self._strips else None

    @image.setter
    def image(self, pixels: np.ndarray) -> None:
        self.show(pixels, self.strips_of(pixels))

    @staticmethod
    def strips_of(pixels: np.ndarray) -> list[Strip]:
        """The rows of half-cell blocks of ``pixels`` (2 rows, cols, 3) uint8: the costly part of
        drawing a band, which :class:`CameraPanel` does in a slot of its own (:meth:`CameraPanel.prepare`).

        Neighbouring cells of the same (upper, lower) colours share one segment: Textual's frame
        (cropping, the line filters, the ANSI text) costs by the segment, and a rendered scene's
        table, walls and background are runs of equal quantised colours (about a third of the
        cells of the simulated agent-view camera are segment starts)."""
        q = (pixels >> (8 - _LEVEL_BITS)).astype(np.int64)
        key = (q[..., 0] << (2 * _LEVEL_BITS)) | (q[..., 1] << _LEVEL_BITS) | q[..., 2]
        pairs = (key[0::2] << (3 * _LEVEL_BITS)) | key[1::2]  # (rows, cols): upper pixel, lower pixel
        cache = _HalfcellBand._segments
        if len(cache) > _CACHE_MAX:
            cache.clear()
        strips = []
        cols = pairs.shape[1]
        starts = np.ones(pairs.shape, dtype=bool)
        starts[:, 1:] = pairs[:, 1:] != pairs[:, :-1]
        for row, start in zip(pairs, starts):
            at = np.flatnonzero(start)
            lengths = np.diff(at, append=cols).tolist()
            segs = []
            for pair, n in zip(row[at].tolist(), lengths):
                seg = cache.get(pair)
                if seg is None:
                    upper, lower = pair >> (3 * _LEVEL_BITS), pair & ((1 << (3 * _LEVEL_BITS)) - 1)
                    seg = cache[pair] = Segment("▀", Style(color=_color(upper), bgcolor=_color(lower)))
                segs.append(seg if n == 1 else Segment("▀" * n, seg.style))
            strips.append(Strip(segs, cols))
        return strips

    def show(self, pixels: np.ndarray, strips: list[Strip]) -> None:
        """Show ``pixels`` drawn as ``strips`` (from :meth:`strips_of`): a reference swap and a repaint."""
        self._pixels = pixels
        self._strips = strips
        self._padded = {}
        self.refresh(layout=not self.fixed)

    def render_line(self, y: int) -> Strip:
        """Textual's line API: the image's row, centred in the band's width."""
        width = self.size.width
        if y >= len(self._strips):
            return Strip.blank(width)
        key = (y, width)
        strip = self._padded.get(key)
        if strip is None:
            row = self._strips[y]
            left = max(0, (width - row.cell_length) // 2)
            strip = self._padded[key] = Strip.join([Strip.blank(left), row]).extend_cell_length(width).crop(0, width)
        return strip


class _TGPBand(_Band, TGPImage, Renderable=TGPImage._Renderable):  # type: ignore[misc,call-arg]
    """A band in Kitty's terminal graphics protocol (``textual-image``)."""


class _SixelBand(_Band, SixelImage, Renderable=SixelImage._Renderable):  # type: ignore[misc,call-arg]
    """A band in Sixel graphics (``textual-image``)."""


_BANDS: dict[str, type[Widget]] = {"halfcell": _HalfcellBand, "tgp": _TGPBand, "sixel": _SixelBand}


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

    DEFAULT_CSS = f"""
    CameraPanel {{ height: auto; }}
    CameraPanel > .band {{ height: {BAND_ROWS}; width: 1fr; }}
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
        if self.kind not in _BANDS:
            raise ConfigError(f"camera panel: kind must be one of {', '.join(_BANDS)}, got {self.kind!r}")
        cls = _BANDS[self.kind]
        # widgets of the _BANDS kinds: each has .image and .fixed, which Widget does not declare
        self.bands: list[Any] = [cls(classes="band") for _ in range(IMAGE_ROWS // BAND_ROWS)]
        self._last_draw_s = -math.inf
        self._cols = 0
        self._widths = [0] * len(self.bands)
        # A frame made ready by prepare() for commit(): (camera, seq, cols, [(band, pixels, strips)]).
        self._prepared: tuple[str, int, int, list[tuple[int, Any, list[Strip] | None]]] | None = None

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
        self._last_draw_s = -math.inf
        self._prepared = None
        self.update_title()
        return self.camera

    # ----------------------------------------------------------------------------- drawing
    def update_title(self) -> None:
        """The title row: the camera, which of how many, the key."""
        cam = self.camera
        if cam is None:
            self.title.set(
                ("camera: ", "bold"), ("none configured, no frames on the bus yet" if self.selected >= 0 else "hidden", "dim")
            )
            return
        frame = self.latest.get(cam)
        n = f" ({self.selected + 1}/{len(self.names)})"
        if frame is None:
            why = self.faults.get(cam, "waiting for its first frame")
            self.title.set(("camera: ", "bold"), (cam, "bold cyan"), (n, ""), (f"  {why}", "dim"))
            return
        h, w = frame.image.shape[:2]
        self.title.set(("camera: ", "bold"), (cam, "bold cyan"), (n, ""), (f"  {w}x{h}", "dim"))

    def _split(self, frame: CameraFrame) -> list[tuple[int, Any]]:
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
        bands = [np.ascontiguousarray(small[i * per : (i + 1) * per]) for i in range(len(self.bands))]
        if self.kind == "halfcell":
            return list(enumerate(bands))
        return [(i, PILImage.fromarray(b)) for i, b in enumerate(bands)]

    def prepare(self, now_s: float) -> bool:
        """Make the selected camera's newest frame ready to show when one is due (at most
        :data:`CAMERA_HZ` frames a second): shrunk, cut into bands, each band's rows built. The
        costly part of a frame, done in a slot of its own; :meth:`commit` then shows it in the
        slot whose frame Textual draws with the dashboard's refresh. True when it prepared one."""
        cam = self.camera
        if cam is None or not self.display or self._prepared is not None:
            return False
        frame = self.latest.get(cam)
        if frame is None or self.shown_seq.get(cam) == frame.seq or now_s - self._last_draw_s < 1.0 / CAMERA_HZ:
            return False
        self._last_draw_s = now_s
        bands = self._split(frame)
        made = [(i, b, _HalfcellBand.strips_of(b) if self.kind == "halfcell" else None) for i, b in bands]
        self._prepared = (cam, frame.seq, self._cols, made)
        return True

    def commit(self) -> bool:
        """Show the prepared frame, every band at once (cheap: the rows are built). True when it did."""
        prepared, self._prepared = self._prepared, None
        if prepared is None:
            return False
        cam, seq, cols, made = prepared
        if cam != self.camera or not self.display:
            return False  # the camera changed or the panel hid meanwhile
        first = cam not in self.shown_seq
        for i, band, strips in made:
            widget = self.bands[i]
            if self._widths[i] != cols:  # a new size: this once, the layout changes
                widget.fixed = False
                if self.kind != "halfcell":  # the half-cell bands span the panel and centre the image
                    widget.styles.width = cols
                self._widths[i] = cols
            if strips is not None:
                widget.show(band, strips)
            else:
                widget.image = band
            widget.fixed = True
            self.bands_drawn += 1
        self.shown_seq[cam] = seq
        self.frames_drawn += 1
        if first:
            self.update_title()
        return True

    def step(self, now_s: float) -> bool:
        """:meth:`prepare` and :meth:`commit` in one go: draw the newest frame when one is due."""
        self.prepare(now_s)
        return self.commit()
