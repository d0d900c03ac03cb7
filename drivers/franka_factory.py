"""The Franka follower's factory, referenced by name (``franka``) from ``copilot.registry``."""

from __future__ import annotations

from typing import Any

from copilot.clock import MONOTONIC, Clock
from copilot.config import CopilotConfig
from copilot.kinematics import RobotModel

__all__ = ["franka_follower"]


def franka_follower(
    cfg: CopilotConfig, model: RobotModel, *, backend: Any = None, clock: Clock = MONOTONIC, **_: Any
) -> Any:
    """A Franka arm from ``[follower.franka]``; it holds when a command is older than ``[safety] watchdog_ms``.

    Args:
        backend: the pylibfranka module or a stand-in with its names (``drivers.franka_fake.FakeFranka``);
            None imports pylibfranka when the follower connects.
    """
    from drivers.franka import FrankaFollower

    return FrankaFollower(
        model, cfg.follower.franka, backend=backend, watchdog_s=cfg.safety.watchdog_ms * 1e-3, clock=clock
    )
