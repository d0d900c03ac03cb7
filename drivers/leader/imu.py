"""Handle orientation from the IMU: a quaternion + gyro-bias extended Kalman filter on filterpy.

State ``x = (qw, qx, qy, qz, bx, by, bz)``: the rotation from the IMU frame to the leader base frame
(z up, the leader base is level) and the gyro bias [rad/s]. Three corrections:

- **gravity**: the mean accelerometer reading of a window, as a unit vector, against ``R(q)^T z``;
  skipped when its norm is far from g (the hand is accelerating), inflated as it departs from g;
- **magnetometer yaw** (optional): the heading of the tilt-compensated field against the reference
  heading the calibration recorded; only yaw is corrected, so a disturbed field cannot tilt the handle;
- **rest** (zero angular rate): after the handle has been still for ``rest_s`` the mean gyro reading
  *is* the bias. This is what keeps yaw from drifting without a magnetometer while the handle only
  turns about the vertical: gravity then tells nothing about the bias about that axis.

Two rates: the quaternion is integrated on every gyro sample (so the output never lags a window),
while the covariance prediction and the corrections run at ``update_hz``; the covariance is
propagated over the window with the window's composed rotation. On one idle core this costs about
17 us per 1 kHz sample, corrections included; running filterpy's predict and update on every sample
would cost about ten times that. The quaternion is additive in the state (a 7-state EKF, normalised
after each correction); the yaw correction acts along the rotation about the base's vertical axis.
"""

from __future__ import annotations

import math
from typing import cast

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from numpy.typing import ArrayLike, NDArray

from drivers.leader.config import ImuNoise

__all__ = [
    "GRAVITY",
    "ImuNoise",
    "OrientationEKF",
    "gravity_alignment",
    "heading",
    "matrix_of_quat",
    "quat_of_matrix",
    "yaw_of",
    "rot_z",
]

FloatArray = NDArray[np.float64]
GRAVITY = 9.80665  # standard gravity [m/s^2]
_Z = np.array([0.0, 0.0, 1.0])


# ---------------------------------------------------------------------------- rotation helpers
def matrix_of_quat(q: ArrayLike) -> FloatArray:
    """Rotation matrix of a quaternion (w, x, y, z), normalised first."""
    w, x, y, z = (float(v) for v in cast("tuple[float, float, float, float]", q))
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_of_matrix(r: ArrayLike) -> FloatArray:
    """Unit quaternion (w, x, y, z) of a rotation matrix, w >= 0 (Shepperd's method)."""
    m = np.asarray(r, dtype=np.float64)
    t = np.trace(m)
    if t > 0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1e-300, 1.0 + m[i, i] - m[j, j] - m[k, k]))
        q = np.empty(4)
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def rot_z(psi: float) -> FloatArray:
    """Rotation by ``psi`` [rad] about z."""
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_of(r: ArrayLike) -> float:
    """Z-Y-X yaw of a rotation matrix [rad]."""
    m = np.asarray(r)
    return math.atan2(float(m[1, 0]), float(m[0, 0]))


def heading(v: ArrayLike) -> float:
    """Heading of a vector's horizontal part, from x towards y [rad]."""
    a = np.asarray(v, dtype=np.float64)
    return math.atan2(float(a[1]), float(a[0]))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def gravity_alignment(accel: ArrayLike) -> FloatArray:
    """The smallest rotation that takes the measured gravity direction ``accel`` onto +z.

    With the sensor at rest, ``R @ accel / |accel| = z``: ``R`` levels the sensor frame.
    """
    f = np.asarray(accel, dtype=np.float64)
    n = float(np.linalg.norm(f))
    if not (math.isfinite(n) and n > 1e-6):
        raise ValueError(f"accelerometer reading has no direction: {f}")
    u = f / n
    axis = np.cross(u, _Z)
    s, c = float(np.linalg.norm(axis)), float(u @ _Z)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / s
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    ang = math.atan2(s, c)
    return np.eye(3) + math.sin(ang) * kx + (1.0 - math.cos(ang)) * (kx @ kx)


# ---------------------------------------------------------------------------- the filter
class _QuaternionEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the mean propagated outside: the quaternion is integrated per sample."""

    def predict_x(self, u: object = 0) -> None:
        pass  # x already holds the integrated state; predict() then propagates only P


def _xi(w: float, x: float, y: float, z: float) -> FloatArray:
    """q (x) [0, v] = Xi(q) v."""
    return np.array([[-x, -y, -z], [w, -z, y], [z, w, -x], [-y, x, w]])


def _right(w: float, x: float, y: float, z: float) -> FloatArray:
    """q (x) p = right(p) q."""
    return np.array([[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]])


def _h_gravity(x: FloatArray) -> FloatArray:
    w, a, b, c = x[0], x[1], x[2], x[3]
    return np.array([2 * (a * c - w * b), 2 * (b * c + w * a), w * w - a * a - b * b + c * c])


def _H_gravity(x: FloatArray) -> FloatArray:
    w, a, b, c = x[0], x[1], x[2], x[3]
    h = np.zeros((3, 7))
    h[0, :4] = (-2 * b, 2 * c, -2 * w, 2 * a)
    h[1, :4] = (2 * a, 2 * w, 2 * c, 2 * b)
    h[2, :4] = (2 * w, -2 * a, -2 * b, 2 * c)
    return h


def _H_world_yaw(x: FloatArray) -> FloatArray:
    """d(rotation about the base's z)/dx: q' = exp(eps z / 2) (x) q moves q along u = (-qz, -qy, qx, qw),
    a unit vector orthogonal to q and to the two tilt directions, so eps = 2 u . dq."""
    w, a, b, c = x[0], x[1], x[2], x[3]
    h = np.zeros((1, 7))
    h[0, :4] = (-2 * c, -2 * b, 2 * a, 2 * w)
    return h


def _zero1(x: FloatArray) -> FloatArray:
    return np.zeros(1)  # the yaw error is measured directly: its prediction is zero


def _h_bias(x: FloatArray) -> FloatArray:
    return x[4:7].copy()


_H_BIAS = np.hstack([np.zeros((3, 4)), np.eye(3)])


def _H_bias(x: FloatArray) -> FloatArray:
    return _H_BIAS


class OrientationEKF:
    """Estimates the handle's orientation in the leader base frame from gyro, accel (and mag).

    Args:
        noise: noise model and tuning.
        alignment: (3, 3) rotation from the IMU frame to the handle frame (``R_handle_imu``, from the
            calibration's gravity alignment); identity when the IMU is mounted square.
        mag_reference: (3,) magnetic field in the leader base frame at calibration [uT]; None (or
            no magnetometer readings) disables the yaw correction.
        gyro_bias: (3,) initial bias estimate (the calibration's mean rate at rest) [rad/s].
        gravity: local gravity [m/s^2].
        init_samples: samples averaged before the first estimate (tilt from their mean reading);
            the rotation during them is lost, so one sample (noisy tilt, corrected within a
            second) beats several while the handle may be turning.

    Call :meth:`step` once per IMU sample; :meth:`handle_rotation` is then the estimate.
    """

    def __init__(
        self,
        noise: ImuNoise | None = None,
        *,
        alignment: ArrayLike | None = None,
        mag_reference: ArrayLike | None = None,
        gyro_bias: ArrayLike = (0.0, 0.0, 0.0),
        gravity: float = GRAVITY,
        init_samples: int = 1,
    ) -> None:
        self.noise = noise or ImuNoise()
        self.alignment = np.eye(3) if alignment is None else np.asarray(alignment, dtype=np.float64)
        self._alignment_t = np.ascontiguousarray(self.alignment.T)
        self.mag_reference = None if mag_reference is None else np.asarray(mag_reference, dtype=np.float64)
        self.gravity = float(gravity)
        self._bias0 = np.asarray(gyro_bias, dtype=np.float64).copy()
        self._init_n = max(1, int(init_samples))
        self._kf = _QuaternionEKF(dim_x=7, dim_z=3)
        self._f = np.eye(7)  # state transition over a window (its bias block stays identity)
        self._qm = np.zeros((7, 7))  # process noise over a window
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self, yaw_hint: float | None = None) -> None:
        """Start over: the next ``init_samples`` readings set tilt (and yaw, from the magnetometer).

        Args:
            yaw_hint: handle yaw to start from when there is no magnetometer [rad]; default 0, the
                reference heading (a reconnect passes the last estimate).
        """
        self._q = (1.0, 0.0, 0.0, 0.0)
        self._b = tuple(float(v) for v in self._bias0)
        self._yaw_hint = 0.0 if yaw_hint is None else float(yaw_hint)
        self.initialized = False
        self._init_acc = np.zeros(3)
        self._init_mag = np.zeros(3)
        self._init_count = 0
        self._init_mag_ok = True
        self._still_s = 0.0
        self._corrections = 0
        self.corrections = {"gravity": 0, "gravity_skipped": 0, "mag": 0, "rest": 0}
        self._clear_window()

    def _clear_window(self) -> None:
        self._win_t = 0.0
        self._win_n = 0
        self._win_gyro = [0.0, 0.0, 0.0]
        self._win_acc = [0.0, 0.0, 0.0]
        self._win_mag = [0.0, 0.0, 0.0]
        self._win_mag_n = 0
        self._win_dq = (1.0, 0.0, 0.0, 0.0)

    @property
    def quaternion(self) -> FloatArray:
        """(4,) rotation IMU -> base as (w, x, y, z)."""
        return np.array(self._q)

    @property
    def bias(self) -> FloatArray:
        """(3,) gyro bias estimate [rad/s]."""
        return np.array(self._b)

    @property
    def covariance(self) -> FloatArray:
        """(7, 7) state covariance."""
        return self._kf.P.copy()

    def imu_rotation(self) -> FloatArray:
        """(3, 3) rotation from the IMU frame to the leader base frame."""
        return matrix_of_quat(self._q)

    def handle_rotation(self) -> FloatArray:
        """(3, 3) orientation of the handle in the leader base frame (body axes as columns)."""
        return matrix_of_quat(self._q) @ self._alignment_t

    # ------------------------------------------------------------------ input
    def step(self, gyro: ArrayLike, accel: ArrayLike, dt: float, mag: ArrayLike | None = None) -> None:
        """One IMU sample.

        Args:
            gyro: (3,) angular rate in the IMU frame [rad/s].
            accel: (3,) specific force in the IMU frame [m/s^2].
            dt: time since the previous sample [s]; non-positive or absurd values are ignored.
            mag: (3,) magnetic field in the IMU frame [uT], or None.
        """
        gx, gy, gz = cast("tuple[float, float, float]", gyro)
        ax, ay, az = cast("tuple[float, float, float]", accel)
        if not self.initialized:
            self._collect_init((ax, ay, az), mag)
            return
        if not (0.0 < dt < 0.25):
            return  # a gap in the data: integrating across it would be a guess
        self._integrate(gx - self._b[0], gy - self._b[1], gz - self._b[2], dt)
        self._accumulate(gx, gy, gz, ax, ay, az, mag, dt)
        if self._win_t >= 1.0 / self.noise.update_hz:
            self._correct()
            self._clear_window()

    def _collect_init(self, accel: tuple[float, float, float], mag: ArrayLike | None) -> None:
        self._init_acc += np.asarray(accel, dtype=np.float64)
        if mag is None:
            self._init_mag_ok = False
        else:
            self._init_mag += np.asarray(mag, dtype=np.float64)
        self._init_count += 1
        if self._init_count >= self._init_n:
            n = self._init_count
            mag_mean = self._init_mag / n if self._init_mag_ok else None
            self._initialize(self._init_acc / n, mag_mean)

    def _initialize(self, accel: FloatArray, mag: FloatArray | None) -> None:
        """Tilt from gravity; yaw from the magnetometer, else from the hint (handle yaw)."""
        level = gravity_alignment(accel)  # IMU -> a levelled frame of unknown yaw
        if mag is not None and self.mag_reference is not None:
            psi = heading(self.mag_reference) - heading(level @ mag)
        else:
            psi = self._yaw_hint - yaw_of(level @ self.alignment.T)
        self._q = cast("tuple[float, float, float, float]", tuple(float(v) for v in quat_of_matrix(rot_z(psi) @ level)))
        kf = self._kf
        kf.x = np.array([*self._q, *self._b])
        # Tilt is well known from the averaged gravity; yaw less so; the bias as the prior says.
        p = np.zeros((7, 7))
        p[:4, :4] = np.eye(4) * (0.02**2)
        p[4:, 4:] = np.eye(3) * self.noise.gyro_bias_init**2
        kf.P = self._project(p)
        self.initialized = True

    def _integrate(self, wx: float, wy: float, wz: float, dt: float) -> None:
        """q <- q (x) exp(w dt / 2), exactly for a constant rate over the sample."""
        ang = math.sqrt(wx * wx + wy * wy + wz * wz) * dt
        if ang < 1e-12:
            return
        half = 0.5 * ang
        s = math.sin(half) / (ang / dt)
        pw, px, py, pz = math.cos(half), wx * s, wy * s, wz * s
        self._q = _qmul(self._q, (pw, px, py, pz))
        self._win_dq = _qmul(self._win_dq, (pw, px, py, pz))

    def _accumulate(
        self, gx: float, gy: float, gz: float, ax: float, ay: float, az: float, mag: ArrayLike | None, dt: float
    ) -> None:
        self._win_t += dt
        self._win_n += 1
        g, a = self._win_gyro, self._win_acc
        g[0] += gx
        g[1] += gy
        g[2] += gz
        a[0] += ax
        a[1] += ay
        a[2] += az
        if mag is not None:
            m = self._win_mag
            mx, my, mz = cast("tuple[float, float, float]", mag)
            m[0] += mx
            m[1] += my
            m[2] += mz
            self._win_mag_n += 1

    # ------------------------------------------------------------------ corrections
    def _correct(self) -> None:
        """Propagate P over the window, then the corrections that apply, one after the other.

        Sequential updates of at most three rows each: the stacked 7-row form would need a larger
        inverse, which the bundled multi-threaded LAPACK makes fifty times slower for tiny matrices.
        """
        kf, n, t = self._kf, self._win_n, self._win_t
        kf.x = np.array([*self._q, *self._b])
        self._predict_covariance(t)
        gyro = np.array(self._win_gyro) / n
        acc = np.array(self._win_acc) / n
        self._gravity_update(acc)
        if self._win_mag_n and self.mag_reference is not None:
            self._mag_update(np.array(self._win_mag) / self._win_mag_n, self._win_mag_n)
        self._rest_update(gyro, acc, t)
        x = kf.x
        x[:4] /= float(np.linalg.norm(x[:4]))
        self._corrections += 1
        if self._corrections % 50 == 0:
            kf.P = self._project(kf.P)  # numerical hygiene; P gains no norm component otherwise
        self._q = (float(x[0]), float(x[1]), float(x[2]), float(x[3]))
        self._b = (float(x[4]), float(x[5]), float(x[6]))

    def _predict_covariance(self, t: float) -> None:
        """P <- F P F^T + Q over the window: F composes its rotation, Q integrates the noise."""
        kf, q, nz = self._kf, self._q, self.noise
        f, qm = self._f, self._qm  # preallocated; the constant blocks stay as set in __init__
        f[:4, :4] = _right(*self._win_dq)
        xi = _xi(*q)
        f[:4, 4:] = xi
        f[:4, 4:] *= -0.5 * t
        np.matmul(xi, xi.T, out=qm[:4, :4])
        qm[:4, :4] *= 0.25 * nz.gyro_noise**2 * t
        np.fill_diagonal(qm[4:, 4:], nz.gyro_bias_walk**2 * t)
        kf.F, kf.Q = f, qm
        kf.predict()

    def _gravity_update(self, acc: FloatArray) -> None:
        norm = float(np.linalg.norm(acc))
        excess = abs(norm - self.gravity)
        if not math.isfinite(norm) or excess > self.noise.accel_gate or norm < 1e-6:
            self.corrections["gravity_skipped"] += 1
            return
        # A reading far from g is mostly hand acceleration: trust it less the further it is.
        sigma = (self.noise.accel_noise + 2.0 * excess) / self.gravity
        self._kf.update(acc / norm, _H_gravity, _h_gravity, R=np.eye(3) * sigma**2)
        self.corrections["gravity"] += 1

    def _mag_update(self, mag: FloatArray, n: int) -> None:
        """Correct yaw only: the heading error of the tilt-compensated field, as a rotation about the
        base's vertical axis, so that a disturbed field can turn the handle but never tilt it."""
        x = self._kf.x
        r = matrix_of_quat(x[:4])
        if abs(r[2, 0]) > 0.95 or abs(r[2, 1]) > 0.95:
            return  # the handle's x or y axis near vertical: its heading is ill-defined
        m_base = r @ mag
        ref = self.mag_reference
        assert ref is not None
        horiz = math.hypot(float(ref[0]), float(ref[1]))
        if horiz < 1e-6 or math.hypot(float(m_base[0]), float(m_base[1])) < 1e-6:
            return
        # If R_true = Rz(d) R_est, the field seen through R_est lags the reference heading by d.
        delta = _wrap(heading(ref) - heading(m_base))
        sigma = self.noise.mag_noise / horiz / math.sqrt(n)
        self._kf.update(np.array([delta]), _H_world_yaw, _zero1, R=np.array([[sigma**2]]))
        self.corrections["mag"] += 1

    def _rest_update(self, gyro: FloatArray, acc: FloatArray, t: float) -> None:
        nz = self.noise
        # A bias not yet learnt looks like motion: widen the threshold by what the bias may still be.
        threshold = nz.rest_gyro + 3.0 * math.sqrt(float(np.max(np.diag(self._kf.P)[4:7])))
        still = (
            float(np.linalg.norm(gyro - self._kf.x[4:7])) < threshold
            and abs(float(np.linalg.norm(acc)) - self.gravity) < 0.1 * nz.accel_gate
        )
        self._still_s = self._still_s + t if still else 0.0
        if self._still_s < nz.rest_s or not still:
            return
        # The window's mean rate at rest is the bias, to within the sensor noise over the window.
        self._kf.update(gyro, _H_bias, _h_bias, R=np.eye(3) * (nz.gyro_noise**2 / t))
        self.corrections["rest"] += 1

    def _project(self, p: FloatArray) -> FloatArray:
        """Remove the quaternion-norm direction from P: the norm is not a degree of freedom, and
        leaving variance there lets the corrections change the norm instead of the rotation."""
        q = self._kf.x[:4] / np.linalg.norm(self._kf.x[:4])
        j = np.eye(7)
        j[:4, :4] -= np.outer(q, q)
        out = j @ p @ j.T
        return 0.5 * (out + out.T)


def _qmul(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )
