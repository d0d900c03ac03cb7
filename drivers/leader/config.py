"""The serial leader's settings: the ``[leader.serial]`` table (its ``imu`` sub-table, the
orientation filter's noise model), and what every motorised leader's joints have.

Named in the core's ``copilot.config.LEADER_SECTIONS`` and validated when the configuration is
loaded. Per-joint tuples have one value per motorised joint, in URDF chain order.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from copilot.checks import positive, vector
from copilot.config import DeviceSection
from copilot.errors import ConfigError

__all__ = ["ImuNoise", "LeaderJoints", "SerialLeaderConfig", "serial_settings"]


@dataclass(frozen=True, kw_only=True)
class ImuNoise:
    """Noise model and tuning of the orientation filter.

    Attributes:
        gyro_noise: gyro white-noise density [rad/s/sqrt(Hz)] (datasheet "rate noise density").
        gyro_bias_walk: gyro bias random walk [rad/s/sqrt(s)] (how fast the bias may wander).
        gyro_bias_init: prior standard deviation of the bias before any correction [rad/s].
        accel_noise: standard deviation of one window's mean accelerometer reading as a gravity
            measurement [m/s^2]; hand accelerations, not the sensor, dominate it.
        accel_gate: skip the gravity correction when | |f| - g | exceeds this [m/s^2].
        mag_noise: magnetometer noise, one sample [uT].
        update_hz: rate of the covariance prediction and the corrections [Hz].
        rest_gyro: the handle counts as still while the bias-corrected mean rate of a window stays
            below this, plus three standard deviations of the bias estimate [rad/s].
        rest_s: how long it must stay still before the rest correction starts [s].
    """

    gyro_noise: float = 2.5e-4
    gyro_bias_walk: float = 1e-5
    gyro_bias_init: float = 0.02
    accel_noise: float = 0.3
    accel_gate: float = 2.0
    mag_noise: float = 1.0
    update_hz: float = 100.0
    rest_gyro: float = 0.01
    rest_s: float = 0.25

    def __post_init__(self) -> None:
        for name in ("gyro_noise", "gyro_bias_init", "accel_noise", "accel_gate", "mag_noise", "update_hz", "rest_gyro"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"{name}: must be a finite number > 0, got {v!r}")
        for name in ("gyro_bias_walk", "rest_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name}: must be a finite number >= 0, got {v!r}")


@dataclass(frozen=True, kw_only=True)
class LeaderJoints(DeviceSection):
    """What every motorised leader's joints have (the serial leader's and the CAN leader's).

    Attributes:
        reference_pose: (n,) joint angles at the device's reference (docking) pose, where the
            calibration records the encoder zeros (and CAN motors are zeroed) [rad]; empty means
            the leader's ``home`` (see :attr:`reference`).
        home: the leader's home pose, from ``[leader] home`` (not a key of this table) [rad].
        gear_ratio: (n,) motor revolutions per joint revolution [-].
        joint_signs: (n,) +1 or -1: whether the motor's positive direction is the URDF joint's.
        friction_coulomb: (n,) Coulomb friction compensated in TELEOP [N m].
        friction_viscous: (n,) viscous friction compensated in TELEOP [N m s/rad].
        friction_smoothing: joint speed over which the Coulomb term ramps in (tanh), so that it
            does not chatter at rest [rad/s].
        torque_limits: (n,) largest torque sent to each motor [N m]; safety.
    """

    reference_pose: tuple[float, ...] = ()
    # Not a key of the table: the leader's home, filled in from [leader] home by completed().
    home: tuple[float, ...] = field(default=(), metadata={"from": "[leader] home"})
    gear_ratio: tuple[float, ...] = (1.0, 1.0, 1.0)
    joint_signs: tuple[int, ...] = (1, 1, 1)
    friction_coulomb: tuple[float, ...] = (0.02, 0.02, 0.015)
    friction_viscous: tuple[float, ...] = (0.01, 0.01, 0.01)
    friction_smoothing: float = 0.05
    torque_limits: tuple[float, ...] = (2.0, 2.0, 1.5)

    def __post_init__(self) -> None:
        if self.reference_pose:
            vector("reference_pose", self.reference_pose)
        for name in ("gear_ratio", "torque_limits"):
            vector(name, getattr(self, name))
            if any(v <= 0 for v in getattr(self, name)):
                raise ConfigError(f"{name}: every value must be > 0, got {getattr(self, name)!r}")
        for name in ("friction_coulomb", "friction_viscous"):
            vector(name, getattr(self, name))
            if any(v < 0 for v in getattr(self, name)):
                raise ConfigError(f"{name}: every value must be >= 0, got {getattr(self, name)!r}")
        if not all(s in (-1, 1) and not isinstance(s, bool) for s in self.joint_signs):
            raise ConfigError(f"joint_signs: each must be +1 or -1, got {self.joint_signs!r}")
        positive("friction_smoothing", self.friction_smoothing)
        sizes = {name: len(getattr(self, name)) for name in self._per_joint()}
        if len(set(sizes.values())) != 1 or 0 in sizes.values():
            listing = ", ".join(f"{k} has {v}" for k, v in sizes.items())
            raise ConfigError(f"per-joint settings must all have one value per joint: {listing}")

    def _per_joint(self) -> tuple[str, ...]:
        """The per-joint tuples, which must all be as long."""
        names = ("gear_ratio", "joint_signs", "friction_coulomb", "friction_viscous", "torque_limits")
        return names + (("reference_pose",) if self.reference_pose else ())

    @property
    def joints(self) -> int:
        """Number of motorised joints the per-joint settings describe."""
        return len(self.gear_ratio)

    @property
    def reference(self) -> tuple[float, ...]:
        """The reference pose in use: ``reference_pose``, or the leader's home where it is empty [rad]."""
        return self.reference_pose or self.home

    def completed(self, device: Any) -> Any:
        """With the leader's home, which the reference pose defaults to."""
        return dataclasses.replace(self, home=tuple(device.home))


READERS = ("process", "thread")  # where the serial leader's port reader runs


@dataclass(frozen=True, kw_only=True)
class SerialLeaderConfig(LeaderJoints):
    """The serial leader: the device on its serial link (``[leader.serial]``).

    Attributes:
        port: serial port path or pyserial URL of the device ("serial"; "emulated" makes its own).
        baudrate: serial line rate [baud]; the 1 kHz state stream needs >= 1 Mbaud.
        calibration: the calibration file ``copilot calibrate leader`` writes (JSON); required by
            "serial"; "emulated" records one against its emulator when empty.
        counts_per_rev: (n,) encoder counts per motor revolution [-].
        velocity_window: encoder samples spanned by the joint velocity estimate [-].
        connect_timeout_s: how long ``connect`` waits for the device's answer to HELLO [s].
        reconnect_interval_s: pause between attempts to reopen a port that went away [s].
        use_magnetometer: correct yaw from the magnetometer when the device has one and the
            calibration recorded a reference field.
        imu: the orientation filter's noise model (``[leader.serial.imu]``).
        reader: where the port's reader runs: "process" (default), a process of its own that
            hands each state over through shared memory, so that decoding and the orientation
            filter at 1 kHz never take the control loop's GIL; "thread", a thread of the
            controller's process (one process fewer; tests reach into it).
    """

    port: str = ""
    baudrate: int = 2_000_000
    calibration: str = ""
    counts_per_rev: tuple[int, ...] = (16384, 16384, 16384)
    velocity_window: int = 8
    connect_timeout_s: float = 2.0
    reconnect_interval_s: float = 0.1
    use_magnetometer: bool = True
    imu: ImuNoise = field(default_factory=ImuNoise)
    reader: str = "process"

    def __post_init__(self) -> None:
        if self.reader not in READERS:
            raise ConfigError(f"reader: must be one of {', '.join(READERS)}, got {self.reader!r}")
        if not (isinstance(self.baudrate, int) and self.baudrate >= 1_000_000):
            raise ConfigError(f"baudrate: must be an integer >= 1000000 (the 1 kHz state stream needs it), got {self.baudrate!r}")
        if not all(isinstance(c, int) and not isinstance(c, bool) and c > 0 for c in self.counts_per_rev):
            raise ConfigError(f"counts_per_rev: must be positive integers, got {self.counts_per_rev!r}")
        super().__post_init__()
        if not (isinstance(self.velocity_window, int) and self.velocity_window >= 1):
            raise ConfigError(f"velocity_window: must be an integer >= 1, got {self.velocity_window!r}")
        if not isinstance(self.use_magnetometer, bool):
            raise ConfigError(f"use_magnetometer: must be true or false, got {self.use_magnetometer!r}")
        positive("connect_timeout_s", self.connect_timeout_s)
        positive("reconnect_interval_s", self.reconnect_interval_s)
        if not isinstance(self.imu, ImuNoise):
            raise ConfigError(f"imu: must be a table [leader.serial.imu], got {self.imu!r}")

    def _per_joint(self) -> tuple[str, ...]:
        return ("counts_per_rev", *super()._per_joint())


def serial_settings(leader: Any) -> SerialLeaderConfig:
    """The serial device settings of a ``LeaderConfig``: its ``[leader.serial]``, else the CAN
    leader's handle board (``[leader.can.handle]``), else the defaults with its home (the device
    that ``copilot emulate leader`` and ``calibrate leader`` talk to)."""
    if isinstance(leader.serial, SerialLeaderConfig):
        return leader.serial
    handle = getattr(leader.can, "handle", None)
    if isinstance(handle, SerialLeaderConfig):
        return handle
    section = dataclasses.replace(leader, driver="emulated").serial
    assert isinstance(section, SerialLeaderConfig)  # the "emulated" driver's table, its defaults
    return section
