"""The factory of the serial leader, referenced by name from ``copilot.registry``.

``serial``: the real device on ``[leader.serial] port`` with the calibration the section names. The same
driver on the firmware emulator (``emulated``) is built by :mod:`sim.emulators.emulated_leader`.
Both take the driver from :func:`serial_driver`, which puts the port's reader where
``[leader.serial] reader`` says: a process of its own (the default) or a thread of this one.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from copilot.config import CopilotConfig
from copilot.kinematics import RobotModel
from drivers.leader.calibration import Calibration, load_calibration
from drivers.leader.config import SerialLeaderConfig
from drivers.leader.reader_process import SerialLeaderProcess
from drivers.leader.serial_leader import SerialLeader

__all__ = ["serial_leader", "serial_driver"]


def serial_driver(
    model: RobotModel,
    config: SerialLeaderConfig,
    calibration: Calibration,
    *,
    port: str | None = None,
    probe: Callable[[int, int, int, int], None] | None = None,
    realtime: str = "off",
    priority: int = 50,
) -> SerialLeader | SerialLeaderProcess:
    """The serial driver with its reader in a process of its own or in a thread (``config.reader``).

    ``realtime`` and ``priority`` are the control loop's (``[loops]``): a reader process's thread
    runs one priority below it (a reader thread follows the loop by itself)."""
    if config.reader == "process":
        return SerialLeaderProcess(model, config, calibration, port=port, probe=probe, realtime=realtime, priority=priority)
    return SerialLeader(model, config, calibration, port=port, probe=probe)


def serial_leader(
    cfg: CopilotConfig, model: RobotModel, *, port: str | None = None, **_: Any
) -> SerialLeader | SerialLeaderProcess:
    """The leader on ``[leader.serial] port`` (or ``port``).

    Raises:
        CalibrationError: no calibration configured, no such file, or one for another joint count.
        ConfigError: no port.
    """
    sc = cfg.leader.serial
    cal = load_calibration(sc.calibration, joints=model.dof)
    return serial_driver(model, sc, cal, port=port, realtime=cfg.loops.realtime, priority=cfg.loops.priority)
