"""LeRobotDataset v3.0: ``copilot dataset export DIR --format lerobot OUT`` and the reader behind
``copilot train --data OUT`` (the round trip).

The layout is LeRobot's v3.0 (the one ``lerobot`` 0.4 to 0.6 reads), written with pyarrow, pandas
(``meta/tasks.parquet`` only) and PyAV, without the ``lerobot`` package::

    OUT/meta/info.json                               schema, fps, path templates, counts
    OUT/meta/stats.json                              global statistics of every numeric feature
    OUT/meta/tasks.parquet                           task string (the index) -> task_index
    OUT/meta/episodes/chunk-000/file-000.parquet     one row per episode: lengths, offsets into the
                                                     data and video files, per-episode stats
    OUT/data/chunk-000/file-000.parquet              one row per frame, one row group per episode
    OUT/videos/observation.images.<cam>/chunk-000/file-000.mp4
                                                     every episode's frames, one after the other

A file grows until it passes ``data_files_size_in_mb`` / ``video_files_size_in_mb``, then the next
episode starts ``file-001`` (``chunks_size`` files per ``chunk-NNN`` folder), as LeRobot does.

Features (per frame):

- ``observation.state`` (n + 1) float32: follower joints [rad] then the gripper [0 open .. 1 closed];
- ``action`` (n + 1) float32: the forwarded joint targets [rad] then the gripper command;
- ``observation.environment_state`` (k) float32: the task state in simulation (``obs/extra``),
  only when the recording has one;
- ``observation.images.<cam>`` (H, W, 3): an H.264 or AV1 video (pts = frame / fps), or PNG
  images inside the parquet file (``video=False``);
- ``timestamp`` float32 = frame_index / fps [s], ``frame_index``, ``episode_index``, ``index``
  (global frame), ``task_index``;
- copilot's labels, outside the ``observation.`` / ``action`` namespaces so that LeRobot's policies
  do not take them as inputs: ``intervention`` (bool), ``is_pre_intervention`` (bool), ``source``
  (string: human / policy / hold), ``ee_pose`` (7) float32 (x, y, z [m], qw, qx, qy, qz),
  ``frame_missing.<cam>`` (bool): the step had no frame of that camera and its image repeats the
  last one that came (``copilot.recording.dataset.MISSING_FRAME_POLICY``).

The episodes table also carries ``copilot/kind`` (demo / clip), ``copilot/source_file`` and
``copilot/first_step`` (the episode's first step in that file), which :func:`read_lerobot` uses.

``trained_only=True`` keeps only the steps copilot trains on (in a demo the human's steps, in a clip
the intervention) and writes each contiguous run of them as its own episode: LeRobot trains on every
frame of every episode.

Statistics are LeRobot's: ``min``, ``max``, ``mean``, ``std``, ``count``, ``q01``, ``q10``, ``q50``,
``q90``, ``q99`` per dimension (exact quantiles), images per channel in [0, 1] with shape (3, 1, 1)
from up to ``n ** 0.75`` (at least 100) evenly spaced frames of each episode. The global stats are
computed over the whole data (for images: over the frames sampled in every episode).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from numpy.typing import NDArray

from copilot import jsonio
from copilot.errors import DatasetError
from copilot.messages import Source
from copilot.recording.dataset import MISSING_FRAME_POLICY, frame_fill, missing_frame_mask
from copilot.recording.schema import IMAGE_GROUP, SOURCE_CODES

__all__ = [
    "CODEBASE_VERSION",
    "LeRobotExportConfig",
    "LeRobotEpisode",
    "export_lerobot",
    "read_lerobot",
    "is_lerobot_dataset",
    "IMAGE_PREFIX",
]

CODEBASE_VERSION = "v3.0"
IMAGE_PREFIX = "observation.images."
MISSING_PREFIX = "frame_missing."  # frame_missing.<cam>: the step's image repeats the last frame that came
STATE, ACTION, ENV_STATE = "observation.state", "action", "observation.environment_state"
INFO_PATH, STATS_PATH, TASKS_PATH = "meta/info.json", "meta/stats.json", "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
_CODECS = {"h264": "libx264", "av1": "libsvtav1"}  # our name -> the PyAV (FFmpeg) encoder
_SOURCE_NAMES = {SOURCE_CODES[s]: s.value for s in Source}
_HUMAN = SOURCE_CODES[Source.HUMAN]
_MB = 1024 * 1024


@dataclass(frozen=True, kw_only=True)
class LeRobotExportConfig:
    """How to write the LeRobot dataset.

    Attributes:
        video: cameras as MP4 videos (True) or as PNG images in the parquet files (False).
        codec: "h264" (libx264) or "av1" (SVT-AV1), through PyAV.
        crf: the encoder's constant rate factor (lower: closer to the recorded frames, larger) [-].
        gop: frames between key frames (small: fast random access, LeRobot's default is 2) [frames].
        trained_only: keep only the steps copilot trains on, each contiguous run as an episode.
        task: the task string of every episode (default: each recording's ``task`` attribute).
        chunks_size: files per ``chunk-NNN`` folder [files].
        data_files_size_in_mb: a data file is closed once it is this large [MiB].
        video_files_size_in_mb: a video file is closed once it is this large [MiB].
        overwrite: replace ``out`` if it exists (otherwise an existing, non-empty ``out`` is refused).
    """

    video: bool = True
    codec: str = "h264"
    crf: int = 18
    gop: int = 2
    trained_only: bool = False
    task: str | None = None
    chunks_size: int = 1000
    data_files_size_in_mb: int = 100
    video_files_size_in_mb: int = 200
    overwrite: bool = False

    def __post_init__(self) -> None:
        if self.codec not in _CODECS:
            raise DatasetError(f"lerobot export: codec must be one of {', '.join(_CODECS)}, got {self.codec!r}")
        if not (0 <= self.crf <= 63):
            raise DatasetError(f"lerobot export: crf must be in 0..63, got {self.crf}")
        for name in ("gop", "chunks_size", "data_files_size_in_mb", "video_files_size_in_mb"):
            if getattr(self, name) < 1:
                raise DatasetError(f"lerobot export: {name} must be >= 1, got {getattr(self, name)}")
        if self.task is not None and not self.task.strip():
            raise DatasetError("lerobot export: the task string must not be empty")


# ------------------------------------------------------------------------------------ helpers


def _require() -> tuple[Any, Any, Any]:
    try:
        import pandas as pd
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as err:
        raise DatasetError(f"the LeRobot format needs pyarrow and pandas ({err}): pip install 'copilot[lerobot]'") from err
    return pa, pq, pd


def _require_av() -> Any:
    try:
        import av
    except ImportError as err:
        raise DatasetError("LeRobot videos need PyAV: pip install 'copilot[lerobot]'") from err
    return av


def _attr(h: h5py.File, key: str, default: str = "") -> str:
    v = h.attrs.get(key, default)
    return v.decode() if isinstance(v, bytes) else str(v)


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """[start, stop) of each run of True in ``mask``."""
    m = np.concatenate([[False], mask.astype(bool), [False]])
    edges = np.flatnonzero(np.diff(m.astype(np.int8)))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def trained_steps(kind: str, source: NDArray[Any], intervention: NDArray[Any]) -> NDArray[np.bool_]:
    """The steps copilot trains on (``docs/dataset.md``): a demo's human steps, a clip's intervention."""
    human: NDArray[np.bool_] = np.asarray(source).astype(np.int64) == _HUMAN
    return human & np.asarray(intervention).astype(bool) if kind == "clip" else human


def feature_stats(x: NDArray[Any], *, image: bool = False) -> dict[str, NDArray[Any]]:
    """LeRobot's statistics of one feature.

    Args:
        x: (N, d) values, or (N, H, W, 3) uint8 frames when ``image``.
        image: per channel, scaled to [0, 1], each stat of shape (3, 1, 1).
    """
    if image:
        v = np.asarray(x, dtype=np.float64).reshape(-1, x.shape[-1]) / 255.0
    else:
        v = np.asarray(x, dtype=np.float64).reshape(x.shape[0], -1)
    out: dict[str, NDArray[Any]] = {
        "min": v.min(axis=0),
        "max": v.max(axis=0),
        "mean": v.mean(axis=0),
        "std": v.std(axis=0),
        "count": np.array([x.shape[0]], dtype=np.int64),
    }
    qs = np.quantile(v, QUANTILES, axis=0)
    for q, row in zip(QUANTILES, qs):
        out[f"q{int(round(q * 100)):02d}"] = row
    if image:
        out = {k: (a if k == "count" else a.reshape(-1, 1, 1)) for k, a in out.items()}
    return out


def pixel_histogram(frames: NDArray[np.uint8]) -> NDArray[np.int64]:
    """(3, 256) counts of each value per channel of (N, H, W, 3) uint8 frames."""
    flat = np.asarray(frames, dtype=np.uint8).reshape(-1, 3)
    return np.stack([np.bincount(flat[:, ch], minlength=256) for ch in range(3)]).astype(np.int64)


def histogram_stats(hist: NDArray[np.int64], frames: int) -> dict[str, NDArray[Any]]:
    """:func:`feature_stats` of images from their :func:`pixel_histogram` (exactly the same
    numbers, np.quantile's linear interpolation included), with ``count`` = ``frames``."""
    v = np.arange(256, dtype=np.float64) / 255.0
    out: dict[str, list[float]] = {k: [] for k in ("min", "max", "mean", "std", *(f"q{round(q * 100):02d}" for q in QUANTILES))}
    for h in hist:
        total = int(h.sum())
        cum = np.cumsum(h)
        nz = np.flatnonzero(h)
        mean = float((h * v).sum() / total)
        out["min"].append(float(v[nz[0]]))
        out["max"].append(float(v[nz[-1]]))
        out["mean"].append(mean)
        out["std"].append(float(np.sqrt((h * (v - mean) ** 2).sum() / total)))
        for q in QUANTILES:
            pos = q * (total - 1)  # np.quantile's "linear": between the order statistics floor(pos), ceil(pos)
            lo, hi = int(np.floor(pos)), int(np.ceil(pos))
            a, b = v[np.searchsorted(cum, lo, side="right")], v[np.searchsorted(cum, hi, side="right")]
            out[f"q{round(q * 100):02d}"].append(float(a + (b - a) * (pos - lo)))
    res = {k: np.asarray(x).reshape(-1, 1, 1) for k, x in out.items()}
    res["count"] = np.array([frames], dtype=np.int64)
    return res


def _sample_frames(n: int) -> NDArray[np.int64]:
    """LeRobot's choice of frames for image statistics: n ** 0.75 of them, 100 at least, evenly spread."""
    k = n if n < 100 else max(100, min(int(n**0.75), 10_000))
    return np.round(np.linspace(0, n - 1, k)).astype(np.int64)


def _downsample(frames: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """LeRobot's stride down to about 150 px for image statistics (frames under 300 px are kept)."""
    h, w = frames.shape[1:3]
    if max(h, w) < 300:
        return frames
    s = int(w / 150) if w > h else int(h / 150)
    return frames[:, ::s, ::s]


def _jsonable(stats: dict[str, dict[str, NDArray[Any]]]) -> dict[str, dict[str, Any]]:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


# ------------------------------------------------------------------------------------- export


@dataclass(frozen=True)
class _Segment:
    """One exported episode: steps [start, stop) of one recorded file."""

    file: Path
    start: int
    stop: int
    kind: str
    task: str


@dataclass
class _Rolling:
    """The current (chunk, file) of one output stream and how large it has grown."""

    limit_bytes: int
    chunks_size: int
    chunk: int = 0
    file: int = 0
    size: int = 0
    frames: int = 0  # frames already in the current file

    def advance_if_full(self) -> bool:
        if self.size < self.limit_bytes:
            return False
        self.file += 1
        if self.file == self.chunks_size:
            self.chunk, self.file = self.chunk + 1, 0
        self.size = self.frames = 0
        return True


class _VideoFile:
    """One MP4 being written: frames get pts 0, 1, 2, ... in a time base of 1 / fps."""

    def __init__(self, path: Path, fps: int, hw: tuple[int, int], cfg: LeRobotExportConfig) -> None:
        av = _require_av()
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.container = av.open(str(path), mode="w")
        self.stream = self.container.add_stream(_CODECS[cfg.codec], rate=fps)
        self.stream.height, self.stream.width = hw
        self.stream.pix_fmt = "yuv420p"
        self.stream.codec_context.time_base = Fraction(1, fps)
        opts = {"g": str(cfg.gop), "crf": str(cfg.crf)}
        if cfg.codec == "av1":
            opts["preset"] = "12"  # SVT-AV1's fastest preset that LeRobot uses as its default
        else:
            opts["preset"] = "veryfast"
        self.stream.options = opts
        self.pts = 0
        self.bytes = 0  # encoded so far (the file's size without the container's index) [B]
        self._frame = av.VideoFrame

    def write(self, frames: NDArray[np.uint8]) -> None:
        for img in frames:
            frame = self._frame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = self.pts
            self.pts += 1
            for packet in self.stream.encode(frame):
                self.bytes += packet.size
                self.container.mux(packet)

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


def _segments(files: Sequence[Path], cfg: LeRobotExportConfig) -> list[_Segment]:
    out = []
    for f in files:
        with h5py.File(f, "r") as h:
            kind = _attr(h, "kind")
            task = cfg.task or _attr(h, "task", "default") or "default"
            n = int(h["time_ns"].shape[0])
            if cfg.trained_only:
                mask = trained_steps(kind, np.asarray(h["source"]), np.asarray(h["intervention"]))
                out += [_Segment(f, a, b, kind, task) for a, b in _runs(mask)]
            elif n:
                out.append(_Segment(f, 0, n, kind, task))
    return out


def _layout(files: Sequence[Path]) -> dict[str, Any]:
    """What every episode must share: joints, extra state size, cameras and their sizes, the rate."""
    first: dict[str, Any] | None = None
    for f in files:
        with h5py.File(f, "r") as h:
            cams = json.loads(_attr(h, "cameras", "[]") or "[]")
            this = {
                "joints": tuple(json.loads(_attr(h, "follower_joint_names", "[]") or "[]")),
                "extra": int(h["obs/extra"].shape[1]) if "obs/extra" in h else 0,
                "cameras": {c: tuple(h[f"{IMAGE_GROUP}/{c}"].shape[1:3]) for c in cams},
                "rate_hz": float(h.attrs.get("rate_hz", 0.0)),
                "robot": _attr(h, "follower_robot"),
            }
        if first is None:
            first = this
            continue
        for key in ("joints", "extra", "cameras", "rate_hz"):
            if this[key] != first[key]:
                raise DatasetError(
                    f"{f}: {key} {this[key]!r} differs from the first episode's {first[key]!r}; "
                    "one LeRobot dataset needs one layout (export these separately)"
                )
    assert first is not None
    fps = first["rate_hz"]
    if not (fps > 0 and abs(fps - round(fps)) < 1e-6):
        raise DatasetError(f"LeRobot needs an integer fps; the recording rate is {fps} Hz")
    first["fps"] = int(round(fps))
    return first


def _features(layout: dict[str, Any], cfg: LeRobotExportConfig) -> dict[str, dict[str, Any]]:
    names = [*layout["joints"], "gripper"]
    feats: dict[str, dict[str, Any]] = {
        STATE: {"dtype": "float32", "shape": [len(names)], "names": names},
        ACTION: {"dtype": "float32", "shape": [len(names)], "names": names},
    }
    if layout["extra"]:
        feats[ENV_STATE] = {
            "dtype": "float32",
            "shape": [layout["extra"]],
            "names": [f"extra_{i}" for i in range(layout["extra"])],
        }
    for cam, (h, w) in layout["cameras"].items():
        ft: dict[str, Any] = {
            "dtype": "video" if cfg.video else "image",
            "shape": [h, w, 3],
            "names": ["height", "width", "channels"],
        }
        if cfg.video:
            ft["info"] = {
                "video.height": h,
                "video.width": w,
                "video.codec": cfg.codec,
                "video.pix_fmt": "yuv420p",
                "is_depth_map": False,
                "video.fps": layout["fps"],
                "video.channels": 3,
                "video.g": cfg.gop,
                "video.crf": cfg.crf,
                "has_audio": False,
            }
        feats[IMAGE_PREFIX + cam] = ft
    for cam in layout["cameras"]:
        feats[MISSING_PREFIX + cam] = {"dtype": "bool", "shape": [1], "names": None}
    feats |= {
        "intervention": {"dtype": "bool", "shape": [1], "names": None},
        "is_pre_intervention": {"dtype": "bool", "shape": [1], "names": None},
        "source": {"dtype": "string", "shape": [1], "names": None},
        "ee_pose": {"dtype": "float32", "shape": [7], "names": ["x", "y", "z", "qw", "qx", "qy", "qz"]},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    return feats


def _episode_columns(h: h5py.File, seg: _Segment, layout: dict[str, Any]) -> dict[str, NDArray[Any]]:
    """The numeric and label columns of one segment (images apart)."""
    sl = slice(seg.start, seg.stop)
    n = seg.stop - seg.start
    cols: dict[str, NDArray[Any]] = {
        STATE: np.concatenate([h["obs/q"][sl], h["obs/gripper"][sl][:, None]], axis=1).astype(np.float32),
        ACTION: np.concatenate([h["action/q"][sl], h["action/gripper"][sl][:, None]], axis=1).astype(np.float32),
    }
    if layout["extra"]:
        cols[ENV_STATE] = np.asarray(h["obs/extra"][sl], dtype=np.float32).reshape(n, -1)
    pre = np.asarray(h["pre_intervention"][sl]).astype(bool) if "pre_intervention" in h else np.zeros(n, bool)
    cols["intervention"] = np.asarray(h["intervention"][sl]).astype(bool)
    cols["is_pre_intervention"] = pre
    cols["source"] = np.array([_SOURCE_NAMES.get(int(s), str(int(s))) for s in h["source"][sl]], dtype=object)
    cols["ee_pose"] = np.concatenate([h["obs/ee_pos"][sl], h["obs/ee_quat"][sl]], axis=1).astype(np.float32)
    return cols


def _arrow_column(pa: Any, a: NDArray[Any], ft: dict[str, Any]) -> Any:
    if ft["dtype"] == "string":
        return pa.array(list(a), type=pa.string())
    if ft["shape"] == [1]:
        return pa.array(np.asarray(a).reshape(-1).astype(ft["dtype"]))
    flat = pa.array(np.ascontiguousarray(a, dtype=ft["dtype"]).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, ft["shape"][0])


def _blocks(ds: h5py.Dataset, index: NDArray[np.int64], size: int = 64) -> Iterator[NDArray[np.uint8]]:
    """The frames ``index`` names (non-decreasing, repeats allowed: a missing frame's step names
    the last one that came), ``size`` at a time (a long episode never all in memory)."""
    for i in range(0, index.size, size):
        picks, where = np.unique(index[i : i + size], return_inverse=True)
        yield np.asarray(ds[picks])[where]


def _png_column(pa: Any, blocks: Iterator[NDArray[np.uint8]]) -> Any:
    import cv2

    blobs = []
    for img in (im for block in blocks for im in block):
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[:, :, ::-1]))
        if not ok:
            raise DatasetError("OpenCV could not encode a frame as PNG")
        blobs.append(buf.tobytes())
    return pa.StructArray.from_arrays(
        [pa.array(blobs, type=pa.binary()), pa.array([None] * len(blobs), type=pa.string())], names=["bytes", "path"]
    )


@contextlib.contextmanager
def _keep_scheduling() -> Iterator[None]:
    """Put the calling thread back on the scheduling policy it had: SVT-AV1 puts the thread that
    drives its encoder on SCHED_FIFO 99, and an export must not leave the caller's process on a
    real-time policy (a control loop beside it, or a busy process it forks, would starve the
    machine)."""
    try:
        policy, priority = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    except (AttributeError, OSError):
        yield
        return
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, policy, os.sched_param(priority))


def export_lerobot(path: str | Path, out: str | Path, cfg: LeRobotExportConfig = LeRobotExportConfig()) -> dict[str, Any]:
    """Export the episodes under ``path`` as a LeRobotDataset v3.0 at ``out`` (see :func:`_export_lerobot`);
    the calling thread's scheduling policy is kept whatever the video encoder does to it."""
    with _keep_scheduling():
        return _export_lerobot(path, out, cfg)


def _export_lerobot(path: str | Path, out: str | Path, cfg: LeRobotExportConfig) -> dict[str, Any]:
    """Write the episodes under ``path`` as a LeRobotDataset v3.0 at ``out`` (a directory).

    Demos come first, then clips (each in name order); the dataset is checked first
    (``copilot dataset verify``) and written to ``out.tmp`` then renamed, so a failed export leaves
    no half-written dataset.

    Returns:
        {"out", "episodes", "frames", "fps", "tasks", "cameras", "video", "missing_frames" (camera
        -> steps without a frame, each written as the last frame that came), "missing_frame_policy"}.

    Raises:
        DatasetError: a dataset with problems, episodes of different layouts, a non-integer rate,
            nothing to export, an existing ``out`` without ``overwrite``, pyarrow or PyAV missing.
    """
    out = Path(out)
    tmp = out.with_name(out.name + ".tmp")
    try:
        return _export(path, out, tmp, cfg)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # never a half-written dataset left behind
        raise


def _export(path: str | Path, out: Path, tmp: Path, cfg: LeRobotExportConfig) -> dict[str, Any]:
    from copilot.recording.dataset import _episodes_for_export

    pa, pq, pd = _require()
    if cfg.video:
        _require_av()

    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not cfg.overwrite:
        raise DatasetError(f"{out}: exists and is not empty; remove it first, or export with overwrite")
    files = _episodes_for_export(path)
    layout = _layout(files)
    segments = _segments(files, cfg)
    if not segments:
        raise DatasetError(f"{path}: no steps to export" + (" (no trained-on steps)" if cfg.trained_only else ""))
    fps = layout["fps"]
    odd = {c: hw for c, hw in layout["cameras"].items() if hw[0] % 2 or hw[1] % 2}
    if cfg.video and odd:
        raise DatasetError(
            f"cameras {odd} have an odd height or width, which yuv420p video cannot hold; export them as images (--images)"
        )
    feats = _features(layout, cfg)
    cams = list(layout["cameras"])
    tasks = list(dict.fromkeys(s.task for s in segments))
    task_index = {t: i for i, t in enumerate(tasks)}

    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "meta").mkdir(parents=True)
    data_roll = _Rolling(cfg.data_files_size_in_mb * _MB, cfg.chunks_size)
    video_roll = {c: _Rolling(cfg.video_files_size_in_mb * _MB, cfg.chunks_size) for c in cams}
    videos: dict[str, _VideoFile] = {}
    writer = None
    schema = None
    rows: list[dict[str, Any]] = []
    all_cols: dict[str, list[NDArray[Any]]] = {}
    image_hist = {c: np.zeros((3, 256), np.int64) for c in cams}  # exact global image stats in constant memory
    image_count = {c: 0 for c in cams}
    missing_counts = {c: 0 for c in cams}
    total = 0
    stack = contextlib.ExitStack()  # the open episode file
    try:
        for ep, seg in enumerate(segments):
            n = seg.stop - seg.start
            h = stack.enter_context(h5py.File(seg.file, "r"))
            cols = _episode_columns(h, seg, layout)
            images = {c: h[f"{IMAGE_GROUP}/{c}"] for c in cams}  # read a block at a time, never whole
            # A step without a frame repeats the last one that came (flagged), never a black frame.
            missing = {c: missing_frame_mask(h, c) for c in cams}
            fill = {c: frame_fill(missing[c])[seg.start : seg.stop] for c in cams}
            for c in cams:
                cols[MISSING_PREFIX + c] = missing[c][seg.start : seg.stop]
                missing_counts[c] += int(cols[MISSING_PREFIX + c].sum())
            fi = np.arange(n, dtype=np.int64)
            cols |= {
                "timestamp": (fi / fps).astype(np.float32),
                "frame_index": fi,
                "episode_index": np.full(n, ep, np.int64),
                "index": total + fi,
                "task_index": np.full(n, task_index[seg.task], np.int64),
            }
            # per-episode stats
            ep_stats = {k: feature_stats(v.reshape(n, -1)) for k, v in cols.items() if feats[k]["dtype"] != "string"}
            for c in cams:
                sample = _downsample(np.concatenate(list(_blocks(images[c], fill[c][np.unique(_sample_frames(n))]))))
                hist = pixel_histogram(sample)
                image_hist[c] += hist
                image_count[c] += sample.shape[0]
                ep_stats[IMAGE_PREFIX + c] = histogram_stats(hist, sample.shape[0])
            for k, v in cols.items():
                all_cols.setdefault(k, []).append(v)
            # data
            arrays = {k: _arrow_column(pa, cols[k], feats[k]) for k in cols}
            if not cfg.video:
                arrays |= {IMAGE_PREFIX + c: _png_column(pa, _blocks(images[c], fill[c])) for c in cams}
            order = [k for k in feats if k in arrays]
            table = pa.table({k: arrays[k] for k in order})
            if writer is not None and data_roll.advance_if_full():
                writer.close()
                writer = None
            if writer is None:
                p = tmp / DATA_PATH.format(chunk_index=data_roll.chunk, file_index=data_roll.file)
                p.parent.mkdir(parents=True, exist_ok=True)
                schema = schema or table.schema
                writer = pq.ParquetWriter(p, schema, compression="snappy")
            writer.write_table(table.cast(schema), row_group_size=max(n, 1))
            row: dict[str, Any] = {
                "episode_index": ep,
                "tasks": [seg.task],
                "length": n,
                "data/chunk_index": data_roll.chunk,
                "data/file_index": data_roll.file,
                "dataset_from_index": total,
                "dataset_to_index": total + n,
            }
            data_roll.size += table.nbytes
            data_roll.frames += n
            # videos
            if cfg.video:
                for c in cams:
                    key = IMAGE_PREFIX + c
                    roll = video_roll[c]
                    if c in videos and roll.advance_if_full():
                        videos.pop(c).close()
                    if c not in videos:
                        p = tmp / VIDEO_PATH.format(video_key=key, chunk_index=roll.chunk, file_index=roll.file)
                        videos[c] = _VideoFile(p, fps, layout["cameras"][c], cfg)
                    start = roll.frames
                    for block in _blocks(images[c], fill[c]):
                        videos[c].write(block)
                    roll.frames += n
                    roll.size = videos[c].bytes  # the encoder may hold frames back: a lower bound
                    row |= {
                        f"videos/{key}/chunk_index": roll.chunk,
                        f"videos/{key}/file_index": roll.file,
                        f"videos/{key}/from_timestamp": start / fps,
                        f"videos/{key}/to_timestamp": (start + n) / fps,
                    }
            row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
            for k, st in ep_stats.items():
                for s, v in st.items():
                    row[f"stats/{k}/{s}"] = np.asarray(v).tolist()
            row |= {"copilot/kind": seg.kind, "copilot/source_file": str(seg.file), "copilot/first_step": seg.start}
            rows.append(row)
            total += n
            stack.close()
    finally:
        stack.close()
        if writer is not None:
            writer.close()
        for video in videos.values():
            video.close()

    # global stats over all the data
    stats = {k: feature_stats(np.concatenate(v).reshape(total, -1)) for k, v in all_cols.items() if feats[k]["dtype"] != "string"}
    for c in cams:
        stats[IMAGE_PREFIX + c] = histogram_stats(image_hist[c], image_count[c])
    (tmp / STATS_PATH).write_text(jsonio.dumps(_jsonable(stats), indent=2))
    ep_path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
    ep_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), ep_path, compression="snappy")
    pd.DataFrame({"task_index": list(range(len(tasks)))}, index=pd.Index(tasks, name="task")).to_parquet(tmp / TASKS_PATH)
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": layout["robot"] or None,
        "total_episodes": len(segments),
        "total_frames": total,
        "total_tasks": len(tasks),
        "chunks_size": cfg.chunks_size,
        "data_files_size_in_mb": cfg.data_files_size_in_mb,
        "video_files_size_in_mb": cfg.video_files_size_in_mb,
        "fps": fps,
        "splits": {"train": f"0:{len(segments)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if cfg.video and cams else None,
        "features": feats,
    }
    (tmp / INFO_PATH).write_text(jsonio.dumps(info, indent=4))
    if out.exists():
        shutil.rmtree(out) if out.is_dir() else out.unlink()
    tmp.rename(out)
    return {
        "out": str(out),
        "episodes": len(segments),
        "frames": total,
        "fps": fps,
        "tasks": tasks,
        "cameras": cams,
        "video": cfg.codec if cfg.video else "png",
        "missing_frames": missing_counts,
        "missing_frame_policy": MISSING_FRAME_POLICY,
    }


# --------------------------------------------------------------------------------------- read


@dataclass(frozen=True, kw_only=True)
class LeRobotEpisode:
    """One episode read back from a LeRobot v3 dataset.

    Attributes:
        index: its ``episode_index``.
        kind: "demo" or "clip" (``copilot/kind``; "demo" for a dataset copilot did not write).
        name: a name unique in the dataset, e.g. ``episode_000003``.
        task: its task string.
        fps: frames per second [Hz].
        state: (N, S) float32 ``observation.state`` [rad, gripper 0..1].
        action: (N, A) float32 ``action``.
        env_state: (N, k) float32 ``observation.environment_state`` (k = 0 when absent).
        intervention: (N,) bool (all True when absent: LeRobot trains on every frame).
        source: (N,) source codes (``copilot.recording.schema.SOURCE_CODES``; human when absent).
        state_names: the names of ``observation.state``'s dimensions.
        images: camera (without the ``observation.images.`` prefix) -> (N, H, W, 3) uint8.
    """

    index: int
    kind: str
    name: str
    task: str
    fps: int
    state: NDArray[np.float32]
    action: NDArray[np.float32]
    env_state: NDArray[np.float32]
    intervention: NDArray[np.bool_]
    source: NDArray[np.uint8]
    state_names: tuple[str, ...]
    images: dict[str, NDArray[np.uint8]] = field(default_factory=dict)


def is_lerobot_dataset(path: str | Path) -> bool:
    """True for a directory with a LeRobot ``meta/info.json``."""
    return (Path(path) / INFO_PATH).is_file()


def _load_info(root: Path) -> dict[str, Any]:
    try:
        info: dict[str, Any] = json.loads((root / INFO_PATH).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise DatasetError(f"{root / INFO_PATH}: cannot read: {err}") from err
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3."):
        raise DatasetError(f"{root}: LeRobot dataset version {version or '(none)'}; copilot reads v3.x")
    for key in ("fps", "features", "data_path"):
        if key not in info:
            raise DatasetError(f"{root / INFO_PATH}: {key!r} missing")
    return info


def decode_video(path: Path, timestamps: NDArray[np.float64], tolerance_s: float) -> NDArray[np.uint8]:
    """The frames of ``path`` at ``timestamps`` [s] (sorted), each within ``tolerance_s`` of a frame's pts."""
    av = _require_av()
    want = np.asarray(timestamps, dtype=np.float64)
    out: list[NDArray[np.uint8] | None] = [None] * len(want)
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        container.seek(max(0, int(want.min() / stream.time_base) - 1), backward=True, any_frame=False, stream=stream)
        j = 0
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            t = float(frame.pts * stream.time_base)
            if j < len(want) and want[j] < t - tolerance_s:
                raise DatasetError(f"{path}: no frame at {want[j]:.4f} s (next frame at {t:.4f} s)")
            if j < len(want) and abs(t - want[j]) <= tolerance_s:
                img = frame.to_ndarray(format="rgb24")
                while j < len(want) and abs(t - want[j]) <= tolerance_s:
                    out[j] = img
                    j += 1
            if j == len(want):
                break
    if j < len(want):
        raise DatasetError(f"{path}: the video ends before {want[j]:.4f} s")
    return np.stack(out)  # type: ignore[arg-type]


def _decode_png(column: Any) -> NDArray[np.uint8]:
    import cv2

    frames = []
    for cell in column.to_pylist():
        img = cv2.imdecode(np.frombuffer(cell["bytes"], np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise DatasetError("an image of the LeRobot dataset does not decode")
        frames.append(img[:, :, ::-1])
    return np.stack(frames)


def read_lerobot(root: str | Path, *, cameras: Sequence[str] = ()) -> Iterator[LeRobotEpisode]:
    """The episodes of a LeRobot v3 dataset, in ``episode_index`` order.

    Args:
        root: the dataset's directory (with ``meta/info.json``).
        cameras: cameras to decode (names without ``observation.images.``).

    Raises:
        DatasetError: not v3, a missing feature, file or camera, a frame the video lacks.
    """
    pa, pq, pd = _require()

    root = Path(root)
    info = _load_info(root)
    feats = info["features"]
    for key in (STATE, ACTION):
        if key not in feats:
            raise DatasetError(f"{root}: feature {key!r} missing; have {', '.join(feats)}")
    have = [k.removeprefix(IMAGE_PREFIX) for k in feats if k.startswith(IMAGE_PREFIX)]
    for cam in cameras:
        if cam not in have:
            raise DatasetError(f"{root}: camera {cam!r} not in the dataset; cameras: {', '.join(have) or 'none'}")
    fps = int(info["fps"])
    ep_files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not ep_files:
        raise DatasetError(f"{root}: no meta/episodes/*/*.parquet")
    episodes = pa.concat_tables([pq.read_table(f) for f in ep_files]).to_pylist()
    episodes.sort(key=lambda e: e["episode_index"])
    tasks = pd.read_parquet(root / TASKS_PATH)
    task_names = {int(i): str(t) for t, i in zip(tasks.index, tasks["task_index"])}
    names = tuple(feats[STATE].get("names") or ())
    tables: dict[Path, Any] = {}
    for ep in episodes:
        p = root / info["data_path"].format(chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"])
        if p not in tables:
            if not p.is_file():
                raise DatasetError(f"{p}: data file missing")
            tables = {p: pq.read_table(p)}  # one file at a time in memory
        t = tables[p]
        idx = np.asarray(t.column("episode_index").to_numpy())
        rows = t.filter(pa.array(idx == ep["episode_index"]))
        n = rows.num_rows
        if n != ep["length"]:
            raise DatasetError(f"{p}: episode {ep['episode_index']} has {n} rows, its metadata says {ep['length']}")

        def vec(key: str, dim: int | None = None, rows: Any = rows, n: int = n) -> NDArray[np.float32]:  # rows: a pyarrow Table
            if key not in rows.column_names:
                return np.zeros((n, dim or 0), np.float32)
            return np.asarray(
                rows.column(key).combine_chunks().flatten().to_numpy(zero_copy_only=False), dtype=np.float32
            ).reshape(n, -1)

        state, action = vec(STATE), vec(ACTION)
        env = vec(ENV_STATE, 0)
        if "intervention" in rows.column_names:
            intervention = np.asarray(rows.column("intervention").to_numpy(zero_copy_only=False), dtype=bool)
        else:
            intervention = np.ones(n, bool)
        if "source" in rows.column_names:
            codes = {s.value: SOURCE_CODES[s] for s in Source}
            source = np.array([codes.get(str(s), _HUMAN) for s in rows.column("source").to_pylist()], np.uint8)
        else:
            source = np.full(n, _HUMAN, np.uint8)
        images = {}
        # frame_index / fps rather than the float32 timestamp column: exact however long the episode
        ts = np.asarray(rows.column("frame_index").to_numpy(), dtype=np.float64) / fps
        for cam in cameras:
            key = IMAGE_PREFIX + cam
            if feats[key]["dtype"] == "video":
                vp = root / info["video_path"].format(
                    video_key=key, chunk_index=ep[f"videos/{key}/chunk_index"], file_index=ep[f"videos/{key}/file_index"]
                )
                if not vp.is_file():
                    raise DatasetError(f"{vp}: video file missing")
                images[cam] = decode_video(vp, ep[f"videos/{key}/from_timestamp"] + ts, 0.5 / fps)
            else:
                images[cam] = _decode_png(rows.column(key))
        yield LeRobotEpisode(
            index=int(ep["episode_index"]),
            kind=str(ep.get("copilot/kind") or "demo"),
            name=f"episode_{int(ep['episode_index']):06d}",
            task=task_names.get(int(rows.column("task_index")[0].as_py()), "") if n else "",
            fps=fps,
            state=state,
            action=action,
            env_state=env,
            intervention=intervention,
            source=source,
            state_names=names,
            images=images,
        )
