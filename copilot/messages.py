"""Messages on the state bus: small frozen dataclasses with a monotonic timestamp and units.

Every message carries ``t_ns``, the ``time.monotonic_ns()`` at which its content was measured or
computed. Arrays are read-only float64 copies (see :func:`copilot.geometry.readonly`), so a message
can be handed to any number of subscribers without one changing what another sees.
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from copilot.geometry import Pose, readonly

__all__ = [
    "Mode",
    "Source",
    "OperatorAction",
    "LeaderState",
    "FollowerState",
    "FollowerCommand",
    "LeaderCommand",
    "ModeChange",
    "OperatorCommand",
    "Fault",
    "Hold",
    "LoopStats",
    "MapState",
    "CameraFrame",
    "RecorderStatus",
    "FinetuneStatus",
    "now_ns",
    "vec",
]

FloatArray = NDArray[np.float64]


def now_ns() -> int:
    """The monotonic clock every message is stamped with [ns]."""
    return time.monotonic_ns()


def vec(a: ArrayLike) -> FloatArray:
    """A read-only float64 copy of a 1-D array (what message fields hold)."""
    return readonly(np.ravel(np.asarray(a, dtype=np.float64)))


class Mode(enum.Enum):
    """Who drives the follower."""

    TELEOP = "teleop"  # the person on the leader
    POLICY = "policy"  # the learned policy; the leader mirrors the follower
    HOLD = "hold"  # nobody: the follower keeps its last commanded pose


class Source(enum.Enum):
    """Where a forwarded follower command came from."""

    HUMAN = "human"
    POLICY = "policy"
    HOLD = "hold"


class OperatorAction(enum.Enum):
    """What an operator can ask of the controller (from the TUI, a hotkey or a button)."""

    TAKE_OVER = "take_over"  # POLICY -> TELEOP
    HAND_BACK = "hand_back"  # TELEOP -> POLICY
    TOGGLE = "toggle"  # take over or hand back, whichever applies (the space bar)
    SET_ALPHA = "set_alpha"  # value: the new alpha
    HOLD = "hold"  # the stop
    RESUME = "resume"  # leave HOLD, into TELEOP
    RECENTRE = "recentre"  # reset the drift of c_t (moves the target; only in HOLD)
    RECORD_START = "record_start"  # open a demonstration file (the recorder acts; the controller ignores it)
    RECORD_STOP = "record_stop"  # close the open demonstration
    RECORD_TOGGLE = "record_toggle"  # start or stop a demonstration, whichever applies
    FINETUNE = "finetune"  # fine-tune the policy on the demos plus the clips now (policy/finetune.py)


@dataclass(frozen=True, slots=True)
class LeaderState:
    """One sample of the leader device.

    Attributes:
        t_ns: measurement time [ns, monotonic].
        q: (n,) joint angles [rad].
        dq: (n,) joint velocities [rad/s].
        orientation: (3, 3) handle orientation in the leader base frame from the IMU, or None when
            the leader's own FK gives it (a 6-DoF leader).
        gripper: trigger position, 0 open .. 1 closed [-].
        buttons: bitmask of pressed buttons (bit 0: takeover button on the handle).
        seq: device sequence number.
    """

    t_ns: int
    q: FloatArray
    dq: FloatArray
    orientation: FloatArray | None = None
    gripper: float = 0.0
    buttons: int = 0
    seq: int = 0


@dataclass(frozen=True, slots=True)
class FollowerState:
    """One sample of the follower arm.

    Attributes:
        t_ns: measurement time [ns, monotonic].
        q: (n,) arm joint positions [rad].
        dq: (n,) arm joint velocities [rad/s].
        gripper: gripper opening command echo / state, 0 open .. 1 closed [-].
        ee_force: (3,) estimated external force at the end effector in the follower base frame [N],
            or None when the follower cannot sense it.
        fault: a driver fault message, or None when healthy.
    """

    t_ns: int
    q: FloatArray
    dq: FloatArray
    gripper: float = 0.0
    ee_force: FloatArray | None = None
    fault: str | None = None


@dataclass(frozen=True, slots=True)
class FollowerCommand:
    """Joint targets for the follower (the action).

    Attributes:
        t_ns: time the command was computed [ns].
        q: (n,) arm joint position targets [rad].
        gripper: gripper command, 0 open .. 1 closed [-].
        source: which channel produced it.
        ee_target: the end-effector pose the targets were solved for (None for a policy that
            outputs joints directly).
    """

    t_ns: int
    q: FloatArray
    gripper: float
    source: Source
    ee_target: Pose | None = None


@dataclass(frozen=True, slots=True)
class LeaderCommand:
    """What the leader's motors should do this tick (the torque law runs on the host).

    Attributes:
        t_ns: time computed [ns].
        q_target: (n,) PD position targets [rad].
        kp: (n,) PD stiffness [N m/rad].
        kd: (n,) PD damping [N m s/rad].
        tau_ff: (n,) feed-forward torque (gravity, friction, force feedback) [N m].
        friction_comp: whether friction compensation is on (TELEOP only).
        force: (3,) translational force fed back to the hand in the leader base frame [N].
    """

    t_ns: int
    q_target: FloatArray
    kp: FloatArray
    kd: FloatArray
    tau_ff: FloatArray
    friction_comp: bool = False
    force: FloatArray = field(default_factory=lambda: vec(np.zeros(3)))


@dataclass(frozen=True, slots=True)
class ModeChange:
    """A switch of the arbiter between channels.

    Attributes:
        t_ns: time of the switch [ns].
        previous: mode before.
        mode: mode after.
        reason: why (an operator action, a fault, the watchdog).
    """

    t_ns: int
    previous: Mode
    mode: Mode
    reason: str


@dataclass(frozen=True, slots=True)
class OperatorCommand:
    """An operator's request.

    Attributes:
        t_ns: time issued [ns].
        action: what is asked.
        value: the argument where the action takes one (alpha for SET_ALPHA) [-].
        origin: where it came from ("tui", "button", "scenario", ...).
    """

    t_ns: int
    action: OperatorAction
    value: float | None = None
    origin: str = "operator"


@dataclass(frozen=True, slots=True)
class Fault:
    """Something went wrong in a component; the controller decides whether it means HOLD.

    Attributes:
        t_ns: time detected [ns].
        source: the component ("leader", "follower", "mapping", "recorder", ...).
        reason: a human-readable explanation.
    """

    t_ns: int
    source: str
    reason: str


@dataclass(frozen=True, slots=True)
class Hold:
    """The follower entered HOLD.

    Attributes:
        t_ns: time [ns].
        reason: why ("stale leader data (63 ms)", "operator stop", "NaN in leader state", ...).
        q: (n,) the held joint targets [rad].
    """

    t_ns: int
    reason: str
    q: FloatArray


@dataclass(frozen=True, slots=True)
class LoopStats:
    """Self-measurement of a fixed-rate loop over its recent window.

    Attributes:
        t_ns: time of the report [ns].
        name: loop name ("control", "policy", ...).
        target_hz: configured rate [Hz].
        hz: achieved rate over the window [Hz].
        period_ms_p50: median period [ms].
        period_ms_p99: 99th percentile period [ms].
        period_ms_max: largest period [ms].
        overruns: ticks missed since start (deadlines that passed before the tick ran).
        ticks: ticks run since start.
        work_ms_p99: 99th percentile of the tick's own run time [ms].
    """

    t_ns: int
    name: str
    target_hz: float
    hz: float
    period_ms_p50: float
    period_ms_p99: float
    period_ms_max: float
    overruns: int
    ticks: int
    work_ms_p99: float


@dataclass(frozen=True, slots=True)
class MapState:
    """The workspace map's live parameters, published when they change.

    Attributes:
        t_ns: time [ns].
        alpha: current scale [-].
        c_t: (3,) current task-workspace centre in the follower base frame [m].
        drift: distance of ``c_t`` from its configured value [m].
    """

    t_ns: int
    alpha: float
    c_t: FloatArray
    drift: float


@dataclass(frozen=True, slots=True)
class CameraFrame:
    """One image from a camera.

    Attributes:
        t_ns: time the frame arrived (was rendered) [ns].
        camera: the camera's name ("agentview", "wrist", ...).
        image: (H, W, 3) uint8 RGB image, read-only.
        seq: frame counter of that camera.
    """

    t_ns: int
    camera: str
    image: NDArray[np.uint8]
    seq: int = 0


@dataclass(frozen=True, slots=True)
class RecorderStatus:
    """The recorder's state, published when it changes and about once a second.

    Attributes:
        t_ns: time [ns].
        recording: whether a demo or clip file is open.
        kind: "demo", "clip" or "demo+clip" (both open) while recording, else "".
        demos: demos closed this session.
        clips: clips closed this session.
        clips_since_finetune: clips closed since the last fine-tune started.
        queue_depth: steps waiting for the writer thread.
        dropped: steps dropped because the writer's queue was full (never silent).
        error: the last recording error ("" when healthy).
    """

    t_ns: int
    recording: bool
    kind: str = ""
    demos: int = 0
    clips: int = 0
    clips_since_finetune: int = 0
    queue_depth: int = 0
    dropped: int = 0
    error: str = ""


@dataclass(frozen=True, slots=True)
class FinetuneStatus:
    """Progress of a live fine-tune.

    Attributes:
        t_ns: time [ns].
        state: "idle", "running", "done" or "failed".
        step: optimiser steps done.
        total: optimiser steps planned.
        loss: latest training loss.
        eta_s: estimated time left [s].
        message: the last result or the reason of a failure.
        policy_version: the version of the policy serving the policy channel.
    """

    t_ns: int
    state: str
    step: int = 0
    total: int = 0
    loss: float = float("nan")
    eta_s: float = float("nan")
    message: str = ""
    policy_version: str = ""
