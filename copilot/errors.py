"""The one exception root of copilot and its subclasses by phase.

Every error copilot raises is a :class:`CopilotError`. Each subclass also inherits the builtin that
fits it, so ``except ValueError`` in a caller still works. Vendor errors are wrapped with
``raise ... from err`` so the original stays attached.
"""

from __future__ import annotations

__all__ = [
    "CopilotError",
    "ConfigError",
    "KinematicsError",
    "URDFError",
    "FrameNotFoundError",
    "MappingError",
    "DeviceError",
    "ConnectionLost",
    "DeviceTimeout",
    "DriverUnavailable",
    "DatasetError",
    "SchemaVersionError",
    "RecordingError",
    "CheckpointError",
    "PolicyError",
    "ProtocolError",
    "CalibrationError",
]


class CopilotError(Exception):
    """Root of every error raised by copilot."""


class ConfigError(CopilotError, ValueError):
    """A configuration value is missing, malformed or out of range."""


class KinematicsError(CopilotError):
    """A robot model cannot be built or used as asked."""


class URDFError(KinematicsError, ValueError):
    """A URDF file does not exist or does not parse; the message names the file and the reason."""


class FrameNotFoundError(KinematicsError, LookupError):
    """A frame name is not in the model; the message lists the frames that exist."""

    def __init__(self, frame: str, available: list[str], urdf: str = "") -> None:
        self.frame = frame
        self.available = list(available)
        where = f" in {urdf}" if urdf else ""
        super().__init__(f"unknown frame {frame!r}{where}; frames that exist: {', '.join(self.available)}")

    def __str__(self) -> str:  # LookupError would otherwise repr() the message
        return str(self.args[0])


class MappingError(ConfigError):
    """The leader-to-follower workspace map was given an invalid parameter."""


class DeviceError(CopilotError):
    """A device (leader, follower, camera) reported a fault."""


class ConnectionLost(DeviceError, ConnectionError):
    """A device stopped answering or its port disappeared."""


class DeviceTimeout(DeviceError, TimeoutError):
    """A device did not answer in time."""


class DriverUnavailable(DeviceError, ImportError):
    """A driver's optional dependency is not installed; the message names the extra to install."""


class ProtocolError(DeviceError, ValueError):
    """Bytes from or for a device do not form a valid frame (bad CRC, wrong length, wrong version)."""


class CalibrationError(ConfigError):
    """A device calibration is missing, malformed, or was recorded for another device or joint count."""


class DatasetError(CopilotError, ValueError):
    """A recorded dataset is missing, malformed or of a newer schema; the message names the file."""


class CheckpointError(CopilotError, ValueError):
    """A policy checkpoint cannot be read or does not fit (truncated file, wrong shapes, other model)."""


class PolicyError(CopilotError, RuntimeError):
    """A policy cannot act on what it was given (a missing camera, an observation of the wrong size)."""


class RecordingError(CopilotError, OSError):
    """A recording could not be written (unwritable directory, full disk, a failed write)."""


class SchemaVersionError(DatasetError):
    """A file was written with a newer schema version than this copilot reads."""
