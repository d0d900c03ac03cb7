"""Disk space for recordings: the check when recording starts, and the reserve that lets a file
that meets a full disk close as a valid episode.

- :func:`check_space` (when a demo or clip starts): below ``[recording] min_free_mb`` the recording
  is refused with the reason; otherwise, when less than :data:`WARN_MINUTES` of recording are left
  at the current rate, a warning says how many.
- :class:`Reserve`: a file of :data:`RESERVE_BYTES` real blocks (``posix_fallocate``) kept in the
  recording folder. When a write meets ``ENOSPC`` the reserve is deleted and the write retried:
  the step that met the full disk is written whole, and the file is closed right after with the
  space the reserve freed (flushing its last rows and HDF5's metadata needs some), marked
  ``truncated`` (``end_reason`` "disk full ..."). Without the reserve the write would fail half
  way and the whole episode would be lost.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from copilot.recording.episode import CameraSpec

__all__ = [
    "RESERVE_BYTES",
    "RESERVE_NAME",
    "WARN_MINUTES",
    "FULL_ERRNOS",
    "Reserve",
    "SpaceCheck",
    "check_space",
    "free_bytes",
    "estimated_rate",
]

RESERVE_BYTES = 256 * 1024  # what closing a file needs at most: its last rows, HDF5's metadata [B]
RESERVE_NAME = ".copilot-reserve"
WARN_MINUTES = 30.0  # warn when less than this much recording is left at the current rate [min]
FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
_MB = 1024 * 1024
# Bytes a recorded step of a camera takes, as a share of the raw image: the simulated scene's
# 320x240 frames deflate to about 24 kB (0.1 of 230 kB, measured); a noisy real camera compresses
# less. Only the first estimate: once a file has closed, its measured rate is used.
_IMAGE_SHARE = 0.2
_STATE_BYTES_PER_STEP = 1024  # the per-step datasets and their checksums [B]


def free_bytes(path: str | Path) -> int:
    """Bytes an ordinary user may still write where ``path`` is (its nearest existing ancestor)."""
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    st = os.statvfs(p)
    return int(st.f_bavail) * int(st.f_frsize)


def estimated_rate(cameras: Sequence[CameraSpec], rate_hz: float) -> float:
    """Bytes per second a recording of ``cameras`` at ``rate_hz`` writes, before any was measured [B/s]."""
    per_step = _STATE_BYTES_PER_STEP + sum(_IMAGE_SHARE * c.width * c.height * 3 for c in cameras)
    return rate_hz * per_step


@dataclass(frozen=True, slots=True)
class SpaceCheck:
    """The result of :func:`check_space`.

    Attributes:
        ok: recording may start.
        free_bytes: free space where the files go [B].
        minutes_left: minutes of recording that fit at ``rate`` [min].
        message: the refusal's reason, or the warning; "" when there is plenty.
    """

    ok: bool
    free_bytes: int
    minutes_left: float
    message: str


def check_space(root: str | Path, *, min_free_mb: float, rate_bytes_s: float) -> SpaceCheck:
    """Whether a recording into ``root`` may start, and how long it can last.

    Refused below ``min_free_mb`` (the documented floor, ``[recording] min_free_mb``); a warning
    when less than :data:`WARN_MINUTES` are left at ``rate_bytes_s``.
    """
    try:
        free = free_bytes(root)
    except OSError as err:
        return SpaceCheck(True, -1, float("inf"), f"cannot tell the free space of {root}: {os.strerror(err.errno or 0)}")
    minutes = free / rate_bytes_s / 60.0 if rate_bytes_s > 0 else float("inf")
    where = f"{free / _MB:.1f} MB free under {root}"
    if free < min_free_mb * _MB:
        return SpaceCheck(
            False, free, minutes, f"disk nearly full: {where}, below the floor of {min_free_mb:g} MB ([recording] min_free_mb)"
        )
    if minutes < WARN_MINUTES:
        return SpaceCheck(
            True,
            free,
            minutes,
            f"low disk space: {where}, about {minutes:.1f} min of recording at {rate_bytes_s * 60 / _MB:.1f} MB/min",
        )
    return SpaceCheck(True, free, minutes, "")


class Reserve:
    """The reserve file in a recording folder (used on the writer thread only).

    Args:
        folder: where the episodes are written (the reserve sits beside them, on the same disk).
        size: its size [B].
    """

    def __init__(self, folder: Path, size: int = RESERVE_BYTES) -> None:
        self.path = Path(folder) / RESERVE_NAME
        self.size = size

    @property
    def held(self) -> bool:
        try:
            return self.path.exists()
        except OSError:  # a file where a folder should be: the open that follows says so
            return False

    def ensure(self) -> bool:
        """Create the reserve if it is not there; False when the disk has not the room for it
        (or the folder cannot be made: the episode's own open then names the reason)."""
        if self.held:
            return True
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT, 0o600)
            try:
                os.posix_fallocate(fd, 0, self.size)  # real blocks: deleting the file frees them
            finally:
                os.close(fd)
        except OSError:
            try:
                self.path.unlink(missing_ok=True)
            except OSError:
                pass
            return False
        return True

    def release(self) -> bool:
        """Delete the reserve (a write met a full disk); True if there was one to free."""
        try:
            self.path.unlink()
        except OSError:
            return False
        return True
