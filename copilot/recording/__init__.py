"""Recording demonstrations and takeover clips to HDF5, and the dataset tools (``docs/dataset.md``).

The recorder samples the bus at a fixed rate and hands steps to a writer thread; the schema module
holds the file layout every reader and writer shares; ``dataset`` reads, checks and exports files.

Names are imported on first use: ``copilot.recording.cli`` registers its commands on every
``copilot`` invocation and must not pay for h5py.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Recorder": "copilot.recording.recorder",
    "RecorderCounters": "copilot.recording.recorder",
    "CameraFeed": "copilot.recording.recorder",
    "CAMERA_SOURCES": "copilot.recording.recorder",
    "make_camera": "copilot.recording.recorder",
    "CameraSpec": "copilot.recording.episode",
    "EpisodeMeta": "copilot.recording.episode",
    "EpisodeFile": "copilot.recording.h5file",
    "Step": "copilot.recording.episode",
    "WriterThread": "copilot.recording.writer",
    "SCHEMA_VERSION": "copilot.recording.schema",
    "check_version": "copilot.recording.schema",
    "info": "copilot.recording.dataset",
    "verify": "copilot.recording.dataset",
    "export_robomimic": "copilot.recording.dataset",
    "export_act": "copilot.recording.dataset",
    "export_lerobot": "copilot.recording.lerobot",
    "LeRobotExportConfig": "copilot.recording.lerobot",
    "read_lerobot": "copilot.recording.lerobot",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'copilot.recording' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
