"""The leader device with its joint motors on a CAN bus (MIT mode) and its handle IMU on its own link.

Joint angles and velocities come from the motors' replies (``q = offset + sign * p / gear``), the
handle's orientation (and trigger and buttons) from an :class:`OrientationSource`: the handle board
on its serial link in a real device, read by the serial leader's driver and its IMU filter
(:class:`DeviceOrientation`), or a fixed orientation where there is none. The host computes the
torque law (the controller's :class:`~copilot.messages.LeaderCommand`); this driver turns it into
one MIT set-point per motor and tick:

    p_des = q_target,  v_des = 0,  kp, kd as commanded,
    t_ff  = tau_ff (+ Coulomb and viscous friction compensation when ``friction_comp``),

with the feed-forward clamped to the joint's torque limit (the configured limits, else the URDF's
effort limits, never above the motor's torque range) and the targets to the URDF's joint limits;
the motor's firmware clamps the total torque to its range. A leader sample is
as old as its oldest part: a motor that stops answering, or an IMU that goes quiet, makes the
whole sample stale, so the controller's watchdog holds the follower.
"""

from __future__ import annotations

import abc
import asyncio
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from copilot.clock import MONOTONIC, Clock
from copilot.devices import Leader
from copilot.errors import ConfigError, DeviceError
from copilot.geometry import readonly
from copilot.kinematics import RobotModel
from copilot.messages import LeaderCommand, LeaderState, vec
from drivers.can_motors.bus import JointMotor, MotorBus, StampedReply, check_ranges
from drivers.can_motors.mit import MitCodecError, MitCommand

__all__ = ["HandleSample", "OrientationSource", "FixedOrientation", "DeviceOrientation", "FrictionModel", "CanLeader"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class HandleSample:
    """What the handle's sensor board reports.

    Attributes:
        t_ns: measurement time [ns, on the leader's clock].
        rotation: (3, 3) handle orientation in the leader base frame, or None (use the FK's).
        gripper: trigger, 0 open .. 1 closed [-].
        buttons: button bitmask (bit 0: the takeover button).
    """

    t_ns: int
    rotation: FloatArray | None
    gripper: float = 0.0
    buttons: int = 0


class OrientationSource(abc.ABC):
    """Where the handle's orientation comes from (an IMU and its fusion, on its own thread or port).

    ``start`` and ``stop`` open and release whatever it reads; ``read`` returns the newest sample
    at once, never waiting for a new one (None before the first).
    """

    async def start(self) -> None:
        """Open the sensor's transport and start sampling."""

    async def stop(self) -> None:
        """Stop sampling and release the transport."""

    @abc.abstractmethod
    async def read(self) -> HandleSample | None:
        """The newest sample, or None before the first."""

    @property
    def counters(self) -> dict[str, int]:
        """The source's own traffic and error counters."""
        return {}


class FixedOrientation(OrientationSource):
    """A handle without an IMU: a constant orientation (or None: the FK's), always fresh.

    Args:
        rotation: (3, 3) orientation in the leader base frame; None hands the FK's orientation on.
        clock: the leader's clock (the samples are stamped now).
    """

    def __init__(self, rotation: ArrayLike | None = None, clock: Clock = MONOTONIC) -> None:
        self.rotation = readonly(np.asarray(rotation, dtype=np.float64)) if rotation is not None else None
        if self.rotation is not None and self.rotation.shape != (3, 3):
            raise ConfigError(f"rotation: must be a 3x3 matrix, got shape {self.rotation.shape}")
        self.clock = clock

    async def read(self) -> HandleSample:
        return HandleSample(self.clock.now_ns(), self.rotation)


class DeviceOrientation(OrientationSource):
    """The handle board as a device of its own: any :class:`~copilot.devices.Leader` whose samples
    carry the orientation, trigger and buttons (the serial leader on an IMU-only board, a simulated
    leader in tests). Its joints, if any, are ignored; it is connected and closed with the CAN leader.
    """

    def __init__(self, device: Leader) -> None:
        self.device = device

    async def start(self) -> None:
        await self.device.connect()

    async def stop(self) -> None:
        await self.device.close()

    async def read(self) -> HandleSample:
        s = await self.device.read()
        return HandleSample(s.t_ns, s.orientation, s.gripper, s.buttons)

    @property
    def counters(self) -> dict[str, int]:
        return self.device.counters


@dataclass(frozen=True, kw_only=True, slots=True)
class FrictionModel:
    """Coulomb plus viscous joint friction, compensated in TELEOP.

    Attributes:
        coulomb: (n,) Coulomb friction per joint [N m].
        viscous: (n,) viscous friction per joint [N m s/rad].
        velocity_eps: velocity over which the Coulomb term ramps in (tanh) [rad/s].
    """

    coulomb: tuple[float, ...]
    viscous: tuple[float, ...]
    velocity_eps: float = 0.05

    def __post_init__(self) -> None:
        if len(self.coulomb) != len(self.viscous):
            raise ConfigError(f"coulomb and viscous: one value per joint each, got {len(self.coulomb)} and {len(self.viscous)}")
        if not all(math.isfinite(v) and v >= 0 for v in (*self.coulomb, *self.viscous)):
            raise ConfigError("coulomb and viscous: must be finite numbers >= 0")
        if not (math.isfinite(self.velocity_eps) and self.velocity_eps > 0):
            raise ConfigError(f"velocity_eps: must be a finite number > 0 [rad/s], got {self.velocity_eps!r}")

    @classmethod
    def from_model(cls, model: RobotModel) -> FrictionModel:
        """The URDF's ``<dynamics friction= damping=>`` values."""
        m = model.pin_model
        return cls(coulomb=tuple(float(v) for v in m.friction), viscous=tuple(float(v) for v in m.damping))

    def torque(self, dq: FloatArray) -> FloatArray:
        """(n,) the friction torque at joint velocities ``dq`` [N m] (what compensation adds)."""
        c, b = np.asarray(self.coulomb), np.asarray(self.viscous)
        return c * np.tanh(dq / self.velocity_eps) + b * dq


class CanLeader(Leader):
    """A leader whose joints are MIT-mode motors on a CAN bus.

    Args:
        motors: the motor bus (opened in ``connect``, closed in ``close``).
        joints: one motor per leader joint, in the model's joint order.
        model: the leader's kinematic model (joint limits, effort limits, friction).
        orientation: the handle's orientation source; a :class:`FixedOrientation` (the FK's
            orientation) when None.
        friction: the friction model compensated in TELEOP; the URDF's by default.
        torque_limits: (n,) joint torque limits [N m]; default: the URDF's effort limits, and
            never more than the motors' torque ranges allow.
        enable_timeout_s: how long ``connect`` waits for every motor to answer the enable [s].
        idle_s: after this long without a command the leader *floats*: the bus's idle thread sends
            gravity compensation at the measured pose with ``idle_kd`` damping, no PD target and
            no force feedback, every ``idle_s``, so the handle stays where the hand leaves it and
            the samples stay fresh [s]; 0: never (the samples then age until the next command).
        idle_kd: joint damping while floating [N m s/rad].
        clock: the time source of the samples' stamps.

    If the whole host goes, the motors' own timeout (where the firmware has one) drops the torque.
    """

    name = "can-leader"

    def __init__(
        self,
        motors: MotorBus,
        joints: Sequence[JointMotor],
        model: RobotModel,
        *,
        orientation: OrientationSource | None = None,
        friction: FrictionModel | None = None,
        torque_limits: ArrayLike | None = None,
        enable_timeout_s: float = 0.5,
        idle_s: float = 0.02,
        idle_kd: float = 0.02,
        clock: Clock = MONOTONIC,
    ) -> None:
        super().__init__()
        if not (math.isfinite(idle_s) and idle_s >= 0 and math.isfinite(idle_kd) and idle_kd >= 0):
            raise ConfigError(f"idle_s and idle_kd: must be finite numbers >= 0, got {idle_s!r}, {idle_kd!r}")
        self.joints = tuple(joints)
        self.dof = model.dof
        if len(self.joints) != model.dof:
            raise ConfigError(
                f"can_motor_ids: the leader {model.name!r} has {model.dof} joints "
                f"({', '.join(model.joint_names)}), got {len(self.joints)} motors"
            )
        for j in self.joints:
            if j.motor_id not in motors.motors:
                raise ConfigError(f"{j.label}: not on the motor bus (ids: {', '.join(map(str, motors.motors))})")
        check_ranges(self.joints, model.joint_names, model.limits.lower, model.limits.upper)
        self.motors = motors
        self.model = model
        self.clock = clock
        self.orientation = orientation or FixedOrientation(None, clock)
        self.friction = friction or FrictionModel.from_model(model)
        if len(self.friction.coulomb) != self.dof:
            raise ConfigError(f"friction: {len(self.friction.coulomb)} joints, the leader has {self.dof}")
        motor_limit = np.array([j.torque_limit for j in self.joints])
        urdf = np.where(model.limits.effort > 0, model.limits.effort, np.inf)
        lim = np.minimum(urdf, motor_limit)
        if torque_limits is not None:
            given = np.asarray(torque_limits, dtype=np.float64)
            if given.shape != (self.dof,) or not np.all(np.isfinite(given)) or np.any(given < 0):
                raise ConfigError(f"torque_limits: must be {self.dof} finite numbers >= 0 [N m], got {torque_limits!r}")
            lim = np.minimum(given, motor_limit)
        self.torque_limits = readonly(lim)
        # One velocity step of the reply at the joint [rad/s]: the 12-bit field cannot say 0 (it
        # reads +-half a step at rest), so friction compensation counts anything below as still.
        self._v_lsb = np.array([j.limits.resolution()["v"] / j.gear for j in self.joints])
        self.enable_timeout_s = enable_timeout_s
        self.idle_s, self.idle_kd = idle_s, idle_kd
        self._idle_model = model.copy()  # gravity on the bus's idle thread: its own Pinocchio buffer
        self._state: LeaderState | None = None
        self._key: tuple[int, ...] = ()
        self._bad_commands = 0
        self._commands = 0

    # ------------------------------------------------------------------ device interface
    async def _connect(self) -> None:
        await asyncio.to_thread(self.motors.open)
        try:
            await self.orientation.start()  # first: a handle board that fails never sees a motor enabled
            ids = [j.motor_id for j in self.joints]
            self.motors.enable(ids)
            await asyncio.to_thread(self.motors.require_replies, self.enable_timeout_s, f"{self.name} enable", ids)
            if self.idle_s > 0:
                self.motors.start_idle(self.idle_s, self._float_frames)
        except BaseException:
            await self._shutdown()
            raise

    async def _close(self) -> None:
        await self._shutdown()

    async def _shutdown(self) -> None:
        try:
            await asyncio.to_thread(self.motors.release, [j.motor_id for j in self.joints])
        finally:
            try:
                await self.orientation.stop()
            finally:
                await asyncio.to_thread(self.motors.close)

    async def _read(self) -> LeaderState:
        latest = [self.motors.latest(j.motor_id) for j in self.joints]
        if any(r is None for r in latest):
            silent = [j.label for j, r in zip(self.joints, latest) if r is None]
            raise DeviceError(f"{self.name}: no reply yet from {', '.join(silent)}")
        replies = cast("list[StampedReply]", latest)  # every motor has replied (checked above)
        hs = await self.orientation.read()
        key = tuple(r.count for r in replies) + ((hs.t_ns,) if hs is not None else (-1,))
        if self._state is not None and key == self._key:
            return self._state  # nothing new: the same sample (the controller publishes new ones only)
        q = np.array([j.joint_position(r.reply.position) for j, r in zip(self.joints, replies)])
        dq = np.array([j.joint_velocity(r.reply.velocity) for j, r in zip(self.joints, replies)])
        t = min(r.t_ns for r in replies)
        if hs is None:
            t, rot, grip, buttons = 0, None, 0.0, 0  # no orientation yet: a stale sample
        else:
            t, rot, grip, buttons = min(t, hs.t_ns), hs.rotation, hs.gripper, hs.buttons
        seq = sum(r.count for r in replies)
        self._state = LeaderState(t, vec(q), vec(dq), rot, float(grip), int(buttons), seq)
        self._key = key
        return self._state

    async def _command(self, cmd: LeaderCommand) -> None:
        n = self.dof
        if cmd.q_target.shape != (n,) or cmd.kp.shape != (n,) or cmd.kd.shape != (n,) or cmd.tau_ff.shape != (n,):
            raise DeviceError(f"{self.name}: command for {cmd.q_target.shape[0]} joints, expected {n}")
        tau = np.array(cmd.tau_ff, dtype=np.float64)
        if cmd.friction_comp and self._state is not None:
            dq = np.asarray(self._state.dq)
            moving = np.sign(dq) * np.maximum(np.abs(dq) - self._v_lsb, 0.0)
            tau = tau + self.friction.torque(moving)
        tau = np.clip(tau, -self.torque_limits, self.torque_limits)
        q_t = self.model.limits.clip(cmd.q_target)
        kp, kd = np.maximum(cmd.kp, 0.0), np.maximum(cmd.kd, 0.0)
        out: dict[int, MitCommand] = {}
        for i, j in enumerate(self.joints):
            if math.isfinite(q_t[i] + kp[i] + kd[i] + tau[i]):
                out[j.motor_id] = j.command(float(q_t[i]), 0.0, float(kp[i]), float(kd[i]), float(tau[i]))
            else:
                # A NaN must not become an arbitrary clamped set-point: damp the joint, no torque.
                self._bad_commands += 1
                out[j.motor_id] = MitCommand(kd=float(kd[i]) / (j.gear * j.gear) if math.isfinite(kd[i]) else 0.0)
        try:
            self.motors.send_commands(out)
        except MitCodecError as err:  # pragma: no cover - every field is checked finite above
            raise DeviceError(f"{self.name}: {err}") from err
        self._commands += 1

    def _float_frames(self) -> dict[int, MitCommand] | None:
        """The idle round (on the bus's idle thread): gravity compensation and damping only."""
        latest = [self.motors.latest(j.motor_id) for j in self.joints]
        if any(r is None for r in latest):
            return None
        reps = cast("list[StampedReply]", latest)  # every motor has replied (checked above)
        q = np.array([j.joint_position(r.reply.position) for j, r in zip(self.joints, reps)])
        tau = np.clip(self._idle_model.gravity(q), -self.torque_limits, self.torque_limits)
        return {j.motor_id: j.command(float(q[i]), 0.0, 0.0, self.idle_kd, float(tau[i])) for i, j in enumerate(self.joints)}

    # ------------------------------------------------------------------ extras
    async def set_zero(self) -> None:
        """Make every motor's present position its zero (the calibration pose). Blocks until all answer."""
        if not self.connected:
            raise DeviceError(f"{self.name}: set_zero() before connect()")
        ids = [j.motor_id for j in self.joints]
        self.motors.set_zero(ids)
        await asyncio.to_thread(self.motors.require_replies, self.enable_timeout_s, f"{self.name} set-zero", ids)

    @property
    def counters(self) -> dict[str, int]:
        """The motor bus's counters (``idle_rounds``: floating), the commands sent, those refused, the IMU's."""
        out = dict(self.motors.counters)
        out["commands"] = self._commands
        out["bad_commands"] = self._bad_commands
        out.update({f"imu_{k}": v for k, v in self.orientation.counters.items()})
        return out
