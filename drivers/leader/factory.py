"""The factory of the serial leader, referenced by name from ``copilot.registry``.

``serial``: the real device on ``[leader.serial] port`` with the calibration the section names. The same
driver on the firmware emulator (``emulated``) is built by :mod:`sim.emulators.emulated_leader`.
"""

from __future__ import annotations

from typing import Any

from copilot.config import CopilotConfig
from copilot.kinematics import RobotModel
from drivers.leader.calibration import load_calibration
from drivers.leader.serial_leader import SerialLeader

__all__ = ["serial_leader"]


def serial_leader(cfg: CopilotConfig, model: RobotModel, *, port: str | None = None, **_: Any) -> SerialLeader:
    """The leader on ``[leader.serial] port`` (or ``port``).

    Raises:
        CalibrationError: no calibration configured, no such file, or one for another joint count.
        ConfigError: no port.
    """
    sc = cfg.leader.serial
    cal = load_calibration(sc.calibration, joints=model.dof)
    return SerialLeader(model, sc, cal, port=port)
