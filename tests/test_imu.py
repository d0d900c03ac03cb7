"""The orientation EKF against the emulator's IMU model and exact ground truth.

Truth is integrated exactly from a body rate profile; the emulator's :class:`ImuSimulator` turns it
into gyro (bias + white noise), accelerometer and magnetometer readings. The issue's figures:
<= 1 deg RMS at rest, <= 3 deg RMS under 180 deg/s rotations, yaw drift <= 1 deg/min with a gyro
bias present.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from copilot.errors import ConfigError
from copilot.geometry import rotation_angle
from drivers.leader.imu import (
    GRAVITY,
    ImuNoise,
    OrientationEKF,
    gravity_alignment,
    matrix_of_quat,
    quat_of_matrix,
    rot_z,
    yaw_of,
)
from sim.emulators.leader import ImuSimConfig, ImuSimulator, tilt

BIAS = (0.006, -0.005, 0.008)  # about 0.3-0.5 deg/s per axis: a plain MEMS gyro


def run(
    rates: np.ndarray,
    dt: float,
    r0: np.ndarray,
    *,
    imu: ImuSimConfig | None = None,
    mag_reference: bool = False,
    noise: ImuNoise | None = None,
    seed: int = 0,
    every: int = 1,
) -> tuple[np.ndarray, np.ndarray, OrientationEKF]:
    """Feed body rates (N, 3) [rad/s] through truth, sensor and filter; returns per-sample errors
    [deg], yaw errors [deg] (NaN where not evaluated: every ``every``-th sample is) and the filter.
    The filter is told nothing of the bias.

    Without a magnetometer yaw is referenced to the handle's heading at the start (the driver's
    convention), so truth is compared in that frame: rotated by minus the initial heading.
    """
    cfg = imu or ImuSimConfig(gyro_bias=BIAS)
    sim = ImuSimulator(cfg, np.random.default_rng(seed))
    mount = np.asarray(cfg.mount)
    ref = np.asarray(cfg.mag_field) if mag_reference else None
    ekf = OrientationEKF(noise, alignment=mount, mag_reference=ref)
    frame = np.eye(3) if mag_reference else rot_z(-yaw_of(r0))
    r = np.array(r0)
    err, yaw_err = np.full(len(rates), np.nan), np.full(len(rates), np.nan)
    zero = np.zeros(3)
    sim.sample(r, zero, dt)
    for k, w in enumerate(rates):
        if w.any():
            r = r @ np.asarray(pin.exp3(w * dt))
        gyro, acc, mag = sim.sample(r, zero, dt)
        ekf.step(gyro, acc, dt, mag)
        if ekf.initialized and k % every == 0:
            est, true = ekf.handle_rotation(), frame @ r
            err[k] = math.degrees(rotation_angle(est, true))
            yaw_err[k] = math.degrees((yaw_of(est) - yaw_of(true) + math.pi) % (2 * math.pi) - math.pi)
    return err, yaw_err, ekf


def drift_deg_per_min(yaw_err: np.ndarray, dt: float, start_s: float) -> float:
    """Slope of a straight line through the yaw error from ``start_s`` on [deg/min]."""
    t = np.arange(len(yaw_err)) * dt
    keep = (t >= start_s) & np.isfinite(yaw_err)
    return float(np.polyfit(t[keep], yaw_err[keep], 1)[0] * 60.0)


def rms(a: np.ndarray) -> float:
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a * a)))


def spin_profile(duration_s: float, dt: float, speed: float = math.pi, seed: int = 3) -> np.ndarray:
    """Body rates at ``speed`` [rad/s] (180 deg/s) about an axis that changes every 0.5 s, with
    50 ms smooth ramps between segments (a wrist turning the handle back and forth)."""
    rng = np.random.default_rng(seed)
    n_seg = int(math.ceil(duration_s / 0.5))
    axes = rng.normal(size=(n_seg, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    t = np.arange(int(round(duration_s / dt))) * dt
    seg = np.minimum((t / 0.5).astype(int), n_seg - 1)
    phase = (t % 0.5) / 0.05
    ramp = np.where(phase < 1.0, np.sin(0.5 * math.pi * np.clip(phase, 0, 1)) ** 2, 1.0)
    end = np.clip((0.5 - (t % 0.5)) / 0.05, 0, 1)
    ramp = ramp * np.sin(0.5 * math.pi * end) ** 2
    return speed * ramp[:, None] * axes[seg]


def test_rotation_helpers_round_trip(rng: np.random.Generator) -> None:
    for _ in range(20):
        r = np.asarray(pin.exp3(rng.normal(size=3)))
        q = quat_of_matrix(r)
        assert q[0] >= 0 and np.isclose(np.linalg.norm(q), 1.0)
        assert np.allclose(matrix_of_quat(q), r, atol=1e-12)
        f = r.T @ np.array([0.0, 0.0, 9.81])
        assert np.allclose(gravity_alignment(f) @ (f / np.linalg.norm(f)), [0, 0, 1], atol=1e-12)
    assert yaw_of(rot_z(0.7)) == pytest.approx(0.7)


def test_noise_parameters_are_validated() -> None:
    with pytest.raises(ConfigError, match="gyro_noise"):
        ImuNoise(gyro_noise=-1.0)
    with pytest.raises(ConfigError, match="rest_s"):
        ImuNoise(rest_s=float("nan"))


def test_at_rest_error_below_one_degree_rms() -> None:
    dt = 0.001
    r0 = tilt((0.3, 1.0, 0.0), math.radians(25.0)) @ rot_z(0.4).T
    err, _, ekf = run(np.zeros((5_000, 3)), dt, np.eye(3) @ tilt((1, 0, 0), math.radians(15)), seed=1, every=5)
    assert rms(err) <= 1.0, rms(err)
    # The rest correction finds the bias it was never told about.
    assert np.allclose(ekf.bias, BIAS, atol=5e-4), ekf.bias
    err2, _, _ = run(np.zeros((2_000, 3)), dt, r0, seed=2, every=5)
    assert rms(err2) <= 1.0


def test_error_under_180_deg_per_s_rotations_below_three_degrees_rms() -> None:
    dt = 0.001
    rates = spin_profile(10.0, dt)
    assert np.max(np.linalg.norm(rates, axis=1)) == pytest.approx(math.pi, rel=1e-3)
    err, _, ekf = run(rates, dt, np.eye(3), seed=4, every=5)
    assert rms(err) <= 3.0, rms(err)
    assert ekf.corrections["gravity"] > 0


def test_filter_beats_plain_gyro_integration_under_rotation() -> None:
    """The corrections must matter: with a 1 deg/s-class bias, plain integration drifts away."""
    dt = 0.002
    rates = spin_profile(10.0, dt)
    imu = ImuSimConfig(gyro_bias=tuple(3 * b for b in BIAS))
    gated = ImuNoise(accel_gate=1e-9, rest_gyro=1e-9)  # every correction skipped
    err_open, _, _ = run(rates, dt, np.eye(3), imu=imu, noise=gated, seed=4, every=5)
    err, _, _ = run(rates, dt, np.eye(3), imu=imu, seed=4, every=5)
    assert rms(err) < 0.5 * rms(err_open)


def test_yaw_drift_at_rest_with_gyro_bias_below_one_degree_per_minute() -> None:
    dt = 0.002
    n = int(31.0 / dt)
    _, yaw_err, _ = run(np.zeros((n, 3)), dt, tilt((1, 1, 0), math.radians(10)), seed=5, every=25)
    drift = drift_deg_per_min(yaw_err, dt, 1.0)  # 30 s after the first second, as deg/min
    assert abs(drift) <= 1.0, drift
    # Without the rest correction the same bias turns the yaw by about 0.45 deg/s.
    _, yaw_open, _ = run(
        np.zeros((n // 3, 3)), dt, np.eye(3), noise=ImuNoise(rest_gyro=1e-9, gyro_bias_init=1e-9), seed=5, every=25
    )
    assert abs(drift_deg_per_min(yaw_open, dt, 1.0)) > 10.0


def test_yaw_drift_with_pauses_and_bias_below_one_degree_per_minute() -> None:
    """Turns of 90 deg at 180 deg/s about the vertical, each followed by a 1.5 s pause."""
    dt = 0.002
    cycle = np.zeros((int(2.0 / dt), 3))
    cycle[: int(0.5 / dt), 2] = math.pi
    rates = np.vstack([cycle * (1 if k % 2 == 0 else -1) for k in range(16)])
    _, yaw_err, _ = run(rates, dt, np.eye(3), seed=6, every=5)
    # Over the 30 s after the first cycle (whose pause learns the bias), as deg/min.
    drift = drift_deg_per_min(yaw_err, dt, 2.0)
    assert abs(drift) <= 1.0, drift


def test_magnetometer_holds_yaw_under_continuous_motion() -> None:
    """Yaw swings of +-90 deg/s with a wrist roll, never still: only the field can pin the yaw."""
    dt = 0.002
    t = np.arange(int(32.0 / dt)) * dt
    rates = np.zeros((t.size, 3))
    rates[:, 2] = (math.pi / 2) * np.sin(2 * math.pi * t / 3.0)
    rates[:, 0] = 0.5 * np.sin(2 * math.pi * t / 1.7)
    imu = ImuSimConfig(gyro_bias=BIAS, magnetometer=True)
    err, yaw_err, ekf = run(rates, dt, np.eye(3), imu=imu, mag_reference=True, seed=7, every=5)
    assert abs(drift_deg_per_min(yaw_err, dt, 2.0)) <= 1.0
    assert rms(err) <= 3.0
    assert ekf.corrections["mag"] > 0
    # Pure yaw swings without the field: the vertical bias is unobservable and turns the yaw.
    yaw_only = rates[: int(10.0 / dt)] * np.array([0.0, 0.0, 1.0])
    _, yaw_open, _ = run(yaw_only, dt, np.eye(3), imu=ImuSimConfig(gyro_bias=BIAS), seed=7, every=5)
    assert abs(drift_deg_per_min(yaw_open, dt, 2.0)) > 10.0


def test_magnetometer_sets_initial_yaw() -> None:
    dt = 0.002
    imu = ImuSimConfig(gyro_bias=BIAS, magnetometer=True)
    r0 = rot_z(math.radians(70.0))  # the filter would start at yaw 0 without the field
    err, _, _ = run(np.zeros((500, 3)), dt, r0, imu=imu, mag_reference=True, seed=8)
    assert np.nanmax(err[-100:]) < 2.0
    # Without the field the filter can only assume the reference heading (yaw 0).
    sim = ImuSimulator(ImuSimConfig(gyro_bias=BIAS), np.random.default_rng(8))
    ekf = OrientationEKF(alignment=np.asarray(ImuSimConfig().mount))
    for _ in range(50):
        gyro, acc, _ = sim.sample(r0, np.zeros(3), dt)
        ekf.step(gyro, acc, dt)
    assert abs(math.degrees(yaw_of(ekf.handle_rotation()))) < 1.0


def test_gravity_update_skipped_under_hand_acceleration() -> None:
    """A hard sideways push must not tilt the estimate as much as trusting the accelerometer would."""

    def pushed(noise: ImuNoise) -> tuple[float, int]:
        ekf = OrientationEKF(noise)
        for _ in range(200):
            ekf.step((0.0, 0.0, 0.0), (0.0, 0.0, GRAVITY), 0.001)
        for _ in range(2000):
            ekf.step((0.0, 0.0, 0.0), (8.0, 0.0, GRAVITY), 0.001)
        return math.degrees(rotation_angle(ekf.handle_rotation(), np.eye(3))), ekf.corrections["gravity_skipped"]

    tilt_gated, skipped = pushed(ImuNoise())
    tilt_trusting, _ = pushed(ImuNoise(accel_gate=100.0))
    assert skipped >= 190  # every window of the 2 s push but the one it starts in
    assert tilt_gated < 0.6 and tilt_trusting > 2 * tilt_gated
