"""A follower arm of MIT-mode CAN motors: any URDF, one motor per arm joint.

The arm is known by its URDF (joint order, position, velocity and effort limits, and the inertias
for gravity compensation) and a joint map from the config's ``[follower.can]`` table: URDF joint
name -> motor id, sign, offset, gear, motor model and gains. ``connect`` enables the motors, checks
that every joint reads inside its URDF limits (a wrong sign or offset is caught before any torque)
and holds the arm where it is; ``close`` disables them. Each command is one MIT set-point per
motor: the position target clipped to the URDF limits, a velocity feed-forward from successive
targets, the configured stiffness and damping, and (``gravity_comp``) the RNEA gravity torque at the
measured pose as feed-forward, clamped to the effort limits. While the controller sends nothing
(a stalled loop), a keep-alive thread re-sends the last target every ``keepalive_ms``, so the arm
holds its pose and its replies keep coming. A motor whose latest reply is older than ``stale_ms``
makes the state carry a fault, so the controller holds.

An arm without brakes falls when its motors are disabled: park it before ``close``.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, ClassVar, cast

import numpy as np

from copilot.clock import MONOTONIC, Clock
from copilot.config import DeviceSection
from copilot.devices import Follower
from copilot.errors import ConfigError, DeviceError
from copilot.kinematics import RobotModel
from copilot.messages import FollowerCommand, FollowerState, vec
from drivers.can_motors.bus import CanSettings, JointMotor, MotorBus, StampedReply, check_ranges
from drivers.can_motors.mit import MitCommand, MotorLimits, motor_limits

__all__ = ["CanArmJoint", "CanArmConfig", "CanArm"]


def _number(where: str, v: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    if ok and positive:
        ok = v > 0
    if ok and nonneg:
        ok = v >= 0
    if not ok:
        want = "> 0" if positive else ">= 0" if nonneg else ""
        raise ConfigError(f"{where}: must be a finite number {want}".rstrip() + f", got {v!r}")
    return float(v)


def _keys(prefix: str, table: Mapping[str, Any], valid: tuple[str, ...]) -> None:
    if not isinstance(table, Mapping):
        raise ConfigError(f"{prefix.rstrip('.') or 'can'}: must be a table, got {table!r}")
    unknown = sorted(set(table) - set(valid))
    if unknown:
        raise ConfigError(f"{prefix}{unknown[0]}: unknown key; valid keys: {', '.join(valid)}")


@dataclass(frozen=True, kw_only=True, slots=True)
class CanArmJoint:
    """One arm joint's motor.

    Attributes:
        joint: the URDF joint name.
        motor_id: the motor's CAN id.
        motor: the motor model (see :data:`drivers.can_motors.mit.MOTOR_MODELS`).
        sign: +1 or -1, motor direction relative to the URDF axis [-].
        offset: joint angle at the motor's zero [rad].
        gear: motor output turns per joint turn [-].
        kp: joint stiffness of the position servo [N m/rad].
        kd: joint damping of the position servo [N m s/rad].
    """

    joint: str
    motor_id: int
    motor: str
    sign: float = 1.0
    offset: float = 0.0
    gear: float = 1.0
    kp: float = 40.0
    kd: float = 1.5

    def motor_map(self) -> JointMotor:
        """The joint-to-motor map the motor layer uses."""
        return JointMotor(
            motor_id=self.motor_id,
            limits=motor_limits(self.motor, f"joints.{self.joint}.motor"),
            sign=self.sign,
            offset=self.offset,
            gear=self.gear,
            name=self.joint,
        )


@dataclass(frozen=True, kw_only=True)
class CanArmConfig(CanSettings, DeviceSection):
    """The ``[follower.can]`` table: the bus, the joint map and the servo settings.

    The bus fields are :class:`~drivers.can_motors.bus.CanSettings`'s (interface, channel, bitrate,
    host_id, id_bits, rx_poll_s, tx_timeout_s, max_rate_hz), as the CAN leader's ``[leader.can.bus]``
    are; only the rate limit's default differs (below).

    Attributes:
        joints: one entry per URDF arm joint.
        stale_ms: a motor whose latest reply is older than this is a fault [ms].
        enable_timeout_s: how long ``connect`` waits for every motor to answer [s].
        limit_tolerance: how far outside its URDF limits a joint may read at connect [rad].
        gravity_comp: add the URDF's gravity torque at the measured pose as feed-forward.
        keepalive_ms: when the controller sent no target for this long, the driver sends the last
            one again, so the arm holds its pose and its state stays fresh [ms]; 0: never (the
            motors' own timeout, where they have one, then drops the torque).
        max_rate_hz: the most set-points per motor and second [Hz]; faster commands are thinned
            out (the newest target goes). A round costs one command and one reply per motor:
            six motors at 1 kHz would need 1.33 Mbit/s, so 500 Hz (67 % of 1 Mbit/s) by default.
    """

    TABLE_REQUIRED: ClassVar[bool] = True  # the joint map has no defaults
    joints: tuple[CanArmJoint, ...] = ()
    stale_ms: float = 30.0
    enable_timeout_s: float = 0.5
    limit_tolerance: float = 0.05
    gravity_comp: bool = True
    keepalive_ms: float = 10.0
    max_rate_hz: float = 500.0

    def __post_init__(self) -> None:
        CanSettings.__post_init__(self)  # interface, channel, bitrate, the id convention, the rates
        _number("stale_ms", self.stale_ms, positive=True)
        _number("enable_timeout_s", self.enable_timeout_s, positive=True)
        _number("limit_tolerance", self.limit_tolerance, nonneg=True)
        _number("keepalive_ms", self.keepalive_ms, nonneg=True)
        if not isinstance(self.gravity_comp, bool):
            raise ConfigError(f"gravity_comp: must be true or false, got {self.gravity_comp!r}")
        if not self.joints:
            raise ConfigError("joints: the joint map is empty: one [follower.can.joints.NAME] per arm joint")
        ids = [j.motor_id for j in self.joints]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ConfigError(f"joints: motor ids must be unique, repeated: {', '.join(map(str, dup))}")
        for j in self.joints:
            j.motor_map()  # validates id, model name, sign, offset and gear with the joint's name

    @property
    def settings(self) -> CanSettings:
        """The bus settings (this section is one)."""
        return self

    @classmethod
    def from_table(cls, table: Mapping[str, Any], where: str = "[follower.can]") -> CanArmConfig:
        """Validate the parsed ``[follower.can]`` TOML table; every error names the key.

        Top-level keys are those of this class, plus ``motor``, ``kp`` and ``kd``: the defaults of
        the joints that do not set their own. ``joints`` maps each URDF joint name to a table with
        ``id`` (required), ``motor``, ``sign``, ``offset``, ``gear``, ``kp`` and ``kd``.
        """
        own = tuple(f.name for f in fields(cls))
        valid = (*own, "motor", "kp", "kd")
        try:
            _keys("", table, valid)
            data = dict(table)
            motor = data.pop("motor", None)
            kp = data.pop("kp", 40.0)
            kd = data.pop("kd", 1.5)
            raw = data.pop("joints", None)
            if raw is None or not isinstance(raw, Mapping) or not raw:
                raise ConfigError("joints: required, one table per arm joint ({joint = {id = 1, motor = ...}})")
            joints = []
            for name, jt in raw.items():
                jw = f"joints.{name}"
                _keys(f"{jw}.", jt, ("id", "motor", "sign", "offset", "gear", "kp", "kd"))
                if "id" not in jt:
                    raise ConfigError(f"{jw}.id: required (the motor's CAN id)")
                m = jt.get("motor", motor)
                if m is None:
                    raise ConfigError(f"{jw}.motor: required (or a default `motor` for all joints)")
                if not isinstance(m, str):
                    raise ConfigError(f"{jw}.motor: must be a motor model name, got {m!r}")
                joints.append(
                    CanArmJoint(
                        joint=name,
                        motor_id=jt["id"],
                        motor=m,
                        sign=_number(f"{jw}.sign", jt.get("sign", 1.0)),
                        offset=_number(f"{jw}.offset", jt.get("offset", 0.0)),
                        gear=_number(f"{jw}.gear", jt.get("gear", 1.0), positive=True),
                        kp=_number(f"{jw}.kp", jt.get("kp", kp), nonneg=True),
                        kd=_number(f"{jw}.kd", jt.get("kd", kd), nonneg=True),
                    )
                )
            return cls(joints=tuple(joints), **data)
        except ConfigError as err:
            msg = str(err)
            raise ConfigError(msg if msg.startswith(where) else f"{where} {msg}") from err
        except TypeError as err:
            raise ConfigError(f"{where} {err}") from err

    def motor_limits(self) -> dict[int, MotorLimits]:
        """Each motor's fixed-point ranges by id (what the motor bus needs)."""
        return {j.motor_id: j.motor_map().limits for j in self.joints}


class CanArm(Follower):
    """A follower arm of MIT-mode CAN motors.

    Args:
        motors: the motor bus (opened in ``connect``, closed in ``close``).
        config: the joint map and servo settings; its joints must be exactly the model's arm joints.
        model: the follower's kinematic model (joint order, limits, gravity).
        clock: the time source of the stamps.
    """

    name = "can-arm"

    def __init__(self, motors: MotorBus, config: CanArmConfig, model: RobotModel, *, clock: Clock = MONOTONIC) -> None:
        super().__init__()
        by_name = {j.joint: j for j in config.joints}
        names = model.joint_names
        unknown = [n for n in by_name if n not in names]
        if unknown:
            raise ConfigError(
                f"[follower.can] joints.{unknown[0]}: not an arm joint of {model.name!r}; arm joints: {', '.join(names)}"
            )
        missing = [n for n in names if n not in by_name]
        if missing:
            raise ConfigError(f"[follower.can] joints: no motor for {', '.join(missing)} (arm joints: {', '.join(names)})")
        self.config = config
        self.arm = tuple(by_name[n] for n in names)
        self.joints = tuple(j.motor_map() for j in self.arm)
        for j in self.joints:
            if j.motor_id not in motors.motors:
                raise ConfigError(f"{j.label}: not on the motor bus (ids: {', '.join(map(str, motors.motors))})")
        lim = model.limits
        check_ranges(self.joints, names, lim.lower, lim.upper)
        self.motors = motors
        self.model = model.copy()  # its own Pinocchio buffer (gravity on the event loop)
        self.clock = clock
        self.dof = model.dof
        self.joint_names = names
        self._kp = np.array([j.kp for j in self.arm])
        self._kd = np.array([j.kd for j in self.arm])
        motor_tau = np.array([j.torque_limit for j in self.joints])
        self.torque_limits = np.minimum(np.where(lim.effort > 0, lim.effort, np.inf), motor_tau)
        self._stale_ns = int(config.stale_ms * 1e6)
        self._gripper = 0.0
        self._prev: tuple[int, np.ndarray] | None = None  # (t_ns, q) of the last controller target
        self._state: FollowerState | None = None
        self._key: tuple[int, ...] = ()
        self._commands = 0
        self._bad_commands = 0
        # The bus's idle thread re-sends the last target with its own model (Pinocchio buffers
        # are per thread).
        self._idle_model = model.copy()
        self._hold_q: np.ndarray | None = None

    # ------------------------------------------------------------------ device interface
    async def _connect(self) -> None:
        await asyncio.to_thread(self.motors.open)
        ids = [j.motor_id for j in self.joints]
        try:
            self.motors.enable(ids)
            await asyncio.to_thread(self.motors.require_replies, self.config.enable_timeout_s, f"{self.name} enable", ids)
            q, _ = self._measured()
            lim, tol = self.model.limits, self.config.limit_tolerance
            for name, v, a, b in zip(self.joint_names, q, lim.lower, lim.upper):
                if not (a - tol <= v <= b + tol):
                    raise DeviceError(
                        f"{self.name}: joint {name!r} reads {v:.3f} rad, outside its URDF limits {a:.3f} .. {b:.3f}: "
                        "check its sign, offset and zero before enabling torque"
                    )
            self._prev = None
            self._state = None
            self._send(lim.clip(q), np.zeros(self.dof), q, self.model)  # hold where it is: no jump at enable
            await asyncio.to_thread(self.motors.require_replies, self.config.enable_timeout_s, f"{self.name} hold", ids)
            if self.config.keepalive_ms > 0:
                self.motors.start_idle(self.config.keepalive_ms * 1e-3, self._hold_frames)
        except BaseException:
            await self._shutdown()
            raise

    async def _close(self) -> None:
        await self._shutdown()

    async def _shutdown(self) -> None:
        try:
            await asyncio.to_thread(self.motors.release, [j.motor_id for j in self.joints])
        finally:
            await asyncio.to_thread(self.motors.close)

    def _measured(self) -> tuple[np.ndarray, np.ndarray]:
        """Joint angles [rad] and velocities [rad/s] from the latest replies."""
        latest = [self.motors.latest(j.motor_id) for j in self.joints]
        if any(r is None for r in latest):
            silent = [j.label for j, r in zip(self.joints, latest) if r is None]
            raise DeviceError(f"{self.name}: no reply yet from {', '.join(silent)}")
        reps = cast("list[StampedReply]", latest)  # every motor has replied (checked above)
        q = np.array([j.joint_position(r.reply.position) for j, r in zip(self.joints, reps)])
        dq = np.array([j.joint_velocity(r.reply.velocity) for j, r in zip(self.joints, reps)])
        return q, dq

    async def _read(self) -> FollowerState:
        now = self.clock.now_ns()
        latest = [self.motors.latest(j.motor_id) for j in self.joints]
        if any(r is None for r in latest):
            silent = [j.label for j, r in zip(self.joints, latest) if r is None]
            raise DeviceError(f"{self.name}: no reply yet from {', '.join(silent)}")
        reps = cast("list[StampedReply]", latest)  # every motor has replied (checked above)
        stale = [(j, now - r.t_ns) for j, r in zip(self.joints, reps) if now - r.t_ns > self._stale_ns]
        key = tuple(r.count for r in reps) + (len(stale),)
        if self._state is not None and key == self._key and not stale:
            return self._state  # nothing new: the same sample (the controller publishes new ones only)
        fault = None
        if stale:
            fault = "; ".join(f"no reply from {j.label} for {age * 1e-6:.0f} ms" for j, age in stale)
        else:
            errs = [(j, r.reply.status) for j, r in zip(self.joints, reps) if r.reply.status]
            if errs:
                fault = "; ".join(f"{j.label} reports error code {s:#x}" for j, s in errs)
        q = np.array([j.joint_position(r.reply.position) for j, r in zip(self.joints, reps)])
        dq = np.array([j.joint_velocity(r.reply.velocity) for j, r in zip(self.joints, reps)])
        t = min(r.t_ns for r in reps)
        self._state = FollowerState(t, vec(q), vec(dq), self._gripper, None, fault)
        self._key = key
        return self._state

    async def _command(self, cmd: FollowerCommand) -> None:
        if cmd.q.shape != (self.dof,):
            raise DeviceError(f"{self.name}: command has {cmd.q.shape[0]} joints, expected {self.dof}")
        q_meas, _ = self._measured()  # the newest replies, whether or not anyone read them
        if not math.isfinite(float(np.sum(cmd.q))):
            # Never turn a NaN into a clamped set-point: keep servoing the last good target.
            self._bad_commands += 1
            if self._hold_q is not None:
                self._send(self._hold_q, np.zeros(self.dof), q_meas, self.model)
            return
        q = self.model.limits.clip(cmd.q)
        dq = np.zeros(self.dof)
        if self._prev is not None:
            t_prev, q_prev = self._prev
            dt = (cmd.t_ns - t_prev) * 1e-9
            if 0.0 < dt <= 0.05:  # successive targets of a running control loop
                v = self.model.limits.velocity
                dq = np.clip((q - q_prev) / dt, -v, v)
        self._prev = (cmd.t_ns, q)
        self._gripper = float(cmd.gripper)
        self._send(q, dq, q_meas, self.model)
        self._commands += 1

    def _frames(self, q: np.ndarray, dq: np.ndarray, q_meas: np.ndarray, model: RobotModel) -> dict[int, MitCommand]:
        """One set-point per motor: target ``q`` [rad], ``dq`` [rad/s], gravity at ``q_meas``."""
        tau = model.gravity(q_meas) if self.config.gravity_comp else np.zeros(self.dof)
        tau = np.clip(tau, -self.torque_limits, self.torque_limits)
        return {
            j.motor_id: j.command(float(q[i]), float(dq[i]), float(self._kp[i]), float(self._kd[i]), float(tau[i]))
            for i, j in enumerate(self.joints)
        }

    def _send(self, q: np.ndarray, dq: np.ndarray, q_meas: np.ndarray, model: RobotModel) -> None:
        self._hold_q = q
        self.motors.send_commands(self._frames(q, dq, q_meas, model))

    def _hold_frames(self) -> dict[int, MitCommand] | None:
        """The idle round (on the bus's idle thread): hold the last target, gravity at the measured
        pose, no velocity feed-forward. MIT motors answer only when spoken to, and many drop their
        torque after a silence: without it a stalled control loop would let a loaded arm fall."""
        q = self._hold_q
        if q is None:
            return None
        q_meas, _ = self._measured()
        return self._frames(q, np.zeros(self.dof), q_meas, self._idle_model)

    @property
    def counters(self) -> dict[str, int]:
        """The motor bus's counters (``idle_rounds``: the keep-alive's), the commands sent, those refused."""
        return {**self.motors.counters, "commands": self._commands, "bad_commands": self._bad_commands}
