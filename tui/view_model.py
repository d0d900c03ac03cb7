"""What the console shows, sampled once per refresh: frozen views of the loops, the devices and the session.

Panels never touch the controller: the app samples the controller and the bus into one frozen
:class:`ConsoleView` per refresh, and each section (:mod:`tui.sections`) turns its part of it
into lines of text. Tests render fixed views.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from copilot.messages import FinetuneStatus, Mode, RecorderStatus

__all__ = ["LoopView", "DeviceView", "ConsoleView"]

XYZ = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class LoopView:
    """One loop's latest statistics.

    Attributes:
        name: loop name ("control", "policy").
        target_hz: configured rate [Hz].
        hz: achieved rate over the recent window [Hz].
        period_ms_p99: 99th percentile period [ms].
        jitter_ms_p99: ``period_ms_p99`` minus the nominal period [ms].
        overruns: missed ticks since start.
        work_ms_p99: 99th percentile of the tick's own run time [ms].
    """

    name: str
    target_hz: float
    hz: float
    period_ms_p99: float
    jitter_ms_p99: float
    overruns: int
    work_ms_p99: float


@dataclass(frozen=True, slots=True)
class DeviceView:
    """One device as the console shows it.

    Attributes:
        role: "leader" or "follower".
        name: the driver's name.
        connected: whether the device is connected.
        counters: (name, value) error and traffic counters.
    """

    role: str
    name: str
    connected: bool
    counters: tuple[tuple[str, int], ...] = ()


@dataclass(frozen=True, slots=True)
class ConsoleView:
    """Everything the screen shows, sampled once per refresh.

    Attributes:
        status: "starting", "running" or "stopped: <why>" (the controller's life).
        t_s: controller time [s].
        mode: the arbiter's mode; None before the controller published one.
        mode_reason: why the last switch happened.
        mode_since_s: controller time of the last switch [s].
        alpha: current scale [-]; presets: the configured presets [-]; alpha_step: factor per key [-].
        c_t: (3,) task-workspace centre [m]; drift_m: its distance from the configured centre [m].
        recorder: the recorder's last status, None while no recorder runs.
        finetune: the last fine-tune status, None while no fine-tuner runs.
        finetune_k: clips that start a fine-tune (K of Algorithm 1; 0: only on command).
        policy_name, policy_version: the policy serving the policy channel.
        policy_queries, policy_errors: queries answered and failed.
        loops: every loop's statistics.
        devices: the leader and the follower.
        leader_ee: (3,) handle position in the leader base frame [m].
        follower_ee: (3,) follower end-effector position in its base frame [m].
        tracking_m: distance from the follower end effector to the teleop target [m].
        policy_gap_rad: largest joint gap between the policy's proposal and the command [rad],
            meaningful while the person drives (TELEOP).
    """

    status: str = "starting"
    t_s: float = 0.0
    mode: Mode | None = None
    mode_reason: str = ""
    mode_since_s: float = 0.0
    alpha: float = math.nan
    presets: tuple[float, ...] = ()
    alpha_step: float = math.nan
    c_t: XYZ | None = None
    drift_m: float = math.nan
    recorder: RecorderStatus | None = None
    finetune: FinetuneStatus | None = None
    finetune_k: int = 0
    policy_name: str = ""
    policy_version: str = ""
    policy_queries: int = 0
    policy_errors: int = 0
    loops: tuple[LoopView, ...] = ()
    devices: tuple[DeviceView, ...] = ()
    leader_ee: XYZ | None = None
    follower_ee: XYZ | None = None
    tracking_m: float = math.nan
    policy_gap_rad: float = math.nan
