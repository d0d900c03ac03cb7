"""The paper's human-in-the-loop experiment, end to end in MuJoCo, and its alpha study.

Every episode is the whole system in lockstep simulated time (:meth:`Controller.run_lockstep`):
the scripted operator (:mod:`sim.operator`) moves the simulated leader, the controller maps it
onto the MuJoCo follower (or the policy drives and the leader mirrors), the recorder
(:class:`copilot.recording.Recorder`) samples the bus into HDF5 demos and takeover clips, and the
policies are trained and fine-tuned by :mod:`policy.train`. Only the clock is simulated: the
episode runs as fast as the CPU allows and is exactly reproducible from its seed.

The protocol (:func:`run_experiment`, ``copilot experiment --task ...``), as in the paper:

1. **warm-up**: the operator records ``warmup`` demonstrations; ACT is trained on them (the base
   policy, Algorithm 1's pi_1 on D0);
2. **baseline**: ``added`` more demonstrations, and a policy trained from scratch on all of them;
3. **copilot**: the base policy is deployed; the operator watches and takes over (HG-DAgger gating,
   :class:`~sim.operator.Gate`), each takeover recorded as a clip, until ``added`` trajectories
   carry an intervention; every ``K`` clips (``finetune_every``; 0: once, at the end) the policy
   is fine-tuned on D0 plus the clips so far and redeployed;
4. **evaluation**: the three policies on the same ``rollouts`` seeds, per stage. A policy that has
   not finished stage 1 within its time is reset to the start of stage 2 by the operator (who
   takes over, completes the grasp and hands back), so stage 2 is scored anyway; "total" is both
   stages by the policy alone;
5. **operator time**: the seconds the operator was in control while collecting the added data.

It writes ``DIR/results.json`` and prints the tables in the layout of the paper's Tables I and
III. Data, checkpoints and an episode log stay under ``DIR``.

Seeds: episode ``i`` of a stream (demos, copilot rollouts, evaluation) has the seed
``SeedSequence([seed, stream, i])``: the scene's randomisation and the operator's noise follow
from it, so every policy is evaluated on the same scenes.

The alpha study (:func:`run_alpha_study`, ``copilot experiment alpha``) has the operator align the
gripper over the Hanoi pole at alpha 2.0 and at 0.5 with the same hand noise, and measures the
lateral and forward RMS deviation in the alignment phase, from the first zero crossing of the
lateral velocity.
"""

from __future__ import annotations

import asyncio
import math
import os
import shutil
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import h5py
import mujoco
import numpy as np
from numpy.typing import NDArray

from copilot import jsonio
from copilot.clock import SimClock
from copilot.config import CopilotConfig, LoopConfig, RecordingConfig
from copilot.controller import Controller
from copilot.errors import ConfigError, CopilotError, DeviceError
from copilot.geometry import Pose
from copilot.jsonio import write_json
from copilot.kinematics import RobotModel, reference_leader_urdf
from copilot.messages import Mode, OperatorAction
from copilot.policy import Policy
from sim.leader import SimLeader
from sim.mujoco_scene import SceneConfig
from sim.operator import Gate, GateConfig, HandConfig, ScriptedOperator, Takeover, operator_profile
from sim.progress import Progress
from sim.tasks import TASKS, make_task
from sim.tasks.base import Plan, Task, Waypoint

__all__ = [
    "RigConfig",
    "TrainSettings",
    "ExperimentConfig",
    "EpisodeResult",
    "Rig",
    "episode_seed",
    "collect_demo",
    "run_rollout",
    "run_experiment",
    "run_recipe_study",
    "RECIPES",
    "AlphaConfig",
    "run_alpha_study",
    "alignment_phase",
    "format_tables",
]

FloatArray = NDArray[np.float64]
STREAMS = {"demo": 1, "copilot": 2, "eval": 3, "alpha": 4}
OBS = ("state", "image")


def episode_seed(seed: int, stream: str, i: int) -> int:
    """The seed of episode ``i`` of ``stream`` ("demo", "copilot", "eval", "alpha") of run ``seed``."""
    return int(np.random.SeedSequence([int(seed), STREAMS[stream], int(i)]).generate_state(1)[0])


# ------------------------------------------------------------------------------- configuration
@dataclass(frozen=True, kw_only=True)
class RigConfig:
    """How the simulated rig runs.

    Attributes:
        control_hz: the control loop in simulated time [Hz]; its period must be a whole number of
            physics steps (1 ms).
        policy_hz: policy queries [Hz] (the ACT runner runs its model at most once per data step).
        record_hz: recording rate, hence the rate the policy's chunks step at [Hz].
        pre_steps: policy steps kept before a takeover in each clip.
        leader_home: leader joint angles where the hand starts and the workspace centre c_l is
            [rad]: a pose with room in every direction (the default shipped pose is near the top of
            the reference leader's reach).
        start_tcp: where the fingertips start, (x, y, height above the table) [m], gripper pointing
            down; the task-workspace centre c_t is there. None: above the middle of the task's
            workspace, at ``start_height``.
        start_height: height of the default start above the table [m].
        alignment_yaw: rotation of the leader's frame onto the follower's about the vertical [rad].
            None: the task's longer side along the leader's wider reach (a small leader at alpha
            2.0 covers about 45 cm one way and 25 cm the other).
        hand: the operator's hand.
        gate: the operator's takeover decision.
        cameras: cameras of the scene recorded and seen by an image policy (none: state only).
        image_size: (width, height) of recorded images [px].
        settle_s: a goal counts once it has held this long [s].
        stage_limits_s: (stage 1, stage 2) time a policy gets in an evaluation [s]; None: the
            task's own, times ``time_scale``.
        operator: the name of the operator profile ``hand`` and ``gate`` come from (a record;
            :meth:`with_operator` sets all three).
        time_scale: the task's time limits are multiplied by this (a slower operator's policy
            is slower too) [-].
    """

    control_hz: float = 250.0
    policy_hz: float = 50.0
    record_hz: float = 25.0
    pre_steps: int = 10
    leader_home: tuple[float, ...] = (0.0, 0.3, 0.3)
    start_tcp: tuple[float, float, float] | None = None
    start_height: float = 0.12
    alignment_yaw: float | None = None
    hand: HandConfig = field(default_factory=HandConfig)
    gate: GateConfig = field(default_factory=GateConfig)
    cameras: tuple[str, ...] = ()
    image_size: tuple[int, int] = (128, 96)
    settle_s: float = 0.3
    stage_limits_s: tuple[float, float] | None = None
    operator: str = "fast"
    time_scale: float = 1.0

    def with_operator(self, name: str) -> RigConfig:
        """This rig with the named operator profile (``sim.operator.OPERATOR_PROFILES``)."""
        p = operator_profile(name)
        return replace(self, hand=p.hand, gate=p.gate, operator=p.name, time_scale=p.time_scale)

    def demo_limit_s(self, task: Task) -> float:
        """The longest a demonstration of ``task`` may take [s]."""
        return task.demo_limit_s * self.time_scale

    def stage_limits(self, task: Task) -> tuple[float, float]:
        """(stage 1, stage 2) time a policy gets in an evaluation of ``task`` [s]."""
        if self.stage_limits_s is not None:
            return self.stage_limits_s
        a, b = task.stage_limits_s
        return a * self.time_scale, b * self.time_scale

    def __post_init__(self) -> None:
        if self.stage_limits_s is not None and not (len(self.stage_limits_s) == 2 and all(v > 0 for v in self.stage_limits_s)):
            raise ConfigError(f"RigConfig.stage_limits_s must be two times > 0 [s], got {self.stage_limits_s!r}")
        for name in ("control_hz", "policy_hz", "record_hz", "settle_s", "time_scale"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"RigConfig.{name} must be a finite number > 0, got {v!r}")
        if self.policy_hz > self.control_hz or self.record_hz > self.control_hz:
            raise ConfigError("RigConfig: policy_hz and record_hz must not exceed control_hz")
        period_ms = 1000.0 / self.control_hz
        if abs(period_ms - round(period_ms)) > 1e-9:
            raise ConfigError(f"RigConfig.control_hz: the period ({period_ms:.3f} ms) must be whole physics steps of 1 ms")
        if self.pre_steps < 0:
            raise ConfigError(f"RigConfig.pre_steps must be >= 0, got {self.pre_steps}")


@dataclass(frozen=True, kw_only=True)
class TrainSettings:
    """Training of the policies.

    Attributes:
        steps: optimiser steps of a from-scratch run (base, baseline).
        finetune_steps: optimiser steps of each fine-tune.
        batch_size: samples per step.
        lr: learning rate of a from-scratch run.
        finetune_lr: learning rate of a fine-tune (a third of it: the policy starts converged).
        sizes: ACT sizes (``policy.act.ActConfig`` fields other than joints, extra_dim, cameras).
        intervention_share: share of clip samples in each fine-tuning batch [-] ("fixed" and
            "loss_weight" recipes).
        clip_share_mode: the fine-tune recipe's clip weighting: "fixed", "proportional" or
            "loss_weight" (``policy.train.TrainConfig``).
        holdout_check: hold out ``holdout_fraction`` of the clips and demos in the final
            fine-tune and keep the policy it started from when the fine-tuned one is not better
            on them (validation L1, weighed as the batches weigh the kinds).
        holdout_fraction: that share of the episodes, per kind [-].
    """

    steps: int = 2000
    finetune_steps: int = 1000
    batch_size: int = 64
    lr: float = 3e-4
    finetune_lr: float = 1e-4
    sizes: tuple[tuple[str, Any], ...] = ()
    intervention_share: float = 0.5
    clip_share_mode: str = "fixed"
    holdout_check: bool = False
    holdout_fraction: float = 0.2

    def __post_init__(self) -> None:
        from policy.train import CLIP_SHARE_MODES

        if self.clip_share_mode not in CLIP_SHARE_MODES:
            raise ConfigError(f"clip_share_mode: must be one of {', '.join(CLIP_SHARE_MODES)}, got {self.clip_share_mode!r}")
        if not 0.0 < self.holdout_fraction < 1.0:
            raise ConfigError(f"holdout_fraction: must be in (0, 1), got {self.holdout_fraction!r}")

    def config(self, *, steps: int, seed: int, finetune: bool = False) -> Any:
        from policy.train import TrainConfig

        lr = self.finetune_lr if finetune else self.lr
        held = finetune and self.holdout_check
        return TrainConfig(
            steps=steps,
            batch_size=self.batch_size,
            lr=lr,
            seed=seed,
            threads=1,
            val_fraction=self.holdout_fraction if held else 0.0,
            val_every=0,
            log_every=max(1, min(50, steps)),
            intervention_share=self.intervention_share,
            clip_share_mode=self.clip_share_mode,
            device="cpu",
        )

    @property
    def recipe(self) -> str:
        """The fine-tune recipe's name ("fixed", "proportional+holdout", ...)."""
        return self.clip_share_mode + ("+holdout" if self.holdout_check else "")


@dataclass(frozen=True, kw_only=True)
class ExperimentConfig:
    """The experiment (``copilot experiment``).

    Attributes:
        task: a task name (``sim.tasks.TASKS``).
        warmup: demonstrations of the base policy.
        added: trajectories added by each method (full demos, or rollouts with interventions).
        rollouts: evaluation rollouts per policy.
        seed: the run's seed.
        obs: "state" (object state from the simulation) or "image" (the rig's cameras).
        finetune_every: K of Algorithm 1: fine-tune after this many clips (0: once, at the end).
        max_copilot_rollouts: give up collecting after this many rollouts (0: 5 x added).
        workers: processes for training and evaluation (1: all in this one).
        leader: the leader the demonstrations are recorded through: "sim" (lockstep simulated
            time) or "emulated" (the serial driver and the firmware emulator, in real time); the
            rollouts run in lockstep either way.
        rig: the simulated rig.
        train: training settings.
        out: the output directory.
    """

    task: str
    warmup: int = 20
    added: int = 20
    rollouts: int = 50
    seed: int = 0
    obs: str = "state"
    finetune_every: int = 0
    max_copilot_rollouts: int = 0
    workers: int = 2
    leader: str = "sim"
    rig: RigConfig = field(default_factory=RigConfig)
    train: TrainSettings = field(default_factory=TrainSettings)
    out: str = "runs/experiment"

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ConfigError(f"task: unknown {self.task!r}; known: {', '.join(TASKS)}")
        if self.leader not in ("sim", "emulated"):
            raise ConfigError(f"leader: must be sim or emulated, got {self.leader!r}")
        if self.obs not in OBS:
            raise ConfigError(f"obs: must be one of {', '.join(OBS)}, got {self.obs!r}")
        for name in ("warmup", "added", "rollouts", "workers"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ConfigError(f"{name}: must be an integer >= 1, got {getattr(self, name)!r}")
        for name in ("finetune_every", "max_copilot_rollouts"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 0):
                raise ConfigError(f"{name}: must be an integer >= 0, got {getattr(self, name)!r}")
        if self.obs == "image" and not self.rig.cameras:
            object.__setattr__(self, "rig", replace(self.rig, cameras=("agentview", "wrist")))


# ------------------------------------------------------------------------------------ the rig
def _rotation_between(a: FloatArray, b: FloatArray) -> FloatArray:
    """The smallest rotation taking unit vector ``a`` onto unit vector ``b``."""
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-9:  # opposite: half a turn about any axis normal to a
        n = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        n /= np.linalg.norm(n)
        return 2 * np.outer(n, n) - np.eye(3)
    k = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + k + k @ k / (1 + c)


class Rig:
    """What every episode of one task shares: the robot models, the start pose, the configuration.

    Args:
        task: the task's name.
        cfg: the rig configuration.
        base: the controller configuration to start from (the follower's URDF and frames; the
            leader's home, the follower's home and the loop rates are the rig's).
    """

    def __init__(self, task: str, cfg: RigConfig | None = None, base: CopilotConfig | None = None) -> None:
        if task not in TASKS:
            raise ConfigError(f"unknown task {task!r}; known: {', '.join(TASKS)}")
        self.task = task
        self.cfg = cfg or RigConfig()
        base = base or CopilotConfig()
        self.follower_model = RobotModel(base.follower.urdf, base.follower.ee_frame)
        self.leader_model = RobotModel(base.leader.urdf or reference_leader_urdf(), base.leader.ee_frame)
        self.scene = SceneConfig()
        if abs(1.0 / self.cfg.control_hz - round(1.0 / self.cfg.control_hz / self.scene.timestep) * self.scene.timestep) > 1e-12:
            raise ConfigError(
                f"control_hz {self.cfg.control_hz}: its period must be whole physics steps of {self.scene.timestep} s"
            )
        self.start_q = self._start_pose(base)
        yaw = self.cfg.alignment_yaw if self.cfg.alignment_yaw is not None else self._alignment_yaw()
        c, s_ = math.cos(yaw), math.sin(yaw)
        alignment = ((c, -s_, 0.0), (s_, c, 0.0), (0.0, 0.0, 1.0))
        self.copilot = replace(
            base,
            map=replace(base.map, alignment=alignment),
            leader=replace(base.leader, home=tuple(self.cfg.leader_home)),
            follower=replace(base.follower, home=tuple(float(v) for v in self.start_q)),
            loops=LoopConfig(
                control_hz=self.cfg.control_hz,
                policy_hz=self.cfg.policy_hz,
                stats_hz=min(base.loops.stats_hz, self.cfg.control_hz),
            ),
        )

    def _alignment_yaw(self) -> float:
        """0, or a quarter turn when the task is longer forward than sideways and the leader
        reaches farther sideways than forward (around its home)."""
        ws = make_task(self.task).workspace
        if ws.x[1] - ws.x[0] <= ws.y[1] - ws.y[0]:
            return 0.0
        lm = self.leader_model
        home = np.asarray(self.cfg.leader_home, dtype=np.float64)
        c = lm.fk(home).position

        def reach(d: FloatArray) -> float:
            out = 0.0
            for k in range(1, 31):
                if not lm.ik_position(c + 0.01 * k * d, home).converged:
                    break
                out = 0.01 * k
            return out

        ex, ey = np.eye(3)[0], np.eye(3)[1]
        forward = min(reach(ex), reach(-ex))
        sideways = min(reach(ey), reach(-ey))
        # Leader +y onto follower +x: the hand's wider range runs along the task's longer side.
        return -math.pi / 2 if sideways > forward else 0.0

    def _start_pose(self, base: CopilotConfig) -> FloatArray:
        """Joints with the fingertips at ``start_tcp`` and the gripper pointing straight down."""
        from sim.mujoco_scene import build_follower_scene, scene_layout

        task = make_task(self.task)
        model = build_follower_scene(self.follower_model, replace(self.scene, extend=task))
        task.attach(model, scene_layout(model, self.follower_model))
        if self.cfg.start_tcp is None:
            ws = task.workspace
            self.start_tcp = (0.5 * (ws.x[0] + ws.x[1]), 0.5 * (ws.y[0] + ws.y[1]), self.cfg.start_height)
        else:
            self.start_tcp = tuple(self.cfg.start_tcp)
        g = task.gripper
        assert g is not None
        home = np.asarray(base.follower.home, dtype=np.float64)
        r0 = self.follower_model.fk(home).rotation
        approach = r0 @ (g.tcp / np.linalg.norm(g.tcp))
        r = _rotation_between(approach, np.array([0.0, 0.0, -1.0])) @ r0
        x, y, h = self.start_tcp
        ee = np.array([x, y, task.table_z + h]) - r @ g.tcp
        res = self.follower_model.ik(Pose.of(ee, r), home, restarts=8)
        if not res.converged:
            raise ConfigError(
                f"start_tcp {self.start_tcp}: the follower cannot reach it pointing down ({1000 * res.pos_err:.1f} mm off)"
            )
        return res.q

    @property
    def physics_steps(self) -> int:
        """Physics steps per control tick."""
        return int(round(1.0 / self.cfg.control_hz / self.scene.timestep))


# ------------------------------------------------------------------------------------ episodes
@dataclass(frozen=True, kw_only=True)
class EpisodeResult:
    """One episode.

    Attributes:
        kind: "demo", "eval" or "copilot".
        seed: its seed.
        stage1: stage 1 achieved (in an evaluation: by the policy, in time).
        stage2: stage 2 achieved (in an evaluation: by the policy, in time, after a reset if stage
            1 failed).
        done: the task was complete at the end (by whoever).
        sim_s: simulated duration [s].
        operator_s: time the operator was in control [s].
        takeovers: the interventions, in order.
        files: recorded files (demos, clips).
        wall_s: wall time of the episode [s].
        notes: what else happened (a failed reset, a fault).
    """

    kind: str
    seed: int
    stage1: bool
    stage2: bool
    done: bool
    sim_s: float
    operator_s: float
    takeovers: tuple[Takeover, ...] = ()
    files: tuple[str, ...] = ()
    wall_s: float = 0.0
    notes: str = ""

    @property
    def total(self) -> bool:
        """Both stages by the policy alone."""
        return self.stage1 and self.stage2

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["takeovers"] = [asdict(t) for t in self.takeovers]
        return d


def _operator_for(
    rig: Rig,
    task: Task,
    data: mujoco.MjData,
    controller: Callable[[], Controller | None],
    seed: int,
    *,
    planner: Callable[[mujoco.MjData], Plan] | None = None,
    refresh: Callable[[], object] | None = None,
) -> ScriptedOperator:
    """The scripted operator of an episode: it presses keys through, and watches the gripper
    command of, the controller that ``controller()`` returns (built after the operator)."""
    cfg = rig.copilot

    def send(action: OperatorAction, value: float | None) -> None:
        c = controller()
        assert c is not None, "the operator acts before the controller exists"
        c.send(action, value, origin="operator")

    def gripper_cmd() -> float:
        c = controller()
        cmd = c.bus.follower_command.latest() if c is not None else None
        return float(cmd.gripper) if cmd is not None else 0.0

    return ScriptedOperator(
        task,
        data,
        send,
        alignment=np.asarray(cfg.map.alignment),
        gripper_cmd=gripper_cmd,
        alpha=cfg.map.alpha,
        config=rig.cfg.hand,
        rng=np.random.default_rng([seed, 7]),
        planner=planner,
        refresh=refresh,
    )


class _Episode:
    """One episode's world: scene, devices, operator, controller, recorder and cameras."""

    def __init__(
        self,
        rig: Rig,
        seed: int,
        *,
        policy: Policy | None,
        root: Path | None,
        planner: Callable[[mujoco.MjData], Plan] | None = None,
    ) -> None:
        from sim.mujoco_follower import MujocoFollower

        self.rig, self.seed = rig, seed
        self.clock = SimClock(start_ns=0)
        self.task: Task = make_task(rig.task)
        self.follower = MujocoFollower(
            rig.follower_model, scene=replace(rig.scene, extend=self.task), q0=rig.start_q, realtime=False, clock=self.clock
        )
        self.policy = policy
        self.root = root
        self.planner = planner
        self.extras: dict[int, FloatArray] = {}
        self.t_s = 0.0
        self._tick = 0
        self._record_every = max(1, int(round(rig.cfg.control_hz / rig.cfg.record_hz)))
        self._decide_every = max(1, int(round(rig.cfg.control_hz / rig.cfg.hand.decision_hz)))
        self.logic: Callable[[float], None] = lambda t: None
        self.cameras: list[Any] = []
        self.recorder: Any = None

    async def setup(self) -> None:
        rig, cfg = self.rig, self.rig.copilot
        await self.follower.connect()
        data = self.follower.data
        self.task.attach(self.follower.model, self.follower.layout)
        self.layout = self.task.reset(data, np.random.default_rng(self.seed))
        self.controller: Controller | None = None
        self.operator = _operator_for(rig, self.task, data, lambda: self.controller, self.seed, planner=self.planner)
        leader = SimLeader(self.rig.leader_model, self.operator, np.asarray(cfg.leader.home, dtype=np.float64), clock=self.clock)
        policy = self.policy
        if policy is None:
            from policy.replay import ReplayPolicy

            policy = ReplayPolicy()
        controller = Controller(
            cfg,
            leader=leader,
            follower=self.follower,
            leader_model=rig.leader_model,
            follower_model=rig.follower_model,
            policy=policy,
            clock=self.clock,
            stats_window=1000,
        )
        self.controller = controller
        self.gate = Gate(self.operator, self.operator.send, rig.cfg.gate)
        policy.attach(controller.bus if rig.cfg.cameras else None, extra=lambda: self.task.extra(data))
        if rig.cfg.cameras:
            from sim.mujoco_camera import MujocoCamera

            w, h = rig.cfg.image_size
            self.cameras = [MujocoCamera(self.follower, name, width=w, height=h) for name in rig.cfg.cameras]
            for cam in self.cameras:
                await cam.connect()
        if self.root is not None:
            from copilot.recording.recorder import Recorder
            from copilot.recording.writer import CameraSpec

            rec = RecordingConfig(dir=str(self.root), task=rig.task, rate_hz=rig.cfg.record_hz, pre_steps=rig.cfg.pre_steps)
            specs = [CameraSpec(name=c.name, width=c.width, height=c.height) for c in self.cameras]
            self.recorder = Recorder(
                controller.bus,
                rec,
                follower_model=rig.follower_model,
                leader_model=rig.leader_model,
                cameras=specs,
                clock=self.clock,
                root=self.root,
                sim=True,
                session_id=f"{rig.task}-{self.seed}",
            )
            self.recorder.start()

    async def _advance(self, dt: float) -> None:
        self.follower.step(self.rig.physics_steps)
        self._tick += 1
        self.t_s = self._tick / self.rig.cfg.control_hz
        if self._tick % self._record_every == 0 and (self.cameras or self.recorder is not None):
            await self._sample()
        if self._tick % self._decide_every == 0:
            self.logic(self.t_s)

    async def _sample(self) -> None:
        t_ns = self.clock.now_ns()
        for cam in self.cameras:
            self.controller.bus.camera.publish(await cam.read())
        if self.recorder is not None:
            self.extras[t_ns] = self.task.extra(self.follower.data)
            self.recorder.step(t_ns)

    async def run(self, horizon_s: float) -> None:
        await self.controller.run_lockstep(horizon_s, self._advance)

    async def finish(self) -> tuple[str, ...]:
        """Close the recorder and cameras; returns the files written, with ``obs/extra`` added."""
        for cam in self.cameras:
            await cam.close()
        if self.recorder is None:
            return ()
        await self.recorder.aclose()
        files = tuple(str(p) for p in self.recorder.counters.files)
        for f in files:
            _add_extra(Path(f), self.extras, len(self.task.extra_names))
        return files

    def stop(self) -> None:
        self.controller.stop()


def _add_extra(path: Path, extras: dict[int, FloatArray], k: int) -> None:
    """Write ``obs/extra`` (N, k) into a closed episode file, matched to its steps by ``time_ns``.

    The recorder samples the bus, where the simulation's object state has no topic; the episode
    logs the state at each recording step and adds it here. The file is marked incomplete while
    it is edited, so a crash in between cannot leave a whole-looking file with half an edit.
    """
    with h5py.File(path, "r+") as h:
        t = np.asarray(h["time_ns"])
        missing = [int(x) for x in t if int(x) not in extras]
        if missing:
            raise CopilotError(f"{path}: no object state logged for {len(missing)} of its steps (first at {missing[0]} ns)")
        rows = np.array([extras[int(x)] for x in t], dtype=np.float64).reshape(len(t), k)
        complete = bool(h.attrs.get("complete", True))
        h.attrs["complete"] = False
        h.flush()
        if "obs/extra" in h:
            del h["obs/extra"]
        h.create_dataset(
            "obs/extra", data=rows, chunks=(max(1, min(256, len(t))), max(1, k)) if len(t) else None, fletcher32=bool(len(t))
        )
        h.attrs["complete"] = complete
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class _Goal:
    """Latches the task's stages and says when the goal has held for ``settle_s``."""

    def __init__(self, task: Task, data: mujoco.MjData, settle_s: float) -> None:
        self.task, self.data, self.settle_s = task, data, settle_s
        self.stage1 = False
        self._since: float | None = None

    def update(self, t_s: float) -> bool:
        s1, s2 = self.task.stages(self.data)
        self.stage1 |= s1
        if not s2:
            self._since = None
            return False
        if self._since is None:
            self._since = t_s
        return t_s - self._since >= self.settle_s


def _remove(files: Iterable[str]) -> None:
    for f in files:
        try:
            Path(f).unlink()
        except OSError:
            pass


async def _demo(rig: Rig, seed: int, root: Path | None) -> EpisodeResult:
    t0 = time.perf_counter()
    ep = _Episode(rig, seed, policy=None, root=root)
    await ep.setup()
    goal = _Goal(ep.task, ep.follower.data, rig.cfg.settle_s)
    out: dict[str, Any] = {"done": False}

    def logic(t: float) -> None:
        if not ep.operator.driving:
            ep.operator.engage()
            ep.controller.send(OperatorAction.RESUME, origin="operator")
            if ep.recorder is not None:
                ep.recorder.start_demo()
        if goal.update(t):
            out["done"] = True
            if ep.recorder is not None:
                ep.recorder.stop_demo("goal reached")
            ep.stop()

    ep.logic = logic
    await ep.run(rig.cfg.demo_limit_s(ep.task))
    files = await ep.finish()
    if not out["done"]:
        _remove(files)  # a failed demonstration is thrown away, as a person would
        files = ()
    return EpisodeResult(
        kind="demo",
        seed=seed,
        stage1=goal.stage1,
        stage2=out["done"],
        done=out["done"],
        sim_s=ep.t_s,
        operator_s=ep.t_s,
        files=files,
        wall_s=time.perf_counter() - t0,
    )


def collect_demo(rig: Rig, seed: int, root: str | Path | None = None, *, leader: str = "sim") -> EpisodeResult:
    """One scripted demonstration through the leader, recorded under ``root`` (kept if it succeeds).

    ``leader`` "sim": the simulated leader in lockstep simulated time; "emulated": the serial
    driver against the firmware emulator on a pseudo-terminal, with the follower's physics in its
    own process, in real time (the path of a person's demonstration, byte for byte).
    """
    out = Path(root) if root is not None else None
    if leader == "sim":
        return asyncio.run(_demo(rig, seed, out))
    if leader == "emulated":
        return asyncio.run(_demo_realtime(rig, seed, out))
    raise ConfigError(f"leader: must be sim or emulated, got {leader!r}")


class _Mirror:
    """A copy of a realtime follower's scene state for the task's checks (one per thread that
    looks: MuJoCo data is not to be shared between threads)."""

    def __init__(self, follower: Any) -> None:
        self.follower = follower
        self.model = follower.model
        self.data = mujoco.MjData(self.model)

    def refresh(self) -> mujoco.MjData:
        """The latest state; the previous one while the physics process is mid-write (a torn
        snapshot on a busy machine), so that a person's look never fails."""
        try:
            _, _, qpos = self.follower.qpos()
        except DeviceError:
            if not self.follower.connected:
                raise
            return self.data
        self.data.qpos[:] = qpos
        mujoco.mj_forward(self.model, self.data)
        return self.data


async def _demo_realtime(rig: Rig, seed: int, root: Path | None) -> EpisodeResult:
    from copilot.clock import MONOTONIC
    from copilot.recording.recorder import Recorder
    from policy.replay import ReplayPolicy
    from sim.emulators.emulated_leader import emulated_leader
    from sim.mujoco_follower import MujocoFollower

    t0 = time.perf_counter()
    cfg = rig.copilot
    task = make_task(rig.task)
    task.preset(task.sample(np.random.default_rng(seed)))  # the scene is built in the physics process
    follower = MujocoFollower(rig.follower_model, scene=replace(rig.scene, extend=task), q0=rig.start_q, realtime=True)
    await follower.connect()
    task.attach(follower.model, follower.layout)
    eyes, ours = _Mirror(follower), _Mirror(follower)  # the operator looks from the emulator's thread
    ref: dict[str, Controller] = {}
    op = _operator_for(rig, task, eyes.data, lambda: ref.get("c"), seed, refresh=eyes.refresh)
    leader = emulated_leader(cfg, rig.leader_model, operator=op, seed=seed)
    controller = ref["c"] = Controller(
        cfg,
        leader=leader,
        follower=follower,
        leader_model=rig.leader_model,
        follower_model=rig.follower_model,
        policy=ReplayPolicy(),
        clock=MONOTONIC,
    )
    recorder = None
    if root is not None:
        rec = RecordingConfig(dir=str(root), task=rig.task, rate_hz=rig.cfg.record_hz, pre_steps=rig.cfg.pre_steps)
        recorder = Recorder(
            controller.bus,
            rec,
            follower_model=rig.follower_model,
            leader_model=rig.leader_model,
            clock=MONOTONIC,
            root=root,
            sim=True,
            session_id=f"{rig.task}-{seed}-emulated",
        )
        recorder.start()
    goal = _Goal(task, ours.data, rig.cfg.settle_s)
    extras: dict[int, FloatArray] = {}
    out = {"done": False, "t_s": 0.0, "resumed": 0.0}

    async def logic() -> None:
        from copilot.timing import PeriodicTimer

        start = time.monotonic()
        with PeriodicTimer(1.0 / rig.cfg.record_hz) as timer:
            while not controller.stopping.is_set():
                await timer.tick()
                if controller.stopping.is_set():
                    break  # the controller is shutting down: the follower may be closed already
                t_ns = MONOTONIC.now_ns()
                t_s = time.monotonic() - start
                data = ours.refresh()
                if not op.driving and controller.bus.leader_state.latest() is not None:
                    op.engage()
                    controller.send(OperatorAction.RESUME, origin="operator")
                    if recorder is not None:
                        recorder.start_demo()
                elif op.driving and controller.mode is Mode.HOLD and t_s - out["resumed"] > 0.5:
                    # A stall of the busy machine tripped the watchdog: the person sees the
                    # follower stop and resumes, as the console's resume key does.
                    controller.send(OperatorAction.RESUME, origin="operator")
                    out["resumed"] = t_s
                if recorder is not None:
                    extras[t_ns] = task.extra(data)
                    recorder.step(t_ns)
                out["t_s"] = t_s
                if goal.update(t_s):
                    out["done"] = True
                    if recorder is not None:
                        recorder.stop_demo("goal reached")
                    controller.stop()

    runner = asyncio.create_task(logic())
    # The episode's logic failing must end the run, not leave the controller going on alone.
    runner.add_done_callback(lambda t: controller.stop() if not t.cancelled() and t.exception() else None)
    try:
        await controller.run(rig.cfg.demo_limit_s(task))
    finally:
        runner.cancel()
        (err,) = await asyncio.gather(runner, return_exceptions=True)
    if isinstance(err, BaseException) and not isinstance(err, asyncio.CancelledError):
        raise err
    files: tuple[str, ...] = ()
    if recorder is not None:
        await recorder.aclose()
        files = tuple(str(p) for p in recorder.counters.files)
        for f in files:
            _add_extra(Path(f), extras, len(task.extra_names))
    if not out["done"]:
        _remove(files)
        files = ()
    holds = [r for r, _ in controller.metrics.holds if r != "shutdown"]
    return EpisodeResult(
        kind="demo",
        seed=seed,
        stage1=goal.stage1,
        stage2=out["done"],
        done=out["done"],
        sim_s=out["t_s"],
        operator_s=out["t_s"],
        files=files,
        wall_s=time.perf_counter() - t0,
        notes="; ".join(holds),
    )


async def _rollout(rig: Rig, policy: Policy, seed: int, mode: str, root: Path | None) -> EpisodeResult:
    t0 = time.perf_counter()
    ep = _Episode(rig, seed, policy=policy, root=root)
    await ep.setup()
    task, gate, op = ep.task, ep.gate, ep.operator
    goal = _Goal(task, ep.follower.data, rig.cfg.settle_s)
    t1, t2 = rig.cfg.stage_limits(task)
    st: dict[str, Any] = {"phase": "start", "s1": False, "s2": False, "t2": 0.0, "done": False, "notes": ""}
    reset_limit = rig.cfg.demo_limit_s(task)

    def logic(t: float) -> None:
        if st["phase"] == "start":
            ep.controller.send(OperatorAction.RESUME, origin="experiment")
            ep.controller.send(OperatorAction.HAND_BACK, origin="experiment")
            gate.start(t)
            st["phase"] = "s1" if mode == "eval" else "copilot"
            return
        reached = goal.update(t)
        if mode == "copilot":
            gate.update(t)
            if reached:
                st["done"] = True
                ep.stop()
            elif gate.gave_up_s is not None:
                st["notes"] = f"the operator gave up and reset the scene: {gate.gave_up_why}"
                ep.stop()
            return
        if st["phase"] == "s1":
            if goal.stage1 or reached:
                st["s1"], st["phase"], st["t2"] = True, "s2", t
            elif t >= t1:
                # The paper's protocol: a failed stage 1 is put right by the operator, and stage 2
                # is still scored from there.
                op.perceive(t)
                gate.take_over(t, "stage 1 failed: reset to the start of stage 2")
                st["phase"], st["t_reset"] = "reset", t
        elif st["phase"] == "reset":
            gate.update(t)
            if not op.driving:
                st["phase"], st["t2"] = "s2", t
            elif t - st["t_reset"] > reset_limit:
                st["notes"] = "the operator could not reset stage 1"
                ep.stop()
        if st["phase"] == "s2":
            if reached:
                st["s2"], st["done"] = True, True
                ep.stop()
            elif t - st["t2"] >= t2:
                ep.stop()

    ep.logic = logic
    horizon = t1 + t2 + reset_limit + 1.0 if mode == "eval" else t1 + t2 + 2 * reset_limit
    await ep.run(horizon)
    files = await ep.finish()
    if gate.gave_up_mid_takeover and files and "clips" in Path(files[-1]).parts:
        # The clip of the takeover given up shows a failed mend, not a correction: not training data.
        _remove(files[-1:])
        files = files[:-1]
    done = st["done"] or goal.update(ep.t_s)
    if mode == "copilot":
        st["s1"], st["s2"] = goal.stage1, done
    return EpisodeResult(
        kind=mode,
        seed=seed,
        stage1=st["s1"],
        stage2=st["s2"],
        done=done,
        sim_s=ep.t_s,
        operator_s=gate.operator_time_s(ep.t_s),
        takeovers=tuple(gate.takeovers),
        files=files,
        wall_s=time.perf_counter() - t0,
        notes=st["notes"],
    )


def run_rollout(rig: Rig, policy: Policy, seed: int, *, mode: str = "eval", root: str | Path | None = None) -> EpisodeResult:
    """One policy rollout: ``mode`` "eval" (per-stage scoring with the stage-1 reset) or "copilot"
    (the operator gates and corrects; takeover clips are recorded under ``root``)."""
    if mode not in ("eval", "copilot"):
        raise ConfigError(f"mode: must be eval or copilot, got {mode!r}")
    return asyncio.run(_rollout(rig, policy, seed, mode, Path(root) if root is not None else None))


# ------------------------------------------------------------------------------ worker jobs
def _act_policy(checkpoint: str | Path) -> Policy:
    from policy.runner import ActPolicy

    # In this process: lockstep runs have no control loop to protect from the model's GIL use.
    return ActPolicy(checkpoint, inference="thread", threads=1)


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def _train_job(
    data: list[str], out: str, steps: int, settings: TrainSettings, seed: int, sizes: dict[str, Any], init: str | None
) -> dict[str, Any]:
    from policy.train import train

    t0 = time.perf_counter()
    cfg = settings.config(steps=steps, seed=seed, finetune=init is not None)
    r = train(data, out, cfg=cfg, sizes=None if init else sizes, init=init)
    return {
        "path": str(r.path),
        "steps": r.steps,
        "first_loss": r.first_loss,
        "train_loss": r.train_loss,
        "val_loss": _finite(r.val_loss),
        "val_loss_before": _finite(r.val_loss_before),
        "seconds": time.perf_counter() - t0,
        "demos": r.demos,
        "clips": r.clips,
        "samples_per_s": r.samples_per_s,
    }


def _finite(x: float) -> float | None:
    """A figure for strict JSON: None for NaN or inf."""
    return float(x) if math.isfinite(x) else None


def _holdout_verdict(ft: dict[str, Any], start: str) -> tuple[str, str]:
    """(the checkpoint to deploy, why) after a fine-tune checked on held-out clips and demos:
    the fine-tuned one unless it is worse than the policy it started from."""
    before, after = ft.get("val_loss_before"), ft.get("val_loss")
    if before is None or after is None:
        return ft["path"], "no held-out samples: the fine-tuned policy is kept"
    if after > before:
        return start, f"held-out L1 {after:.4f} > {before:.4f} before: the base policy is kept"
    return ft["path"], f"held-out L1 {after:.4f} <= {before:.4f} before: the fine-tuned policy is deployed"


_WORKER_RIGS: dict[tuple[str, str, str], tuple[Rig, Policy]] = {}  # a worker's rig and policy, kept between jobs


def _copilot_job(task: str, rig_cfg: RigConfig, checkpoint: str, seed: int, root: str) -> tuple[EpisodeResult, str]:
    """One copilot rollout of a fixed policy in a worker process (its clips under ``root``). The
    rig and the policy stay loaded for the worker's next rollout of the same run."""
    key = (task, repr(rig_cfg), checkpoint)
    if key not in _WORKER_RIGS:
        for _, old in _WORKER_RIGS.values():
            old.close()
        _WORKER_RIGS.clear()
        _WORKER_RIGS[key] = (Rig(task, rig_cfg), _act_policy(checkpoint))
    rig, policy = _WORKER_RIGS[key]
    return run_rollout(rig, policy, seed, mode="copilot", root=root), str(policy.version)


def _eval_job(task: str, rig_cfg: RigConfig, checkpoint: str, seeds: list[int]) -> list[EpisodeResult]:
    rig = Rig(task, rig_cfg)
    policy = _act_policy(checkpoint)
    try:
        return [run_rollout(rig, policy, s, mode="eval") for s in seeds]
    finally:
        policy.close()


# ------------------------------------------------------------------------------ the protocol
def _pct(values: Sequence[bool]) -> float:
    return round(100.0 * sum(values) / len(values), 1) if values else 0.0


def _scores(results: Sequence[EpisodeResult]) -> dict[str, float]:
    return {
        "stage1": _pct([r.stage1 for r in results]),
        "stage2": _pct([r.stage2 for r in results]),
        "total": _pct([r.total for r in results]),
    }


class _Jobs:
    """Training and evaluation jobs in worker processes (or inline with one worker)."""

    def __init__(self, workers: int) -> None:
        import multiprocessing as mp

        self.pool = (
            ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_init_worker)
            if workers > 1
            else None
        )

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        if self.pool is not None:
            from copilot.shutdown import SHUTDOWN, Interrupted

            # A stop signal inside submit() could leave the pool's manager thread created but
            # not started, and the shutdown after it would fail: the signal waits for the block.
            with SHUTDOWN.deferring():
                fut = self.pool.submit(fn, *args)
            if SHUTDOWN.signum is not None:
                raise Interrupted(SHUTDOWN.signum)
            return fut
        f: Future = Future()
        try:
            f.set_result(fn(*args))
        except BaseException as err:  # noqa: BLE001 - handed to the caller through the future
            f.set_exception(err)
        return f

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)

    def abort(self) -> None:
        """End the workers now (a stop signal, a failure): a running training or evaluation job
        is not waited for. Its checkpoint is written to a temporary and renamed when whole, so
        nothing half-written is left under a checkpoint's name."""
        if self.pool is not None:
            for proc in list((getattr(self.pool, "_processes", None) or {}).values()):
                if proc.is_alive():
                    proc.terminate()
            try:
                self.pool.shutdown(wait=True, cancel_futures=True)
            except RuntimeError:
                pass  # a pool stopped half-way through its start: its workers are ended above
            self.pool = None


def _collect_demos(
    rig: Rig, cfg: ExperimentConfig, count: int, start: int, root: Path, progress: Progress, key: str, log: list[dict[str, Any]]
) -> tuple[list[EpisodeResult], int]:
    """``count`` successful demos from demo seeds ``start``...; failures are retried with new seeds."""
    kept: list[EpisodeResult] = []
    i = start
    limit = start + 3 * count + 5
    while len(kept) < count:
        if i >= limit:
            raise CopilotError(f"{cfg.task}: only {len(kept)} of {count} scripted demonstrations succeeded in {i - start} tries")
        r = collect_demo(rig, episode_seed(cfg.seed, "demo", i), root, leader=cfg.leader)
        log.append(r.to_dict() | {"index": i})
        i += 1
        if r.done:
            kept.append(r)
            progress.advance(key, info=f"{r.sim_s:.1f} s")
        else:
            progress.advance(key, 0, info=f"attempt failed ({i - start - len(kept)} so far)")
    return kept, i


def run_experiment(cfg: ExperimentConfig, *, progress: bool = True, echo: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the whole protocol; writes ``<out>/results.json`` and returns what it holds."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    data = out / "data"
    ckpt = out / "checkpoints"
    ckpt.mkdir(parents=True, exist_ok=True)
    rig = Rig(cfg.task, cfg.rig)
    sizes = dict(cfg.train.sizes)
    if cfg.rig.cameras:
        sizes["cameras"] = tuple(cfg.rig.cameras)
    log: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    jobs = _Jobs(cfg.workers)
    timings: dict[str, float] = {}
    try:
        with Progress(progress) as bar:
            bar.add("warmup", "warm-up demos", cfg.warmup)
            bar.add("base", "train base policy", 1)
            bar.add("added", "added demos (baseline)", cfg.added)
            bar.add("full", "train baseline policy", 1)
            bar.add("copilot", "copilot rollouts", cfg.added)
            bar.add("finetune", "fine-tune (copilot)", 1)
            bar.add("eval", "evaluate 3 policies", 3 * cfg.rollouts)
            t = time.perf_counter()
            bar.start("warmup")
            # The demos of both sets live under one folder: a trainer given several folders names
            # each file relative to its own folder, and two recorders both start at demo_000001.
            warm, nxt = _collect_demos(rig, cfg, cfg.warmup, 0, data / "demos" / "warmup", bar, "warmup", log)
            timings["warmup_demos_s"] = time.perf_counter() - t
            bar.done("warmup", f"{timings['warmup_demos_s']:.0f} s wall")
            bar.start("base", "in a worker process")
            base_f = jobs.submit(
                _train_job,
                [str(data / "demos" / "warmup")],
                str(ckpt / "base.pt"),
                cfg.train.steps,
                cfg.train,
                cfg.seed,
                sizes,
                None,
            )
            t = time.perf_counter()
            bar.start("added")
            added, _ = _collect_demos(rig, cfg, cfg.added, nxt, data / "demos" / "added", bar, "added", log)
            timings["added_demos_s"] = time.perf_counter() - t
            bar.done("added", f"{timings['added_demos_s']:.0f} s wall")
            bar.start("full", "in a worker process")
            full_f = jobs.submit(
                _train_job, [str(data / "demos")], str(ckpt / "base_full.pt"), cfg.train.steps, cfg.train, cfg.seed, sizes, None
            )
            base = base_f.result()
            bar.done("base", f"loss {base['train_loss']:.3f}, {base['seconds']:.0f} s")
            t = time.perf_counter()
            copilot_res, ft = _copilot(rig, cfg, base["path"], data, ckpt, jobs, bar, log)
            timings["copilot_s"] = time.perf_counter() - t
            full = full_f.result()
            bar.done("full", f"loss {full['train_loss']:.3f}, {full['seconds']:.0f} s")
            t = time.perf_counter()
            bar.start("eval")
            evals = _evaluate(cfg, {"base_warmup": base["path"], "base_full": full["path"], "copilot": ft["path"]}, jobs, bar)
            timings["evaluation_s"] = time.perf_counter() - t
            bar.done("eval", f"{timings['evaluation_s']:.0f} s wall")
    except BaseException:
        jobs.abort()  # a signal or a failure: do not wait for a job that is running
        raise
    finally:
        jobs.close()
    for name, results in evals.items():
        log += [r.to_dict() | {"policy": name} for r in results]
    interventions = [r for r in copilot_res if r.files]
    results = {
        "task": cfg.task,
        "rollouts": cfg.rollouts,
        "warmup": cfg.warmup,
        "added": cfg.added,
        "seed": cfg.seed,
        "obs": cfg.obs,
        "operator": cfg.rig.operator,
        "recipe": cfg.train.recipe,
        **provenance(),
        "base_warmup": _scores(evals["base_warmup"]),
        "base_full": _scores(evals["base_full"]),
        "copilot": _scores(evals["copilot"]),
        "collection_s": {
            "base_full": round(sum(r.operator_s for r in added), 1),
            "copilot": round(sum(r.operator_s for r in copilot_res), 1),
        },
        "details": {
            "copilot_rollouts": len(copilot_res),
            "copilot_trajectories_with_interventions": len(interventions),
            "copilot_shortfall": max(0, cfg.added - len(interventions)),
            "clips": sum(len(r.files) for r in copilot_res),
            "takeover_reasons": _reasons(copilot_res),
            "finetunes": ft["count"],
            "demo_sim_s_mean": round(float(np.mean([r.sim_s for r in warm + added])), 2),
            "train": {"base": base, "base_full": full, "copilot": ft["last"]},
            "eval_seeds": [episode_seed(cfg.seed, "eval", i) for i in range(cfg.rollouts)],
            "timings_s": {k: round(v, 1) for k, v in timings.items()} | {"total": round(time.perf_counter() - t_start, 1)},
            "config": _plain(asdict(cfg)),
        },
    }
    write_json(out / "results.json", _plain(results))
    (out / "episodes.jsonl").write_text("".join(jsonio.dumps(_plain(e)) + "\n" for e in log))
    if echo is not None:
        echo(format_tables(results))
    return results


def provenance() -> dict[str, Any]:
    """``command``: the command line that runs this; ``commit``: the source tree's git commit
    (with ``-dirty`` when it has uncommitted changes; None outside a git checkout)."""
    import shlex
    import subprocess
    import sys

    argv = ["copilot", *sys.argv[1:]] if Path(sys.argv[0]).name in ("copilot", "cli.py") else sys.argv
    root = Path(__file__).resolve().parents[1]
    commit: str | None = None
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        if head.returncode == 0:
            dirty = subprocess.run(
                ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                capture_output=True,
                text=True,
                timeout=10,
            ).stdout.strip()
            commit = head.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        commit = None
    return {"command": shlex.join(argv), "commit": commit}


def _reasons(results: Sequence[EpisodeResult]) -> dict[str, int]:
    out: dict[str, int] = {}
    for r in results:
        for t in r.takeovers:
            kind = t.reason.split(":")[0]
            out[kind] = out.get(kind, 0) + 1
    return out


def _plain(x: Any) -> Any:
    """JSON-ready data: tuples as lists, numpy scalars as numbers, dataclasses as dicts."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return x


def _copilot(
    rig: Rig,
    cfg: ExperimentConfig,
    base_ckpt: str,
    data: Path,
    ckpt: Path,
    jobs: _Jobs,
    bar: Progress,
    log: list[dict[str, Any]],
    final_finetune: bool = True,
) -> tuple[list[EpisodeResult], dict[str, Any]]:
    """Algorithm 1: deploy, intervene, record clips, fine-tune every K clips, redeploy (and,
    with ``final_finetune``, the last fine-tune on all the clips)."""
    clips_root = data / "clips"
    current = base_ckpt
    limit = cfg.max_copilot_rollouts or 5 * cfg.added
    bar.start("copilot", f"at most {limit} rollouts")
    count = 0
    last: dict[str, Any] = {}
    if cfg.finetune_every or cfg.workers < 2:
        results, current, count, last = _copilot_rollouts_redeploying(
            rig, cfg, current, data, clips_root, ckpt, jobs, bar, log, limit
        )
    else:
        results = _copilot_rollouts_parallel(cfg, current, clips_root, jobs, bar, log, limit)
    with_interventions = sum(1 for r in results if r.files)
    bar.done("copilot", f"{len(results)} rollouts, {with_interventions} corrected")
    if not any(r.files for r in results):
        # The base policy never needed help in ``limit`` rollouts: there is nothing to fine-tune on,
        # and the copilot policy is the base policy (the results say so).
        bar.done("finetune", "no clips: the base policy is kept")
        return results, {"path": current, "count": count, "last": last}
    if not final_finetune:
        return results, {"path": current, "count": count, "last": last}
    count += 1
    bar.start("finetune", cfg.train.recipe)
    last = finetune_job(cfg, data, clips_root, ckpt / "copilot.pt", current, count, jobs)
    bar.done("finetune", f"loss {last['train_loss']:.3f}, {last['seconds']:.0f} s; {last['verdict']}")
    return results, {"path": last["deployed"], "count": count, "last": last}


def _count_rollout(results: list[EpisodeResult], r: EpisodeResult, bar: Progress) -> None:
    """Account one copilot rollout, in rollout order."""
    results.append(r)
    if r.files:  # a trajectory carries an intervention once a clip of it is kept
        clips = sum(len(x.files) for x in results)
        bar.advance("copilot", info=f"{clips} clips, {sum(x.operator_s for x in results):.0f} s")
    else:
        bar.advance("copilot", 0, info=f"rollout {len(results)}: {'given up' if r.takeovers else 'no help needed'}")


def _copilot_rollouts_parallel(
    cfg: ExperimentConfig, policy_path: str, clips_root: Path, jobs: _Jobs, bar: Progress, log: list[dict[str, Any]], limit: int
) -> list[EpisodeResult]:
    """The copilot rollouts of one fixed policy (K = 0), run by the workers a few ahead and taken in
    rollout order: the same rollouts, results and stopping point as one after the other, since a
    lockstep rollout depends only on its seed and the policy. Rollouts started past the stopping
    point are discarded with their clips. Each rollout records under a folder of its own, so two
    at once never pick the same clip number."""
    ahead = 2 * cfg.workers
    pending: deque[tuple[int, Future]] = deque()
    results: list[EpisodeResult] = []
    nxt = 0
    try:
        while sum(1 for r in results if r.files) < cfg.added and len(results) < limit:
            while len(pending) < ahead and nxt < limit:
                root = clips_root / f"rollout_{nxt:03d}"
                seed = episode_seed(cfg.seed, "copilot", nxt)
                pending.append((nxt, jobs.submit(_copilot_job, cfg.task, cfg.rig, policy_path, seed, str(root))))
                nxt += 1
            i, fut = pending.popleft()
            r, version = fut.result()
            log.append(r.to_dict() | {"index": i, "policy_version": version})
            _count_rollout(results, r, bar)
    except BaseException:
        for _, fut in pending:  # a failure or a signal: the caller ends the workers
            fut.cancel()
        raise
    for _, fut in pending:
        fut.cancel()
    for i, fut in pending:  # started past the stopping point: not part of the run
        if not fut.cancelled():
            try:
                _remove(fut.result()[0].files)
            except Exception:  # noqa: BLE001 - a discarded rollout's failure is not the run's
                pass
        shutil.rmtree(clips_root / f"rollout_{i:03d}", ignore_errors=True)
    return results


def _copilot_rollouts_redeploying(
    rig: Rig,
    cfg: ExperimentConfig,
    current: str,
    data: Path,
    clips_root: Path,
    ckpt: Path,
    jobs: _Jobs,
    bar: Progress,
    log: list[dict[str, Any]],
    limit: int,
) -> tuple[list[EpisodeResult], str, int, dict[str, Any]]:
    """The copilot rollouts one after the other in this process, fine-tuning every K clips and
    redeploying (Algorithm 1 with K > 0): (results, the policy deployed last, fine-tunes, the last
    fine-tune's figures)."""
    policy = _act_policy(current)
    results: list[EpisodeResult] = []
    since = count = 0
    last: dict[str, Any] = {}
    try:
        i = 0
        while sum(1 for r in results if r.files) < cfg.added and i < limit:
            r = run_rollout(rig, policy, episode_seed(cfg.seed, "copilot", i), mode="copilot", root=clips_root)
            log.append(r.to_dict() | {"index": i, "policy_version": policy.version})
            _count_rollout(results, r, bar)
            i += 1
            since += len(r.files)
            k = cfg.finetune_every
            if k and since >= k and sum(1 for x in results if x.files) < cfg.added:
                count += 1
                out = ckpt / f"copilot_{count}.pt"
                last = jobs.submit(
                    _train_job,
                    [str(data / "demos" / "warmup"), str(clips_root)],
                    str(out),
                    cfg.train.finetune_steps,
                    cfg.train,
                    cfg.seed + count,
                    {},
                    current,
                ).result()
                current = last["path"]
                policy.close()
                policy = _act_policy(current)  # redeploy the fine-tuned policy
                since = 0
    finally:
        policy.close()
    return results, current, count, last


def finetune_job(
    cfg: ExperimentConfig, data: Path, clips_root: Path, out: Path, start: str, count: int, jobs: _Jobs
) -> dict[str, Any]:
    """The final fine-tune of the recipe in ``cfg.train`` (blocking); its figures with
    ``deployed`` (the checkpoint to evaluate) and ``verdict`` (why)."""
    last = jobs.submit(
        _train_job,
        [str(data / "demos" / "warmup"), str(clips_root)],
        str(out),
        cfg.train.finetune_steps,
        cfg.train,
        cfg.seed + count,
        {},
        start,
    ).result()
    if cfg.train.holdout_check:
        deployed, verdict = _holdout_verdict(last, start)
    else:
        deployed, verdict = last["path"], "no held-out check"
    return last | {"deployed": deployed, "verdict": verdict, "recipe": cfg.train.recipe}


def _evaluate(cfg: ExperimentConfig, checkpoints: dict[str, str], jobs: _Jobs, bar: Progress) -> dict[str, list[EpisodeResult]]:
    seeds = [episode_seed(cfg.seed, "eval", i) for i in range(cfg.rollouts)]
    per = max(1, math.ceil(len(seeds) / max(1, 2 * cfg.workers)))  # small jobs: the bar moves, the load balances
    futures: list[tuple[str, Future]] = []
    evaluated_as: dict[str, str] = {}  # checkpoint path -> the first name it is evaluated under
    evaluated: set[str] = set()
    for name, path in checkpoints.items():
        if path in evaluated_as:
            continue
        evaluated_as[path] = name
        evaluated.add(name)
        for j in range(0, len(seeds), per):
            futures.append((name, jobs.submit(_eval_job, cfg.task, cfg.rig, path, seeds[j : j + per])))
    out: dict[str, list[EpisodeResult]] = {name: [] for name in checkpoints}
    for name, path in checkpoints.items():
        if name not in evaluated:  # the same checkpoint as an earlier name (a held-out check kept the base)
            out[name] = out[evaluated_as[path]]  # the same list, filled below
            bar.advance("eval", len(seeds), info=f"{name}: same policy as {evaluated_as[path]}")
    for name, f in futures:
        res = f.result()
        out[name] += res
        bar.advance("eval", len(res), info=name)
    return out


# ------------------------------------------------------------------------------ recipe study
RECIPES: dict[str, dict[str, Any]] = {
    "fixed": {"clip_share_mode": "fixed"},
    "proportional": {"clip_share_mode": "proportional"},
    "loss_weight": {"clip_share_mode": "loss_weight"},
    "fixed+holdout": {"clip_share_mode": "fixed", "holdout_check": True},
    "proportional+holdout": {"clip_share_mode": "proportional", "holdout_check": True},
}


def run_recipe_study(cfg: ExperimentConfig, recipes: Sequence[str] = tuple(RECIPES), *, progress: bool = True) -> dict[str, Any]:
    """Compare fine-tune recipes on the same clips (meant for development seeds only).

    The warm-up demos, the base policy and the copilot rollouts (Algorithm 1 with one fine-tune
    at the end, K = 0: the rollouts run the base policy, so their clips do not depend on the
    recipe) are made once; each recipe then fine-tunes the base policy on them, and the base
    policy and every recipe's deployed policy are evaluated on the same ``rollouts`` seeds.
    Writes ``<out>/recipes.json`` and returns what it holds.
    """
    if cfg.finetune_every:
        raise ConfigError("the recipe study compares final fine-tunes: it needs finetune_every = 0")
    unknown = [r for r in recipes if r not in RECIPES]
    if unknown:
        raise ConfigError(f"unknown recipe(s) {', '.join(unknown)}; known: {', '.join(RECIPES)}")
    out = Path(cfg.out)
    data, ckpt = out / "data", out / "checkpoints"
    ckpt.mkdir(parents=True, exist_ok=True)
    rig = Rig(cfg.task, cfg.rig)
    sizes = dict(cfg.train.sizes) | ({"cameras": tuple(cfg.rig.cameras)} if cfg.rig.cameras else {})
    log: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    jobs = _Jobs(cfg.workers)
    fts: dict[str, dict[str, Any]] = {}
    try:
        with Progress(progress) as bar:
            bar.add("warmup", "warm-up demos", cfg.warmup)
            bar.add("base", "train base policy", 1)
            bar.add("copilot", "copilot rollouts", cfg.added)
            bar.add("finetune", "fine-tune recipes", len(recipes))
            bar.add("eval", f"evaluate base + {len(recipes)} recipes", (1 + len(recipes)) * cfg.rollouts)
            bar.start("warmup")
            _collect_demos(rig, cfg, cfg.warmup, 0, data / "demos" / "warmup", bar, "warmup", log)
            bar.done("warmup")
            bar.start("base")
            base = jobs.submit(
                _train_job,
                [str(data / "demos" / "warmup")],
                str(ckpt / "base.pt"),
                cfg.train.steps,
                cfg.train,
                cfg.seed,
                sizes,
                None,
            ).result()
            bar.done("base", f"loss {base['train_loss']:.3f}")
            copilot_res, _ = _copilot(rig, cfg, base["path"], data, ckpt, jobs, bar, log, final_finetune=False)
            bar.start("finetune")
            futures = {}
            for name in recipes:
                c = replace(cfg, train=replace(cfg.train, **RECIPES[name]))
                futures[name] = jobs.submit(_recipe_job, c, str(data), str(ckpt / f"copilot-{name}.pt"), base["path"])
            for name, f in futures.items():
                fts[name] = f.result()
                bar.advance("finetune", info=f"{name}: {fts[name]['verdict']}")
            bar.done("finetune")
            bar.start("eval")
            evals = _evaluate(cfg, {"base_warmup": base["path"]} | {n: fts[n]["deployed"] for n in recipes}, jobs, bar)
            bar.done("eval")
    except BaseException:
        jobs.abort()  # a signal or a failure: do not wait for a job that is running
        raise
    finally:
        jobs.close()
    result = {
        "task": cfg.task,
        "seed": cfg.seed,
        "rollouts": cfg.rollouts,
        "warmup": cfg.warmup,
        "added": cfg.added,
        "operator": cfg.rig.operator,
        **provenance(),
        "clips": sum(len(r.files) for r in copilot_res),
        "corrected": sum(1 for r in copilot_res if r.files),
        "copilot_rollouts": len(copilot_res),
        "base_warmup": _scores(evals["base_warmup"]),
        "recipes": {
            n: _scores(evals[n])
            | {"verdict": fts[n]["verdict"], "val_loss": fts[n]["val_loss"], "val_loss_before": fts[n]["val_loss_before"]}
            for n in recipes
        },
        "seconds": round(time.perf_counter() - t_start, 1),
    }
    write_json(out / "recipes.json", _plain(result))
    return result


def _recipe_job(cfg: ExperimentConfig, data: str, out: str, start: str) -> dict[str, Any]:
    """One recipe's fine-tune, in a worker process (it runs the training inline)."""
    return finetune_job(cfg, Path(data), Path(data) / "clips", Path(out), start, 1, _Jobs(1))


# ---------------------------------------------------------------------------------- the tables
def format_tables(results: dict[str, Any]) -> str:
    """The results in the layout of the paper's Table I (success, %) and Table III (collection time, s)."""
    from io import StringIO

    from rich.console import Console
    from rich.table import Table

    t1 = Table(title=f"Success rate (%), {results['rollouts']} rollouts per policy")
    t1.add_column("Task")
    t1.add_column("Num of Traj")
    for head in ("Base S1", "Base S2", "Base Total", "Proposed S1", "Proposed S2", "Proposed Total"):
        t1.add_column(head, justify="right")
    w, a = results.get("warmup", "?"), results.get("added", "?")
    b0, b1, c = results["base_warmup"], results["base_full"], results["copilot"]
    t1.add_row(results["task"], f"{w} (warmup)", *(f"{b0[k]:.0f}" for k in ("stage1", "stage2", "total")), "--", "--", "--")
    total = w + a if isinstance(w, int) and isinstance(a, int) else "?"
    t1.add_row(
        "",
        f"{total}",
        *(f"{b1[k]:.0f}" for k in ("stage1", "stage2", "total")),
        *(f"{c[k]:.0f}" for k in ("stage1", "stage2", "total")),
    )
    t3 = Table(title="Data collection time (s)")
    for head in ("Task", "Added", "Base", "Prop."):
        t3.add_column(head, justify="right" if head != "Task" else "left")
    cs = results["collection_s"]
    t3.add_row(results["task"], f"{a}", f"{cs['base_full']:.1f}", f"{cs['copilot']:.1f}")
    buf = StringIO()
    console = Console(file=buf, width=120, force_terminal=False, color_system=None)
    console.print(t1)
    console.print(t3)
    return buf.getvalue()


# ------------------------------------------------------------------------------- alpha study
@dataclass(frozen=True, kw_only=True)
class AlphaConfig:
    """The alpha study.

    Attributes:
        alphas: the scales compared [-].
        trials: runs per alpha; trial ``i`` uses the same hand-noise seed at every alpha.
        seed: the study's seed.
        distance: how far to the side of the pole the fingertips start [m] (at alpha 0.5 the hand
            moves twice that: the leader's workspace bounds it).
        above: the target: this far above the pole's top [m].
        window_s: length of the alignment phase measured after the first zero crossing [s].
        horizon_s: longest run [s].
        rig: the rig (its hand model is the one compared).
        out: output directory.
    """

    alphas: tuple[float, ...] = (2.0, 0.5)
    trials: int = 5
    seed: int = 0
    distance: float = 0.08
    above: float = 0.03
    window_s: float = 3.0
    horizon_s: float = 12.0
    rig: RigConfig = field(default_factory=RigConfig)
    out: str = "runs/alpha"

    def __post_init__(self) -> None:
        if not self.alphas or not all(a > 0 for a in self.alphas):
            raise ConfigError(f"alphas: must be scales > 0, got {self.alphas!r}")
        if self.trials < 1:
            raise ConfigError(f"trials: must be >= 1, got {self.trials}")
        for name in ("distance", "above", "window_s", "horizon_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name}: must be > 0, got {getattr(self, name)!r}")


def alignment_phase(t: FloatArray, lateral: FloatArray, smooth_s: float = 0.1) -> int:
    """Index where the alignment phase starts: the first zero crossing of the lateral velocity
    after the hand has started moving (the arrival, or the first overshoot's turning point).

    The position is first averaged over ``smooth_s`` [s] (about one period of hand tremor), so that
    the tremor does not make crossings of its own. Returns len(t) when the velocity never changes sign.
    """
    n = max(1, int(round(smooth_s / max(float(np.median(np.diff(t))), 1e-9)))) if len(t) > 1 else 1
    kernel = np.ones(n) / n
    padded = np.concatenate([np.full(n, lateral[0]), lateral, np.full(n, lateral[-1])])
    smooth = np.convolve(padded, kernel, mode="same")[n:-n]
    v = np.gradient(smooth, t)
    moving = np.flatnonzero(np.abs(v) > 0.2 * np.max(np.abs(v)))
    if moving.size == 0:
        return len(t)
    first = int(moving[0])
    s = np.sign(v[first])
    after = np.flatnonzero(np.sign(v[first:]) == -s)
    return first + int(after[0]) if after.size else len(t)


async def _align_trial(rig: Rig, cfg: AlphaConfig, alpha: float, seed: int) -> dict[str, Any]:
    """One approach to the pole at a fixed alpha; returns the TCP trace and the target."""
    target: dict[str, FloatArray] = {}

    def planner(data: mujoco.MjData) -> Plan:
        return Plan(
            key="align", index=0, stage=1, waypoints=(Waypoint(target=target["p"], alpha=alpha, tol=1e-6, label="align"),)
        )

    ep = _Episode(rig, seed, policy=None, root=None, planner=planner)
    await ep.setup()
    task = ep.task
    data = ep.follower.data
    t_pos = task.pos(data, "tower")
    target["p"] = np.array([t_pos[0], t_pos[1], task.pole_top + cfg.above])  # type: ignore[attr-defined]
    trace: list[tuple[float, float, float, float]] = []

    def logic(t: float) -> None:
        if not ep.operator.driving:
            ep.operator.engage()
            ep.controller.send(OperatorAction.RESUME, origin="operator")
        p = task.tcp(data)
        trace.append((t, float(p[0]), float(p[1]), float(p[2])))

    ep.logic = logic
    await ep.run(cfg.horizon_s)
    await ep.finish()
    a = np.array(trace)
    return {"t": a[:, 0], "x": a[:, 1], "y": a[:, 2], "z": a[:, 3], "target": target["p"]}


def run_alpha_study(cfg: AlphaConfig, *, progress: bool = True, echo: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Alignment to the Hanoi pole under each alpha; writes ``alpha.json`` and ``alpha.png``."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    runs: dict[float, list[dict[str, Any]]] = {a: [] for a in cfg.alphas}
    with Progress(progress) as bar:
        bar.add("alpha", "alpha study", cfg.trials * len(cfg.alphas))
        for i in range(cfg.trials):
            seed = episode_seed(cfg.seed, "alpha", i)
            tower = make_task("hanoi").sample(np.random.default_rng(seed))["tower"]
            # The fingertips start to the side of the pole (the randomised tower decides where).
            hanoi = make_task("hanoi").config  # type: ignore[attr-defined]
            height = 2 * hanoi.base_half + hanoi.pole_height + cfg.above
            for alpha in cfg.alphas:
                rig = Rig("hanoi", replace(cfg.rig, start_tcp=(tower.x, tower.y + cfg.distance, height)))
                tr = asyncio.run(_align_trial(rig, cfg, alpha, seed))
                runs[alpha].append(tr)
                bar.advance("alpha", info=f"alpha {alpha}")
    summary: dict[str, Any] = {
        "alphas": list(cfg.alphas),
        "trials": cfg.trials,
        "seed": cfg.seed,
        "window_s": cfg.window_s,
        "per_alpha": {},
    }
    for alpha, trs in runs.items():
        lat, fwd, arrive = [], [], []
        for tr in trs:
            k = alignment_phase(tr["t"], tr["y"])
            if k >= len(tr["t"]):
                continue
            w = (tr["t"] >= tr["t"][k]) & (tr["t"] <= tr["t"][k] + cfg.window_s)
            lat.append(float(np.sqrt(np.mean((tr["y"][w] - tr["target"][1]) ** 2))))
            fwd.append(float(np.sqrt(np.mean((tr["x"][w] - tr["target"][0]) ** 2))))
            arrive.append(float(tr["t"][k]))
            tr["phase_start"] = float(tr["t"][k])
        summary["per_alpha"][str(alpha)] = {
            "lateral_rms_mm": round(1000 * float(np.mean(lat)), 2) if lat else None,
            "forward_rms_mm": round(1000 * float(np.mean(fwd)), 2) if fwd else None,
            "lateral_rms_mm_trials": [round(1000 * v, 2) for v in lat],
            "forward_rms_mm_trials": [round(1000 * v, 2) for v in fwd],
            "alignment_starts_s": [round(v, 2) for v in arrive],
        }
    write_json(out / "alpha.json", summary)
    _plot_alpha(runs, cfg, out / "alpha.png")
    if echo is not None:
        lines = [f"alpha study, {cfg.trials} trials, alignment window {cfg.window_s:.1f} s after the first zero crossing"]
        for a, s in summary["per_alpha"].items():
            lines.append(f"  alpha {a}: lateral RMS {s['lateral_rms_mm']} mm, forward RMS {s['forward_rms_mm']} mm")
        echo("\n".join(lines))
    return summary


def _plot_alpha(runs: dict[float, list[dict[str, Any]]], cfg: AlphaConfig, path: Path) -> None:
    """Fig. 5's two panels: lateral position over time; deviations in the alignment phase."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # matplotlib is the optional [plot] extra; OpenCV is always there
        _plot_alpha_cv(runs, cfg, path)
        return
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 7))
    colours = ["tab:red", "tab:blue", "tab:green", "tab:purple"]
    for (alpha, trs), colour in zip(runs.items(), colours):
        tr = trs[0]
        top.plot(tr["t"], 1000 * (tr["y"] - tr["target"][1]), color=colour, label=f"alpha = {alpha}")
        if "phase_start" in tr:
            w = (tr["t"] >= tr["phase_start"]) & (tr["t"] <= tr["phase_start"] + cfg.window_s)
            tt = tr["t"][w] - tr["phase_start"]
            bottom.plot(tt, 1000 * (tr["y"][w] - tr["target"][1]), color=colour, label=f"lateral, alpha = {alpha}")
            bottom.plot(
                tt, 1000 * (tr["x"][w] - tr["target"][0]), color=colour, linestyle="--", label=f"forward, alpha = {alpha}"
            )
    top.set_xlabel("time [s]")
    top.set_ylabel("lateral offset from the pole [mm]")
    top.legend()
    bottom.set_xlabel("time since the first velocity zero crossing [s]")
    bottom.set_ylabel("deviation [mm]")
    bottom.axhline(0.0, color="grey", linewidth=0.5)
    bottom.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_alpha_cv(runs: dict[float, list[dict[str, Any]]], cfg: AlphaConfig, path: Path) -> None:
    import cv2

    w, h = 900, 700
    img = np.full((h, w, 3), 255, np.uint8)
    colours = [(40, 40, 220), (220, 90, 30), (40, 160, 40)]
    for panel, (y0, y1) in enumerate(((20, 330), (370, 680))):
        cv2.rectangle(img, (60, y0), (w - 20, y1), (0, 0, 0), 1)
        series = []
        for alpha, trs in runs.items():
            tr = trs[0]
            if panel == 0:
                series.append((alpha, tr["t"], 1000 * (tr["y"] - tr["target"][1])))
            elif "phase_start" in tr:
                m = (tr["t"] >= tr["phase_start"]) & (tr["t"] <= tr["phase_start"] + cfg.window_s)
                series.append((alpha, tr["t"][m] - tr["phase_start"], 1000 * (tr["y"][m] - tr["target"][1])))
        if not series:
            continue
        tmax = max(float(s[1].max()) for s in series) or 1.0
        vals = np.concatenate([s[2] for s in series])
        lo, hi = float(vals.min()), float(vals.max())
        hi = hi if hi > lo else lo + 1.0
        for (alpha, t, v), colour in zip(series, colours):
            px = 60 + (t / tmax) * (w - 80)
            py = y1 - (v - lo) / (hi - lo) * (y1 - y0)
            cv2.polylines(img, [np.stack([px, py], 1).astype(np.int32)], False, colour, 2)
            cv2.putText(img, f"alpha {alpha}", (int(px[-1]) - 120, int(py[-1]) - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1)
        title = "lateral offset [mm] over time [s]" if panel == 0 else "lateral deviation [mm] in the alignment phase"
        cv2.putText(img, title, (70, y0 + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1)
    cv2.imwrite(str(path), img[:, :, ::-1])
