"""The experiment's settings: the rig, the training budget and the protocol, and the seed streams."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from copilot.errors import ConfigError
from sim.operator import GateConfig, HandConfig, operator_profile
from sim.tasks import TASKS
from sim.tasks.base import Task

__all__ = ["RigConfig", "TrainSettings", "ExperimentConfig", "episode_seed"]

FloatArray = NDArray[np.float64]


# Why an experiment's recording of a finished task closes: a demo stops at the goal; a copilot
# rollout's clip still open at the rollout's end closes with it (the rollout ends at the goal).
GOAL_END_REASONS = ("goal reached", "shutdown")

STREAMS = {"demo": 1, "copilot": 2, "eval": 3, "alpha": 4}


OBS = ("state", "image")


def episode_seed(seed: int, stream: str, i: int) -> int:
    """The seed of episode ``i`` of ``stream`` ("demo", "copilot", "eval", "alpha") of run ``seed``."""
    return int(np.random.SeedSequence([int(seed), STREAMS[stream], int(i)]).generate_state(1)[0])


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
        shadow_size: side of the scene's shadow map in the recorded cameras' renders [px]: at
            128 x 96 a 512 map draws the shadows the images can resolve, at 7.2 ms a frame on this
            CPU against 10.1 ms for the console's 1024 (``SceneConfig.shadow_size``).
        object_state: whether the recordings carry the task's object state (``obs/extra``) and the
            policy sees it: the simulation's privileged state, which a real robot does not have;
            an image run (``obs = "image"``) leaves it out, so its policy sees joints and cameras only.
        relative_state: the object state also carries each tracked body's position relative to
            the fingertips (:meth:`sim.tasks.base.Task.observed`; off in the frozen protocol).
        settle_s: a goal counts once it has held this long [s].
        stage_limits_s: (stage 1, stage 2) time a policy gets in an evaluation [s]; None: the
            task's own, times ``time_scale``.
        operator: the name of the operator profile ``hand`` and ``gate`` come from (a record;
            :meth:`with_operator` sets all three).
        time_scale: the task's time limits are multiplied by this (a slower operator's policy
            is slower too) [-].
        layout_seed: every episode's objects are placed by this seed instead of the episode's
            own, so every demonstration and rollout meets the same layout (a diagnosis: a policy
            that cannot learn one layout lacks more than coverage of the layouts; None in the
            protocol). The operator's own randomness still follows the episode's seed.
        end_decided: an evaluation stage ends as soon as its outcome is decided by a rule that
            is the same for every policy (``sim.experiment.episodes.Decided``: an object fell
            off the table or lies tipped over, or the fingertips idle as long as the gate's
            stall rule allows) instead of running to its time limit; off in the frozen protocol
            (the committed runs), so their results stay reproducible.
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
    shadow_size: int = 512
    object_state: bool = True
    relative_state: bool = False
    settle_s: float = 0.3
    stage_limits_s: tuple[float, float] | None = None
    operator: str = "fast"
    time_scale: float = 1.0
    layout_seed: int | None = None
    end_decided: bool = False

    def with_operator(self, name: str) -> RigConfig:
        """This rig with the named operator profile (``sim.operator.OPERATOR_PROFILES``)."""
        p = operator_profile(name)
        return replace(self, hand=p.hand, gate=p.gate, operator=p.name, time_scale=p.time_scale)

    def layout_seed_for(self, episode_seed: int) -> int:
        """The seed that places an episode's objects: ``layout_seed`` where set, else the episode's."""
        return episode_seed if self.layout_seed is None else self.layout_seed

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
        if not isinstance(self.end_decided, bool):
            raise ConfigError(f"RigConfig.end_decided must be true or false, got {self.end_decided!r}")
        if self.layout_seed is not None and self.layout_seed < 0:
            raise ConfigError(f"RigConfig.layout_seed must be >= 0 or None, got {self.layout_seed}")


@dataclass(frozen=True, kw_only=True)
class TrainSettings:
    """Training of the policies.

    Attributes:
        steps: optimiser steps of a from-scratch run (base, baseline), unless ``epochs`` is set.
        epochs: when > 0, a from-scratch run makes this many passes over its training samples
            instead of ``steps`` steps (``policy.train.TrainConfig.epochs``): base(40) then gets
            base(20)'s passes, twice its steps. 0 in the frozen protocol (2000 steps of 64: about
            10 passes over 20 human demos, 5 over 40) [-].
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
        holdout_rule: "pooled" (the kinds weighed as the batches weigh them) or "each" (also
            worse on the held-out demos alone, or on the clips alone, keeps the base policy).
        hold_goal_end: a fine-tune holds the last action of every demo and clip that ended at
            the task's goal past its end as a target, instead of padding it
            (``TrainConfig.hold_end_reasons``: a demo's "goal reached"; a rollout's clip open
            when the rollout ended, "shutdown", which in a lockstep rollout is the goal: a
            takeover given up is dropped, and none outlasts the horizon). Off in the frozen
            protocol (issue 33's stage-2 fall).
    """

    steps: int = 2000
    epochs: float = 0.0
    finetune_steps: int = 1000
    batch_size: int = 64
    lr: float = 3e-4
    finetune_lr: float = 1e-4
    sizes: tuple[tuple[str, Any], ...] = ()
    intervention_share: float = 0.5
    clip_share_mode: str = "fixed"
    holdout_check: bool = False
    holdout_fraction: float = 0.2
    holdout_rule: str = "pooled"
    hold_goal_end: bool = False

    def __post_init__(self) -> None:
        from policy.train import CLIP_SHARE_MODES

        if self.clip_share_mode not in CLIP_SHARE_MODES:
            raise ConfigError(f"clip_share_mode: must be one of {', '.join(CLIP_SHARE_MODES)}, got {self.clip_share_mode!r}")
        if self.holdout_rule not in ("pooled", "each"):
            raise ConfigError(f"holdout_rule: must be pooled or each, got {self.holdout_rule!r}")
        if not (math.isfinite(self.epochs) and self.epochs >= 0):
            raise ConfigError(f"epochs: must be a finite number >= 0, got {self.epochs!r}")
        if not 0.0 < self.holdout_fraction < 1.0:
            raise ConfigError(f"holdout_fraction: must be in (0, 1), got {self.holdout_fraction!r}")

    def config(self, *, steps: int, seed: int, finetune: bool = False) -> Any:
        from policy.train import TrainConfig

        lr = self.finetune_lr if finetune else self.lr
        held = finetune and self.holdout_check
        return TrainConfig(
            steps=steps,
            epochs=0.0 if finetune else self.epochs,
            batch_size=self.batch_size,
            lr=lr,
            seed=seed,
            threads=1,
            val_fraction=self.holdout_fraction if held else 0.0,
            val_every=0,
            log_every=max(1, min(50, steps)),
            intervention_share=self.intervention_share,
            clip_share_mode=self.clip_share_mode,
            hold_end_reasons=GOAL_END_REASONS if finetune and self.hold_goal_end else (),
            device="cpu",
        )

    @property
    def recipe(self) -> str:
        """The fine-tune recipe's name ("fixed", "proportional+holdout", ...)."""
        name = self.clip_share_mode
        if self.holdout_check:
            name += "+holdout-each" if self.holdout_rule == "each" else "+holdout"
        return name + ("+hold-end" if self.hold_goal_end else "")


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
        side_by_side: each evaluation job runs its rollouts of one policy side by side in one
            event loop, sharing one batched forward pass per policy tick
            (:class:`policy.batch.BatchedModel`; temporal ensembling per rollout as before).
            The chunks agree with one-by-one inference to float32 rounding, not to the bit (a
            matrix product's summation order depends on the batch size), so a rollout may part
            from its one-by-one twin after many steps: off in the frozen protocol.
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
    side_by_side: bool = False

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
        if self.obs == "image":  # the paper's setting: both cameras, and no object state
            cams = self.rig.cameras or ("agentview", "wrist")
            object.__setattr__(self, "rig", replace(self.rig, cameras=cams, object_state=False))
        if self.rig.cameras:  # the policy sees the images as recorded: fail before any demo is
            from policy.act import MIN_IMAGE_PX

            if min(self.rig.image_size) < MIN_IMAGE_PX:
                raise ConfigError(
                    f"image_size: the policy's backbone needs at least {MIN_IMAGE_PX} px a side, got {self.rig.image_size}"
                )

    def policy_sizes(self) -> dict[str, Any]:
        """The ACT sizes of a from-scratch training: the run's own, and with cameras, the cameras
        and the recorded image size (the backbone sees the images as recorded, not resized)."""
        sizes = dict(self.train.sizes)
        if self.rig.cameras:
            w, h = self.rig.image_size
            sizes |= {"cameras": tuple(self.rig.cameras), "image_hw": (h, w)}
        return sizes
