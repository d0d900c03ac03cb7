"""The dataset schema (``docs/dataset.md``) as constants, and the version check every reader runs.

One HDF5 file per demonstration or clip. The names, codes and shapes here are the single source the
writer, ``copilot dataset verify`` and the exports use; the document describes the same thing for
people and for readers in other projects.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from copilot.errors import DatasetError, SchemaVersionError
from copilot.messages import Mode, Source

__all__ = [
    "SCHEMA_VERSION",
    "KINDS",
    "KIND_DIRS",
    "EXTENSION",
    "TMP_SUFFIX",
    "MODE_CODES",
    "SOURCE_CODES",
    "FILE_ATTRS",
    "OPTIONAL_ATTRS",
    "DatasetSpec",
    "STEP_DATASETS",
    "IMAGE_GROUP",
    "STAMP_GROUP",
    "FRAME_SEQ_GROUP",
    "STAMP_TOPICS",
    "check_version",
    "episode_name",
    "episode_number",
]

SCHEMA_VERSION = 1
KINDS = ("demo", "clip")
KIND_DIRS = {"demo": "demos", "clip": "clips"}  # <dir>/<task>/<KIND_DIRS[kind]>/<kind>_NNNNNN.hdf5
EXTENSION = ".hdf5"
TMP_SUFFIX = ".tmp"  # NAME.hdf5.tmp while open; renamed to NAME.hdf5 once closed

MODE_CODES: dict[Mode, int] = {Mode.TELEOP: 0, Mode.POLICY: 1, Mode.HOLD: 2}
SOURCE_CODES: dict[Source, int] = {Source.HUMAN: 0, Source.POLICY: 1, Source.HOLD: 2}

# File attributes and the Python types a reader may expect (str attributes that hold lists are JSON).
FILE_ATTRS: dict[str, type] = {
    "schema_version": int,
    "kind": str,
    "task": str,
    "leader_robot": str,
    "follower_robot": str,
    "leader_urdf_sha256": str,
    "follower_urdf_sha256": str,
    "follower_joint_names": str,
    "alpha": float,
    "session_id": str,
    "start_time": str,
    "software_version": str,
    "rate_hz": float,
    "pre_steps": int,
    "cameras": str,
}
# Written by the recorder, checked when present (files from other writers may lack them).
OPTIONAL_ATTRS: dict[str, type] = {
    "complete": bool,  # False while open; True once every step is written (set just before rename)
    "steps": int,  # N
    "dropped_steps": int,  # steps lost to a full writer queue while this file was open
    "sim": bool,  # recorded in simulation
    "end_reason": str,  # why it was closed ("hand back", "operator", "hold", "shutdown", "disk full", ...)
    "truncated": bool,  # cut short by a full disk: every step up to the last whole one (docs/dataset.md)
}


@dataclass(frozen=True, slots=True)
class DatasetSpec:
    """One per-step dataset.

    Attributes:
        name: path inside the file.
        dtype: numpy dtype name.
        trailing: shape after the step axis; "n" is the follower's joint count, "m" the leader's.
        required: whether every file has it.
    """

    name: str
    dtype: str
    trailing: tuple[int | str, ...] = ()
    required: bool = True


STEP_DATASETS: tuple[DatasetSpec, ...] = (
    DatasetSpec("time_ns", "int64"),
    DatasetSpec("mode", "uint8"),
    DatasetSpec("source", "uint8"),
    DatasetSpec("intervention", "bool"),
    DatasetSpec("pre_intervention", "bool", required=False),
    DatasetSpec("action/q", "float64", ("n",)),
    DatasetSpec("action/gripper", "float64"),
    DatasetSpec("obs/q", "float64", ("n",)),
    DatasetSpec("obs/dq", "float64", ("n",)),
    DatasetSpec("obs/gripper", "float64"),
    DatasetSpec("obs/ee_pos", "float64", (3,)),
    DatasetSpec("obs/ee_quat", "float64", (4,)),
    DatasetSpec("leader/q", "float64", ("m",)),
    DatasetSpec("leader/handle_pos", "float64", (3,)),
    DatasetSpec("leader/handle_quat", "float64", (4,)),
    DatasetSpec("map/alpha", "float64"),
    DatasetSpec("map/c_t", "float64", (3,)),
    DatasetSpec("policy/q", "float64", ("n",)),
    DatasetSpec("policy/gripper", "float64"),
)
IMAGE_GROUP = "images"  # images/<cam>: (N, H, W, 3) uint8, one frame per chunk, deflate-compressed
STAMP_GROUP = "stamps"  # stamps/<topic or cam>: (N,) int64 [ns], 0 where that source had no sample
FRAME_SEQ_GROUP = "frame_seq"  # frame_seq/<cam>: (N,) int64, the camera's frame counter (-1: none)
STAMP_TOPICS = ("leader_state", "follower_state", "follower_command", "policy_command")

_NAME = re.compile(r"^(demo|clip)_(\d{6,})\.hdf5$")


def check_version(attrs: Mapping[str, Any], path: str | Path) -> int:
    """The file's schema version, after checking that this copilot can read it.

    Raises:
        SchemaVersionError: the file was written by a newer schema.
        DatasetError: the attribute is missing or not an integer.
    """
    raw = attrs.get("schema_version")
    if raw is None:
        raise DatasetError(f"{path}: no schema_version attribute: not a copilot recording")
    try:
        version = int(raw)
    except (TypeError, ValueError) as err:
        raise DatasetError(f"{path}: schema_version must be an integer, got {raw!r}") from err
    if version > SCHEMA_VERSION:
        raise SchemaVersionError(
            f"{path}: schema version {version} is newer than this copilot reads (up to {SCHEMA_VERSION}); "
            "upgrade copilot to read it"
        )
    if version < 1:
        raise DatasetError(f"{path}: schema_version must be >= 1, got {version}")
    return version


def episode_name(kind: str, number: int) -> str:
    """The final file name of episode ``number`` of ``kind`` ("clip_000003.hdf5")."""
    if kind not in KINDS:
        raise DatasetError(f"kind must be one of {', '.join(KINDS)}; got {kind!r}")
    return f"{kind}_{number:06d}{EXTENSION}"


def episode_number(filename: str) -> int | None:
    """The number in an episode's file name (closed or still ``.tmp``), or None for other files."""
    name = filename[: -len(TMP_SUFFIX)] if filename.endswith(TMP_SUFFIX) else filename
    m = _NAME.match(name)
    return int(m.group(2)) if m else None
