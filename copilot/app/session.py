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


def session_config(
    cfg: CopilotConfig, *, record: str | Path | None = None, policy: str | Path | None = None, task: str | None = None
) -> CopilotConfig:
    """``cfg`` as a session with these command-line options runs it.

    ``policy`` (``--policy CHECKPOINT``): an ACT policy from that checkpoint, the rest of
    ``[policy]`` as configured. ``record`` (``--record DIR``): the recorder writes under DIR, and
    the live fine-tune trains on what ``DIR/<task>`` holds (demos and clips, from earlier sessions
    too) before whatever ``finetune_data`` adds. ``task`` (``--task NAME``): the task's rig
    (``sim.console_task.task_config``: the MuJoCo follower, its start pose, rates and recording
    task). Applying it twice changes nothing more.
    """
    if task is not None:
        from sim.console_task import task_config

        cfg = task_config(cfg, task)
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
        hand: the scripted hand that moves a simulated or emulated leader (with a task, the
            experiment's scripted operator: ``sim.console_task.TaskStandIn``); None for a real
            leader. Its ``engage(bool)`` grabs or lets go of the handle.
        task: the task on the table (``sim.console_task.TaskScene``: its reset, its object
            state), or None for the empty table.
    """

    controller: Controller
    hand: Any
    task: Any = None


def check_policy_fits(
    cfg: CopilotConfig, joints: tuple[str, ...], *, cameras: tuple[str, ...], extra_dim: int = 0, task: str | None = None
) -> None:
    """Refuse an ACT checkpoint that does not fit the setup, before anything starts.

    Args:
        joints: the follower's joint names, in order.
        cameras: the cameras the session runs (names).
        extra_dim: the task state values the session gives the policy (object poses; 0 without a task).
        task: the task on the table, named in the message.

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
        gives = (
            f"{extra_dim}, task {task}'s"
            if task
            else f"{extra_dim}"
            if extra_dim
            else "none (no task: --task NAME puts a task's objects on the table)"
        )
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
    task: str | None = None,
) -> Session:
    """Models, devices, policy and controller for ``cfg``, whatever its drivers are.

    A simulated or emulated leader gets ``hand`` (a scripted hand by default) as its operator.
    ``leader_options`` and ``follower_options`` go to the drivers' factories (the emulated leader
    takes ``faults``, the Franka a ``backend``). ``recording``: the session runs a recorder and
    its cameras (an ACT policy may then see them); an ACT checkpoint that does not fit is
    refused (:func:`check_policy_fits`) before any process starts. ``task``: that task's scene
    on the table (:mod:`sim.console_task`; ``cfg`` must have been through ``session_config(task=...)``)
    with the experiment's scripted operator at a simulated leader.

    Raises:
        ConfigError: an unknown driver, or a configuration its factory refuses.
        KinematicsError: a URDF or frame that cannot be loaded.
    """
    leader_model = RobotModel(cfg.leader.urdf or reference_leader_urdf(), cfg.leader.ee_frame)
    follower_model = RobotModel(cfg.follower.urdf, cfg.follower.ee_frame)
    scene = _task_scene(cfg, task) if task is not None else None
    if cfg.policy.kind == "act":
        from copilot.app.recording import recording_cameras

        cameras = tuple(c.name for c in recording_cameras(cfg)) if recording else ()
        extra = scene.extra_dim if scene is not None else 0
        check_policy_fits(cfg, follower_model.joint_names, cameras=cameras, extra_dim=extra, task=task)
    options = dict(leader_options or {})
    if cfg.leader.driver in SIMULATED_LEADERS:
        hand = scene.stand_in if scene is not None else hand or ScriptedHand(speed=0.2)
        options["operator"] = hand
    else:
        hand = None
    leader = make_leader(cfg, leader_model, **options)
    follower = scene.follower if scene is not None else make_follower(cfg, follower_model, **(follower_options or {}))
    controller = Controller(
        cfg,
        leader=leader,
        follower=follower,
        leader_model=leader_model,
        follower_model=follower_model,
        policy=policy_from_config(cfg.policy),
        stats_window=stats_window,
    )
    if scene is not None:
        scene.controller = controller  # the stand-in presses its keys (alpha) through it
        controller.runner.policy.attach(extra=scene.extra)  # a state policy sees the objects
    return Session(controller, hand, scene)


def _task_scene(cfg: CopilotConfig, task: str) -> Any:
    """The task's scene for ``cfg`` (already through ``session_config(task=...)``), with the object
    state a state policy from ``[policy]`` takes: world positions, or with the relative ones too."""
    from sim.console_task import TaskScene

    relative = False
    if cfg.policy.kind == "act":
        from policy.checkpoint import peek_checkpoint

        need = int(peek_checkpoint(cfg.policy.checkpoint).get("config", {}).get("extra_dim", 0) or 0)
        relative = need == TaskScene.state_sizes(task)[1] != TaskScene.state_sizes(task)[0]
    return TaskScene(cfg, task, relative=relative)
