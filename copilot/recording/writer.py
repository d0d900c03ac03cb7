"""The HDF5 writer: one file per demo or clip, written on a thread behind a bounded queue.

The recorder (on the event loop) only hands :class:`Step` values to :class:`WriterThread`, which
never blocks: a full queue drops the step and counts it. Everything slow happens on the writer's
thread: forward kinematics for the poses, deflating the images, HDF5 calls, ``fsync``.

Why the writes look the way they do: h5py holds the GIL in every call, and a thread that holds it
delays the 1 kHz control loop by as long as it does. So images are deflated with ISA-L (the zlib
format, ~10x faster than zlib, GIL released) and stored with ``write_direct_chunk`` into a
deflate-filtered dataset, which any HDF5 reader decompresses as usual; per-step values are buffered
and each step flushes only one dataset, so no single burst of HDF5 calls grows with the file.

Write errors: HDF5 does not survive its own I/O errors (after a failed write, closing the file can
crash the process). So HDF5 writes through :class:`_GuardedFile`, which never fails towards HDF5: the
first failed write (a full disk, a quota, EIO) is kept, later writes are discarded, and the episode
raises :class:`~copilot.errors.RecordingError` after the HDF5 call; the file is then closed into the
void and deleted. The controller's process is never at risk.

Crash safety: a file is written as ``NAME.hdf5.tmp`` with ``complete = False``; closing flushes,
sets ``complete = True``, ``fsync``s, and renames it to ``NAME.hdf5``. A killed process leaves at
most the ``.tmp`` of the files that were open, and never a ``.hdf5`` that is not whole.
"""

from __future__ import annotations

import io
import json
import math
import os
import threading
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from numpy.typing import NDArray

from copilot.errors import RecordingError
from copilot.geometry import quat_from_matrix
from copilot.kinematics import RobotModel
from copilot.messages import CameraFrame, FollowerCommand, FollowerState, LeaderState, MapState, Mode, Source
from copilot.recording.schema import (
    FRAME_SEQ_GROUP,
    IMAGE_GROUP,
    KIND_DIRS,
    KINDS,
    MODE_CODES,
    SCHEMA_VERSION,
    SOURCE_CODES,
    STAMP_GROUP,
    STAMP_TOPICS,
    STEP_DATASETS,
    TMP_SUFFIX,
    episode_name,
    episode_number,
)

try:  # the same zlib stream, ~10x faster and off the GIL
    from isal import isal_zlib as _deflate_lib
except ImportError:  # pragma: no cover - isal is a dependency; zlib is the slow fallback
    import zlib as _deflate_lib

__all__ = [
    "CameraSpec",
    "EpisodeMeta",
    "Step",
    "Kinematics",
    "EpisodeFile",
    "WriterThread",
    "WriterEvent",
    "IMAGE_DEFLATE_LEVEL",
]

FloatArray = NDArray[np.float64]

IMAGE_DEFLATE_LEVEL = 1  # the fastest level: 2 cameras at 30 Hz must cost little CPU
WRITER_NICE = 10  # the writer thread's nice value: the control loop gets a busy CPU first
_ROW_CHUNK = 256  # rows per chunk of the per-step datasets (about 8 s at 30 Hz)
_BREATHE_S = 50e-6  # GIL-free pause between HDF5 calls of an open or close [s]
_NEVER = threading.Event()


def _breathe() -> None:
    """Let a thread that waits for the GIL (the control loop) have it.

    h5py holds the GIL in every call, and a thread that wants the GIL waits until the holder
    blocks or for the 5 ms switch interval. Opening or closing a file is dozens of HDF5 calls in a
    row (several ms); a short GIL-free wait between them keeps each stretch to one call.
    """
    _NEVER.wait(_BREATHE_S)


_IMAGE_GROW = 256  # image datasets are grown this many frames at a time (shrunk at close)


@dataclass(frozen=True, kw_only=True, slots=True)
class CameraSpec:
    """A recorded camera: ``images/<name>`` is (N, height, width, 3) uint8.

    Attributes:
        name: the camera's name.
        width: image width [px].
        height: image height [px].
    """

    name: str
    width: int
    height: int


@dataclass(frozen=True, kw_only=True)
class EpisodeMeta:
    """What a file's attributes say about it (``docs/dataset.md``, file attributes).

    Attributes:
        kind: "demo" or "clip".
        task: the task's name (a directory under the recording root).
        leader_robot, follower_robot: robot names from the URDFs.
        leader_urdf_sha256, follower_urdf_sha256: hashes of the URDF files.
        follower_joint_names: joint order of every follower array.
        leader_dof: number of leader joints (m).
        alpha: alpha when the file was opened [-].
        session_id: one id per controller run.
        start_time: when the file was opened, ISO 8601 UTC.
        software_version: copilot's version.
        rate_hz: recording rate [Hz].
        pre_steps: steps before the takeover kept at the start of a clip.
        cameras: the recorded cameras, in order.
        sim: recorded in simulation.
    """

    kind: str
    task: str
    leader_robot: str
    follower_robot: str
    leader_urdf_sha256: str
    follower_urdf_sha256: str
    follower_joint_names: tuple[str, ...]
    leader_dof: int
    alpha: float
    session_id: str
    start_time: str
    software_version: str
    rate_hz: float
    pre_steps: int
    cameras: tuple[CameraSpec, ...] = ()
    sim: bool = False

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise RecordingError(f"kind must be one of {', '.join(KINDS)}; got {self.kind!r}")

    def attrs(self) -> dict[str, Any]:
        """The file attributes, as written at open."""
        return {
            "schema_version": SCHEMA_VERSION,
            "kind": self.kind,
            "task": self.task,
            "leader_robot": self.leader_robot,
            "follower_robot": self.follower_robot,
            "leader_urdf_sha256": self.leader_urdf_sha256,
            "follower_urdf_sha256": self.follower_urdf_sha256,
            "follower_joint_names": json.dumps(list(self.follower_joint_names)),
            "alpha": float(self.alpha),
            "session_id": self.session_id,
            "start_time": self.start_time,
            "software_version": self.software_version,
            "rate_hz": float(self.rate_hz),
            "pre_steps": int(self.pre_steps if self.kind == "clip" else 0),
            "cameras": json.dumps([c.name for c in self.cameras]),
            "sim": bool(self.sim),
            "complete": False,
            "steps": 0,
            "dropped_steps": 0,
            "end_reason": "",
        }


@dataclass(frozen=True, kw_only=True, slots=True)
class Step:
    """One recording step: the latest bus values at ``t_ns``, by reference (messages are immutable).

    Attributes:
        t_ns: the step's sample time [ns].
        mode: the controller's mode.
        command: the forwarded follower command (the action), or None before the first.
        follower: the latest follower state.
        leader: the latest leader state.
        map: the latest map parameters.
        policy: the policy's latest proposal when fresh, else None.
        frames: the latest frame of each recorded camera (in the cameras' order), None if none.
    """

    t_ns: int
    mode: Mode
    command: FollowerCommand | None
    follower: FollowerState | None
    leader: LeaderState | None
    map: MapState | None
    policy: FollowerCommand | None
    frames: tuple[CameraFrame | None, ...] = ()


class Kinematics:
    """The poses a step records: follower end effector and leader handle (writer thread only).

    Args:
        follower: the follower's model (copied: Pinocchio buffers are per thread).
        leader: the leader's model (copied).
    """

    def __init__(self, follower: RobotModel, leader: RobotModel) -> None:
        self.follower = follower.copy()
        self.leader = leader.copy()
        # As the pipeline does: a leader with a full wrist measures orientation by FK, else the IMU.
        self._leader_has_wrist = leader.dof >= 6
        self.n = follower.dof
        self.m = leader.dof

    def ee(self, q: FloatArray | None) -> tuple[FloatArray, FloatArray]:
        """(position (3,) [m], quaternion (4,) w, x, y, z) of the follower's end effector; NaN if unknown."""
        if q is None or q.shape != (self.n,) or not math.isfinite(float(q.sum())):
            return _NAN3, _NAN4
        pose = self.follower.fk(q)
        return pose.position, quat_from_matrix(pose.rotation)

    def handle(self, ls: LeaderState | None) -> tuple[FloatArray, FloatArray]:
        """(position (3,) [m], quaternion (4,)) of the leader's handle; NaN if unknown."""
        if ls is None or ls.q.shape != (self.m,) or not math.isfinite(float(ls.q.sum())):
            return _NAN3, _NAN4
        pose = self.leader.fk(ls.q)
        rot = pose.rotation if ls.orientation is None or self._leader_has_wrist else ls.orientation
        if not math.isfinite(float(np.sum(rot))):
            return pose.position, _NAN4
        return pose.position, quat_from_matrix(rot)


_NAN3 = np.full(3, np.nan)
_NAN4 = np.full(4, np.nan)


def _nan(n: int) -> FloatArray:
    return np.full(n, np.nan)


class _GuardedFile(io.RawIOBase):
    """The file HDF5 writes through: an I/O error is kept for the writer, never shown to HDF5.

    Args:
        path: the file to create (truncated).

    Raises:
        OSError: the file cannot be created (the only error that reaches the caller directly).
    """

    def __init__(self, path: Path) -> None:
        super().__init__()
        self._f = open(path, "w+b", buffering=0)
        self.error: OSError | None = None

    def readable(self) -> bool:
        return True

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = 0) -> int:
        return self._f.seek(offset, whence)

    def tell(self) -> int:
        return self._f.tell()

    def readinto(self, buffer: Any) -> int:
        return self._f.readinto(buffer)

    def write(self, buffer: Any) -> int:
        view = memoryview(buffer).cast("B")
        n = view.nbytes
        if self.error is None:
            try:
                done = 0
                while done < n:  # a raw write may be partial
                    done += self._f.write(view[done:])
                return n
            except OSError as err:
                self.error = err
        self._f.seek(n, 1)  # after an error: as if written, so HDF5 stays consistent with itself
        return n

    def truncate(self, size: int | None = None) -> int:
        if self.error is None:
            try:
                return self._f.truncate(size)
            except OSError as err:
                self.error = err
        return self.tell() if size is None else size

    def flush(self) -> None:
        pass  # unbuffered: every write is already in the kernel

    def fileno(self) -> int:
        return self._f.fileno()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()
        super().close()


class EpisodeFile:
    """One demo or clip being written (used on the writer thread only).

    Args:
        path: the final path (``.../demos/demo_000001.hdf5``); the file is written at
            ``path + ".tmp"`` until :meth:`close`.
        meta: the file attributes.
        kin: the pose computations.

    Raises:
        RecordingError: (from :meth:`open`, :meth:`append`, :meth:`close`) the file cannot be
            written; the message names it and the reason.
    """

    def __init__(self, path: Path, meta: EpisodeMeta, kin: Kinematics) -> None:
        self.path = path
        self.tmp = path.with_name(path.name + TMP_SUFFIX)
        self.meta = meta
        self.kin = kin
        self.steps = 0
        self.pre_steps = 0
        self.intervention_steps = 0
        self.missing_frames = [0] * len(meta.cameras)
        self._h5: h5py.File | None = None
        self._raw: _GuardedFile | None = None
        self._names: list[str] = []
        self._sets: list[h5py.Dataset] = []
        self._pending: list[list[Any]] = []
        self._written = 0  # rows already in the file, for every per-step dataset but the one flushing
        self._flushed: list[int] = []
        self._flush_next = 0
        self._images: list[h5py.Dataset] = []
        self._image_capacity = 0
        self._blank: list[tuple[int, bytes]] = []
        self._packers: list[_ChunkPacker] = []

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> None:
        """Create the ``.tmp`` file with its attributes and empty datasets."""
        try:
            self.tmp.parent.mkdir(parents=True, exist_ok=True)
            self._raw = _GuardedFile(self.tmp)
            self._h5 = h5py.File(self._raw, "w")
            for key, value in self.meta.attrs().items():
                self._h5.attrs[key] = value
            _breathe()
            self._create_datasets(self._h5)
            self._check_io()
        except (OSError, ValueError, RuntimeError) as err:
            self.abort()
            raise RecordingError(f"{self.tmp}: cannot create the recording: {_reason(err)}") from err

    def append(self, step: Step, *, pre: bool = False) -> None:
        """Add one step; ``pre`` marks a pre-intervention step of a clip."""
        try:
            self._append(step, pre)
            self._check_io()
        except (OSError, ValueError, RuntimeError) as err:
            raise RecordingError(f"{self.tmp}: write failed at step {self.steps}: {_reason(err)}") from err

    def close(self, *, reason: str = "", dropped: int = 0) -> Path:
        """Flush, mark complete, ``fsync`` and rename to the final name; returns the final path."""
        h = self._h5
        if h is None:
            raise RecordingError(f"{self.tmp}: close() of a file that is not open")
        try:
            for i in range(len(self._sets)):
                self._flush(i)
                self._sets[i].resize(self.steps, axis=0)
                _breathe()
            for ds, missing in zip(self._images, self.missing_frames):
                ds.resize(self.steps, axis=0)
                ds.attrs["missing_frames"] = missing
                _breathe()
            h.attrs.update({"steps": self.steps, "dropped_steps": int(dropped), "end_reason": reason, "complete": True})
            _breathe()
            h.close()
            self._h5 = None
            self._check_io()
            raw = self._raw
            assert raw is not None
            os.fsync(raw.fileno())
            raw.close()
            self._raw = None
            os.replace(self.tmp, self.path)
            _fsync_dir(self.path.parent)
        except (OSError, ValueError, RuntimeError) as err:
            self.abort()
            raise RecordingError(f"{self.tmp}: closing failed: {_reason(err)}") from err
        return self.path

    def abort(self) -> None:
        """Close without completing and delete the ``.tmp`` (after an error, or an empty clip)."""
        h, self._h5 = self._h5, None
        raw, self._raw = self._raw, None
        for obj in (h, raw):
            if obj is not None:
                try:
                    obj.close()
                except Exception:  # noqa: BLE001 - the file is being thrown away; its errors do not matter
                    pass
        try:
            self.tmp.unlink()
        except OSError:
            pass  # never created, or the directory is gone: nothing is left that looks valid

    # ------------------------------------------------------------------ internals
    def _check_io(self) -> None:
        """Raise the I/O error the guarded file kept from HDF5, if any."""
        raw = self._raw
        if raw is not None and raw.error is not None:
            raise raw.error

    def _create_datasets(self, h: h5py.File) -> None:
        n, m = self.kin.n, self.kin.m
        dims = {"n": n, "m": m}
        for spec in STEP_DATASETS:
            trailing = tuple(dims[d] if isinstance(d, str) else d for d in spec.trailing)
            self._add(h, spec.name, spec.dtype, trailing)
        for topic in STAMP_TOPICS:
            self._add(h, f"{STAMP_GROUP}/{topic}", "int64", ())
        for cam in self.meta.cameras:
            self._add(h, f"{STAMP_GROUP}/{cam.name}", "int64", ())
            self._add(h, f"{FRAME_SEQ_GROUP}/{cam.name}", "int64", ())
            shape = (cam.height, cam.width, 3)
            ds = h.create_dataset(
                f"{IMAGE_GROUP}/{cam.name}",
                shape=(0, *shape),
                maxshape=(None, *shape),
                dtype="uint8",
                chunks=(1, *shape),
                compression="gzip",
                compression_opts=IMAGE_DEFLATE_LEVEL,
            )
            ds.attrs["layout"] = "HWC RGB"
            self._images.append(ds)
            _breathe()
            self._packers.append(_ChunkPacker())
            self._blank.append(self._packers[-1].pack(np.zeros(shape, dtype=np.uint8)))
        self._flushed = [0] * len(self._sets)

    def _add(self, h: h5py.File, name: str, dtype: str, trailing: tuple[int, ...]) -> None:
        ds = h.create_dataset(
            name,
            shape=(0, *trailing),
            maxshape=(None, *trailing),
            dtype=dtype,
            chunks=(_ROW_CHUNK, *trailing),
            fletcher32=True,
        )
        self._names.append(name)
        self._sets.append(ds)
        self._pending.append([])
        _breathe()

    def _append(self, step: Step, pre: bool) -> None:
        if self._h5 is None:
            raise RecordingError(f"{self.tmp}: append() to a file that is not open")
        for pending, value in zip(self._pending, self._row(step, pre)):
            pending.append(value)
        self._write_images(step)
        self.steps += 1
        self.pre_steps += pre
        # One dataset per step: the file's cost per step stays small and constant.
        self._flush(self._flush_next)
        self._flush_next = (self._flush_next + 1) % len(self._sets)

    def _row(self, step: Step, pre: bool) -> list[Any]:
        """The per-step values in the order of the datasets created by ``_create_datasets``."""
        n, m = self.kin.n, self.kin.m
        cmd, fs, ls, mp, pol = step.command, step.follower, step.leader, step.map, step.policy
        source = cmd.source if cmd is not None else Source.HOLD
        human = source is Source.HUMAN and not pre
        self.intervention_steps += human
        ee_pos, ee_quat = self.kin.ee(fs.q if fs is not None else None)
        h_pos, h_quat = self.kin.handle(ls)
        row: list[Any] = [
            step.t_ns,
            MODE_CODES[step.mode],
            SOURCE_CODES[source],
            human,
            pre,
            _fit(cmd.q, n) if cmd else _nan(n),
            cmd.gripper if cmd else math.nan,
            _fit(fs.q, n) if fs else _nan(n),
            _fit(fs.dq, n) if fs else _nan(n),
            fs.gripper if fs else math.nan,
            ee_pos,
            ee_quat,
            _fit(ls.q, m) if ls else _nan(m),
            h_pos,
            h_quat,
            mp.alpha if mp else math.nan,
            mp.c_t if mp else _NAN3,
            _fit(pol.q, n) if pol else _nan(n),
            pol.gripper if pol else math.nan,
            ls.t_ns if ls else 0,
            fs.t_ns if fs else 0,
            cmd.t_ns if cmd else 0,
            pol.t_ns if pol else 0,
        ]
        for frame in step.frames:
            row += [frame.t_ns, frame.seq] if frame is not None else [0, -1]
        return row

    def _write_images(self, step: Step) -> None:
        k = self.steps
        if self._images and k >= self._image_capacity:
            self._image_capacity = k + _IMAGE_GROW
            for ds in self._images:
                ds.resize(self._image_capacity, axis=0)
        for i, (ds, cam) in enumerate(zip(self._images, self.meta.cameras)):
            frame = step.frames[i] if i < len(step.frames) else None
            if frame is None or frame.image.shape != (cam.height, cam.width, 3) or frame.image.dtype != np.uint8:
                self.missing_frames[i] += 1
                mask, data = self._blank[i]
            else:
                mask, data = self._packers[i].pack(frame.image)
            ds.id.write_direct_chunk((k, 0, 0, 0), data, mask)

    def _flush(self, i: int) -> None:
        pending = self._pending[i]
        if not pending:
            return
        ds, start = self._sets[i], self._flushed[i]
        rows = np.asarray(pending, dtype=ds.dtype)
        ds.resize(start + len(rows), axis=0)
        ds[start:] = rows
        self._flushed[i] = start + len(rows)
        pending.clear()


def _fit(a: FloatArray, n: int) -> FloatArray:
    """``a`` if it has ``n`` values, else NaN (a device that reported the wrong size)."""
    return a if a.shape == (n,) else _nan(n)


class _ChunkPacker:
    """Deflates one camera's frames into chunks; a frame that does not shrink is stored raw.

    A stream that has not shrunk for ``GIVE_UP`` frames in a row (sensor noise defeats deflate) is
    stored raw for the next ``PAUSE`` frames without trying, then tried again: deflating costs
    about 0.4 ms of CPU per 320x240 frame for nothing on such a stream.
    """

    GIVE_UP = 3
    PAUSE = 30
    WORTH = 0.97  # a deflated chunk is kept when it is below this share of the raw size

    def __init__(self) -> None:
        self._misses = 0
        self._skip = 0
        self.raw_chunks = 0

    def pack(self, image: NDArray[np.uint8]) -> tuple[int, bytes]:
        """(filter mask, chunk bytes); mask bit 0 set means the deflate filter was not applied.

        Always bytes: h5py drops the filter mask of a read-only buffer (a camera frame).
        """
        raw = np.ascontiguousarray(image)
        if self._skip > 0:
            self._skip -= 1
            self.raw_chunks += 1
            return 1, raw.tobytes()
        packed = _deflate_lib.compress(raw, IMAGE_DEFLATE_LEVEL)
        if len(packed) < self.WORTH * raw.nbytes:
            self._misses = 0
            return 0, packed
        self._misses += 1
        if self._misses >= self.GIVE_UP:
            self._misses, self._skip = 0, self.PAUSE
        if len(packed) < raw.nbytes:
            return 0, packed
        self.raw_chunks += 1
        return 1, raw.tobytes()


def _lower_priority(nice: int) -> None:
    """Give the calling thread a lower CPU priority (Linux: a thread has its own nice value).

    On a busy machine the control loop then gets the CPU first; the writer has its queue's worth
    of time to catch up, and most of its CPU time (deflating) is spent without the GIL.
    """
    if nice <= 0 or not hasattr(os, "setpriority") or not hasattr(threading, "get_native_id"):
        return
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except OSError:
        pass  # not permitted here: the writer runs at the process's priority


def _reason(err: BaseException) -> str:
    if isinstance(err, OSError) and err.errno is not None:
        return f"{os.strerror(err.errno)} ({type(err).__name__}: {err})"
    return f"{type(err).__name__}: {err}"


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return  # some file systems do not open directories; the rename itself has happened
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# ---------------------------------------------------------------------------------------- thread


@dataclass(frozen=True, slots=True)
class WriterEvent:
    """What the writer thread reports back to the recorder.

    Attributes:
        episode: the episode's id (given by the recorder at open).
        kind: "demo" or "clip".
        what: "closed" (``path`` is final), "discarded" (nothing worth keeping), or "failed".
        path: the final path ("closed"), else the path it would have had (or None if unknown).
        steps: steps written.
        error: the reason of a failure.
    """

    episode: int
    kind: str
    what: str
    path: Path | None = None
    steps: int = 0
    error: str = ""


@dataclass(frozen=True, slots=True)
class _Open:
    episode: int
    root: Path
    meta: EpisodeMeta
    pre: tuple[Step, ...]


@dataclass(frozen=True, slots=True)
class _Append:
    step: Step
    episodes: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class _Close:
    episode: int
    reason: str
    dropped: int
    keep_empty: bool


_STOP = object()


class _Inbox:
    """A FIFO whose steps are bounded (control items never are): ``put`` never blocks."""

    def __init__(self, max_steps: int) -> None:
        self._items: deque[Any] = deque()
        self._cond = threading.Condition()
        self.max_steps = max_steps
        self.steps = 0
        self.peak = 0

    def put(self, item: Any, *, bounded: bool) -> bool:
        with self._cond:
            if bounded:
                if self.steps >= self.max_steps:
                    return False
                self.steps += 1
                self.peak = max(self.peak, self.steps)
            self._items.append(item)
            self._cond.notify()
        return True

    def get(self) -> Any:
        with self._cond:
            while not self._items:
                self._cond.wait()
            item = self._items.popleft()
            if isinstance(item, _Append):
                self.steps -= 1
            return item


class WriterThread:
    """Owns the open files and writes them on its own thread.

    Args:
        kin: the pose computations (used on the writer thread only).
        queue_size: steps the writer may fall behind before ``append`` drops steps.
        nice: the thread's nice value (Linux; 0 keeps the process's priority).

    Every method but :meth:`join` returns at once and may be called from the event loop.
    """

    def __init__(self, kin: Kinematics, *, queue_size: int = 256, nice: int = WRITER_NICE) -> None:
        self.kin = kin
        self.nice = nice
        self._inbox = _Inbox(queue_size)
        self._events: deque[WriterEvent] = deque()
        self._files: dict[int, EpisodeFile] = {}
        self._numbers: dict[Path, int] = {}
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self.dropped = 0
        self.written = 0

    @property
    def depth(self) -> int:
        """Steps waiting to be written."""
        return self._inbox.steps

    @property
    def peak_depth(self) -> int:
        """The largest number of steps that ever waited."""
        return self._inbox.peak

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def start(self) -> None:
        self._thread.start()

    def open(self, episode: int, root: Path, meta: EpisodeMeta, pre: Sequence[Step] = ()) -> None:
        """Open a file for ``episode`` under ``root/<demos|clips>``, starting with the ``pre`` steps."""
        self._inbox.put(_Open(episode, root, meta, tuple(pre)), bounded=False)

    def append(self, step: Step, episodes: tuple[int, ...]) -> bool:
        """Queue ``step`` for the open ``episodes``; False when the queue was full (the step is dropped)."""
        if self._inbox.put(_Append(step, episodes), bounded=True):
            return True
        self.dropped += 1
        return False

    def close(self, episode: int, *, reason: str, dropped: int = 0, keep_empty: bool = False) -> None:
        """Close ``episode``; a file without a step of its own (only pre steps) is discarded."""
        self._inbox.put(_Close(episode, reason, dropped, keep_empty), bounded=False)

    def stop(self) -> None:
        """Finish everything queued, then end the thread (open files are closed as "shutdown")."""
        self._inbox.put(_STOP, bounded=False)

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the thread to end (blocking: call it from a worker thread); True if it did."""
        if self._thread.is_alive():
            self._thread.join(timeout)
        return not self._thread.is_alive()

    def events(self) -> list[WriterEvent]:
        """Events since the last call (deque pops are atomic across threads)."""
        out = []
        while self._events:
            out.append(self._events.popleft())
        return out

    # ------------------------------------------------------------------ writer thread
    def _run(self) -> None:
        _lower_priority(self.nice)
        while True:
            item = self._inbox.get()
            if item is _STOP:
                break
            try:
                self._handle(item)
            except Exception as err:  # noqa: BLE001 - a dying writer must report, never vanish
                self._fail_all(f"writer thread error: {type(err).__name__}: {err}")
        for episode in list(self._files):
            self._close(_Close(episode, "shutdown", 0, False))

    def _handle(self, item: Any) -> None:
        if isinstance(item, _Append):
            for episode in item.episodes:
                f = self._files.get(episode)
                if f is not None:
                    self._guard(episode, lambda f=f: f.append(item.step))
            self.written += 1
        elif isinstance(item, _Open):
            self._open(item)
        elif isinstance(item, _Close):
            self._close(item)

    def _open(self, item: _Open) -> None:
        kind = item.meta.kind
        try:
            folder = item.root / KIND_DIRS[kind]
            path = folder / episode_name(kind, self._next_number(folder))
            f = EpisodeFile(path, item.meta, self.kin)
            f.open()
            for step in item.pre:
                f.append(step, pre=True)
        except RecordingError as err:
            self._events.append(WriterEvent(item.episode, kind, "failed", error=str(err)))
            return
        self._files[item.episode] = f

    def _next_number(self, folder: Path) -> int:
        """1 + the largest number in ``folder`` (closed or ``.tmp``), scanned once per folder."""
        if folder not in self._numbers:
            try:
                names = os.listdir(folder)
            except FileNotFoundError:
                names = []
            except OSError as err:
                raise RecordingError(f"{folder}: cannot list the recording directory: {_reason(err)}") from err
            numbers = [episode_number(name) for name in names]
            self._numbers[folder] = max([k for k in numbers if k is not None], default=0)
        self._numbers[folder] += 1
        return self._numbers[folder]

    def _close(self, item: _Close) -> None:
        f = self._files.pop(item.episode, None)
        if f is None:
            return  # it failed earlier, and that was reported
        kind = f.meta.kind
        if not item.keep_empty and f.steps == f.pre_steps:
            f.abort()
            self._events.append(WriterEvent(item.episode, kind, "discarded", f.path, f.steps))
            return
        try:
            path = f.close(reason=item.reason, dropped=item.dropped)
        except RecordingError as err:
            self._events.append(WriterEvent(item.episode, kind, "failed", f.path, f.steps, str(err)))
            return
        self._events.append(WriterEvent(item.episode, kind, "closed", path, f.steps))

    def _guard(self, episode: int, action: Any) -> None:
        try:
            action()
        except RecordingError as err:
            f = self._files.pop(episode)
            f.abort()
            self._events.append(WriterEvent(episode, f.meta.kind, "failed", f.path, f.steps, str(err)))

    def _fail_all(self, error: str) -> None:
        for episode, f in list(self._files.items()):
            f.abort()
            self._events.append(WriterEvent(episode, f.meta.kind, "failed", f.path, f.steps, error))
        self._files.clear()
