"""Seqlock-protected blocks of shared memory: one writer, any number of readers, in any processes.

A block is a fixed layout of named int64, float64 and byte fields in a
:class:`multiprocessing.shared_memory.SharedMemory` segment, behind a 16-byte header::

    [0:8]   seq: uint64, even when the block is consistent, odd while the writer is in it
    [8:16]  crc: CRC-32 of the payload, written last, just before seq turns even again
    [16:]   payload: the fields, each 8-byte aligned

The writer bumps ``seq`` to odd, writes the fields, stores the payload's CRC and bumps ``seq`` back
to even. A reader copies header and payload in one ``memcpy`` and keeps the copy only if ``seq``
was even and unchanged around the copy and the CRC matches; otherwise it retries, a bounded number
of times, and then reports failure (the caller keeps its previous snapshot). Nobody ever waits on
a lock, so a writer that is descheduled, stopped or killed mid-write cannot block a reader.

Why the CRC: the even/odd test alone relies on stores and loads not being reordered across the
``seq`` accesses. x86-64 (TSO) guarantees that, but Python has no memory fence to offer on weaker
architectures (aarch64); a torn copy there fails the CRC instead. CRC-32 costs about 0.2 us for a
state block and 50 us for a 320x240 RGB frame, at most once per write and per read.

One writer per block: the writer side keeps no lock of its own, so two threads must not write the
same block at once (each block here has exactly one writing thread).
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable
from dataclasses import dataclass
from multiprocessing import shared_memory
from typing import Any

import numpy as np

from copilot.errors import DeviceError

__all__ = ["Field", "BlockLayout", "SharedBlock", "Snapshot", "READ_TRIES", "write_text", "read_text"]

HEADER_BYTES = 16
READ_TRIES = 200  # attempts before a read gives up; one attempt is ~1 us for a state block

_DTYPES: dict[str, np.dtype[Any]] = {"i": np.dtype(np.int64), "f": np.dtype(np.float64), "b": np.dtype(np.uint8)}


@dataclass(frozen=True, slots=True)
class Field:
    """One named field of a block.

    Attributes:
        name: field name.
        kind: "i" int64, "f" float64 or "b" bytes.
        count: number of elements.
    """

    name: str
    kind: str
    count: int = 1


@dataclass(frozen=True, slots=True)
class BlockLayout:
    """The fields of a block and their byte offsets (picklable: it travels to the other process).

    Attributes:
        fields: the fields in storage order.
    """

    fields: tuple[Field, ...]

    def __post_init__(self) -> None:
        names = [f.name for f in self.fields]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate field names in {names}")
        for f in self.fields:
            if f.kind not in _DTYPES or f.count < 0:
                raise ValueError(f"bad field {f}")

    @classmethod
    def of(cls, fields: Iterable[tuple[str, str, int] | tuple[str, str]]) -> BlockLayout:
        """A layout from ``(name, kind[, count])`` tuples."""
        return cls(tuple(Field(*f) for f in fields))

    def offsets(self) -> dict[str, int]:
        """Byte offset of each field from the start of the block."""
        out, pos = {}, HEADER_BYTES
        for f in self.fields:
            out[f.name] = pos
            pos += -(-f.count * _DTYPES[f.kind].itemsize // 8) * 8
        return out

    @property
    def size(self) -> int:
        """Bytes of the whole block, header included."""
        last = self.fields[-1] if self.fields else None
        if last is None:
            return HEADER_BYTES
        end = self.offsets()[last.name] + last.count * _DTYPES[last.kind].itemsize
        return -(-end // 8) * 8


def _views(buf: memoryview | np.ndarray, layout: BlockLayout) -> dict[str, np.ndarray]:
    offsets = layout.offsets()
    return {f.name: np.ndarray((f.count,), dtype=_DTYPES[f.kind], buffer=buf, offset=offsets[f.name]) for f in layout.fields}


class Snapshot:
    """A reader's private copy of a block, with the same field views over the copy.

    Attributes:
        fields: name -> (count,) array over the private copy (overwritten by the next read).
        seq: the block's sequence number of the copy (-1 before the first successful read).
    """

    def __init__(self, layout: BlockLayout) -> None:
        self._raw = np.zeros(layout.size, dtype=np.uint8)
        self._body = self._raw[8:]  # crc + payload: what a read copies
        self._crc = self._raw[8:16].view(np.uint64)
        self._payload = self._raw[HEADER_BYTES:]
        self.fields = _views(self._raw, layout)
        self.seq = -1

    def __getitem__(self, name: str) -> np.ndarray:
        return self.fields[name]


class SharedBlock:
    """A seqlock block in shared memory, created by one process and attached to by others.

    Args:
        layout: the fields.
        name: the segment to attach to; None creates a new segment (this object then owns it and
            should :meth:`unlink` it when done).

    Raises:
        DeviceError: the segment does not exist or is smaller than the layout.
    """

    def __init__(self, layout: BlockLayout, name: str | None = None) -> None:
        self.layout = layout
        try:
            if name is None:
                self._shm = shared_memory.SharedMemory(create=True, size=layout.size)
            else:
                self._shm = shared_memory.SharedMemory(name=name)
        except (FileNotFoundError, OSError) as err:
            raise DeviceError(f"shared memory block {name!r}: {err}") from err
        if self._shm.size < layout.size:
            self._shm.close()
            raise DeviceError(f"shared memory block {name!r} has {self._shm.size} bytes, layout needs {layout.size}")
        self.owner = name is None
        buf = self._shm.buf
        assert buf is not None
        self._seq = np.ndarray((1,), dtype=np.uint64, buffer=buf, offset=0)
        self._crc = np.ndarray((1,), dtype=np.uint64, buffer=buf, offset=8)
        self._body = np.ndarray((layout.size - 8,), dtype=np.uint8, buffer=buf, offset=8)
        self._payload = np.ndarray((layout.size - HEADER_BYTES,), dtype=np.uint8, buffer=buf, offset=HEADER_BYTES)
        self.fields = _views(buf, layout)
        self._closed = False

    @property
    def name(self) -> str:
        """The segment's name (what another process attaches to)."""
        return self._shm.name

    @property
    def seq(self) -> int:
        """The current sequence number (odd while a write is in progress)."""
        return int(self._seq[0])

    # ---------------------------------------------------------------------------- writer
    def begin(self) -> None:
        """Start a write: readers will retry until :meth:`end`."""
        self._seq[0] += 1

    def end(self) -> None:
        """Finish a write: store the payload's CRC and publish."""
        self._crc[0] = zlib.crc32(self._payload.data)
        self._seq[0] += 1

    # ---------------------------------------------------------------------------- reader
    def read(self, snap: Snapshot, tries: int = READ_TRIES) -> bool:
        """Copy a consistent version of the block into ``snap``; False after ``tries`` torn reads.

        On False ``snap`` holds garbage; keep a previous result instead.
        """
        seq, body, dst = self._seq, self._body, snap._body
        for _ in range(tries):
            s1 = int(seq[0])
            if s1 & 1:
                continue
            np.copyto(dst, body)
            if int(seq[0]) != s1:
                continue
            if zlib.crc32(snap._payload.data) != int(snap._crc[0]):
                continue  # a torn copy on a weakly ordered CPU, or a block never written
            snap.seq = s1
            return True
        return False

    def snapshot(self) -> Snapshot:
        """A new, empty private copy for :meth:`read`."""
        return Snapshot(self.layout)

    # ------------------------------------------------------------------------- lifetime
    def close(self) -> None:
        """Detach from the segment (the views die with it). Idempotent."""
        if self._closed:
            return
        self._closed = True
        # The numpy views export the segment's buffer: they must go before the segment closes.
        self.fields = {}
        del self._seq, self._crc, self._body, self._payload
        self._shm.close()

    def unlink(self) -> None:
        """Remove the segment from the system (its creator's job). Idempotent."""
        try:
            self._shm.unlink()
        except FileNotFoundError:
            pass


def write_text(field: np.ndarray, text: str) -> int:
    """Store ``text`` (UTF-8, cut to the field) in a byte field; returns the bytes stored."""
    raw = text.encode("utf-8", errors="replace")[: field.size]
    field[: len(raw)] = np.frombuffer(raw, dtype=np.uint8)
    return len(raw)


def read_text(field: np.ndarray, n: int) -> str:
    """The first ``n`` bytes of a byte field as text."""
    return bytes(field[:n]).decode("utf-8", errors="replace")
