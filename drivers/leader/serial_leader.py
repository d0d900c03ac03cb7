"""The leader on a serial port (USB CDC or a UART): the host side of ``docs/leader-protocol.md``.

A reader thread owns the port's input: it blocks in the port's read (with a timeout, off the event
loop), stamps the bytes when they arrive, decodes frames, runs every IMU sample through the
orientation filter and publishes the newest :class:`~copilot.messages.LeaderState` by replacing one
reference, which :meth:`SerialLeader.read` returns. Commands are encoded and written from the
caller's thread by a non-blocking write at the control rate; they are the device's heartbeat.

Faults never reach the control loop as exceptions. Bad bytes are counted and skipped by the
decoder. A port that disappears makes the state stale (the controller's watchdog then holds the
follower), the thread reopens the port every ``reconnect_interval_s`` and resumes after a new
handshake, and a device that reports fault bits stops updating the state likewise.
"""

from __future__ import annotations

import asyncio
import random
import threading
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np

from copilot.devices import Leader
from copilot.errors import ConfigError, CopilotError, DeviceError, DeviceTimeout, ProtocolError
from copilot.kinematics import RobotModel
from copilot.messages import LeaderCommand, LeaderState
from copilot.realtime import helper_thread
from drivers.leader.calibration import Calibration, EncoderMap, check_calibration
from drivers.leader.command import CommandEncoder
from drivers.leader.config import SerialLeaderConfig
from drivers.leader.imu import OrientationEKF, yaw_of
from drivers.leader.link import PORT_ERRORS, Link, open_link, serial_port
from drivers.leader.protocol import (
    FaultBits,
    Feature,
    Frame,
    Hello,
    Info,
    StateFrame,
    Status,
    StreamDecoder,
    encode_frame,
)

__all__ = ["SerialLeader", "LINK_COUNTERS", "check_setup"]

# The driver's own counters, beside the decoder's (``Leader.counters`` lists both, then commands_invalid).
LINK_COUNTERS = (
    "reconnects",
    "link_losses",
    "commands_sent",
    "commands_dropped",
    "device_fault_frames",
    "imu_invalid_frames",
    "stream_restarts",
    "reader_errors",
)
_STALL_S = 0.25  # no state frame for this long on an open port: ask for the stream again
_IMU_OK, _MAG_OK = int(Status.IMU_OK), int(Status.MAG_OK)  # plain ints: IntFlag arithmetic is slow


def check_setup(
    model: RobotModel, config: SerialLeaderConfig, calibration: Calibration, port: str, *, has_opener: bool = False
) -> str:
    """The port to open, once the settings, the calibration and the model agree (both forms of the driver).

    Raises:
        ConfigError: no port (and no opener), or per-joint settings that do not match the model.
        CalibrationError: the calibration is for another joint count.
    """
    if config.joints != model.dof:
        raise ConfigError(f"[leader.serial] per-joint settings describe {config.joints} joints, the leader URDF has {model.dof}")
    check_calibration(calibration, joints=model.dof, source="leader calibration")
    if not port and not has_opener:
        raise ConfigError("[leader.serial] port: required for the serial leader (a device path or pyserial URL)")
    return port


class _Velocity:
    """Joint velocity over a sliding window of encoder samples (quantisation noise / window)."""

    def __init__(self, n: int, window: int) -> None:
        self._t = np.zeros(window + 1, dtype=np.int64)
        self._c = np.zeros((window + 1, n))
        self._k = 0

    def reset(self) -> None:
        self._k = 0

    def push(self, t_us: int, counts: tuple[int, ...]) -> None:
        i = self._k % self._t.size
        self._t[i] = t_us
        self._c[i] = counts
        self._k += 1

    def counts_per_s(self) -> np.ndarray:
        """(n,) count rate over the window [counts/s] (zero until two samples)."""
        k, size = self._k, self._t.size
        if k < 2:
            return np.zeros(self._c.shape[1])
        new, old = (k - 1) % size, (k - min(k, size)) % size
        dt = (int(self._t[new]) - int(self._t[old])) * 1e-6
        return (self._c[new] - self._c[old]) / dt if dt > 0 else np.zeros(self._c.shape[1])


class SerialLeader(Leader):
    """The leader device behind a serial port.

    Args:
        model: the leader's kinematic model (its dof must match the device and the calibration).
        config: the ``[leader]`` section (port, baudrate, encoders, friction, limits, IMU noise).
        calibration: the device's calibration (see :mod:`drivers.leader.calibration`).
        port: overrides ``config.port``.
        opener: returns an open pyserial-like port; default opens ``port`` with pyserial. Called in
            ``connect`` and on every reconnect, never in ``__init__``.
        probe: called in the reader thread for each published sample with
            ``(seq, device t_us, arrival ns, published ns)`` (benchmarks measure latency with it).

    Raises:
        ConfigError: no port, or per-joint settings that do not match the model.
        CalibrationError: the calibration is for another joint count.
    """

    name = "serial-leader"

    def __init__(
        self,
        model: RobotModel,
        config: SerialLeaderConfig,
        calibration: Calibration,
        *,
        port: str | None = None,
        opener: Callable[[], Any] | None = None,
        probe: Callable[[int, int, int, int], None] | None = None,
    ) -> None:
        super().__init__()
        self.dof = model.dof
        self.url = check_setup(model, config, calibration, port or config.port, has_opener=opener is not None)
        self.cfg = config
        self.calibration = calibration
        self._opener = opener or partial(serial_port, self.url, config.baudrate)
        self._probe = probe
        self._enc = EncoderMap.of(config, calibration)
        self._rad_per_count = self._enc.sign * self._enc.scale
        self.encoder = CommandEncoder(config, self._enc)
        mag_ref = calibration.mag_reference if config.use_magnetometer else None
        self.ekf = OrientationEKF(
            config.imu, alignment=calibration.imu_alignment, mag_reference=mag_ref, gyro_bias=calibration.gyro_bias
        )
        self._velocity = _Velocity(self.dof, config.velocity_window)
        self._decoder = StreamDecoder()
        self._lock = threading.Lock()  # guards self._link against the reader swapping it mid-write
        self._link: Link | None = None
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._state: LeaderState | None = None
        self._prev_t_us: int | None = None
        self._last_frame_ns = 0
        self._last_hello_ns = 0
        self._cpu_clock: int | None = None
        self._reader_cpu_final = 0.0  # the reader's CPU time once it has ended [s]
        self.info: Info | None = None
        self.last_error = ""
        self.device_fault = ""
        self.link_lost_ns: list[int] = []
        self.link_back_ns: list[int] = []
        self._n = dict.fromkeys(LINK_COUNTERS, 0)
        self._command_cpu_ns = 0

    # ------------------------------------------------------------------ Leader
    async def _connect(self) -> None:
        link = await asyncio.to_thread(self._open_checked, self.cfg.connect_timeout_s)
        self._stop.clear()
        self._ready.clear()
        self._install(link)
        self._thread = threading.Thread(target=self._run, name=f"{self.name}-reader", daemon=True)
        self._thread.start()
        if not await asyncio.to_thread(self._ready.wait, self.cfg.connect_timeout_s):
            await self._shutdown_reader()
            raise DeviceTimeout(
                f"{self.url}: no complete leader state within {self.cfg.connect_timeout_s:.1f} s "
                f"(last problem: {self.device_fault or self.last_error or 'none'})"
            )

    async def _close(self) -> None:
        self._send(self._off_frame())  # torques off before letting go of the port
        await self._shutdown_reader()

    async def _read(self) -> LeaderState:
        state = self._state
        assert state is not None  # connect() returns only once a state exists
        return state

    async def _command(self, cmd: LeaderCommand) -> None:
        t0 = time.thread_time_ns()
        if cmd.q_target.shape != (self.dof,):
            raise DeviceError(f"{self.name}: command has {cmd.q_target.shape[0]} joints, expected {self.dof}")
        self._send(self._command_frame(cmd))
        self._command_cpu_ns += time.thread_time_ns() - t0

    @property
    def counters(self) -> dict[str, int]:
        """Decoder counters (frames_ok, frames_bad_crc, bytes_skipped, seq_gaps, ...) and link counters."""
        return {**self._decoder.stats.as_dict(), **self._n, "commands_invalid": self.encoder.invalid}

    @property
    def link_up(self) -> bool:
        """Whether the port is open and the device answered the handshake."""
        return self._link is not None

    def cpu_seconds(self) -> dict[str, float]:
        """CPU time the driver used: its reader thread, and the command path on the caller's thread [s]."""
        reader = self._reader_cpu_final  # once the thread has ended (0 before it started)
        if self._cpu_clock is not None:
            try:
                reader = time.clock_gettime(self._cpu_clock)
            except OSError:  # the thread has ended
                reader = self._reader_cpu_final
        return {"reader": reader, "command": self._command_cpu_ns * 1e-9}

    # ------------------------------------------------------------------ torque output
    def friction(self, dq: np.ndarray) -> np.ndarray:
        """(n,) Coulomb + viscous friction torque at joint velocity ``dq`` [N m]."""
        return self.encoder.friction(dq)

    def _command_frame(self, cmd: LeaderCommand) -> bytes:
        state = self._state
        return self.encoder.frame(cmd, state.dq if state is not None else None)

    def _off_frame(self) -> bytes:
        return self.encoder.off()

    def _send(self, data: bytes, frames: int = 1) -> None:
        """Write ``data`` (``frames`` command frames) to the port without blocking, counting them."""
        with self._lock:
            link = self._link
            if link is None:
                self._n["commands_dropped"] += frames
                return
            try:
                ok = link.write(data)
            except PORT_ERRORS:
                ok = False  # the reader finds out and reconnects; the control loop must not
        self._n["commands_sent" if ok else "commands_dropped"] += frames

    # ------------------------------------------------------------------ link management
    def _open_checked(self, timeout_s: float) -> Link:
        link = open_link(self.url, self.cfg.baudrate, timeout_s=timeout_s, opener=self._opener, decoder=self._decoder)
        try:
            self._check_info(link.info)
        except BaseException:
            link.close()
            raise
        return link

    def _check_info(self, info: Info) -> None:
        if info.joints != self.dof:
            raise ProtocolError(f"{self.url}: the device has {info.joints} joints, the leader URDF has {self.dof}")
        check_calibration(self.calibration, device_id=info.device_id, source="leader calibration")

    def _install(self, link: Link) -> None:
        """Make ``link`` current: fresh filter and velocity state, then its handshake frames."""
        yaw = yaw_of(self.ekf.handle_rotation()) if self.ekf.initialized else None
        self.ekf.reset(yaw_hint=yaw)
        self._velocity.reset()
        self._prev_t_us = None
        self.info = link.info
        with self._lock:
            self._link = link
        self._last_frame_ns = link.arrived_ns
        self._ingest(link.frames, link.arrived_ns)

    def _link_down(self, err: BaseException) -> None:
        with self._lock:
            link, self._link = self._link, None
        if link is not None:
            link.close()
            self._n["link_losses"] += 1
            self.link_lost_ns.append(time.monotonic_ns())
        self.last_error = f"{type(err).__name__}: {err}"

    def _try_reconnect(self) -> None:
        try:
            link = self._open_checked(min(0.5, self.cfg.connect_timeout_s))
        except (CopilotError, *PORT_ERRORS) as err:
            self.last_error = f"{type(err).__name__}: {err}"
            return
        self._install(link)
        self._n["reconnects"] += 1
        self.link_back_ns.append(time.monotonic_ns())

    async def _shutdown_reader(self) -> None:
        self._stop.set()
        link = self._link
        if link is not None and hasattr(link.port, "cancel_read"):
            try:
                link.port.cancel_read()  # wake a blocked read now rather than at its timeout
            except PORT_ERRORS:
                pass
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 2.0)
            self._thread = None
        with self._lock:
            link, self._link = self._link, None
        if link is not None:
            link.close()

    # ------------------------------------------------------------------ reader thread
    def _run(self) -> None:
        try:
            self._cpu_clock = time.pthread_getcpuclockid(threading.get_ident())
        except (AttributeError, OSError):
            self._cpu_clock = None
        try:
            # The control loop reads what this thread publishes, under the GIL: while the loop runs
            # SCHED_FIFO so does this thread, one priority below (copilot.realtime.helper_thread).
            with helper_thread():
                while not self._stop.is_set():
                    self._run_once()
        finally:
            self._reader_cpu_final = time.thread_time()
            self._cpu_clock = None

    def _run_once(self) -> None:
        link = self._link
        if link is None:
            if not self._stop.wait(self.cfg.reconnect_interval_s):
                self._try_reconnect()
            return
        try:
            frames, t = link.read()
        except PORT_ERRORS as err:
            if not self._stop.is_set():
                self._link_down(err)
            return
        try:
            self._ingest(frames, t)
            self._keep_streaming(link, t)
        except Exception as err:  # noqa: BLE001 - a bug in decoding must not kill the thread: count it, keep reading
            self._n["reader_errors"] += 1
            self.last_error = f"{type(err).__name__}: {err}"

    def _keep_streaming(self, link: Link, t: int) -> None:
        # A device that restarted without the port going away stops streaming until it hears HELLO.
        if t - self._last_frame_ns > _STALL_S * 1e9 and t - self._last_hello_ns > _STALL_S * 1e9:
            self._last_hello_ns = t
            self._n["stream_restarts"] += 1
            with self._lock:
                if self._link is link:
                    try:
                        link.write(encode_frame(Hello(nonce=random.getrandbits(32))))
                    except PORT_ERRORS:
                        pass

    def _ingest(self, frames: list[Frame], t: int) -> None:
        last: StateFrame | None = None
        for f in frames:
            if type(f) is StateFrame:
                if self._sample(f):
                    last = f
        if last is not None:
            self._last_frame_ns = t
            self._publish(last, t)

    def _sample(self, f: StateFrame) -> bool:
        """Feed one state frame to the filter and the velocity window; False for a faulted frame."""
        if f.faults:
            self._n["device_fault_frames"] += 1
            self.device_fault = f"device fault bits {FaultBits(f.faults)!r}"
            return False
        prev, self._prev_t_us = self._prev_t_us, f.t_us
        dt = (f.t_us - prev) * 1e-6 if prev is not None else 0.0
        if f.status & _IMU_OK:
            mag = f.mag if (f.status & _MAG_OK and self.ekf.mag_reference is not None) else None
            self.ekf.step(f.gyro, f.accel, dt, mag)
        else:
            self._n["imu_invalid_frames"] += 1
        self._velocity.push(f.t_us, f.counts)
        return True

    def _publish(self, f: StateFrame, t: int) -> None:
        if not self.ekf.initialized:
            return  # no orientation yet: a state without one would be a guess
        q = self._enc.angles(f.counts)
        dq = self._rad_per_count * self._velocity.counts_per_s()
        rot = self.ekf.handle_rotation()
        for a in (q, dq, rot):
            a.setflags(write=False)  # fresh arrays: freezing them is the read-only copy
        self._state = state = LeaderState(t, q, dq, rot, float(f.gripper), int(f.buttons), int(f.seq))
        self._on_state(state, f)
        self.device_fault = ""
        if not self._ready.is_set():  # Event.set takes a lock: once per connect, not per frame
            self._ready.set()
        if self._probe is not None:
            self._probe(f.seq, f.t_us, t, time.monotonic_ns())

    def _on_state(self, state: LeaderState, frame: StateFrame) -> None:
        """Called on the reader thread with each state as it is published (before ``connect``
        returns for the first); the reader process's child hands it over here."""

    @property
    def has_magnetometer(self) -> bool:
        """Whether the connected device reported a magnetometer."""
        return bool(self.info is not None and self.info.features & Feature.MAGNETOMETER)
