"""The controller's configuration: one TOML file loaded into frozen, validated dataclasses.

Every section is a keyword-only frozen dataclass whose ``__post_init__`` rejects bad values; the
loader adds the file and the key to the message (``setup.toml: [map] alpha: must be > 0, got -1``)
and rejects unknown keys, listing the valid ones. The defaults describe the simulated setup (the
reference leader driving a Panda in MuJoCo), so ``copilot run --sim`` needs no file at all.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

import numpy as np

from copilot.errors import ConfigError
from copilot.geometry import is_rotation

__all__ = [
    "LeaderConfig",
    "FollowerConfig",
    "MapConfig",
    "LoopConfig",
    "SafetyConfig",
    "GainsConfig",
    "PolicyConfig",
    "CopilotConfig",
    "load_config",
    "config_from_dict",
]

PANDA_URDF = "panda_description/urdf/panda.urdf"
PANDA_READY = (0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785)


def _positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ConfigError(f"{name}: must be a finite number > 0, got {value!r}")


def _nonneg(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        raise ConfigError(f"{name}: must be a finite number >= 0, got {value!r}")


def _vector(name: str, value: tuple[float, ...] | None, n: int | None = None) -> None:
    if value is None:
        return
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != 1 or (n is not None and a.size != n) or not np.all(np.isfinite(a)):
        want = f"{n} finite numbers" if n else "a list of finite numbers"
        raise ConfigError(f"{name}: must be {want}, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class LeaderConfig:
    """The leader device.

    Attributes:
        driver: "sim" (kinematic model moved by a scripted operator) or a driver name that later
            issues add ("emulated", "serial", "can").
        urdf: the leader's URDF; empty means the reference leader shipped with copilot.
        ee_frame: the handle frame.
        home: (n,) joint angles of the comfortable middle pose [rad]; c_l defaults to its FK.
    """

    driver: str = "sim"
    urdf: str = ""
    ee_frame: str = "handle"
    home: tuple[float, ...] = (0.0, 0.3, -0.5)

    def __post_init__(self) -> None:
        if not self.driver:
            raise ConfigError("driver: must not be empty")
        _vector("home", self.home)


@dataclass(frozen=True, kw_only=True)
class FollowerConfig:
    """The follower arm.

    Attributes:
        driver: "mujoco" (simulated) or a driver name that later issues add ("franka", "can").
        urdf: URDF path (or relative to example-robot-data's robots/).
        ee_frame: end-effector frame.
        gripper_joints: joints expected outside the arm chain (checked against the URDF when set).
        home: (n,) joint angles of the start pose [rad]; c_t defaults to its FK.
    """

    driver: str = "mujoco"
    urdf: str = PANDA_URDF
    ee_frame: str = "panda_hand"
    gripper_joints: tuple[str, ...] = ()
    home: tuple[float, ...] = PANDA_READY

    def __post_init__(self) -> None:
        if not self.driver or not self.urdf or not self.ee_frame:
            raise ConfigError("driver, urdf and ee_frame must not be empty")
        _vector("home", self.home)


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
    """Loop rates.

    Attributes:
        control_hz: the control loop (mapping, arbiter, safety) [Hz].
        policy_hz: how often the policy is queried [Hz].
        stats_hz: how often loop statistics are published [Hz].
    """

    control_hz: float = 1000.0
    policy_hz: float = 100.0
    stats_hz: float = 10.0

    def __post_init__(self) -> None:
        for name in ("control_hz", "policy_hz", "stats_hz"):
            _positive(name, getattr(self, name))
        if self.policy_hz > self.control_hz:
            raise ConfigError(f"policy_hz: must not exceed control_hz ({self.control_hz}), got {self.policy_hz}")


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
    """

    kind: str = "replay"
    checkpoint: str = ""

    def __post_init__(self) -> None:
        if self.kind not in ("replay", "act"):
            raise ConfigError(f"kind: must be one of replay, act; got {self.kind!r}")
        if self.kind == "act" and not self.checkpoint:
            raise ConfigError("checkpoint: required when kind = 'act'")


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
    return value


def _section(cls: type, data: dict[str, Any], where: str) -> Any:
    hints = get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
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
        parts[name] = _section(hints[name], value, f"{source}: [{name}] ")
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
