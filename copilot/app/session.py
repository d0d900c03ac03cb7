"""A session: the models, devices, policy and controller that a configuration names."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from copilot.config import CopilotConfig
from copilot.controller import Controller
from copilot.kinematics import RobotModel, reference_leader_urdf
from copilot.policy import policy_from_config
from copilot.registry import make_follower, make_leader
from sim.leader import ScriptedHand

__all__ = ["Session", "build_session", "SIMULATED_LEADERS", "SIMULATED_FOLLOWERS", "is_simulated"]

# Leader drivers moved by a scripted hand (the operator model of sim/), and followers that are
# simulations: a session of both can play the scripted scenario; any other has a person at it.
SIMULATED_LEADERS = frozenset({"sim", "emulated"})
SIMULATED_FOLLOWERS = frozenset({"mujoco", "kinematic"})


def is_simulated(cfg: CopilotConfig) -> bool:
    """Both devices of ``cfg`` are simulations (no hardware, no person needed)."""
    return cfg.leader.driver in SIMULATED_LEADERS and cfg.follower.driver in SIMULATED_FOLLOWERS


@dataclass
class Session:
    """A controller wired to the configured devices.

    Attributes:
        controller: the controller, its devices not yet connected.
        hand: the scripted hand that moves a simulated or emulated leader; None for a real leader.
    """

    controller: Controller
    hand: ScriptedHand | None


def build_session(
    cfg: CopilotConfig,
    *,
    hand: ScriptedHand | None = None,
    stats_window: int = 20_000,
    leader_options: dict[str, Any] | None = None,
    follower_options: dict[str, Any] | None = None,
) -> Session:
    """Models, devices, policy and controller for ``cfg``, whatever its drivers are.

    A simulated or emulated leader gets ``hand`` (a scripted hand by default) as its operator.
    ``leader_options`` and ``follower_options`` go to the drivers' factories (the emulated leader
    takes ``faults``, the Franka a ``backend``).

    Raises:
        ConfigError: an unknown driver, or a configuration its factory refuses.
        KinematicsError: a URDF or frame that cannot be loaded.
    """
    leader_model = RobotModel(cfg.leader.urdf or reference_leader_urdf(), cfg.leader.ee_frame)
    follower_model = RobotModel(cfg.follower.urdf, cfg.follower.ee_frame)
    options = dict(leader_options or {})
    if cfg.leader.driver in SIMULATED_LEADERS:
        hand = hand or ScriptedHand(speed=0.2)
        options["operator"] = hand
    else:
        hand = None
    leader = make_leader(cfg, leader_model, **options)
    follower = make_follower(cfg, follower_model, **(follower_options or {}))
    controller = Controller(
        cfg,
        leader=leader,
        follower=follower,
        leader_model=leader_model,
        follower_model=follower_model,
        policy=policy_from_config(cfg.policy),
        stats_window=stats_window,
    )
    return Session(controller, hand)
