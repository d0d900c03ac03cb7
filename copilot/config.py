"""The controller's configuration: one TOML file loaded into frozen, validated dataclasses.

Every section is a keyword-only frozen dataclass whose ``__post_init__`` rejects bad values; the
loader adds the file and the key to the message (``setup.toml: [map] alpha: must be > 0, got -1``)
and rejects unknown keys, listing the valid ones. The defaults describe the simulated setup (the
reference leader driving a Panda in MuJoCo), so ``copilot run --sim`` needs no file at all.
"""

from __future__ import annotations

import copy
import dataclasses
import importlib
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, get_args, get_origin, get_type_hints

import numpy as np

from copilot.checks import nonneg as _nonneg
from copilot.checks import positive as _positive
from copilot.checks import vector as _vector
from copilot.errors import ConfigError
from copilot.geometry import is_rotation

__all__ = [
    "LeaderConfig",
    "FollowerConfig",
    "DeviceSection",
    "LEADER_SECTIONS",
    "FOLLOWER_SECTIONS",
    "section_class",
    "section_from_table",
    "MapConfig",
    "LoopConfig",
    "SafetyConfig",
    "GainsConfig",
    "PolicyConfig",
    "TuiKeys",
    "TuiConfig",
    "CameraConfig",
    "RecordingConfig",
    "CopilotConfig",
    "load_config",
    "config_from_dict",
]

PANDA_URDF = "panda_description/urdf/panda.urdf"
PANDA_READY = (0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785)


# ---------------------------------------------------------------------------- device sections
# The settings a driver owns: a typed frozen dataclass of its own package (a DeviceSection), read
# from the ``[leader.<table>]`` or ``[follower.<table>]`` table, and named here by string (the core
# imports no driver, as copilot.registry names the drivers themselves). A table is validated when
# the configuration is built, so a bad key fails at load, not at connect; a driver's table that the
# file leaves out takes the section's defaults, unless the section has none to give.
LEADER_SECTIONS: dict[str, str] = {
    "serial": "drivers.leader.config:SerialLeaderConfig",
    "can": "drivers.can_motors.config:CanLeaderConfig",
}
LEADER_DRIVER_TABLES: dict[str, str] = {"serial": "serial", "emulated": "serial", "can": "can"}
FOLLOWER_SECTIONS: dict[str, str] = {
    "franka": "drivers.franka.config:FrankaConfig",
    "can": "drivers.can_motors.arm:CanArmConfig",
}


class DeviceSection:
    """Base of a driver's own configuration section (a frozen, keyword-only dataclass).

    The defaults here are what most sections need; a section overrides what it must.
    """

    TABLE_REQUIRED: ClassVar[bool] = False  # True: no defaults stand in for a missing table

    @classmethod
    def from_table(cls, table: dict[str, Any], where: str) -> Any:
        """The section from its parsed TOML table ``where`` (``"[leader.serial]"``); errors start
        with ``where`` and name the key."""
        return section_from_table(cls, table, f"{where} ")

    def check_chosen(self) -> None:
        """Raise ConfigError for what must be set once this section's driver is the one chosen."""

    def completed(self, device: Any) -> Any:
        """This section with what it takes from its device's core settings (``LeaderConfig`` or
        ``FollowerConfig``: the home pose, say) filled in."""
        return self


def section_class(path: str) -> type[DeviceSection]:
    """The section class ``"package.module:Class"`` names (imported now)."""
    module, name = path.split(":")
    cls = getattr(importlib.import_module(module), name)
    if not (isinstance(cls, type) and issubclass(cls, DeviceSection)):
        raise ConfigError(f"{path}: not a DeviceSection")
    return cls


def _resolve_sections(device: Any, kind: str, sections: dict[str, str], chosen: str | None) -> None:
    """Turn ``device``'s section fields (tables from TOML, instances or None) into typed sections."""
    for table, path in sections.items():
        value = getattr(device, table)
        if value is None and table != chosen:
            continue
        cls, where = section_class(path), f"[{kind}.{table}]"
        if value is None:
            if cls.TABLE_REQUIRED:
                what = (cls.__doc__ or "").strip().splitlines()[0]
                raise ConfigError(f"{table}: driver {device.driver!r} needs a {where} table ({what})")
            value = cls()
        elif not isinstance(value, cls):
            if not isinstance(value, Mapping):
                raise ConfigError(f"{table}: must be a table {where}, got {value!r}")
            value = cls.from_table(copy.deepcopy(dict(value)), where)  # not aliased to the parsed TOML
        section = value.completed(device)
        if table == chosen:
            try:
                section.check_chosen()
            except ConfigError as err:
                raise ConfigError(f"{where} {err}") from err
        object.__setattr__(device, table, section)


@dataclass(frozen=True, kw_only=True)
class LeaderConfig:
    """The leader device.

    Attributes:
        driver: "sim" (kinematic model moved by a scripted operator), "serial" (the device on its
            serial link), "emulated" (the serial driver on the firmware emulator) or "can" (the
            joints' motors on a CAN bus).
        urdf: the leader's URDF; empty means the reference leader shipped with copilot.
        ee_frame: the handle frame.
        home: (n,) joint angles of the comfortable middle pose [rad]; c_l defaults to its FK, and
            a device's reference (docking) pose defaults to it.
        serial: the serial leader's settings, ``drivers.leader.config.SerialLeaderConfig`` (a
            ``[leader.serial]`` table; "serial" and "emulated" use it); None otherwise.
        can: the CAN leader's settings, ``drivers.can_motors.config.CanLeaderConfig`` (a
            ``[leader.can]`` table, required by "can"); None otherwise.
    """

    driver: str = "sim"
    urdf: str = ""
    ee_frame: str = "handle"
    home: tuple[float, ...] = (0.0, 0.3, -0.5)
    serial: Any = None
    can: Any = None

    # Where the device keys of files written before the sections (session 6) went.
    MOVED_KEYS: ClassVar[dict[str, str]] = {
        **{k: f"[leader.serial] {k}" for k in ("port", "baudrate", "calibration", "counts_per_rev", "velocity_window")},
        **{k: f"[leader.serial] {k}" for k in ("connect_timeout_s", "reconnect_interval_s", "use_magnetometer")},
        **{
            k: f"[leader.serial] {k} (or [leader.can] {k})"
            for k in ("reference_pose", "gear_ratio", "joint_signs", "torque_limits")
            + ("friction_coulomb", "friction_viscous", "friction_smoothing")
        },
        **{f"imu_{k}": f"[leader.serial.imu] {k}" for k in ("gyro_noise", "gyro_bias_walk", "gyro_bias_init")},
        **{f"imu_{k}": f"[leader.serial.imu] {k}" for k in ("accel_noise", "accel_gate", "mag_noise")},
        **{f"imu_{k}": f"[leader.serial.imu] {k}" for k in ("update_hz", "rest_gyro", "rest_s")},
        **{f"can_{k}": f"[leader.can.bus] {k}" for k in ("interface", "channel", "bitrate", "host_id", "id_bits")},
        **{f"can_{k}": f"[leader.can] {k}" for k in ("motor_ids", "motors", "offsets")},
    }

    def __post_init__(self) -> None:
        if not self.driver:
            raise ConfigError("driver: must not be empty")
        _vector("home", self.home)
        _resolve_sections(self, "leader", LEADER_SECTIONS, LEADER_DRIVER_TABLES.get(self.driver))


@dataclass(frozen=True, kw_only=True)
class FollowerConfig:
    """The follower arm.

    Attributes:
        driver: "mujoco" (simulated) or a driver name that later issues add ("franka", "can").
        urdf: URDF path (or relative to example-robot-data's robots/).
        ee_frame: end-effector frame.
        gripper_joints: joints expected outside the arm chain (checked against the URDF when set).
        home: (n,) joint angles of the start pose [rad]; c_t defaults to its FK.
        franka: the Franka driver's settings, ``drivers.franka.config.FrankaConfig`` (a
            ``[follower.franka]`` table; its defaults when the driver is "franka" and the file
            has none); None otherwise.
        can: the CAN arm's bus and joint map, ``drivers.can_motors.arm.CanArmConfig`` (a
            ``[follower.can]`` table, required by the "can" driver); None otherwise.

        A driver's table is validated when the configuration is built, with the driver's own
        section class (``FOLLOWER_SECTIONS``), so a bad key fails at load, not at connect.
    """

    driver: str = "mujoco"
    urdf: str = PANDA_URDF
    ee_frame: str = "panda_hand"
    gripper_joints: tuple[str, ...] = ()
    home: tuple[float, ...] = PANDA_READY
    franka: Any = None
    can: Any = None

    def __post_init__(self) -> None:
        if not self.driver or not self.urdf or not self.ee_frame:
            raise ConfigError("driver, urdf and ee_frame must not be empty")
        _vector("home", self.home)
        _resolve_sections(self, "follower", FOLLOWER_SECTIONS, self.driver if self.driver in FOLLOWER_SECTIONS else None)


@dataclass(frozen=True, kw_only=True)
class MapConfig:
    """The leader-to-follower workspace map.

    Attributes:
        alpha: initial scale [-] (x_f = alpha * R (x_l - c_l) + c_t).
        presets: the scales the operator picks with one key [-] (coarse transport, fine alignment).
        alpha_step: factor one +/- key press multiplies alpha by [-].
        c_l: (3,) leader workspace centre in the leader base frame [m]; default: FK of leader home.
        c_t: (3,) task workspace centre in the follower base frame [m]; default: FK of follower home.
        alignment: (3, 3) rotation from the leader base frame to the follower base frame (rows).
        box_lo: (3,) lower corner of the follower workspace box [m].
        box_hi: (3,) upper corner of the follower workspace box [m].
    """

    alpha: float = 2.0
    presets: tuple[float, ...] = (2.0, 0.5)
    alpha_step: float = 1.25
    c_l: tuple[float, ...] | None = None
    c_t: tuple[float, ...] | None = None
    alignment: tuple[tuple[float, ...], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    box_lo: tuple[float, ...] = (0.15, -0.55, 0.02)
    box_hi: tuple[float, ...] = (0.85, 0.55, 0.90)

    def __post_init__(self) -> None:
        _positive("alpha", self.alpha)
        if not self.presets:
            raise ConfigError("presets: must list at least one alpha")
        for a in self.presets:
            _positive("presets", a)
        if not (self.alpha_step > 1.0 and math.isfinite(self.alpha_step)):
            raise ConfigError(f"alpha_step: must be a finite number > 1, got {self.alpha_step!r}")
        _vector("c_l", self.c_l, 3)
        _vector("c_t", self.c_t, 3)
        _vector("box_lo", self.box_lo, 3)
        _vector("box_hi", self.box_hi, 3)
        lo, hi = np.asarray(self.box_lo), np.asarray(self.box_hi)
        if np.any(hi <= lo):
            axis = "xyz"[int(np.argmax(hi <= lo))]
            raise ConfigError(f"box_lo/box_hi: the box has no volume on axis {axis} ({self.box_lo} .. {self.box_hi})")
        try:
            ok = is_rotation(np.asarray(self.alignment, dtype=np.float64))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ConfigError(f"alignment: must be a 3x3 rotation matrix (orthonormal, det +1), got {self.alignment!r}")


@dataclass(frozen=True, kw_only=True)
class LoopConfig:
    """Loop rates and how the control loop is scheduled by the OS (``copilot.realtime``).

    Attributes:
        control_hz: the control loop (mapping, arbiter, safety) [Hz].
        policy_hz: how often the policy is queried [Hz].
        stats_hz: how often loop statistics are published [Hz].
        realtime: "auto": the control loop's thread and the simulated physics process ask for
            SCHED_FIFO and carry on at normal priority (one warning line) when refused; "off":
            never ask; "required": a refusal is an error.
        priority: SCHED_FIFO priority of the control loop [1-99]; the physics process takes
            the same (a PREEMPT_RT kernel runs its interrupt threads at 50).
        mlockall: also lock the control process's memory (no page faults in a tick); needs
            CAP_IPC_LOCK or a memlock limit, refused like ``realtime``.
        affinity: "auto": with 4 or more CPUs the control loop gets the last CPU, the physics
            the one before, background work (fine-tune, inference) the rest; with fewer CPUs
            nothing is pinned. "off": never pin.
    """

    control_hz: float = 1000.0
    policy_hz: float = 100.0
    stats_hz: float = 10.0
    realtime: str = "auto"
    priority: int = 50
    mlockall: bool = False
    affinity: str = "auto"

    def __post_init__(self) -> None:
        for name in ("control_hz", "policy_hz", "stats_hz"):
            _positive(name, getattr(self, name))
        if self.policy_hz > self.control_hz:
            raise ConfigError(f"policy_hz: must not exceed control_hz ({self.control_hz}), got {self.policy_hz}")
        if self.realtime not in ("auto", "off", "required"):
            raise ConfigError(f"realtime: must be auto, off or required, got {self.realtime!r}")
        if isinstance(self.priority, bool) or not isinstance(self.priority, int) or not 1 <= self.priority <= 99:
            raise ConfigError(f"priority: must be an integer in [1, 99], got {self.priority!r}")
        if not isinstance(self.mlockall, bool):
            raise ConfigError(f"mlockall: must be true or false, got {self.mlockall!r}")
        if self.affinity not in ("auto", "off"):
            raise ConfigError(f"affinity: must be auto or off, got {self.affinity!r}")


@dataclass(frozen=True, kw_only=True)
class SafetyConfig:
    """Safety limits.

    Attributes:
        watchdog_ms: leader or follower data older than this puts the follower in HOLD [ms].
        velocity_scale: fraction of the URDF joint velocity limits a command may use per tick [-].
        blend_s: time over which a residual tracking offset is blended out after a switch [s].
    """

    watchdog_ms: float = 50.0
    velocity_scale: float = 1.0
    blend_s: float = 0.3

    def __post_init__(self) -> None:
        _positive("watchdog_ms", self.watchdog_ms)
        if not (0.0 < self.velocity_scale <= 1.0):
            raise ConfigError(f"velocity_scale: must be in (0, 1], got {self.velocity_scale!r}")
        _nonneg("blend_s", self.blend_s)


@dataclass(frozen=True, kw_only=True)
class GainsConfig:
    """Leader PD gains and force feedback.

    Attributes:
        teleop_kp: leader stiffness while the human drives (low) [N m/rad].
        teleop_kd: leader damping while the human drives [N m s/rad].
        policy_kp: leader stiffness while it mirrors the policy (stiff) [N m/rad].
        policy_kd: leader damping while it mirrors [N m s/rad].
        force_gain: follower external force to hand force scale [-].
        force_max_n: clamp on the fed-back force [N].
    """

    teleop_kp: float = 0.0
    teleop_kd: float = 0.02
    policy_kp: float = 8.0
    policy_kd: float = 0.25
    force_gain: float = 0.3
    force_max_n: float = 5.0

    def __post_init__(self) -> None:
        for name in ("teleop_kp", "teleop_kd", "policy_kp", "policy_kd", "force_gain", "force_max_n"):
            _nonneg(name, getattr(self, name))
        if self.policy_kp <= self.teleop_kp:
            raise ConfigError(f"policy_kp: must be stiffer than teleop_kp ({self.teleop_kp}), got {self.policy_kp}")


@dataclass(frozen=True, kw_only=True)
class PolicyConfig:
    """The policy channel.

    Attributes:
        kind: "replay" (plays back the last teleop segment) or "act" (a checkpoint).
        checkpoint: the checkpoint file for "act".
        ensemble: how "act" turns action chunks into actions: "temporal" (temporal ensembling,
            the model runs every data step) or "queue" (a chunk's actions are played in order).
        ensemble_m: temporal ensembling decay, w_i = exp(-m * i) with w_0 the oldest prediction [-].
        execute_steps: "queue" mode: steps played from a chunk before the next inference (0: all).
        threads: torch threads for inference (the control loop needs the other cores).
        inference: where "act" runs its model: "process" (an inference process of its own, which
            keeps the GIL free for the control loop) or "thread" (the runner's worker thread).
        finetune_k: clips since the last fine-tune that start the next one (0: only on the
            operator's command).
        finetune_steps: optimiser steps of a live fine-tune.
        finetune_data: directories of the base demos and the clips (empty: the recording task's
            directory).
        finetune_dir: where fine-tuned checkpoints go (empty: next to ``checkpoint``).
        finetune_max_regression: a fine-tuned policy is swapped in only if its validation loss is
            at most (1 + this) times the running policy's on the same episodes [-].
        intervention_weighting: clip samples get a fixed share of each batch (Sirius's weighting).
        intervention_share: that share, in (0, 1) [-].
    """

    kind: str = "replay"
    checkpoint: str = ""
    ensemble: str = "temporal"
    ensemble_m: float = 0.01
    execute_steps: int = 0
    threads: int = 1
    inference: str = "process"
    finetune_k: int = 10
    finetune_steps: int = 2000
    finetune_data: tuple[str, ...] = ()
    finetune_dir: str = ""
    finetune_max_regression: float = 0.1
    intervention_weighting: bool = True
    intervention_share: float = 0.5

    def __post_init__(self) -> None:
        if self.kind not in ("replay", "act"):
            raise ConfigError(f"kind: must be one of replay, act; got {self.kind!r}")
        if self.kind == "act" and not self.checkpoint:
            raise ConfigError("checkpoint: required when kind = 'act'")
        if self.ensemble not in ("temporal", "queue"):
            raise ConfigError(f"ensemble: must be one of temporal, queue; got {self.ensemble!r}")
        if self.inference not in ("process", "thread"):
            raise ConfigError(f"inference: must be one of process, thread; got {self.inference!r}")
        _nonneg("ensemble_m", self.ensemble_m)
        _nonneg("finetune_max_regression", self.finetune_max_regression)
        _count("execute_steps", self.execute_steps, 0, 100_000)
        _count("threads", self.threads, 1, 256)
        _count("finetune_k", self.finetune_k, 0, 100_000)
        _count("finetune_steps", self.finetune_steps, 1, 10_000_000)
        if not (isinstance(self.finetune_data, tuple) and all(isinstance(d, str) and d for d in self.finetune_data)):
            raise ConfigError(f"finetune_data: must be a list of directory paths, got {self.finetune_data!r}")
        if not isinstance(self.intervention_weighting, bool):
            raise ConfigError(f"intervention_weighting: must be true or false, got {self.intervention_weighting!r}")
        share = self.intervention_share
        if not (isinstance(share, (int, float)) and 0.0 < share < 1.0):
            raise ConfigError(f"intervention_share: must be in (0, 1), got {share!r}")


@dataclass(frozen=True, kw_only=True)
class TuiKeys:
    """The console's key bindings, in Textual's key names; a comma separates alternatives.

    Attributes:
        toggle: take over / hand back.
        alpha_up: multiply alpha by ``map.alpha_step``.
        alpha_down: divide alpha by ``map.alpha_step``.
        presets: one key per entry of ``map.presets``, in order (the extra keys are unused).
        record: start / stop a demo recording.
        finetune: trigger a fine-tune.
        hold: the stop (HOLD).
        resume: leave HOLD into TELEOP.
        quit: quit safely (asks first while a recording is open).
        camera: the camera panel: the next camera, then hidden (``tui.view``).
        plots: the plot panel: plots or the same figures as numbers.
        reset: with a task on the table (``copilot tui --task``): HOLD, and the objects at the
            next layout.
    """

    toggle: str = "space"
    alpha_up: str = "plus"
    alpha_down: str = "minus"
    presets: tuple[str, ...] = ("1", "2", "3", "4", "5", "6", "7", "8", "9")
    record: str = "r"
    finetune: str = "f"
    hold: str = "h,escape"
    resume: str = "g"
    quit: str = "q"
    camera: str = "c"
    plots: str = "p"
    reset: str = "n"

    def __post_init__(self) -> None:
        seen: dict[str, str] = {}
        for action, spec in self.bindings():
            keys = [k.strip() for k in spec.split(",")] if isinstance(spec, str) else []
            if not keys or not all(keys):
                raise ConfigError(f"{action}: must name at least one key, got {spec!r}")
            for key in keys:
                if key in seen:
                    raise ConfigError(f"{action}: key {key!r} is already bound to {seen[key]}")
                seen[key] = action

    def bindings(self) -> tuple[tuple[str, str], ...]:
        """(action, keys) for every binding; presets appear as ``preset_1``, ``preset_2``, ..."""
        fixed = tuple((f.name, getattr(self, f.name)) for f in dataclasses.fields(self) if f.name != "presets")
        return fixed + tuple((f"preset_{i + 1}", k) for i, k in enumerate(self.presets))


@dataclass(frozen=True, kw_only=True)
class TuiConfig:
    """The operator's console (``copilot tui``).

    Attributes:
        refresh_hz: how often the screen's figures are refreshed [Hz]. Each refresh shares the
            event loop with the control loop and a frame of the terminal can outlast the gap
            between two control ticks, so the default sits just above the 10 Hz an operator needs.
        log_lines: events kept in the console's log.
        keys: the key bindings (a ``[tui.keys]`` table; keys not given keep their defaults).
    """

    refresh_hz: float = 10.5
    log_lines: int = 200
    keys: TuiKeys = field(default_factory=TuiKeys)

    def __post_init__(self) -> None:
        _positive("refresh_hz", self.refresh_hz)
        if self.refresh_hz > 60.0:
            raise ConfigError(f"refresh_hz: must be at most 60 (the terminal's frame rate), got {self.refresh_hz!r}")
        if not (isinstance(self.log_lines, int) and self.log_lines >= 10):
            raise ConfigError(f"log_lines: must be an integer >= 10, got {self.log_lines!r}")
        if isinstance(self.keys, dict):  # a [tui.keys] table from TOML
            object.__setattr__(self, "keys", section_from_table(TuiKeys, self.keys, "keys."))
        elif not isinstance(self.keys, TuiKeys):
            raise ConfigError(f"keys: must be a table of action = key, got {self.keys!r}")


def _count(name: str, value: int, lo: int, hi: int) -> None:
    if not (isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi):
        raise ConfigError(f"{name}: must be an integer in [{lo}, {hi}], got {value!r}")


def _plain_name(name: str, value: str) -> None:
    # These names become directory and HDF5 dataset names: no separators, nothing hidden.
    if not (
        isinstance(value, str)
        and value
        and value.strip() == value
        and not value.startswith(".")
        and not any(c in value for c in '/\\:*?"<>|')
    ):
        raise ConfigError(f"{name}: must be a plain name (no '/', '\\', ':' or leading '.'), got {value!r}")


@dataclass(frozen=True, kw_only=True)
class CameraConfig:
    """One camera recorded with every step (a ``[[recording.cameras]]`` table).

    Attributes:
        name: the camera's name: ``images/<name>`` in the files ("agentview", "wrist", ...).
        source: where frames come from: ``pattern`` (a generated moving pattern), ``mujoco:<camera>``
            (a render camera of the simulation), ``opencv:<index or path>``, or a bare device index
            or video path (OpenCV).
        width: image width [px].
        height: image height [px].
        fps: capture rate [Hz].
    """

    name: str = ""
    source: str = "pattern"
    width: int = 320
    height: int = 240
    fps: float = 30.0

    def __post_init__(self) -> None:
        _plain_name("name", self.name)
        if not (isinstance(self.source, str) and self.source.strip()):
            raise ConfigError(
                f"source: must name a camera source (pattern, mujoco:<camera>, opencv:<index|path>), got {self.source!r}"
            )
        _count("width", self.width, 8, 8192)
        _count("height", self.height, 8, 8192)
        _positive("fps", self.fps)
        if self.fps > 1000:
            raise ConfigError(f"fps: must be at most 1000, got {self.fps!r}")


@dataclass(frozen=True, kw_only=True)
class RecordingConfig:
    """Recording demonstrations and takeover clips (``docs/dataset.md``).

    Attributes:
        dir: root directory; files go to ``<dir>/<task>/demos`` and ``<dir>/<task>/clips``.
        task: the task's name (a directory name).
        rate_hz: steps recorded per second, each sampling the latest bus values [Hz].
        pre_steps: steps before a takeover kept at the start of its clip (0: none).
        queue_size: steps the writer thread may fall behind before steps are dropped (and counted).
        cameras: the cameras recorded with every step (none: state only).
        min_free_mb: a demo or clip does not start with less free disk space than this [MB]
            (the floor; with less than 30 min of recording left a warning says how long).
    """

    dir: str = "runs/recordings"
    task: str = "default"
    rate_hz: float = 30.0
    pre_steps: int = 15
    queue_size: int = 256
    cameras: tuple[CameraConfig, ...] = ()
    min_free_mb: float = 100.0

    def __post_init__(self) -> None:
        if not (isinstance(self.dir, str) and self.dir.strip()):
            raise ConfigError(f"dir: must be a directory path, got {self.dir!r}")
        _plain_name("task", self.task)
        _positive("rate_hz", self.rate_hz)
        if self.rate_hz > 1000:
            raise ConfigError(f"rate_hz: must be at most 1000 (the control rate), got {self.rate_hz!r}")
        _count("pre_steps", self.pre_steps, 0, 100_000)
        _count("queue_size", self.queue_size, 1, 1_000_000)
        if (
            isinstance(self.min_free_mb, bool)
            or not isinstance(self.min_free_mb, (int, float))
            or not 0 <= self.min_free_mb < 1e9
        ):
            raise ConfigError(f"min_free_mb: must be a number of MB >= 0, got {self.min_free_mb!r}")
        if not isinstance(self.cameras, tuple):
            raise ConfigError(f"cameras: must be a list of [[recording.cameras]] tables, got {self.cameras!r}")
        cams = tuple(
            section_from_table(CameraConfig, c, f"cameras[{i}].") if isinstance(c, dict) else c
            for i, c in enumerate(self.cameras)
        )
        for i, c in enumerate(cams):
            if not isinstance(c, CameraConfig):
                raise ConfigError(f"cameras[{i}]: must be a table with name, source, width, height, fps; got {c!r}")
        names = [c.name for c in cams]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ConfigError(f"cameras: names must be unique, {dup[0]!r} appears {names.count(dup[0])} times")
        object.__setattr__(self, "cameras", cams)  # TOML tables -> CameraConfig


@dataclass(frozen=True, kw_only=True)
class CopilotConfig:
    """The whole configuration, one section per component."""

    leader: LeaderConfig = field(default_factory=LeaderConfig)
    follower: FollowerConfig = field(default_factory=FollowerConfig)
    map: MapConfig = field(default_factory=MapConfig)
    loops: LoopConfig = field(default_factory=LoopConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    gains: GainsConfig = field(default_factory=GainsConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    tui: TuiConfig = field(default_factory=TuiConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)


def _convert(value: Any, hint: Any, key: str) -> Any:
    """TOML value -> the field's type: lists become (nested) tuples; ints are accepted as floats."""
    origin = get_origin(hint)
    args = [a for a in get_args(hint) if a is not type(None)]
    if origin is None and hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if origin in (tuple,) or (args and get_origin(args[0]) is tuple):
        if not isinstance(value, list):
            raise ConfigError(f"{key}: must be a list, got {value!r}")
        return tuple(tuple(v) if isinstance(v, list) else v for v in value)
    if hint in (str,) and not isinstance(value, str):
        raise ConfigError(f"{key}: must be a string, got {value!r}")
    for kind in [hint, *args]:
        if isinstance(kind, type) and dataclasses.is_dataclass(kind) and isinstance(value, dict):
            return section_from_table(kind, value, f"{key}.")  # a sub-table ([leader.serial.imu])
    return value


def section_from_table(cls: type, data: dict[str, Any], where: str) -> Any:
    """A section dataclass from its parsed TOML table: unknown keys and bad values name the key."""
    hints = get_type_hints(cls)
    # A field with "from" metadata is filled in from elsewhere in the file, not a key of this table.
    names = [f.name for f in dataclasses.fields(cls) if "from" not in f.metadata]
    unknown = sorted(set(data) - set(names))
    moved: dict[str, str] = getattr(cls, "MOVED_KEYS", {})
    if unknown and unknown[0] in moved:
        raise ConfigError(f"{where}{unknown[0]}: moved to {moved[unknown[0]]}")
    if unknown:
        raise ConfigError(f"{where}{unknown[0]}: unknown key; valid keys: {', '.join(names)}")
    kwargs = {k: _convert(v, hints[k], f"{where}{k}") for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError as err:
        raise ConfigError(f"{where}{err}") from err
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{where}{err}") from err


def config_from_dict(data: dict[str, Any], source: str = "<config>") -> CopilotConfig:
    """Build and validate a configuration from a parsed TOML document."""
    sections = {f.name: f for f in dataclasses.fields(CopilotConfig)}
    unknown = sorted(set(data) - set(sections))
    if unknown:
        raise ConfigError(f"{source}: [{unknown[0]}]: unknown section; valid sections: {', '.join(sections)}")
    hints = get_type_hints(CopilotConfig)
    parts = {}
    for name, value in data.items():
        if not isinstance(value, dict):
            raise ConfigError(f"{source}: {name}: must be a table [{name}]")
        parts[name] = section_from_table(hints[name], value, f"{source}: [{name}] ")
    return CopilotConfig(**parts)


def load_config(path: str | Path | None) -> CopilotConfig:
    """Load a TOML file (None gives the simulated defaults)."""
    if path is None:
        return CopilotConfig()
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError as err:
        raise ConfigError(f"{p}: no such config file") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p}: not valid TOML: {err}") from err
    return config_from_dict(data, str(p))
