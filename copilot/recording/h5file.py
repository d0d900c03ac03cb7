"""One episode's HDF5 file, written crash-safe and without putting the controller's process at risk.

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

import errno
import io
import math
import os
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from copilot.errors import RecordingError
from copilot.messages import Source
from copilot.recording.episode import NAN3, EpisodeMeta, FloatArray, Kinematics, Step, nan_vector
from copilot.recording.packer import IMAGE_DEFLATE_LEVEL, ChunkPacker
from copilot.recording.schema import (
    FRAME_SEQ_GROUP,
    IMAGE_GROUP,
    MODE_CODES,
    SOURCE_CODES,
    STAMP_GROUP,
    STAMP_TOPICS,
    STEP_DATASETS,
    TMP_SUFFIX,
)
from copilot.recording.space import FULL_ERRNOS

__all__ = ["EpisodeFile", "DiskFull", "error_reason"]


class DiskFull(RecordingError):
    """The disk is full: the episode holds every step so far and must be closed now (truncated)."""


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


class _GuardedFile(io.RawIOBase):
    """The file HDF5 writes through: an I/O error is kept for the writer, never shown to HDF5.

    Args:
        path: the file to create (truncated).

    Raises:
        OSError: the file cannot be created (the only error that reaches the caller directly).
    """

    def __init__(self, path: Path, on_full: Callable[[], bool] | None = None) -> None:
        super().__init__()
        self._f = open(path, "w+b", buffering=0)
        self.error: OSError | None = None
        # A full disk: ``on_full`` frees the reserve (True if it freed some) and the write is
        # retried once; ``full`` then tells the episode to close after this step.
        self.on_full = on_full
        self.full = False

    def _room(self, err: OSError) -> bool:
        """After ``err``: whether freeing the reserve made room to retry."""
        if err.errno not in FULL_ERRNOS or self.on_full is None or self.full:
            return False
        self.full = True
        return self.on_full()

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
            done = 0
            try:
                while done < n:  # a raw write may be partial
                    done += self._f.write(view[done:])
                return n
            except OSError as err:
                if self._room(err):
                    try:
                        while done < n:
                            done += self._f.write(view[done:])
                        return n
                    except OSError as again:
                        err = again
                self.error = err
                self._f.seek(n - done, 1)
                return n
        self._f.seek(n, 1)  # after an error: as if written, so HDF5 stays consistent with itself
        return n

    def truncate(self, size: int | None = None) -> int:
        if self.error is None:
            try:
                return self._f.truncate(size)
            except OSError as err:
                if self._room(err):
                    try:
                        return self._f.truncate(size)
                    except OSError as again:
                        err = again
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

    def __init__(self, path: Path, meta: EpisodeMeta, kin: Kinematics, on_full: Callable[[], bool] | None = None) -> None:
        self.path = path
        self.on_full = on_full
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
        self._packers: list[ChunkPacker] = []

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> None:
        """Create the ``.tmp`` file with its attributes and empty datasets."""
        try:
            self.tmp.parent.mkdir(parents=True, exist_ok=True)
            self._raw = _GuardedFile(self.tmp, self.on_full)
            self._h5 = h5py.File(self._raw, "w")
            for key, value in self.meta.attrs().items():
                self._h5.attrs[key] = value
            _breathe()
            self._create_datasets(self._h5)
            self._check_io()
        except (OSError, ValueError, RuntimeError) as err:
            self.abort()
            raise RecordingError(f"{self.tmp}: cannot create the recording: {error_reason(err)}") from err

    @property
    def disk_full(self) -> bool:
        """A write met a full disk and was retried in the reserve's room: close the file now."""
        return self._raw is not None and self._raw.full and self._raw.error is None

    def append(self, step: Step, *, pre: bool = False) -> None:
        """Add one step; ``pre`` marks a pre-intervention step of a clip.

        Raises:
            DiskFull: the step is written but the disk is full: close the file (it holds every
                step so far) with ``truncated=True``.
            RecordingError: the step could not be written (the file is lost).
        """
        try:
            self._append(step, pre)
            self._check_io()
        except (OSError, ValueError, RuntimeError) as err:
            raise RecordingError(f"{self.tmp}: write failed at step {self.steps}: {error_reason(err)}") from err
        if self.disk_full:
            raise DiskFull(
                f"{self.path}: disk full at step {self.steps}: {os.strerror(errno.ENOSPC)}; closed with the steps so far"
            )

    def close(self, *, reason: str = "", dropped: int = 0, truncated: bool = False) -> Path:
        """Flush, mark complete, ``fsync`` and rename to the final name; returns the final path.

        ``truncated``: the episode was cut short (a full disk) and says so (``truncated`` attribute).
        """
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
            h.attrs.update(
                {
                    "steps": self.steps,
                    "dropped_steps": int(dropped),
                    "end_reason": reason,
                    "truncated": truncated,
                    "complete": True,
                }
            )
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
            raise RecordingError(f"{self.tmp}: closing failed: {error_reason(err)}") from err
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
            self._packers.append(ChunkPacker())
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
            _fit(cmd.q, n) if cmd else nan_vector(n),
            cmd.gripper if cmd else math.nan,
            _fit(fs.q, n) if fs else nan_vector(n),
            _fit(fs.dq, n) if fs else nan_vector(n),
            fs.gripper if fs else math.nan,
            ee_pos,
            ee_quat,
            _fit(ls.q, m) if ls else nan_vector(m),
            h_pos,
            h_quat,
            mp.alpha if mp else math.nan,
            mp.c_t if mp else NAN3,
            _fit(pol.q, n) if pol else nan_vector(n),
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
    return a if a.shape == (n,) else nan_vector(n)


def error_reason(err: BaseException) -> str:
    """An I/O error as a person reads it: the errno's text first, then the exception."""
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
