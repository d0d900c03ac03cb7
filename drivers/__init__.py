"""drivers: the device drivers (see README.md).

The leader's serial stack is re-exported here lazily: ``import drivers`` (which every ``copilot``
command does, for its subcommands) imports neither pyserial nor filterpy until a name is used.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "SerialLeader",
    "EmulatedLeader",
    "LeaderEmulator",
    "EmulatorConfig",
    "FaultProfile",
    "OrientationEKF",
    "ImuNoise",
    "Calibration",
    "load_calibration",
    "record_calibration",
    "save_calibration",
    "StreamDecoder",
    "encode_frame",
    "decode_frame",
]

# name -> module that defines it
_LAZY = {
    "SerialLeader": "drivers.serial_leader",
    "EmulatedLeader": "drivers.factory",
    "LeaderEmulator": "drivers.emulator",
    "EmulatorConfig": "drivers.emulator",
    "FaultProfile": "drivers.emulator",
    "OrientationEKF": "drivers.imu",
    "ImuNoise": "drivers.imu",
    "Calibration": "drivers.calibration",
    "load_calibration": "drivers.calibration",
    "record_calibration": "drivers.calibration",
    "save_calibration": "drivers.calibration",
    "StreamDecoder": "drivers.protocol",
    "encode_frame": "drivers.protocol",
    "decode_frame": "drivers.protocol",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'drivers' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
