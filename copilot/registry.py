"""Device registries: a driver name maps to (module, factory), imported only when chosen.

Adding a device is one module and one entry here. A factory takes the configuration, the device's
kinematic model and keyword options, and returns an unconnected device.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any, cast

from copilot.config import CopilotConfig
from copilot.devices import Follower, Leader
from copilot.errors import ConfigError
from copilot.kinematics import RobotModel

__all__ = ["LEADERS", "FOLLOWERS", "make_leader", "make_follower"]

LEADERS: dict[str, tuple[str, str]] = {
    "sim": ("sim.factory", "sim_leader"),
    "serial": ("drivers.leader.factory", "serial_leader"),
    "emulated": ("sim.emulators.emulated_leader", "emulated_leader"),
    "can": ("drivers.can_motors.factory", "can_leader"),
}
FOLLOWERS: dict[str, tuple[str, str]] = {
    "mujoco": ("sim.factory", "mujoco_follower"),
    "kinematic": ("sim.factory", "kinematic_follower"),
    "franka": ("drivers.franka.factory", "franka_follower"),
    "can": ("drivers.can_motors.factory", "can_arm"),
}


def _factory(table: dict[str, tuple[str, str]], kind: str, name: str) -> Callable[..., Any]:
    if name not in table:
        raise ConfigError(f"unknown {kind} driver {name!r}; known: {', '.join(sorted(table))}")
    module, func = table[name]
    return cast("Callable[..., Any]", getattr(importlib.import_module(module), func))


def make_leader(cfg: CopilotConfig, model: RobotModel, **options: Any) -> Leader:
    """The leader named by ``cfg.leader.driver``."""
    return cast(Leader, _factory(LEADERS, "leader", cfg.leader.driver)(cfg, model, **options))


def make_follower(cfg: CopilotConfig, model: RobotModel, **options: Any) -> Follower:
    """The follower named by ``cfg.follower.driver``."""
    return cast(Follower, _factory(FOLLOWERS, "follower", cfg.follower.driver)(cfg, model, **options))
