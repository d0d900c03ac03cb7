"""drivers: the device drivers (see README.md).

The leader's serial stack is re-exported here lazily: ``import drivers`` (which every ``copilot``
command does, for its subcommands) imports neither pyserial nor filterpy until a name is used.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "SerialLeader",
    "open_link",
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
    "SerialLeader": "drivers.leader.serial_leader",
    "open_link": "drivers.leader.link",
    "OrientationEKF": "drivers.leader.imu",
    "ImuNoise": "drivers.leader.imu",
    "Calibration": "drivers.leader.calibration",
    "load_calibration": "drivers.leader.calibration",
    "record_calibration": "drivers.leader.calibration",
    "save_calibration": "drivers.leader.calibration",
    "StreamDecoder": "drivers.leader.protocol",
    "encode_frame": "drivers.leader.protocol",
    "decode_frame": "drivers.leader.protocol",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'drivers' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
