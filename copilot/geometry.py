"""Poses and rotations: small, read-only values shared by kinematics and mapping.

Conventions: positions in metres in a robot's base frame; rotations as 3x3 matrices (columns are the
body axes expressed in the base frame); quaternions as (w, x, y, z).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

__all__ = ["Pose", "readonly", "is_rotation", "rotation_angle", "quat_from_matrix", "matrix_from_quat"]

FloatArray = NDArray[np.float64]


def readonly(a: ArrayLike, shape: tuple[int, ...] | None = None) -> FloatArray:
    """A float64 copy of ``a`` that cannot be written to (arrays handed across components)."""
    out = np.array(a, dtype=np.float64, copy=True)
    if shape is not None and out.shape != shape:
        raise ValueError(f"expected shape {shape}, got {out.shape}")
    out.setflags(write=False)
    return out


def is_rotation(r: ArrayLike, tol: float = 1e-6) -> bool:
    """True when ``r`` is a finite 3x3 orthonormal matrix with determinant +1."""
    m = np.asarray(r, dtype=np.float64)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        return False
    return bool(np.allclose(m.T @ m, np.eye(3), atol=tol) and abs(np.linalg.det(m) - 1.0) < tol)


def rotation_angle(r_a: FloatArray, r_b: FloatArray) -> float:
    """Geodesic angle between two rotations [rad], in [0, pi].

    ``atan2(sin, cos)`` of the relative rotation, not ``arccos`` of its trace: near zero the
    trace's rounding (1e-16) would become an angle of 1e-8 rad, and equal rotations computed by
    two paths would differ by that much or not at all, as the rounding falls.
    """
    r = r_a.T @ r_b
    c = (r[0, 0] + r[1, 1] + r[2, 2] - 1.0) * 0.5
    s = 0.5 * math.sqrt((r[2, 1] - r[1, 2]) ** 2 + (r[0, 2] - r[2, 0]) ** 2 + (r[1, 0] - r[0, 1]) ** 2)
    return float(math.atan2(s, c))


def quat_from_matrix(r: ArrayLike) -> FloatArray:
    """Unit quaternion (w, x, y, z) of a rotation matrix, with w >= 0 (Eigen's conversion)."""
    x, y, z, w = pin.Quaternion(np.asarray(r, dtype=np.float64)).normalized().coeffs()
    q = np.array([w, x, y, z])
    return q if w >= 0.0 else -q


def matrix_from_quat(q: ArrayLike) -> FloatArray:
    """Rotation matrix of a quaternion (w, x, y, z); the quaternion is normalised first."""
    w, x, y, z = (float(v) for v in np.asarray(q, dtype=np.float64))
    return np.array(pin.Quaternion(w, x, y, z).normalized().toRotationMatrix())


@dataclass(frozen=True, slots=True)
class Pose:
    """A rigid pose in some base frame.

    Attributes:
        position: (3,) origin of the frame [m].
        rotation: (3, 3) orientation matrix (body axes in the base frame).
    """

    position: FloatArray
    rotation: FloatArray

    @staticmethod
    def of(position: ArrayLike, rotation: ArrayLike | None = None) -> Pose:
        """Build a read-only pose; ``rotation`` defaults to identity."""
        rot = np.eye(3) if rotation is None else rotation
        return Pose(readonly(position, (3,)), readonly(rot, (3, 3)))

    def quaternion(self) -> FloatArray:
        """Orientation as a unit quaternion (w, x, y, z)."""
        return quat_from_matrix(self.rotation)

    def is_finite(self) -> bool:
        """True when no entry is NaN or infinite."""
        return bool(np.all(np.isfinite(self.position)) and np.all(np.isfinite(self.rotation)))
