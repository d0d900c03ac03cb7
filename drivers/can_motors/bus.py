"""A bus of MIT-mode motors over python-can: one command per motor and tick, the latest reply of each.

The motor layer that the CAN leader (:mod:`drivers.can_motors.leader`) and the CAN arm
(:mod:`drivers.can_motors.arm`) share. A :class:`MotorBus` owns

- the python-can bus: injected (any ``can.BusABC``), or built in :meth:`MotorBus.open` from
  :class:`CanSettings` (``can.Bus(interface=..., channel=..., bitrate=...)``), never in ``__init__``;
- a receive thread that blocks in ``bus.recv`` off the event loop, decodes every reply, and keeps
  the latest one per motor id with its arrival stamp (from the injected clock);
- an optional idle sender (:meth:`MotorBus.start_idle`): a thread that sends the device's idle
  round when its owner has sent nothing for a period (the arm holds, the leader floats);
- counters of what went through it, for the console and the run statistics.

Sending is non-blocking and happens in the caller (the control tick): an MIT motor answers each
command frame with one reply, so ``send_commands`` once per tick both drives the motors and polls
them. A command that was not answered by the next one counts as a reply timeout.

:class:`JointMotor` maps one motor onto one joint: ``q = offset + sign * p / gear``, with the
command's stiffness and damping scaled by ``1 / gear**2`` and torques by ``gear``, so that a joint
stiffness [N m/rad] gives the same joint torque whatever the transmission.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass

import can

from copilot.clock import MONOTONIC, Clock
from copilot.errors import ConfigError, ConnectionLost, DeviceError, DeviceTimeout, DriverUnavailable
from copilot.realtime import as_helper
from copilot.timing import PeriodicTimer
from drivers.can_motors.mit import (
    DISABLE,
    ENABLE,
    SET_ZERO,
    MitCodecError,
    MitCommand,
    MotorLimits,
    MotorReply,
    pack_command,
    unpack_reply,
)

__all__ = [
    "CanSettings",
    "JointMotor",
    "StampedReply",
    "MotorBus",
    "COUNTERS",
    "joint_motors",
    "check_ranges",
    "frame_bits",
    "bus_load",
    "check_bus_load",
]

COUNTERS = (
    "frames_ok",  # replies decoded and stored
    "frames_bad",  # frames on the reply id that do not decode (wrong length)
    "unknown_ids",  # replies from a motor id that is not on this bus
    "foreign",  # frames on other arbitration ids (other devices, other hosts)
    "error_frames",  # CAN error frames reported by the interface
    "reply_timeouts",  # commands not answered before the next command to the same motor
    "commands_sent",  # set-point frames sent
    "tx_errors",  # frames the interface refused (transmit buffer full, bus off)
    "rx_errors",  # exceptions from the interface's receive call
    "rounds_skipped",  # set-point rounds asked for faster than max_rate_hz
    "idle_rounds",  # rounds the idle sender sent while nobody else did (see MotorBus.start_idle)
)


@dataclass(frozen=True, kw_only=True, slots=True)
class CanSettings:
    """How to reach the motors.

    Attributes:
        interface: the python-can interface name (socketcan, slcan, gs_usb, pcan, virtual, ...).
        channel: the interface's channel (``can0``, ``/dev/ttyACM0``, a virtual channel name).
        bitrate: the bus bit rate [bit/s] (MIT motors ship at 1 Mbit/s; socketcan takes it from
            ``ip link`` and ignores this).
        host_id: the arbitration id the motors reply on (their "master id") [-].
        id_bits: how many low bits of the reply's byte 0 hold the motor id (8; Damiao: 4).
        rx_poll_s: how long one receive call blocks before the thread checks for shutdown [s].
        tx_timeout_s: how long a send may wait for room in the transmit queue [s]; 0 never waits
            (a full queue drops the frame and counts a tx error, the tick is not delayed).
        max_rate_hz: the most set-point rounds per second [Hz]; a round asked for sooner is
            skipped (the next one carries the newest targets); 0: no limit. See :func:`bus_load`.
    """

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 1_000_000
    host_id: int = 0
    id_bits: int = 8
    rx_poll_s: float = 0.05
    tx_timeout_s: float = 0.0
    max_rate_hz: float = 0.0

    def __post_init__(self) -> None:
        if not self.interface or not isinstance(self.interface, str):
            raise ConfigError(f"interface: must be a python-can interface name, got {self.interface!r}")
        if not isinstance(self.channel, str) or not self.channel:
            raise ConfigError(f"channel: must be a non-empty string, got {self.channel!r}")
        if not (isinstance(self.bitrate, int) and not isinstance(self.bitrate, bool) and self.bitrate > 0):
            raise ConfigError(f"bitrate: must be a positive integer [bit/s], got {self.bitrate!r}")
        if not (isinstance(self.id_bits, int) and 1 <= self.id_bits <= 8):
            raise ConfigError(f"id_bits: must be an integer in 1..8, got {self.id_bits!r}")
        if not (isinstance(self.host_id, int) and 0 <= self.host_id <= 0x7FF):
            raise ConfigError(f"host_id: must be an 11-bit CAN id (0..2047), got {self.host_id!r}")
        if not (self.rx_poll_s > 0 and math.isfinite(self.rx_poll_s)):
            raise ConfigError(f"rx_poll_s: must be a finite number > 0 [s], got {self.rx_poll_s!r}")
        if not (self.tx_timeout_s >= 0 and math.isfinite(self.tx_timeout_s)):
            raise ConfigError(f"tx_timeout_s: must be a finite number >= 0 [s], got {self.tx_timeout_s!r}")
        if not (isinstance(self.max_rate_hz, (int, float)) and self.max_rate_hz >= 0 and math.isfinite(self.max_rate_hz)):
            raise ConfigError(f"max_rate_hz: must be a finite number >= 0 [Hz] (0: no limit), got {self.max_rate_hz!r}")


@dataclass(frozen=True, kw_only=True, slots=True)
class JointMotor:
    """One motor driving one joint.

    Attributes:
        motor_id: the motor's CAN id (the arbitration id of its commands) [-].
        limits: the motor model's fixed-point ranges.
        sign: +1 or -1, the direction of the motor relative to the joint's URDF axis [-].
        offset: the joint angle at the motor's zero [rad].
        gear: motor output turns per joint turn, for a transmission after the motor [-].
        name: the joint's name, for messages.
    """

    motor_id: int
    limits: MotorLimits
    sign: float = 1.0
    offset: float = 0.0
    gear: float = 1.0
    name: str = ""

    def __post_init__(self) -> None:
        label = self.name or f"motor {self.motor_id}"
        if not (isinstance(self.motor_id, int) and not isinstance(self.motor_id, bool) and 1 <= self.motor_id <= 0x7FF):
            raise ConfigError(f"{label}: motor id must be an integer in 1..2047, got {self.motor_id!r}")
        if self.sign not in (1, -1):
            raise ConfigError(f"{label}: sign must be +1 or -1, got {self.sign!r}")
        if not (isinstance(self.offset, (int, float)) and math.isfinite(self.offset)):
            raise ConfigError(f"{label}: offset must be a finite number [rad], got {self.offset!r}")
        if not (isinstance(self.gear, (int, float)) and math.isfinite(self.gear) and self.gear > 0):
            raise ConfigError(f"{label}: gear must be a finite number > 0, got {self.gear!r}")

    @property
    def label(self) -> str:
        """``joint (motor id)`` for messages."""
        return f"{self.name} (motor {self.motor_id})" if self.name else f"motor {self.motor_id}"

    def joint_position(self, p: float) -> float:
        """Joint angle [rad] from the motor position [rad]."""
        return self.offset + self.sign * p / self.gear

    def joint_velocity(self, v: float) -> float:
        """Joint velocity [rad/s] from the motor velocity [rad/s]."""
        return self.sign * v / self.gear

    def joint_torque(self, t: float) -> float:
        """Joint torque [N m] from the motor torque [N m]."""
        return self.sign * self.gear * t

    def motor_position(self, q: float) -> float:
        """Motor position [rad] at the joint angle ``q`` [rad]."""
        return self.sign * self.gear * (q - self.offset)

    @property
    def torque_limit(self) -> float:
        """The largest joint torque the motor's torque range allows [N m]."""
        return self.limits.t_max * self.gear

    @property
    def joint_range(self) -> tuple[float, float]:
        """The joint angles the motor's position range covers [rad]."""
        a = self.joint_position(-self.limits.p_max)
        b = self.joint_position(self.limits.p_max)
        return (min(a, b), max(a, b))

    def command(self, q: float, dq: float, kp: float, kd: float, tau: float) -> MitCommand:
        """The motor set-point for a joint target ``q`` [rad], ``dq`` [rad/s], joint gains
        ``kp`` [N m/rad] and ``kd`` [N m s/rad] and a joint feed-forward ``tau`` [N m]."""
        g, s = self.gear, self.sign
        return MitCommand(p_des=s * g * (q - self.offset), v_des=s * g * dq, kp=kp / (g * g), kd=kd / (g * g), t_ff=s * tau / g)


@dataclass(frozen=True, slots=True)
class StampedReply:
    """A motor's latest reply and when it arrived.

    Attributes:
        reply: the decoded frame.
        t_ns: arrival time on the bus's clock [ns].
        count: replies received from this motor so far (this one included).
    """

    reply: MotorReply
    t_ns: int
    count: int


class MotorBus:
    """MIT-mode motors on one CAN bus.

    Args:
        motors: the motors' fixed-point ranges by CAN id.
        settings: interface, channel, bit rate and the reply's id convention.
        bus: an open python-can bus to use instead of building one from ``settings`` (it then
            stays open after :meth:`close`: whoever made it shuts it down).
        clock: the time source of the arrival stamps.
    """

    def __init__(
        self,
        motors: Mapping[int, MotorLimits],
        settings: CanSettings | None = None,
        *,
        bus: can.BusABC | None = None,
        clock: Clock = MONOTONIC,
    ) -> None:
        self.settings = settings or CanSettings()
        if not motors:
            raise ConfigError("a motor bus needs at least one motor")
        top = 1 << self.settings.id_bits
        for mid in motors:
            if not 0 < mid < top or mid == self.settings.host_id:
                raise ConfigError(
                    f"motor id {mid}: must be in 1..{top - 1} ({self.settings.id_bits} id bits) "
                    f"and differ from host_id {self.settings.host_id}"
                )
        self.motors: dict[int, MotorLimits] = dict(motors)
        self.clock = clock
        self._injected = bus
        self._bus: can.BusABC | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._latest: dict[int, StampedReply] = {}
        self._rx_count: dict[int, int] = {mid: 0 for mid in motors}
        self._mark: dict[int, int] = {}  # rx counts at each motor's last command
        self._cond = threading.Condition()
        self._waiting = 0
        self._count = dict.fromkeys(COUNTERS, 0)
        self.last_error = ""
        self._id_mask = top - 1
        r = self.settings.max_rate_hz
        # 10 % slack: a control tick that wakes a little early still sends at the intended rate.
        self._min_period_ns = int(0.9e9 / r) if r > 0 else 0
        self._last_round_ns: int | None = None
        self._last_send_ns = 0
        self._tx_lock = threading.Lock()
        self._idle_stop = threading.Event()
        self._idle_thread: threading.Thread | None = None

    # ------------------------------------------------------------------ life cycle
    @property
    def is_open(self) -> bool:
        """Whether :meth:`open` succeeded and :meth:`close` has not been called."""
        return self._bus is not None

    def open(self) -> None:
        """Build the python-can bus (unless one was injected) and start the receive thread.

        Blocking (an slcan adapter takes a moment to open): call it through ``asyncio.to_thread``.

        Raises:
            ConfigError: the interface name is unknown (the message lists the valid ones).
            ConnectionLost: the interface or channel cannot be opened.
            DriverUnavailable: the interface needs a package that is not installed.
        """
        if self._bus is not None:
            return
        if self._injected is not None:
            self._bus = self._injected
        else:
            s = self.settings
            if s.interface not in can.VALID_INTERFACES:
                raise ConfigError(
                    f"interface: unknown python-can interface {s.interface!r}; valid: {', '.join(sorted(can.VALID_INTERFACES))}"
                )
            try:
                self._bus = can.Bus(interface=s.interface, channel=s.channel, bitrate=s.bitrate)
            except ImportError as err:
                raise DriverUnavailable(
                    f"python-can's {s.interface!r} interface needs a package that is not installed: {err}"
                ) from err
            except (can.CanError, OSError, ValueError) as err:
                raise ConnectionLost(f"cannot open CAN interface {s.interface!r} channel {s.channel!r}: {err}") from err
        self._stop.clear()
        # The control loop reads what this thread receives: while the loop runs SCHED_FIFO, so does
        # this thread, one priority below (copilot.realtime.helper_thread).
        self._thread = threading.Thread(target=as_helper(self._rx_loop), name=f"can-rx-{self.settings.channel}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the receive thread and shut the bus down if this object built it. Idempotent."""
        self.stop_idle()
        bus = self._bus
        if bus is None:
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self.settings.rx_poll_s * 4 + 1.0)
            self._thread = None
        self._bus = None
        if self._injected is None:
            bus.shutdown()

    def __enter__(self) -> MotorBus:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ sending
    def _send(self, arbitration_id: int, data: bytes) -> bool:
        bus = self._bus
        if bus is None:
            raise ConnectionLost(f"CAN bus {self.settings.channel!r} is not open")
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
        try:
            bus.send(msg, timeout=self.settings.tx_timeout_s)
        except (can.CanError, OSError) as err:
            self._count["tx_errors"] += 1
            self.last_error = f"send to {arbitration_id}: {err}"
            return False
        return True

    def _ids(self, ids: Iterable[int] | None) -> list[int]:
        if ids is None:
            return list(self.motors)
        out = list(ids)
        for mid in out:
            if mid not in self.motors:
                raise ConfigError(f"motor id {mid} is not on this bus; motors: {', '.join(map(str, self.motors))}")
        return out

    def _special(self, data: bytes, ids: Iterable[int] | None) -> None:
        targets = self._ids(ids)
        with self._tx_lock:
            for mid in targets:
                self._mark[mid] = self._rx_count[mid]
                self._send(mid, data)

    def enable(self, ids: Iterable[int] | None = None) -> None:
        """Send the enable frame ("motor mode") to the motors (all by default)."""
        self._special(ENABLE, ids)

    def disable(self, ids: Iterable[int] | None = None) -> None:
        """Send the disable frame ("rest mode": no torque) to the motors (all by default)."""
        self._special(DISABLE, ids)

    def set_zero(self, ids: Iterable[int] | None = None) -> None:
        """Make each motor's current position its zero (a calibration step; the motor should be still)."""
        self._special(SET_ZERO, ids)

    def send_commands(self, commands: Mapping[int, MitCommand]) -> int:
        """Send one set-point per motor (this tick's); returns how many frames went out.

        With ``max_rate_hz`` set, a round asked for sooner than one period after the last is
        skipped (returns 0, counted as ``rounds_skipped``).

        Raises:
            MitCodecError: a set-point has a NaN or infinite field (nothing is sent for it).
        """
        frames = [(mid, pack_command(cmd, self.motors[mid])) for mid, cmd in commands.items()]
        with self._tx_lock:  # the caller's thread and the idle thread
            now = self.clock.now_ns()
            if self._min_period_ns:
                if self._last_round_ns is not None and now - self._last_round_ns < self._min_period_ns:
                    self._count["rounds_skipped"] += 1
                    return 0
                self._last_round_ns = now
            self._last_send_ns = now
            sent = 0
            for mid, data in frames:
                n = self._rx_count[mid]
                prev = self._mark.get(mid)
                if prev is not None and n == prev:
                    self._count["reply_timeouts"] += 1
                self._mark[mid] = n
                if self._send(mid, data):
                    sent += 1
            self._count["commands_sent"] += sent
        return sent

    def start_idle(self, period_s: float, commands: Callable[[], Mapping[int, MitCommand] | None]) -> None:
        """While nobody sends, send ``commands()`` every ``period_s`` [s] from a thread of the bus.

        MIT motors answer only when spoken to: without this, a pause of the control loop would
        freeze the state, and motors whose firmware has a timeout would drop their torque. What
        an idle round sends is the device's choice (the arm holds its last target, the leader
        floats). ``commands`` runs on the idle thread; it returns None to skip a round.
        """
        if self._idle_thread is not None:
            raise DeviceError("the idle sender is already running")
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ConfigError(f"idle period: must be a finite number > 0 [s], got {period_s!r}")
        self._idle_stop.clear()
        self._idle_thread = threading.Thread(
            target=self._idle_loop, args=(period_s, commands), name=f"can-idle-{self.settings.channel}", daemon=True
        )
        self._idle_thread.start()

    def release(self, ids: Iterable[int] | None = None, reply_s: float = 0.1) -> None:
        """The first half of a driver's shutdown (blocking): stop the idle sender, then disable the
        motors (all by default) and give them ``reply_s`` [s] to answer; a closed bus is left be."""
        self.stop_idle()
        if self.is_open:
            self.disable(ids)
            self.wait_for_replies(reply_s)

    def stop_idle(self) -> None:
        """Stop the idle sender (a no-op when none runs)."""
        self._idle_stop.set()
        if self._idle_thread is not None:
            self._idle_thread.join(timeout=1.0)
            self._idle_thread = None

    def _idle_loop(self, period_s: float, commands: Callable[[], Mapping[int, MitCommand] | None]) -> None:
        period_ns = int(period_s * 1e9)
        with PeriodicTimer(period_s) as timer:
            while not self._idle_stop.is_set():
                timer.wait()
                if self._idle_stop.is_set() or self._bus is None:
                    continue
                if self.clock.now_ns() - self._last_send_ns < period_ns:
                    continue  # the device's owner is sending: nothing to do
                try:
                    cmds = commands()
                    if cmds and self.send_commands(cmds):
                        self._count["idle_rounds"] += 1
                except Exception as err:  # noqa: BLE001 - a bad value, a motor not heard from: try again next period
                    self.last_error = f"idle round: {type(err).__name__}: {err}"

    # ------------------------------------------------------------------ receiving
    def latest(self, motor_id: int) -> StampedReply | None:
        """The motor's most recent reply, or None before its first."""
        return self._latest.get(motor_id)

    def reply_counts(self) -> dict[int, int]:
        """Replies received so far, by motor id."""
        return dict(self._rx_count)

    def wait_for_replies(self, timeout_s: float, ids: Iterable[int] | None = None) -> list[int]:
        """Block until each motor has answered its last command or special frame.

        Blocking: a driver calls it through ``asyncio.to_thread`` (enable on connect), a lockstep
        test between ticks. Returns the ids that did not answer within ``timeout_s`` [s].
        """
        want = {mid: self._mark.get(mid, -1) for mid in self._ids(ids)}

        def missing() -> list[int]:
            return [mid for mid, n in want.items() if self._rx_count[mid] <= n]

        with self._cond:
            self._waiting += 1
            try:
                self._cond.wait_for(lambda: not missing(), timeout=timeout_s)
            finally:
                self._waiting -= 1
        return missing()

    def require_replies(self, timeout_s: float, what: str, ids: Iterable[int] | None = None) -> None:
        """:meth:`wait_for_replies`, raising :class:`DeviceTimeout` that names the silent motors."""
        silent = self.wait_for_replies(timeout_s, ids)
        if silent:
            raise DeviceTimeout(
                f"{what}: no reply within {timeout_s * 1e3:.0f} ms from motor(s) {', '.join(map(str, silent))} "
                f"on {self.settings.interface} {self.settings.channel} (powered? ids? bitrate? termination?)"
            )

    def _rx_loop(self) -> None:
        bus = self._bus
        assert bus is not None
        poll = self.settings.rx_poll_s
        while not self._stop.is_set():
            try:
                msg = bus.recv(timeout=poll)
            except (can.CanError, OSError, ValueError) as err:
                if self._stop.is_set():
                    break
                self._count["rx_errors"] += 1
                self.last_error = f"receive: {err}"
                self._stop.wait(poll)  # an interface that fails at once must not spin a core
                continue
            if msg is not None:
                try:
                    self._on_frame(msg)
                except Exception as err:  # noqa: BLE001 - a bug in decoding must not end the thread: count it, go on
                    self._count["rx_errors"] += 1
                    self.last_error = f"decode: {type(err).__name__}: {err}"

    def _on_frame(self, msg: can.Message) -> None:
        t = self.clock.now_ns()
        count = self._count
        if msg.is_error_frame:
            count["error_frames"] += 1
            return
        if msg.arbitration_id != self.settings.host_id or msg.is_extended_id or msg.is_remote_frame:
            count["foreign"] += 1
            return
        data = msg.data
        if not 6 <= len(data) <= 8:
            count["frames_bad"] += 1
            return
        mid = data[0] & self._id_mask
        limits = self.motors.get(mid)
        if limits is None:
            count["unknown_ids"] += 1
            return
        try:
            reply = unpack_reply(data, limits, id_bits=self.settings.id_bits)
        except MitCodecError:
            count["frames_bad"] += 1
            return
        n = self._rx_count[mid] + 1
        self._latest[mid] = StampedReply(reply, t, n)
        self._rx_count[mid] = n
        count["frames_ok"] += 1
        if self._waiting:
            with self._cond:
                self._cond.notify_all()

    # ------------------------------------------------------------------ figures
    @property
    def counters(self) -> dict[str, int]:
        """Traffic and error counters by name (see :data:`COUNTERS`)."""
        return dict(self._count)


def joint_motors(
    ids: Sequence[int],
    limits: Sequence[MotorLimits],
    signs: Sequence[float] = (),
    offsets: Sequence[float] = (),
    gears: Sequence[float] = (),
    names: Sequence[str] = (),
) -> tuple[JointMotor, ...]:
    """One :class:`JointMotor` per id; empty signs, offsets and gears default to +1, 0 and 1."""
    n = len(ids)
    signs = tuple(signs) or (1.0,) * n
    offsets = tuple(offsets) or (0.0,) * n
    gears = tuple(gears) or (1.0,) * n
    names = tuple(names) or ("",) * n
    for key, seq in (("limits", limits), ("signs", signs), ("offsets", offsets), ("gears", gears), ("names", names)):
        if len(seq) != n:
            raise ConfigError(f"{key}: needs one value per motor id ({n}), got {len(seq)}")
    if len(set(ids)) != n:
        dup = sorted({i for i in ids if list(ids).count(i) > 1})
        raise ConfigError(f"motor ids must be unique, repeated: {', '.join(map(str, dup))}")
    return tuple(
        JointMotor(motor_id=i, limits=lim, sign=s, offset=o, gear=g, name=nm)
        for i, lim, s, o, g, nm in zip(ids, limits, signs, offsets, gears, names)
    )


def check_ranges(joints: Sequence[JointMotor], names: Sequence[str], lower: Iterable[float], upper: Iterable[float]) -> None:
    """Every joint's position range [rad] must fit inside what its motor can report, else it wraps.

    Raises:
        ConfigError: naming the joint, its range and the motor's, when a range does not fit or a
            joint is unbounded.
    """
    for j, name, a, b in zip(joints, names, lower, upper):
        r0, r1 = j.joint_range
        if not (math.isfinite(a) and math.isfinite(b)):
            raise ConfigError(
                f"joint {name!r} has no position limits in the URDF: {j.label} reports positions only "
                f"over {r0:.2f} .. {r1:.2f} rad; give the joint limits"
            )
        if a < r0 or b > r1:
            raise ConfigError(
                f"joint {name!r}: URDF range {a:.3f} .. {b:.3f} rad exceeds what {j.label} can report "
                f"({r0:.3f} .. {r1:.3f} rad with gear {j.gear}, offset {j.offset}, p_max {j.limits.p_max}); "
                "check offset and gear"
            )


def frame_bits(data_bytes: int) -> int:
    """Bits one classical CAN frame with an 11-bit id occupies on the wire, bit stuffing aside.

    Start of frame, id, RTR, IDE, r0, DLC (19), the data, CRC and its delimiter (16), ACK (2), end
    of frame (7) and the interframe space (3). Stuffing adds up to about one bit in five more.
    """
    return 47 + 8 * data_bytes


def bus_load(motors: int, rate_hz: float, bitrate: int, reply_bytes: int = 8) -> float:
    """Fraction of a bus that ``motors`` MIT motors take at ``rate_hz`` set-points each [-].

    One 8-byte command and one reply per motor and round, without stuffing: 6 motors at 1 kHz
    with 8-byte replies need 1.33 Mbit/s, more than a 1 Mbit/s bus has.
    """
    return motors * rate_hz * (frame_bits(8) + frame_bits(reply_bytes)) / bitrate


def check_bus_load(motors: int, rate_hz: float, bitrate: int, key: str, limit: float = 0.9) -> None:
    """Refuse a set-up whose nominal bus load exceeds ``limit`` (the frames would queue and age).

    Raises:
        ConfigError: naming ``key``, the load and the highest rate that fits.
    """
    load = bus_load(motors, rate_hz, bitrate)
    if load > limit:
        best = limit * bitrate / (motors * 2 * frame_bits(8))
        raise ConfigError(
            f"{key}: {motors} motors at {rate_hz:.0f} Hz need {load:.0%} of a {bitrate / 1e6:g} Mbit/s bus "
            f"(one command and one reply each per round); at most {best:.0f} Hz fits under {limit:.0%}: lower the "
            "rate or split the motors over two buses"
        )
