"""A session: the models, devices, policy and controller that a configuration names."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from copilot.config import CopilotConfig
from copilot.controller import Controller
from copilot.errors import ConfigError
from copilot.kinematics import RobotModel, reference_leader_urdf
from copilot.policy import policy_from_config
from copilot.registry import make_follower, make_leader
from sim.leader import ScriptedHand

__all__ = [
    "Session",
    "build_session",
    "session_config",
    "check_policy_fits",
    "SIMULATED_LEADERS",
    "SIMULATED_FOLLOWERS",
    "is_simulated",
]

# Leader drivers moved by a scripted hand (the operator model of sim/), and followers that are
# simulations: a session of both can play the scripted scenario; any other has a person at it.
SIMULATED_LEADERS = frozenset({"sim", "emulated"})
SIMULATED_FOLLOWERS = frozenset({"mujoco", "kinematic"})


def is_simulated(cfg: CopilotConfig) -> bool:
    """Both devices of ``cfg`` are simulations (no hardware, no person needed)."""
    return cfg.leader.driver in SIMULATED_LEADERS and cfg.follower.driver in SIMULATED_FOLLOWERS


def session_config(cfg: CopilotConfig, *, record: str | Path | None = None, policy: str | Path | None = None) -> CopilotConfig:
    """``cfg`` as a session with these command-line options runs it.

    ``policy`` (``--policy CHECKPOINT``): an ACT policy from that checkpoint, the rest of
    ``[policy]`` as configured. ``record`` (``--record DIR``): the recorder writes under DIR, and
    the live fine-tune trains on what ``DIR/<task>`` holds (demos and clips, from earlier sessions
    too) before whatever ``finetune_data`` adds. Applying it twice changes nothing more.
    """
    if policy is not None:
        cfg = replace(cfg, policy=replace(cfg.policy, kind="act", checkpoint=str(policy)))
    if record is not None:
        mine = str(Path(record) / cfg.recording.task)
        data = (mine, *(d for d in cfg.policy.finetune_data if d != mine))
        cfg = replace(cfg, recording=replace(cfg.recording, dir=str(record)), policy=replace(cfg.policy, finetune_data=data))
    return cfg


@dataclass
class Session:
    """A controller wired to the configured devices.

    Attributes:
        controller: the controller, its devices not yet connected.
        hand: the scripted hand that moves a simulated or emulated leader; None for a real leader.
    """

    controller: Controller
    hand: ScriptedHand | None


def check_policy_fits(cfg: CopilotConfig, joints: tuple[str, ...], *, cameras: tuple[str, ...], extra_dim: int = 0) -> None:
    """Refuse an ACT checkpoint that does not fit the setup, before anything starts.

    Args:
        joints: the follower's joint names, in order.
        cameras: the cameras the session runs (names).
        extra_dim: the task state values the session gives the policy (object poses; 0 without a task).

    Raises:
        ConfigError: one line naming what the policy needs and what the setup gives.
        CheckpointError: the file is missing or not a checkpoint.
    """
    if cfg.policy.kind != "act":
        return
    from policy.act import ActConfig
    from policy.checkpoint import peek_checkpoint

    path = cfg.policy.checkpoint
    meta = peek_checkpoint(path)
    try:
        need_joints = tuple(str(j) for j in meta["joint_names"])
        model = ActConfig.from_dict(meta["config"])
    except (KeyError, TypeError, ValueError) as err:
        raise ConfigError(f"{path}: bad checkpoint metadata: {err}") from err
    problems = []
    if need_joints != tuple(joints):
        problems.append(f"joints {', '.join(need_joints)} (the follower has {', '.join(joints)})")
    if model.extra_dim != extra_dim:
        gives = f"{extra_dim}" if extra_dim else "none (no task: copilot tui --task NAME gives a task's object state)"
        problems.append(f"{model.extra_dim} extra state values, object poses (the setup gives {gives})")
    missing = [c for c in model.cameras if c not in cameras]
    if missing:
        gives = ", ".join(cameras) if cameras else "none (cameras run with --record DIR or [recording] cameras)"
        problems.append(f"cameras {', '.join(model.cameras)} (the setup gives {gives})")
    if problems:
        raise ConfigError(f"{path} does not fit this setup: the policy needs " + "; ".join(problems))


def build_session(
    cfg: CopilotConfig,
    *,
    hand: ScriptedHand | None = None,
    stats_window: int = 20_000,
    leader_options: dict[str, Any] | None = None,
    follower_options: dict[str, Any] | None = None,
    recording: bool = False,
) -> Session:
    """Models, devices, policy and controller for ``cfg``, whatever its drivers are.

    A simulated or emulated leader gets ``hand`` (a scripted hand by default) as its operator.
    ``leader_options`` and ``follower_options`` go to the drivers' factories (the emulated leader
    takes ``faults``, the Franka a ``backend``). ``recording``: the session runs a recorder and
    its cameras (an ACT policy may then see them); an ACT checkpoint that does not fit is
    refused (:func:`check_policy_fits`) before any process starts.

    Raises:
        ConfigError: an unknown driver, or a configuration its factory refuses.
        KinematicsError: a URDF or frame that cannot be loaded.
    """
    leader_model = RobotModel(cfg.leader.urdf or reference_leader_urdf(), cfg.leader.ee_frame)
    follower_model = RobotModel(cfg.follower.urdf, cfg.follower.ee_frame)
    if cfg.policy.kind == "act":
        from copilot.app.recording import recording_cameras

        cameras = tuple(c.name for c in recording_cameras(cfg)) if recording else ()
        check_policy_fits(cfg, follower_model.joint_names, cameras=cameras)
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
