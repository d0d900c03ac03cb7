"""Leader calibration: encoder zeros at the reference pose, IMU gravity alignment, yaw reference.

``copilot calibrate leader`` holds the device still in its reference (docking) pose, averages a
second of state frames, and writes a JSON file that the config names (``[leader.serial] calibration``).
The file records which device it belongs to and how many joints it has; a driver refuses a file
recorded for another device or joint count, and a missing file is an error, not a silent zero.

Conventions: at the reference pose the handle is level and square with the leader base (its
rotation in the base frame is the identity). The gravity alignment is the smallest rotation that
levels the IMU there, so any mounting yaw of the IMU about the handle's vertical axis is taken as
zero. The yaw reference is the magnetic field in the base frame when the device has a
magnetometer; without one, yaw is referenced to the handle's heading when the driver connects.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from copilot import jsonio
from copilot.errors import CalibrationError, ConfigError
from copilot.geometry import is_rotation
from drivers.leader.config import SerialLeaderConfig
from drivers.leader.imu import GRAVITY, gravity_alignment
from drivers.leader.link import open_link
from drivers.leader.protocol import Info, StateFrame, Status

__all__ = [
    "CALIBRATION_FORMAT",
    "CALIBRATION_VERSION",
    "Calibration",
    "EncoderMap",
    "calibrate_from_frames",
    "check_calibration",
    "load_calibration",
    "save_calibration",
    "record_calibration",
]

FloatArray = NDArray[np.float64]
CALIBRATION_FORMAT = "copilot-leader-calibration"
CALIBRATION_VERSION = 1
_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True, kw_only=True)
class Calibration:
    """One device's calibration.

    Attributes:
        device_id: the serial number the device reported in INFO.
        joints: number of motorised joints.
        zero_counts: (n,) raw encoder counts at the reference pose.
        reference_pose: (n,) URDF joint angles of the reference pose [rad].
        imu_alignment: (3, 3) rotation from the IMU frame to the handle frame (rows).
        gravity: (3,) mean accelerometer reading at the reference pose, IMU frame [m/s^2].
        gyro_bias: (3,) mean gyro reading at rest, IMU frame [rad/s].
        mag_reference: (3,) magnetic field in the leader base frame [uT], or None without a
            magnetometer.
        samples: state frames averaged.
        created: when it was recorded (ISO 8601, UTC).
    """

    device_id: int
    joints: int
    zero_counts: tuple[int, ...]
    reference_pose: tuple[float, ...]
    imu_alignment: tuple[tuple[float, float, float], ...]
    gravity: tuple[float, float, float]
    gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mag_reference: tuple[float, float, float] | None = None
    samples: int = 0
    created: str = ""

    def __post_init__(self) -> None:
        if not (isinstance(self.joints, int) and self.joints >= 1):
            raise CalibrationError(f"joints: must be an integer >= 1, got {self.joints!r}")
        for name in ("zero_counts", "reference_pose"):
            if len(getattr(self, name)) != self.joints:
                raise CalibrationError(f"{name}: must have {self.joints} values (one per joint), got {getattr(self, name)!r}")
        if not all(isinstance(c, int) for c in self.zero_counts):
            raise CalibrationError(f"zero_counts: must be integers, got {self.zero_counts!r}")
        try:
            ok = is_rotation(np.asarray(self.imu_alignment, dtype=np.float64), tol=1e-5)
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise CalibrationError(f"imu_alignment: must be a 3x3 rotation matrix, got {self.imu_alignment!r}")
        vectors = {"gravity": self.gravity, "gyro_bias": self.gyro_bias, "reference_pose": self.reference_pose}
        if self.mag_reference is not None:
            vectors["mag_reference"] = self.mag_reference
        for name, v in vectors.items():
            a = np.asarray(v, dtype=np.float64)
            if (name != "reference_pose" and a.shape != (3,)) or not np.all(np.isfinite(a)):
                raise CalibrationError(f"{name}: must be finite numbers (3 of them for a vector), got {v!r}")


@dataclass(frozen=True, kw_only=True)
class EncoderMap:
    """Raw counts <-> URDF joint angles, and the device's own joint coordinates.

    ``q = sign * 2 pi (counts - zero) / (cpr * gear) + q_ref``. The device runs its PD in its raw
    joint angle ``theta = 2 pi counts / (cpr * gear)`` and applies torques in the direction of
    increasing counts, so targets and torques are converted here before they are sent.

    Attributes:
        scale: (n,) joint radians per count [rad].
        sign: (n,) +1 or -1.
        zero: (n,) counts at the reference pose.
        reference: (n,) URDF joint angles at the reference pose [rad].
    """

    scale: FloatArray
    sign: FloatArray
    zero: FloatArray
    reference: FloatArray

    @staticmethod
    def of(cfg: SerialLeaderConfig, cal: Calibration) -> EncoderMap:
        """The map for a configured device and its calibration."""
        cpr = np.asarray(cfg.counts_per_rev, dtype=np.float64)
        gear = np.asarray(cfg.gear_ratio, dtype=np.float64)
        return EncoderMap(
            scale=_TWO_PI / (cpr * gear),
            sign=np.asarray(cfg.joint_signs, dtype=np.float64),
            zero=np.asarray(cal.zero_counts, dtype=np.float64),
            reference=np.asarray(cal.reference_pose, dtype=np.float64),
        )

    def angles(self, counts: ArrayLike) -> FloatArray:
        """(n,) URDF joint angles [rad] of raw counts."""
        c = np.array(counts, dtype=np.float64)
        c -= self.zero
        c *= self.sign * self.scale
        c += self.reference
        return c

    def device_angles(self, q: ArrayLike) -> FloatArray:
        """(n,) the device's raw joint angles [rad] for URDF joint angles ``q``."""
        return self.scale * self.zero + self.sign * (np.asarray(q, dtype=np.float64) - self.reference)

    def device_torques(self, tau: ArrayLike) -> FloatArray:
        """(n,) URDF joint torques [N m] as the device applies them (positive: increasing counts)."""
        return self.sign * np.asarray(tau, dtype=np.float64)


def _now_iso() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def calibrate_from_frames(
    frames: Sequence[StateFrame],
    info: Info,
    reference_pose: ArrayLike,
    *,
    max_count_spread: int = 4,
    max_gyro: float = 0.05,
) -> Calibration:
    """A calibration from state frames recorded while the device sat still at its reference pose.

    Args:
        frames: the recorded state frames (one second at the state rate is plenty).
        info: the device's INFO (device id, joint count, magnetometer).
        reference_pose: (n,) URDF joint angles of the reference pose [rad].
        max_count_spread: largest spread of any encoder over the recording [counts].
        max_gyro: largest mean angular rate [rad/s].

    Raises:
        CalibrationError: too few frames, the device moved, or the IMU is not valid.
    """
    ref = tuple(float(v) for v in np.asarray(reference_pose, dtype=np.float64))
    if len(frames) < 10:
        raise CalibrationError(f"only {len(frames)} state frames recorded; need at least 10")
    if len(ref) != info.joints:
        raise CalibrationError(f"reference_pose has {len(ref)} values, the device has {info.joints} joints")
    counts = np.array([f.counts for f in frames], dtype=np.int64)
    spread = counts.max(axis=0) - counts.min(axis=0)
    if np.any(spread > max_count_spread):
        j = int(np.argmax(spread))
        raise CalibrationError(
            f"the device moved during calibration (joint {j} spread over {int(spread[j])} counts, at most "
            f"{max_count_spread} allowed): hold it still in its reference pose and try again"
        )
    if not all(f.status & Status.IMU_OK for f in frames):
        raise CalibrationError("the device reported its IMU as not valid during calibration")
    gyro = np.mean([f.gyro for f in frames], axis=0)
    if float(np.linalg.norm(gyro)) > max_gyro:
        raise CalibrationError(f"the handle rotated during calibration ({np.linalg.norm(gyro):.3f} rad/s): hold it still")
    accel = np.mean([f.accel for f in frames], axis=0)
    if abs(float(np.linalg.norm(accel)) - GRAVITY) > 1.0:
        raise CalibrationError(f"the accelerometer does not read gravity at rest (|a| = {np.linalg.norm(accel):.2f} m/s^2)")
    align = gravity_alignment(accel)
    mag_ok = all(f.status & Status.MAG_OK for f in frames)
    mag_ref = (
        cast("tuple[float, float, float]", tuple(float(v) for v in align @ np.mean([f.mag for f in frames], axis=0)))
        if mag_ok
        else None
    )
    zero = tuple(int(v) for v in cast("NDArray[np.int64]", np.round(np.median(counts, axis=0)).astype(np.int64)))  # (n,)
    return Calibration(
        device_id=info.device_id,
        joints=info.joints,
        zero_counts=zero,
        reference_pose=ref,
        imu_alignment=tuple(cast("tuple[float, float, float]", tuple(float(v) for v in row)) for row in align),
        gravity=cast("tuple[float, float, float]", tuple(float(v) for v in accel)),
        gyro_bias=cast("tuple[float, float, float]", tuple(float(v) for v in gyro)),
        mag_reference=mag_ref,
        samples=len(frames),
        created=_now_iso(),
    )


def save_calibration(cal: Calibration, path: str | os.PathLike[str]) -> Path:
    """Write ``cal`` as JSON, atomically (a crash leaves the old file or the new one, never half)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    doc = {"format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION, **asdict(cal)}
    fd, tmp = tempfile.mkstemp(prefix=p.name + ".", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(jsonio.dumps(doc, indent=2))
            fh.write("\n")
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return p


def _not_json(name: str) -> Any:
    raise ValueError(f"{name} is not JSON (strict JSON has no NaN or Infinity)")


def _tuples(v: Any) -> Any:
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v


def load_calibration(path: str | os.PathLike[str], *, joints: int | None = None, device_id: int | None = None) -> Calibration:
    """Read a calibration file and check it against the device when ``joints`` / ``device_id`` are given.

    Raises:
        CalibrationError: no path, no file, not a calibration, or one for another device or joint count.
    """
    if not str(path):
        raise CalibrationError(
            'no leader calibration configured: set [leader.serial] calibration = "PATH" and record it with `copilot calibrate leader`'
        )
    p = Path(path)
    try:
        # Strict JSON, as copilot writes it: NaN or Infinity (which Python's json would take) is
        # not a calibration any other tool could read, nor one to trust.
        doc = json.loads(p.read_text(), parse_constant=_not_json)
    except FileNotFoundError as err:
        raise CalibrationError(f"{p}: no such calibration file; record one with `copilot calibrate leader`") from err
    except (OSError, ValueError) as err:  # json.JSONDecodeError is a ValueError
        raise CalibrationError(f"{p}: not a readable calibration file: {err}") from err
    if not isinstance(doc, dict) or doc.get("format") != CALIBRATION_FORMAT:
        raise CalibrationError(f"{p}: not a leader calibration (format {CALIBRATION_FORMAT!r} expected)")
    if doc.get("version") != CALIBRATION_VERSION:
        raise CalibrationError(f"{p}: calibration version {doc.get('version')!r}; this copilot reads {CALIBRATION_VERSION}")
    body = {k: _tuples(v) for k, v in doc.items() if k not in ("format", "version")}
    try:
        cal = Calibration(**body)
    except TypeError as err:
        raise CalibrationError(f"{p}: {err}") from err
    except CalibrationError as err:
        raise CalibrationError(f"{p}: {err}") from err
    check_calibration(cal, joints=joints, device_id=device_id, source=str(p))
    return cal


def check_calibration(
    cal: Calibration, *, joints: int | None = None, device_id: int | None = None, source: str = "calibration"
) -> None:
    """Refuse a calibration recorded for another joint count or another device.

    Raises:
        CalibrationError: the message names both devices (or joint counts) and the way out.
    """
    if joints is not None and cal.joints != joints:
        raise CalibrationError(
            f"{source}: recorded for a leader with {cal.joints} joints, this one has {joints}; "
            "recalibrate with `copilot calibrate leader`"
        )
    if device_id is not None and cal.device_id != device_id:
        raise CalibrationError(
            f"{source}: recorded for device {cal.device_id:#010x}, the connected device is {device_id:#010x}; "
            "recalibrate with `copilot calibrate leader` or name that device's file"
        )


def record_calibration(
    cfg: SerialLeaderConfig,
    *,
    port: str | None = None,
    duration_s: float = 1.0,
    opener: Any = None,
    wait_button: bool = False,
    button_timeout_s: float = 120.0,
    settle_s: float = 0.5,
    prompt: Any = None,
) -> Calibration:
    """Record a calibration from the device on ``port`` (default ``cfg.port``); blocks for ``duration_s``.

    The device must sit still in its reference pose (``cfg.reference``: ``reference_pose``, or the leader's home).
    With ``wait_button``, recording starts once the handle's button (bit 0) has been pressed and
    released, after ``settle_s`` more for the hand to leave the device at rest; ``prompt(text)``
    (if given) is told when the device waits and when it records.

    Raises:
        CalibrationError: the device moved, did not stream enough frames, or the button was not
            pressed within ``button_timeout_s``.
        ConnectionLost, DeviceTimeout, ProtocolError: the device could not be reached.
    """
    ref = cfg.reference  # reference_pose, or the leader's home
    if not ref:
        raise ConfigError("reference_pose: empty: use the section of a LeaderConfig (cfg.leader.serial), which has its home")
    link = open_link(port or cfg.port, cfg.baudrate, timeout_s=cfg.connect_timeout_s, opener=opener)
    frames: list[StateFrame] = [f for f in link.frames if isinstance(f, StateFrame)]
    try:
        if wait_button:
            if prompt is not None:
                prompt("put the device in its reference pose, then press and release the handle's button")
            _wait_for_button(link, frames, button_timeout_s)
            _drain_for(link, settle_s)  # the press itself moved the device a little
            frames = []
            if prompt is not None:
                prompt(f"recording {duration_s:.1f} s: keep the device still")
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            frames.extend(f for f in link.read_frames() if isinstance(f, StateFrame))
    finally:
        link.close()
    return calibrate_from_frames(frames, link.info, ref)


def _wait_for_button(link: Any, pending: list[StateFrame], timeout_s: float) -> None:
    """Read until the takeover button (bit 0) goes down and up again."""
    pressed = False
    deadline = time.monotonic() + timeout_s
    batch: list[StateFrame] = list(pending)
    while True:
        for f in batch:
            down = bool(f.buttons & 1)
            if down:
                pressed = True
            elif pressed:
                return
        if time.monotonic() > deadline:
            raise CalibrationError(f"the handle's button was not pressed and released within {timeout_s:.0f} s")
        batch = [f for f in link.read_frames() if isinstance(f, StateFrame)]


def _drain_for(link: Any, seconds: float) -> None:
    """Read and drop frames for ``seconds``."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        link.read_frames()
