"""Factories of the simulated devices, referenced by name from ``copilot.registry``."""

from __future__ import annotations

from typing import Any

import numpy as np

from copilot.clock import MONOTONIC, Clock
from copilot.config import CopilotConfig
from copilot.kinematics import RobotModel
from sim.leader import OperatorModel, ScriptedHand, SimLeader

__all__ = ["sim_leader", "mujoco_follower", "kinematic_follower"]


def sim_leader(
    cfg: CopilotConfig, model: RobotModel, *, operator: OperatorModel | None = None, clock: Clock = MONOTONIC, **_: Any
) -> SimLeader:
    """The kinematic reference leader moved by ``operator`` (a scripted hand by default)."""
    return SimLeader(model, operator or ScriptedHand(), np.asarray(cfg.leader.home, dtype=np.float64), clock=clock)


def mujoco_follower(cfg: CopilotConfig, model: RobotModel, *, realtime: bool = True, clock: Clock = MONOTONIC, **_: Any) -> Any:
    """The MuJoCo follower built from the follower's URDF."""
    from copilot.realtime import cpu_plan
    from sim.mujoco_follower import MujocoFollower

    q0 = np.asarray(cfg.follower.home, dtype=np.float64)
    lc = cfg.loops
    return MujocoFollower(
        model,
        q0=q0,
        realtime=realtime,
        clock=clock,
        scheduling=lc.realtime,
        priority=lc.priority,
        cpus=cpu_plan(lc.affinity).physics,
    )


def kinematic_follower(cfg: CopilotConfig, model: RobotModel, *, clock: Clock = MONOTONIC, **_: Any) -> Any:
    """A physics-free follower whose joints track commands with a first-order lag."""
    from sim.kinematic_follower import KinematicFollower

    return KinematicFollower(model, np.asarray(cfg.follower.home, dtype=np.float64), clock=clock)
