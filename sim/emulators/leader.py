"""A firmware emulator of the reference leader that speaks ``docs/leader-protocol.md`` on a pty.

It stands in for the device's microcontroller, so the real driver and the real serial stack run
without hardware: a pseudo-terminal (``os.openpty``) replaces the USB CDC port, and a symlink at a
fixed path plays the device node (``/dev/ttyACM0``), so a port that disappears and comes back is
the same path, as after a replug.

What it simulates, on a thread at the state rate (1 kHz by default):

- **joint dynamics** of the leader's URDF (Pinocchio's ABA: inertia, Coriolis, gravity) under the
  motor torques, Coulomb + viscous friction, and the hand force of an operator model (a stiff spring
  damper between the hand and the handle while the hand is engaged);
- **the firmware's torque law**: ``tau = clamp(tau_ff + kp (q_t - q) - kd dq, +-tau_max)`` in its
  raw joint coordinates, every physics substep, and the **heartbeat**: no valid command for
  ``heartbeat_ms`` and every torque drops to zero;
- **sensors**: quantised absolute encoders with arbitrary zeros, an IMU (gyro with bias and noise,
  accelerometer with noise and the handle's linear acceleration, optional magnetometer) mounted
  with a small tilt on the handle;
- **the reference cradle**: the device starts docked at its reference pose (still, handle level),
  which is where ``copilot calibrate leader`` records; the first active command undocks it and the
  operator's hand takes the handle;
- **faults**: ``noisy`` (1 % of frames with a flipped bit, random garbage bursts) and
  ``disconnect`` (the port disappears at t = 5 s for 2 s, then returns at the same path).

The device clock is the host's monotonic clock in microseconds, read when a frame is sent, so a
benchmark measures the latency of the whole path from the frame itself.
"""

from __future__ import annotations

import math
import os
import select
import tempfile
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from copilot.errors import ConfigError, DeviceError
from copilot.kinematics import RobotModel
from copilot.realtime import as_helper
from copilot.timing import PeriodicTimer
from drivers.leader.config import SerialLeaderConfig
from drivers.leader.imu import GRAVITY
from drivers.leader.protocol import (
    CommandFrame,
    CommandMode,
    Feature,
    Hello,
    Info,
    StateFrame,
    Status,
    StreamDecoder,
    encode_frame,
)
from sim.leader import HandSample, OperatorModel

__all__ = [
    "FaultProfile",
    "FAULT_PROFILES",
    "fault_profile",
    "ImuSimConfig",
    "ImuSimulator",
    "EmulatorConfig",
    "LeaderDynamics",
    "LeaderEmulator",
    "EmulatorStats",
    "Truth",
    "StillHand",
    "tilt",
]

FloatArray = NDArray[np.float64]


# ---------------------------------------------------------------------------- configuration
@dataclass(frozen=True, kw_only=True)
class FaultProfile:
    """Faults the emulator injects.

    Attributes:
        name: the profile's name.
        bitflip_fraction: fraction of frames sent with one bit flipped [-].
        garbage_rate_hz: random garbage bursts per second, between frames [1/s].
        garbage_max_bytes: longest burst [bytes].
        disconnect_at_s: time after start when the port disappears [s]; None: never.
        disconnect_for_s: how long it stays away [s].
    """

    name: str = "none"
    bitflip_fraction: float = 0.0
    garbage_rate_hz: float = 0.0
    garbage_max_bytes: int = 64
    disconnect_at_s: float | None = None
    disconnect_for_s: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.bitflip_fraction <= 1.0:
            raise ConfigError(f"bitflip_fraction: must be in [0, 1], got {self.bitflip_fraction}")
        if self.garbage_rate_hz < 0 or self.garbage_max_bytes < 1 or self.disconnect_for_s < 0:
            raise ConfigError("garbage_rate_hz and disconnect_for_s must be >= 0, garbage_max_bytes >= 1")


FAULT_PROFILES: dict[str, FaultProfile] = {
    "none": FaultProfile(),
    "noisy": FaultProfile(name="noisy", bitflip_fraction=0.01, garbage_rate_hz=5.0),
    "disconnect": FaultProfile(name="disconnect", disconnect_at_s=5.0, disconnect_for_s=2.0),
}


def fault_profile(name: str | None) -> FaultProfile:
    """The named fault profile ("none", "noisy", "disconnect"); None or "" is "none".

    Raises:
        ConfigError: an unknown name (the message lists the known ones).
    """
    key = name or "none"
    if key not in FAULT_PROFILES:
        raise ConfigError(f"unknown leader fault profile {key!r}; known: {', '.join(FAULT_PROFILES)}")
    return FAULT_PROFILES[key]


def tilt(axis: ArrayLike, angle: float) -> FloatArray:
    """Rotation by ``angle`` [rad] about ``axis`` (normalised)."""
    k = np.asarray(axis, dtype=np.float64)
    return np.array(pin.exp3(k / np.linalg.norm(k) * angle))


_MOUNT = tuple(tuple(float(v) for v in row) for row in tilt((1.0, 0.6, 0.0), math.radians(2.5)))


@dataclass(frozen=True, kw_only=True)
class ImuSimConfig:
    """The emulated IMU.

    Attributes:
        gyro_noise: white-noise density [rad/s/sqrt(Hz)].
        gyro_bias: (3,) constant bias, IMU frame [rad/s].
        accel_noise: white-noise density [m/s^2/sqrt(Hz)].
        magnetometer: whether the device has one.
        mag_field: (3,) the local field in the leader base frame [uT].
        mag_noise: noise of one sample [uT].
        mount: (3, 3) rotation from the IMU frame to the handle frame (a tilt about a horizontal
            axis, so that the gravity alignment of the calibration can recover it).
        gravity: local gravity [m/s^2].
    """

    gyro_noise: float = 2.5e-4
    gyro_bias: tuple[float, float, float] = (0.004, -0.003, 0.005)
    accel_noise: float = 1.5e-3
    magnetometer: bool = False
    mag_field: tuple[float, float, float] = (20.0, 4.0, -42.0)
    mag_noise: float = 0.4
    mount: tuple[tuple[float, ...], ...] = _MOUNT
    gravity: float = GRAVITY


class ImuSimulator:
    """Gyro, accelerometer and magnetometer readings of an IMU whose true orientation is given.

    Args:
        cfg: the sensor model.
        rng: the noise source.
    """

    def __init__(self, cfg: ImuSimConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self._rng = rng
        self._mount = np.asarray(cfg.mount, dtype=np.float64)
        self._bias = np.asarray(cfg.gyro_bias, dtype=np.float64)
        self._field = np.asarray(cfg.mag_field, dtype=np.float64)
        self._gravity = np.array([0.0, 0.0, cfg.gravity])
        self._prev: FloatArray | None = None
        self._normals = np.empty((0, 9))
        self._k = 0

    def _unit_noise(self) -> FloatArray:
        # Drawn a thousand samples at a time: one draw per sample costs more than the rest of it.
        if self._k >= len(self._normals):
            self._normals = self._rng.standard_normal((1000, 9))
            self._k = 0
        self._k += 1
        return self._normals[self._k - 1]

    def reset(self) -> None:
        """Forget the previous orientation (the next gyro reading is its bias and noise only)."""
        self._prev = None

    def sample(
        self, r_base_handle: FloatArray, accel_base: FloatArray, dt: float
    ) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        """One reading.

        Args:
            r_base_handle: (3, 3) the handle's true orientation in the base frame.
            accel_base: (3,) the handle's linear acceleration in the base frame [m/s^2].
            dt: time since the previous reading [s].

        Returns:
            gyro [rad/s], accel [m/s^2] and mag [uT] (None without a magnetometer), IMU frame.
        """
        r = r_base_handle @ self._mount
        if self._prev is None or dt <= 0:
            rate = np.zeros(3)
        else:
            # The mean body rate over the step: integrating it exactly reproduces the true rotation.
            rate = np.asarray(pin.log3(self._prev.T @ r)) / dt
        self._prev = r
        cfg, e = self.cfg, self._unit_noise()
        # Discrete samples of white noise of density d have a standard deviation d / sqrt(dt).
        root = 1.0 / math.sqrt(dt) if dt > 0 else 0.0
        gyro = rate + self._bias + (cfg.gyro_noise * root) * e[0:3]
        accel = r.T @ (accel_base + self._gravity) + (cfg.accel_noise * root) * e[3:6]
        mag = r.T @ self._field + cfg.mag_noise * e[6:9] if cfg.magnetometer else None
        return gyro, accel, mag


@dataclass(frozen=True, kw_only=True)
class EmulatorConfig:
    """The emulated device.

    Attributes:
        rate_hz: state frame rate [Hz] (>= 500).
        device_id: serial number reported in INFO.
        firmware: firmware version reported in INFO.
        heartbeat_ms: torques drop after this long without a valid command [ms].
        counts_per_rev, gear_ratio, joint_signs: encoder geometry per joint (as in SerialLeaderConfig).
        encoder_offsets: (n,) raw counts at joint angle 0; None draws them from ``seed`` (absolute
            encoders are mounted at arbitrary zeros).
        friction_coulomb: (n,) the joints' Coulomb friction [N m].
        friction_viscous: (n,) the joints' viscous friction [N m s/rad].
        friction_smoothing: speed over which Coulomb friction ramps in [rad/s].
        hand_stiffness: stiffness of the grip between hand and handle [N/m].
        hand_damping: damping of that grip [N s/m].
        hand_max_force: largest force the hand applies [N].
        reference_pose: (n,) joint angles of the reference cradle [rad].
        docked: whether the device starts in its cradle.
        substep_s: longest physics step [s]; semi-implicit Euler at 1 ms keeps omega dt below 0.4
            for the hand, the PD gains and the smoothed friction of the reference leader.
        imu: the IMU model.
        faults: injected faults.
        seed: seed of every random draw (noise, offsets, faults).
    """

    rate_hz: float = 1000.0
    device_id: int = 0x1EAD0001
    firmware: tuple[int, int, int] = (1, 0, 0)
    heartbeat_ms: int = 100
    counts_per_rev: tuple[int, ...] = (16384, 16384, 16384)
    gear_ratio: tuple[float, ...] = (1.0, 1.0, 1.0)
    joint_signs: tuple[int, ...] = (1, 1, 1)
    encoder_offsets: tuple[int, ...] | None = None
    friction_coulomb: tuple[float, ...] = (0.02, 0.02, 0.015)
    friction_viscous: tuple[float, ...] = (0.01, 0.01, 0.01)
    friction_smoothing: float = 0.02
    hand_stiffness: float = 400.0
    hand_damping: float = 8.0
    hand_max_force: float = 30.0
    reference_pose: tuple[float, ...] = (0.0, 0.3, -0.5)
    docked: bool = True
    substep_s: float = 0.001
    imu: ImuSimConfig = field(default_factory=ImuSimConfig)
    faults: FaultProfile = field(default_factory=FaultProfile)
    seed: int = 0

    def __post_init__(self) -> None:
        if not (500.0 <= self.rate_hz <= 10_000.0):
            raise ConfigError(f"rate_hz: must be in [500, 10000], got {self.rate_hz}")
        if self.heartbeat_ms < 1 or self.substep_s <= 0:
            raise ConfigError("heartbeat_ms must be >= 1 and substep_s > 0")

    @staticmethod
    def for_leader(cfg: SerialLeaderConfig, **overrides: object) -> EmulatorConfig:
        """The device that ``cfg`` describes: same encoders, friction, and reference pose."""
        base: dict[str, object] = {
            "counts_per_rev": cfg.counts_per_rev,
            "gear_ratio": cfg.gear_ratio,
            "joint_signs": cfg.joint_signs,
            "friction_coulomb": cfg.friction_coulomb,
            "friction_viscous": cfg.friction_viscous,
            "reference_pose": cfg.reference,
        }
        base.update(overrides)
        return EmulatorConfig(**base)  # type: ignore[arg-type]


class StillHand(OperatorModel):
    """A hand that holds the handle where it grabbed it, level (calibration, benchmarks)."""

    def __init__(self, engaged: bool = True) -> None:
        self.engaged = engaged
        self._anchor: FloatArray | None = None
        self._press: tuple[float, float] | None = None  # (from, until) of a button press [s]
        self._t_s = 0.0

    def press(self, after_s: float = 0.0, hold_s: float = 0.2) -> None:
        """Press the handle's button (bit 0) ``after_s`` from now, for ``hold_s`` [s]."""
        start = self._t_s + after_s
        self._press = (start, start + hold_s)

    def engage(self, engaged: bool) -> None:
        """Grab (True) or let go of (False) the handle."""
        if engaged and not self.engaged:
            self._anchor = None
        self.engaged = engaged

    def sample(self, t_s: float, handle: FloatArray) -> HandSample:
        if self._anchor is None:
            self._anchor = np.array(handle, dtype=np.float64)
        return HandSample(self._anchor, np.eye(3), self.engaged, buttons=self.buttons_at(t_s))

    def buttons_at(self, t_s: float) -> int:
        """The button bitmask at ``t_s`` (also read while the device is docked)."""
        self._t_s = t_s
        p = self._press
        return 1 if p is not None and p[0] <= t_s < p[1] else 0


# ---------------------------------------------------------------------------- physics
class LeaderDynamics:
    """Rigid-body dynamics of the leader's joints with friction, a hand and joint stops.

    Args:
        model: the leader's model (revolute or prismatic joints, one coordinate each).
        q0: initial joint angles [rad].
        cfg: friction and hand parameters.
    """

    def __init__(self, model: RobotModel, q0: ArrayLike, cfg: EmulatorConfig) -> None:
        self._m = model.pin_model
        if self._m.nq != self._m.nv:
            raise DeviceError("the emulator supports joints with one coordinate each (no continuous joints)")
        self._d = self._m.createData()
        self._fid = self._m.getFrameId(model.ee_frame)
        self._lo, self._hi = np.array(model.limits.lower), np.array(model.limits.upper)
        self.cfg = cfg
        self.q = np.array(q0, dtype=np.float64)
        self.dq = np.zeros(self._m.nv)
        self._fc = np.asarray(cfg.friction_coulomb, dtype=np.float64)
        self._fv = np.asarray(cfg.friction_viscous, dtype=np.float64)
        self.handle = self._handle()[0]
        self.handle_velocity = np.zeros(3)

    def _handle(self) -> tuple[FloatArray, FloatArray]:
        jac = pin.computeFrameJacobian(self._m, self._d, self.q, self._fid, pin.LOCAL_WORLD_ALIGNED)[:3]
        return np.array(self._d.oMf[self._fid].translation), jac

    def step(self, dt: float, motor: Callable[[FloatArray, FloatArray], FloatArray], hand: HandSample | None) -> None:
        """Advance by ``dt`` [s]; ``motor(q, dq)`` is the motor torque law, re-evaluated per substep."""
        steps = max(1, int(math.ceil(dt / self.cfg.substep_s)))
        h = dt / steps
        for _ in range(steps):
            pos, jac = self._handle()
            tau = motor(self.q, self.dq) - self._fc * np.tanh(self.dq / self.cfg.friction_smoothing) - self._fv * self.dq
            if hand is not None and hand.engaged:
                tau = tau + jac.T @ self._hand_force(hand, pos, jac @ self.dq)
            ddq = pin.aba(self._m, self._d, self.q, self.dq, tau)
            self.dq = self.dq + h * ddq
            q = self.q + h * self.dq
            # Joint stops: inelastic; the velocity into the stop is lost.
            hit = (q < self._lo) | (q > self._hi)
            if hit.any():
                q = np.minimum(np.maximum(q, self._lo), self._hi)
                self.dq = np.where(hit, 0.0, self.dq)
            self.q = q
        pos, jac = self._handle()
        self.handle, self.handle_velocity = pos, jac @ self.dq

    def _hand_force(self, hand: HandSample, pos: FloatArray, vel: FloatArray) -> FloatArray:
        f = self.cfg.hand_stiffness * (hand.position - pos) - self.cfg.hand_damping * vel
        n = float(np.linalg.norm(f))
        return f * (self.cfg.hand_max_force / n) if n > self.cfg.hand_max_force else f

    def hold(self, q: ArrayLike) -> None:
        """Put the joints at ``q`` at rest (the cradle)."""
        self.q = np.array(q, dtype=np.float64)
        self.dq[:] = 0.0
        self.handle, self.handle_velocity = self._handle()[0], np.zeros(3)


# ---------------------------------------------------------------------------- the device
@dataclass
class EmulatorStats:
    """What the emulator did (the tests compare it with what the driver saw)."""

    state_frames: int = 0
    info_frames: int = 0
    frames_corrupted: int = 0
    frames_dropped: int = 0
    frames_partial: int = 0
    garbage_bursts: int = 0
    garbage_bytes: int = 0
    commands: int = 0
    hellos: int = 0
    heartbeat_trips: int = 0
    ticks: int = 0
    overruns: int = 0


@dataclass(frozen=True, slots=True)
class Truth:
    """The emulated device's true state at one tick.

    Attributes:
        t_ns: when [ns, monotonic]; q, dq: joints [rad], [rad/s]; rotation: (3, 3) the handle in
        the base frame; handle: (3,) handle position [m]; docked: in the cradle; torque_on: motors on.
    """

    t_ns: int
    q: FloatArray
    dq: FloatArray
    rotation: FloatArray
    handle: FloatArray
    docked: bool
    torque_on: bool


class LeaderEmulator:
    """The reference leader's firmware on a pseudo-terminal.

    Args:
        model: the leader's model (the dynamics and the joint count).
        operator: the hand; None leaves the handle alone.
        config: the device.
        link: the path of the port symlink; default a fresh temporary path.

    ``start()`` creates the port and returns its path; ``stop()`` removes it. The emulator is also a
    context manager.
    """

    def __init__(
        self,
        model: RobotModel,
        operator: OperatorModel | None = None,
        config: EmulatorConfig | None = None,
        *,
        link: str | os.PathLike[str] | None = None,
    ) -> None:
        self.cfg = config or EmulatorConfig()
        self.model = model.copy()
        self.operator = operator
        self.n = model.dof
        for name in ("counts_per_rev", "gear_ratio", "joint_signs", "friction_coulomb", "friction_viscous", "reference_pose"):
            if len(getattr(self.cfg, name)) != self.n:
                raise ConfigError(f"emulator {name}: needs {self.n} values (the URDF's joints), got {getattr(self.cfg, name)!r}")
        self._rng = np.random.default_rng(self.cfg.seed)
        self._tmpdir: str | None = None
        if link is None:
            self._tmpdir = tempfile.mkdtemp(prefix="copilot-leader-")
            link = Path(self._tmpdir) / "leader"
        self.link = Path(link)
        cpr = np.asarray(self.cfg.counts_per_rev, dtype=np.float64)
        self._scale = 2.0 * math.pi / (cpr * np.asarray(self.cfg.gear_ratio, dtype=np.float64))
        self._sign = np.asarray(self.cfg.joint_signs, dtype=np.float64)
        offsets = self.cfg.encoder_offsets
        if offsets is None:
            offsets = tuple(int(v) for v in self._rng.integers(-(2**20), 2**20, self.n))
        self.encoder_offsets = np.asarray(offsets, dtype=np.int64)
        self.reference = np.asarray(self.cfg.reference_pose, dtype=np.float64)
        self.dynamics = LeaderDynamics(self.model, self.reference, self.cfg)
        self.imu = ImuSimulator(self.cfg.imu, self._rng)
        self.stats = EmulatorStats()
        self.docked = self.cfg.docked
        self.port_lost_ns: list[int] = []
        self.port_back_ns: list[int] = []
        self._decoder = StreamDecoder()
        self._master = self._slave = -1
        self._streaming = False
        self._host_error = False
        self._cmd: CommandFrame | None = None
        self._last_cmd_ns = 0
        self._torque_was_on = False
        self._seq = 0
        self._rotation = np.eye(3)
        self._hand: HandSample | None = None
        self._docked_buttons = 0
        self._velocity_prev = np.zeros(3)
        self._truth: Truth | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._t0_ns = 0
        self._reopen_at: float | None = None
        self._disconnected = False
        self.last_error = ""

    # ------------------------------------------------------------------ lifecycle
    @property
    def port(self) -> str:
        """The port's path (the symlink)."""
        return str(self.link)

    def start(self) -> str:
        """Create the port and start the firmware thread; returns the port's path."""
        if self._thread is not None:
            return self.port
        self._open_port()
        self._t0_ns = time.monotonic_ns()
        self._stop.clear()
        # In the controller's process (tests, the experiment) the firmware thread keeps its place
        # beside a SCHED_FIFO control loop: it follows the loop one priority below.
        self._thread = threading.Thread(target=as_helper(self._run), name="leader-emulator", daemon=True)
        self._thread.start()
        return self.port

    def stop(self) -> None:
        """Stop the thread and remove the port. Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        self._close_port()
        if self._tmpdir is not None:
            try:
                os.rmdir(self._tmpdir)
            except OSError:
                pass

    def __enter__(self) -> LeaderEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def truth(self) -> Truth:
        """The latest true state."""
        t = self._truth
        if t is None:
            return self._make_truth(time.monotonic_ns(), False)
        return t

    def silence(self) -> None:
        """Stop streaming until the next HELLO, as a device that restarted behind an open port."""
        self._streaming = False

    def undock(self) -> None:
        """Take the handle out of its cradle (the first active command does this too)."""
        self.docked = False

    def counts(self, q: ArrayLike) -> NDArray[np.int64]:
        """The raw encoder counts at joint angles ``q`` (what the device would send)."""
        raw = np.round(self._sign * np.asarray(q, dtype=np.float64) / self._scale).astype(np.int64)
        return raw + self.encoder_offsets

    # ------------------------------------------------------------------ the port
    def _open_port(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing: the bytes pass untouched
        os.set_blocking(master, False)
        name = os.ttyname(slave)
        tmp = self.link.with_name(self.link.name + ".new")
        tmp.unlink(missing_ok=True)
        os.symlink(name, tmp)
        os.replace(tmp, self.link)  # atomic: a reader sees the old port or the new one
        # The emulator keeps the slave open too, so the port survives the host closing it.
        self._master, self._slave = master, slave
        self._streaming = False
        self._decoder.restart()

    def _close_port(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = -1
        self._streaming = False
        try:
            self.link.unlink()
        except FileNotFoundError:
            pass

    def _schedule_port(self, t_s: float) -> None:
        f = self.cfg.faults
        if f.disconnect_at_s is None:
            return
        if not self._disconnected and t_s >= f.disconnect_at_s:
            self._disconnected = True
            self._close_port()
            self.port_lost_ns.append(time.monotonic_ns())
            self._reopen_at = f.disconnect_at_s + f.disconnect_for_s
        elif self._reopen_at is not None and t_s >= self._reopen_at:
            self._reopen_at = None
            self._open_port()
            self.port_back_ns.append(time.monotonic_ns())

    def _write(self, data: bytes) -> bool:
        if self._master < 0:
            return False
        try:
            n = os.write(self._master, data)
        except BlockingIOError:
            self.stats.frames_dropped += 1  # nobody reads: the buffer is full, as on a real port
            return False
        except OSError:
            return False
        if n != len(data):
            self.stats.frames_partial += 1
        return True

    # ------------------------------------------------------------------ firmware loop
    def _run(self) -> None:
        period = 1.0 / self.cfg.rate_hz
        # Half a period off the control loop's grid, so the two do not wake at the same instant.
        with PeriodicTimer(period, phase=0.5) as timer:
            while not self._stop.is_set():
                n = timer.wait()
                self.stats.overruns += n - 1
                try:
                    self._tick(min(n, 20) * period)
                except Exception as err:  # noqa: BLE001 - the firmware must keep running; record, do not die
                    self.last_error = f"{type(err).__name__}: {err}"

    def _tick(self, dt: float) -> None:
        now = time.monotonic_ns()
        t_s = (now - self._t0_ns) * 1e-9
        self.stats.ticks += 1
        self._schedule_port(t_s)
        self._receive(now)
        torque_on = self._torque_on(now)
        hand = None
        self._docked_buttons = 0
        if not self.docked and self.operator is not None:
            hand = self.operator.sample(t_s, self.dynamics.handle)
        elif self.operator is not None:
            # A hand can press the button while the device sits in its cradle (calibration).
            self._docked_buttons = int(self.operator.buttons_at(t_s))
        self._hand = hand
        if self.docked:
            self.dynamics.hold(self.reference)
        else:
            self.dynamics.step(dt, self._motor if torque_on else _no_torque, hand)
        if hand is not None:
            self._rotation = np.asarray(hand.rotation, dtype=np.float64)
        accel = (self.dynamics.handle_velocity - self._velocity_prev) / dt
        self._velocity_prev = self.dynamics.handle_velocity
        gyro, acc, mag = self.imu.sample(self._rotation, accel, dt)
        self._truth = self._make_truth(now, torque_on)
        if self._streaming and self._master >= 0:
            self._send_state(gyro, acc, mag, hand, torque_on)
            self._maybe_garbage(dt)

    def _make_truth(self, now: int, torque_on: bool) -> Truth:
        d = self.dynamics
        return Truth(now, d.q.copy(), d.dq.copy(), self._rotation.copy(), d.handle.copy(), self.docked, torque_on)

    def _torque_on(self, now: int) -> bool:
        cmd = self._cmd
        alive = cmd is not None and now - self._last_cmd_ns <= self.cfg.heartbeat_ms * 1_000_000
        on = alive and cmd is not None and cmd.mode != CommandMode.OFF
        if self._torque_was_on and not alive:
            self.stats.heartbeat_trips += 1
        self._torque_was_on = on
        return on

    def _motor(self, q: FloatArray, dq: FloatArray) -> FloatArray:
        """The firmware's torque law in raw joint coordinates (quantised encoder, sign, zero)."""
        cmd = self._cmd
        assert cmd is not None
        theta = self._scale * self.counts(q)
        dtheta = self._sign * dq
        tau = np.asarray(cmd.tau_ff) + np.asarray(cmd.kp) * (np.asarray(cmd.q_target) - theta) - np.asarray(cmd.kd) * dtheta
        lim = np.asarray(cmd.tau_max)
        if cmd.mode == CommandMode.DAMP:
            tau = -np.asarray(cmd.kd) * dtheta
        return self._sign * np.minimum(np.maximum(tau, -lim), lim)

    def _receive(self, now: int) -> None:
        if self._master < 0:
            return
        # Poll first: a pty read waits for the kernel's flip-buffer work, slow on a busy machine.
        if not select.select([self._master], [], [], 0.0)[0]:
            return
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, OSError):
            return
        before = self._decoder.stats.frames_bad
        for f in self._decoder.feed(data):
            if isinstance(f, Hello):
                self._answer_hello(f)
            elif isinstance(f, CommandFrame) and len(f.tau_ff) == self.n:
                self._cmd, self._last_cmd_ns = f, now
                self.stats.commands += 1
                if self.docked and f.mode != CommandMode.OFF:
                    self.docked = False  # the host takes control: the operator lifts the handle
        if self._decoder.stats.frames_bad > before:
            self._host_error = True

    def _answer_hello(self, hello: Hello) -> None:
        self.stats.hellos += 1
        features = Feature.GRIPPER | (Feature.MAGNETOMETER if self.cfg.imu.magnetometer else 0)
        info = Info(
            nonce=hello.nonce,
            device_id=self.cfg.device_id,
            joints=self.n,
            firmware=self.cfg.firmware,
            features=int(features),
            rate_hz=int(self.cfg.rate_hz),
            heartbeat_ms=self.cfg.heartbeat_ms,
        )
        if self._write(encode_frame(info)):
            self.stats.info_frames += 1
        self._streaming = True

    def _send_state(
        self, gyro: FloatArray, acc: FloatArray, mag: FloatArray | None, hand: HandSample | None, torque_on: bool
    ) -> None:
        status = Status.IMU_OK
        if torque_on:
            status |= Status.TORQUE_ON
        elif self._cmd is not None:
            status |= Status.HEARTBEAT_LOST
        if mag is not None:
            status |= Status.MAG_OK
        if self.docked:
            status |= Status.DOCKED
        if self._host_error:
            status |= Status.HOST_FRAME_ERROR
            self._host_error = False
        self._seq += 1
        frame = StateFrame(
            seq=self._seq,
            t_us=time.monotonic_ns() // 1000,
            counts=tuple(int(c) for c in self.counts(self.dynamics.q)),
            gripper=float(hand.gripper) if hand is not None else 0.0,
            buttons=int(hand.buttons) if hand is not None else self._docked_buttons,
            gyro=tuple(gyro.tolist()),
            accel=tuple(acc.tolist()),
            mag=tuple(mag.tolist()) if mag is not None else (0.0, 0.0, 0.0),
            status=int(status),
        )
        wire = encode_frame(frame)
        corrupt = bool(self.cfg.faults.bitflip_fraction) and self._rng.random() < self.cfg.faults.bitflip_fraction
        if corrupt:
            wire = _flip_bit(wire, self._rng)
        if self._write(wire):
            self.stats.state_frames += 1
            self.stats.frames_corrupted += corrupt

    def _maybe_garbage(self, dt: float) -> None:
        f = self.cfg.faults
        if f.garbage_rate_hz and self._rng.random() < f.garbage_rate_hz * dt:
            n = int(self._rng.integers(1, f.garbage_max_bytes + 1))
            if self._write(self._rng.bytes(n)):
                self.stats.garbage_bursts += 1
                self.stats.garbage_bytes += n


def _no_torque(q: FloatArray, dq: FloatArray) -> FloatArray:
    return np.zeros_like(q)


def _flip_bit(wire: bytes, rng: np.random.Generator) -> bytes:
    """``wire`` with one random bit of one random byte (delimiters included) inverted."""
    b = bytearray(wire)
    i = int(rng.integers(0, len(b)))
    b[i] ^= 1 << int(rng.integers(0, 8))
    return bytes(b)
