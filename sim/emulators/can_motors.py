"""An emulator of MIT-mode CAN motors: joint dynamics under the commanded PD law, on any python-can bus.

Each emulated motor drives one joint (the same :class:`~drivers.can_motors.bus.JointMotor` map the drivers
use: sign, offset, gear). On every command frame the motor applies

    tau_m = kp (p_des - p) + kd (v_des - v) + t_ff,   clamped to +-t_max,

and answers with a reply frame (position, velocity, applied torque, temperature and error bytes).
The joints integrate ``I ddq = gear sign tau_m - g(q) + tau_ext - b dq - c sign(dq)``: inertia,
viscous and Coulomb friction, the gravity torque ``g(q)`` of a :class:`~copilot.kinematics.RobotModel`
when one is given (and its joint limits as hard stops), and an optional external torque (a hand).
The PD part is integrated implicitly, so any gains the protocol can carry are stable.

Like the firmware, a motor starts disabled and applies torque only once enabled; disable stops the
torque, set-zero makes the present position zero, and a motor that gets no set-point for
``heartbeat_s`` (100 ms) drops its torque until the next one (the heartbeat). Faults can be
injected: dropped replies, replies with a corrupted motor id, and motors that stop answering.

One thread receives frames and integrates the physics up to the clock's present on every frame and
at least every ``poll_s``; with a :class:`~copilot.clock.SimClock` the joints move in simulated time.
"""

from __future__ import annotations

import math
import random
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import can
import numpy as np
from numpy.typing import ArrayLike, NDArray

from copilot.clock import MONOTONIC, Clock
from copilot.errors import ConfigError
from copilot.kinematics import RobotModel
from copilot.realtime import as_helper
from drivers.can_motors.bus import CanSettings, JointMotor
from drivers.can_motors.mit import MitCodecError, MitCommand, MotorReply, Special, pack_reply, special_kind, unpack_command

__all__ = ["JointPhysics", "EmulatorConfig", "MotorSnapshot", "MotorEmulator", "ExternalTorque", "EMULATOR_COUNTERS"]

FloatArray = NDArray[np.float64]
# (t_s, q [rad], dq [rad/s]) -> external joint torques [N m]
ExternalTorque = Callable[[float, FloatArray, FloatArray], ArrayLike]

EMULATOR_COUNTERS = (
    "setpoints",  # set-point frames applied
    "ignored",  # set-points to a disabled motor
    "specials",  # enable, disable and set-zero frames
    "replies",  # reply frames sent
    "replies_dropped",  # replies withheld by fault injection or a muted motor
    "ids_corrupted",  # replies sent with a wrong motor id
    "heartbeat_trips",  # times a motor dropped its torque for want of set-points
    "bad_frames",  # frames to a motor id that are neither 8-byte set-points nor mode changes
    "errors",  # exceptions in the emulator's thread (see last_error)
)


@dataclass(frozen=True, kw_only=True, slots=True)
class JointPhysics:
    """The passive dynamics of one emulated joint.

    Attributes:
        inertia: inertia about the joint axis, rotor reflected through the gear included [kg m^2].
        viscous: viscous friction [N m s/rad].
        coulomb: Coulomb friction [N m].
    """

    inertia: float = 0.005
    viscous: float = 0.01
    coulomb: float = 0.01

    def __post_init__(self) -> None:
        if not (math.isfinite(self.inertia) and self.inertia > 0):
            raise ConfigError(f"inertia: must be a finite number > 0 [kg m^2], got {self.inertia!r}")
        for key in ("viscous", "coulomb"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{key}: must be a finite number >= 0, got {v!r}")


@dataclass(frozen=True, kw_only=True, slots=True)
class EmulatorConfig:
    """Timing and fault injection of the emulator.

    Attributes:
        heartbeat_s: a motor without a set-point for this long drops its torque [s].
        substep_s: the largest integration step [s].
        poll_s: the longest the thread waits for a frame before it integrates anyway [s].
        max_catch_up_s: the longest interval integrated at once (after a pause of the clock) [s].
        drop_replies: probability that a reply is not sent [-].
        corrupt_ids: probability that a reply carries a motor id no motor on the bus has [-].
        temperature_c: the temperature reported in the reply's seventh byte [degC].
        brakes: a joint whose motor applies no set-point (disabled, none since enable, or the
            heartbeat tripped) does not move, as with a holding brake that the drive releases only
            while it servos; without brakes such a joint is free and falls under gravity.
        seed: seed of the fault injection's random draws.
    """

    heartbeat_s: float = 0.1
    substep_s: float = 0.001
    poll_s: float = 0.001
    max_catch_up_s: float = 1.0
    drop_replies: float = 0.0
    corrupt_ids: float = 0.0
    temperature_c: int = 30
    brakes: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        for key in ("heartbeat_s", "substep_s", "poll_s", "max_catch_up_s"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{key}: must be a finite number > 0 [s], got {v!r}")
        for key in ("drop_replies", "corrupt_ids"):
            v = getattr(self, key)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"{key}: must be a probability in [0, 1], got {v!r}")
        if not 0 <= self.temperature_c <= 255:
            raise ConfigError(f"temperature_c: must fit one byte (0..255), got {self.temperature_c!r}")


@dataclass(frozen=True, slots=True)
class MotorSnapshot:
    """What one emulated motor is doing.

    Attributes:
        motor_id: its CAN id.
        enabled: whether it is in motor mode.
        torque_on: whether it applies its set-point now (enabled, commanded, heartbeat alive).
        q: the joint angle [rad] (ground truth, before any zeroing or quantisation).
        dq: the joint velocity [rad/s].
        position: the position it reports [rad] (after set-zero).
        torque: the motor torque it applies [N m].
        muted: whether it has stopped answering.
        setpoint: the last set-point it accepted, as decoded (motor units), or None since enable.
    """

    motor_id: int
    enabled: bool
    torque_on: bool
    q: float
    dq: float
    position: float
    torque: float
    muted: bool
    setpoint: MitCommand | None


class MotorEmulator:
    """MIT-mode motors on a CAN bus, driving emulated joints.

    Args:
        joints: one motor per joint, in the joint order of ``model`` when a model is given.
        bus: an open python-can bus to use; otherwise one is built from ``settings`` in :meth:`start`.
        settings: interface and channel to build the bus from, and the reply's id convention
            (``host_id``, ``id_bits``); the defaults of :class:`CanSettings` otherwise.
        physics: one :class:`JointPhysics` for all joints or one per joint.
        model: the robot whose gravity loads the joints and whose limits are hard stops, or None.
        q0: initial joint angles [rad] (zeros by default).
        external: a function of (t [s], q, dq) giving external joint torques [N m] (a hand), or None.
        config: timing and fault injection.
        clock: the time the joints move in (a SimClock in lockstep tests).
    """

    def __init__(
        self,
        joints: Sequence[JointMotor],
        *,
        bus: can.BusABC | None = None,
        settings: CanSettings | None = None,
        physics: JointPhysics | Sequence[JointPhysics] = JointPhysics(),
        model: RobotModel | None = None,
        q0: ArrayLike | None = None,
        external: ExternalTorque | None = None,
        config: EmulatorConfig | None = None,
        clock: Clock = MONOTONIC,
    ) -> None:
        self.joints = tuple(joints)
        n = len(self.joints)
        if n == 0:
            raise ConfigError("the emulator needs at least one motor")
        ids = [j.motor_id for j in self.joints]
        if len(set(ids)) != n:
            raise ConfigError(f"motor ids must be unique, got {ids}")
        self.settings = settings or CanSettings(interface="virtual", channel="copilot-motors")
        self.cfg = config or EmulatorConfig()
        self.clock = clock
        self._injected = bus
        self._bus: can.BusABC | None = None
        phys = [physics] * n if isinstance(physics, JointPhysics) else list(physics)
        if len(phys) != n:
            raise ConfigError(f"physics: one for all joints or one per joint ({n}), got {len(phys)}")
        if model is not None and model.dof != n:
            raise ConfigError(f"the emulator drives {n} joints but the model {model.name!r} has {model.dof}")
        self.model = model.copy() if model is not None else None
        self.external = external
        self._index = {mid: i for i, mid in enumerate(ids)}
        self._ids = ids
        unused = [k for k in range(1, 1 << self.settings.id_bits) if k not in self._index and k != self.settings.host_id]
        self._bad_id = unused[0] if unused else 0
        # Per-joint parameters and state (arrays: the physics runs on all joints at once).
        self._s = np.array([j.sign for j in self.joints], dtype=np.float64)
        self._g = np.array([j.gear for j in self.joints], dtype=np.float64)
        self._off = np.array([j.offset for j in self.joints], dtype=np.float64)
        self._tmax = np.array([j.limits.t_max for j in self.joints], dtype=np.float64)
        self._inertia = np.array([p.inertia for p in phys])
        self._visc = np.array([p.viscous for p in phys])
        self._coul = np.array([p.coulomb for p in phys])
        if self.model is not None:
            self._lo, self._hi = self.model.limits.lower, self.model.limits.upper
        else:
            self._lo, self._hi = np.full(n, -np.inf), np.full(n, np.inf)
        q_init = np.zeros(n) if q0 is None else np.asarray(q0, dtype=np.float64).copy()
        if q_init.shape != (n,):
            raise ConfigError(f"q0: needs {n} joint angles, got shape {q_init.shape}")
        self._q = np.minimum(np.maximum(q_init, self._lo), self._hi)
        self._dq = np.zeros(n)
        self._zero = np.zeros(n)  # motor positions made zero by set-zero [rad]
        self._p_des = np.zeros(n)
        self._v_des = np.zeros(n)
        self._kp = np.zeros(n)
        self._kd = np.zeros(n)
        self._tff = np.zeros(n)
        self._tau = np.zeros(n)  # applied motor torque [N m]
        self._enabled = np.zeros(n, dtype=bool)
        self._commanded = np.zeros(n, dtype=bool)
        self._tripped = np.zeros(n, dtype=bool)
        self._last_cmd_ns = np.zeros(n, dtype=np.int64)
        self._muted = np.zeros(n, dtype=bool)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._rng = random.Random(self.cfg.seed)
        self._t_ns: int | None = None
        self._t0_ns = 0
        self._count = dict.fromkeys(EMULATOR_COUNTERS, 0)
        self.last_error = ""

    # ------------------------------------------------------------------ life cycle
    def start(self) -> MotorEmulator:
        """Open the bus (unless injected) and start answering frames. Returns self."""
        if self._thread is not None:
            return self
        if self._injected is not None:
            self._bus = self._injected
        else:
            s = self.settings
            self._bus = can.Bus(interface=s.interface, channel=s.channel, bitrate=s.bitrate)
        with self._lock:
            self._t_ns = self._t0_ns = self.clock.now_ns()
        self._stop.clear()
        # Beside a SCHED_FIFO control loop in this process the emulated motors follow it one priority below.
        self._thread = threading.Thread(target=as_helper(self._loop), name="can-motor-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop answering and release the bus if the emulator built it. Idempotent."""
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._thread = None
        if self._injected is None and self._bus is not None:
            self._bus.shutdown()
        self._bus = None

    def __enter__(self) -> MotorEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ test hooks
    def mute(self, motor_id: int, muted: bool = True) -> None:
        """Make a motor stop answering (it still obeys), or answer again."""
        with self._lock:
            self._muted[self._index[motor_id]] = muted

    def set_joint(self, q: ArrayLike, dq: ArrayLike | None = None) -> None:
        """Put the joints at ``q`` [rad] (and ``dq`` [rad/s]): someone moved the arm by hand."""
        with self._lock:
            self._integrate_to(self.clock.now_ns())  # what happened until now happened first
            self._q = np.minimum(np.maximum(np.asarray(q, dtype=np.float64), self._lo), self._hi)
            self._dq = np.zeros_like(self._q) if dq is None else np.asarray(dq, dtype=np.float64).copy()

    def sync(self) -> None:
        """Integrate up to the clock's present now (the thread does it on its own at least every poll_s)."""
        with self._lock:
            self._integrate_to(self.clock.now_ns())

    def joint_state(self) -> tuple[FloatArray, FloatArray]:
        """Copies of the joint angles [rad] and velocities [rad/s] (ground truth)."""
        with self._lock:
            return self._q.copy(), self._dq.copy()

    def motor(self, motor_id: int) -> MotorSnapshot:
        """What the motor with this id is doing now."""
        with self._lock:
            i = self._index[motor_id]
            on = bool(self._enabled[i] and self._commanded[i] and not self._tripped[i])
            sp = None
            if self._commanded[i]:
                sp = MitCommand(
                    p_des=float(self._p_des[i]),
                    v_des=float(self._v_des[i]),
                    kp=float(self._kp[i]),
                    kd=float(self._kd[i]),
                    t_ff=float(self._tff[i]),
                )
            return MotorSnapshot(
                motor_id,
                bool(self._enabled[i]),
                on,
                float(self._q[i]),
                float(self._dq[i]),
                float(self._reported_p(i)),
                float(self._tau[i]),
                bool(self._muted[i]),
                sp,
            )

    @property
    def counters(self) -> dict[str, int]:
        """What the emulator did (see :data:`EMULATOR_COUNTERS`)."""
        return dict(self._count)

    # ------------------------------------------------------------------ the thread
    def _loop(self) -> None:
        bus = self._bus
        assert bus is not None
        poll = self.cfg.poll_s
        while not self._stop.is_set():
            try:
                msg = bus.recv(timeout=poll)
            except (can.CanError, OSError, ValueError):
                if self._stop.is_set():
                    break
                self._stop.wait(poll)
                continue
            out = None
            with self._lock:
                now = self.clock.now_ns()
                try:
                    self._integrate_to(now)
                except Exception as err:  # noqa: BLE001 - a failing external-torque function: skip the interval, answer on
                    self._error(err)
                    self._t_ns = now
                if msg is not None:
                    try:
                        out = self._handle(msg)
                    except Exception as err:  # noqa: BLE001
                        self._error(err)
            if out is not None:
                try:
                    bus.send(out)
                except (can.CanError, OSError):
                    self._count["replies_dropped"] += 1

    def _error(self, err: Exception) -> None:
        self._count["errors"] += 1
        self.last_error = f"{type(err).__name__}: {err}"

    def _handle(self, msg: can.Message) -> can.Message | None:
        i = self._index.get(msg.arbitration_id)
        if i is None or msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            return None  # not for these motors (another device, or a reply on the host id)
        data = bytes(msg.data)
        kind = special_kind(data)
        limits = self.joints[i].limits
        now = self._t_ns if self._t_ns is not None else self.clock.now_ns()
        if kind is not None:
            self._count["specials"] += 1
            if kind is Special.ENABLE:
                self._enabled[i] = True
                self._commanded[i] = False  # a fresh motor mode starts with no set-point: no torque
            elif kind is Special.DISABLE:
                self._enabled[i] = False
                self._commanded[i] = False
                self._tau[i] = 0.0
            elif kind is Special.SET_ZERO:
                self._zero[i] = self._raw_p(i)
        else:
            try:
                cmd = unpack_command(data, limits)
            except MitCodecError:
                self._count["bad_frames"] += 1
                return None
            if self._enabled[i]:
                self._p_des[i], self._v_des[i] = cmd.p_des, cmd.v_des
                self._kp[i], self._kd[i], self._tff[i] = cmd.kp, cmd.kd, cmd.t_ff
                self._commanded[i] = True
                self._tripped[i] = False
                self._last_cmd_ns[i] = now
                self._count["setpoints"] += 1
            else:
                self._count["ignored"] += 1
        return self._reply(i)

    def _reply(self, i: int) -> can.Message | None:
        cfg = self.cfg
        if self._muted[i] or (cfg.drop_replies > 0 and self._rng.random() < cfg.drop_replies):
            self._count["replies_dropped"] += 1
            return None
        mid = self._ids[i]
        if cfg.corrupt_ids > 0 and self._rng.random() < cfg.corrupt_ids:
            mid = self._bad_id
            self._count["ids_corrupted"] += 1
        lim = self.joints[i].limits
        reply = MotorReply(
            motor_id=mid,
            position=float(self._reported_p(i)),
            velocity=float(self._s[i] * self._g[i] * self._dq[i]),
            torque=float(self._tau[i]),
            extra=bytes((cfg.temperature_c, 0)),
        )
        data = pack_reply(reply, lim, id_bits=self.settings.id_bits)
        self._count["replies"] += 1
        return can.Message(arbitration_id=self.settings.host_id, data=data, is_extended_id=False)

    # ------------------------------------------------------------------ physics
    def _raw_p(self, i: int) -> float:
        return float(self._s[i] * self._g[i] * (self._q[i] - self._off[i]))

    def _reported_p(self, i: int) -> float:
        return self._raw_p(i) - float(self._zero[i])

    def _integrate_to(self, t_ns: int) -> None:
        if self._t_ns is None:
            self._t_ns = t_ns
            return
        dt = (t_ns - self._t_ns) * 1e-9
        if dt <= 1e-7:
            return
        dt_run = min(dt, self.cfg.max_catch_up_s)
        steps = max(1, math.ceil(dt_run / self.cfg.substep_s - 1e-9))
        h = dt_run / steps
        hb_ns = int(self.cfg.heartbeat_s * 1e9)
        t0 = self._t_ns
        for k in range(1, steps + 1):
            t_sub = t0 + int(round(k * h * 1e9))
            alive = self._enabled & self._commanded & ((t_sub - self._last_cmd_ns) <= hb_ns)
            trips = self._enabled & self._commanded & ~alive & ~self._tripped
            if trips.any():
                self._tripped |= trips
                self._count["heartbeat_trips"] += int(trips.sum())
            self._step(h, alive & ~self._tripped, (t_sub - self._t0_ns) * 1e-9)
        self._t_ns = t_ns

    def _step(self, h: float, on: NDArray[np.bool_], t_s: float) -> None:
        """One implicit step of all joints over ``h`` [s]; ``on``: motors applying their set-point."""
        s, g, q, dq, inertia = self._s, self._g, self._q, self._dq, self._inertia
        kp = np.where(on, self._kp, 0.0)
        kd = np.where(on, self._kd, 0.0)
        tff = np.where(on, self._tff, 0.0)
        p = s * g * (q - self._off) - self._zero
        v = s * g * dq
        tau_m = kp * (self._p_des - p) + kd * (self._v_des - v) + tff  # motor torque now [N m]
        tau_o = np.zeros_like(q)
        if self.model is not None:
            tau_o -= self.model.gravity(q)
        if self.external is not None:
            tau_o += np.asarray(self.external(t_s, q.copy(), dq.copy()), dtype=np.float64)
        k_j, d_j = kp * g * g, kd * g * g  # the PD law's stiffness and damping at the joint
        m = inertia / h
        # Implicit in the PD law and the viscous friction: linear in the new velocity.
        num = m * dq + s * g * tau_m + d_j * dq + tau_o
        den = m + k_j * h + d_j + self._visc
        dq_new = self._coulomb(num, den)
        tau_end = tau_m - (kp * s * g * h * dq_new) - kd * s * g * (dq_new - dq)
        sat = np.abs(tau_end) > self._tmax
        if sat.any():
            # Saturated motors: the firmware's clamp makes the torque constant over the step.
            tau_c = np.clip(tau_m, -self._tmax, self._tmax)
            dq_sat = self._coulomb(m * dq + s * g * tau_c + tau_o, m + self._visc)
            dq_new = np.where(sat, dq_sat, dq_new)
            tau_end = np.where(sat, tau_c, tau_end)
        if self.cfg.brakes:
            dq_new = np.where(on, dq_new, 0.0)
        q_new = q + h * dq_new
        hit = (q_new < self._lo) | (q_new > self._hi)
        if hit.any():
            q_new = np.minimum(np.maximum(q_new, self._lo), self._hi)
            dq_new = np.where(hit, 0.0, dq_new)
        self._q, self._dq = q_new, dq_new
        self._tau = np.where(on, np.clip(tau_end, -self._tmax, self._tmax), 0.0)

    def _coulomb(self, num: FloatArray, den: FloatArray) -> FloatArray:
        """The new velocity ``num / den`` with Coulomb friction: it sticks when the drive is weaker."""
        c = self._coul
        stick = np.abs(num) <= c
        return np.where(stick, 0.0, (num - np.sign(num) * c) / den)
