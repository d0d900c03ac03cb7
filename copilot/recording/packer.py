"""Deflating camera frames into HDF5 chunks (ISA-L's zlib stream, off the GIL), raw where deflate does not pay."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

try:  # the same zlib stream, ~10x faster and off the GIL
    from isal import isal_zlib as _deflate_lib
except ImportError:  # pragma: no cover - isal is a dependency; zlib is the slow fallback
    import zlib as _deflate_lib  # type: ignore[no-redef]  # the zlib fallback: the same interface


__all__ = ["ChunkPacker", "IMAGE_DEFLATE_LEVEL"]

IMAGE_DEFLATE_LEVEL = 1  # the fastest level: 2 cameras at 30 Hz must cost little CPU


class ChunkPacker:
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
