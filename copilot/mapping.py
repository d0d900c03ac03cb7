"""The leader-to-follower workspace map: scaled positions, unscaled orientations.

The paper's position map sends a leader handle position ``x_l`` (leader base frame [m]) to a follower
target ``x_f`` (follower base frame [m])::

    x_f = alpha * R (x_l - c_l) + c_t        x_l = R^T (x_f - c_t) / alpha + c_l

where ``R`` is the fixed alignment rotation from the leader base frame to the follower base frame,
``c_l`` the leader workspace centre and ``c_t`` the task workspace centre. Changing ``alpha`` at run
time re-anchors ``c_t`` so that the follower target does not jump (:meth:`WorkspaceMap.with_alpha`);
the distance ``c_t`` has moved from its configured value is :attr:`WorkspaceMap.drift`.

Orientation is not scaled: ``R_f = alignment @ R_l @ offset``, with ``offset`` re-anchored at takeover
so the follower keeps its current orientation (:meth:`OrientationMap.anchored`).

Every value here is validated once, when it is built; the per-tick methods (``to_follower``,
``to_leader``, ``target``) do no checks and allocate only their results, because they run at 1 kHz.
They multiply with ``ndarray.dot`` and clamp with ``minimum``/``maximum``: on 3-vectors and 3x3
matrices the ``@`` operator and ``np.clip`` cost two to three times as much in call overhead (about
2.5 us against 0.8 us a product here), which is most of a mapping tick.
They assume inputs of the documented shapes and let NaN through unchanged: rejecting NaN is the
safety layer's job (it puts the follower in HOLD).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from numbers import Real
from typing import cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from copilot.errors import MappingError
from copilot.geometry import Pose, is_rotation, readonly

__all__ = ["WorkspaceBox", "WorkspaceMap", "OrientationMap", "LeaderFollowerMap"]

FloatArray = NDArray[np.float64]
_AXES = "xyz"
# Largest entry-wise difference at which two alignment matrices count as the same one.
_ALIGNMENT_MATCH_TOL = 1e-9


def _array(name: str, value: ArrayLike, shape: tuple[int, ...]) -> FloatArray:
    """``value`` as a read-only finite float64 copy of ``shape``, else MappingError naming ``name``."""
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise MappingError(f"{name} must be an array of numbers of shape {shape}, got {value!r}") from err
    if a.shape != shape:
        raise MappingError(f"{name} must have shape {shape}, got shape {a.shape}: {value!r}")
    if not np.all(np.isfinite(a)):
        raise MappingError(f"{name} must be finite, got {a.tolist()}")
    return readonly(a)


def _rotation(name: str, value: ArrayLike) -> FloatArray:
    """``value`` validated as a proper rotation and snapped onto SO(3), read-only."""
    m = _array(name, value, (3, 3))
    if not is_rotation(m):
        ortho = float(np.max(np.abs(m.T @ m - np.eye(3))))
        raise MappingError(
            f"{name} must be a proper rotation (orthonormal, det +1), got det={np.linalg.det(m):.6g}, "
            f"max|R^T R - I|={ortho:.3g}: {m.tolist()}"
        )
    # is_rotation accepts errors up to 1e-6 (rounded config values); the nearest exact rotation makes
    # the inverse maps exact instead of off by that much.
    u, _, vt = np.linalg.svd(m)
    return readonly(u @ vt)


def _alpha(name: str, value: object) -> float:
    """``value`` as a finite scale factor > 0, else MappingError naming ``name``."""
    # bool is a Real, but True as a scale is a config slip, not a request for alpha = 1.
    if isinstance(value, bool) or not isinstance(value, Real):
        raise MappingError(f"{name} must be a finite number > 0, got {value!r}")
    a = float(value)
    if not (math.isfinite(a) and a > 0.0):
        raise MappingError(f"{name} must be a finite number > 0, got {value!r}")
    return a


def _frozen(a: FloatArray) -> FloatArray:
    """Mark a freshly computed array read-only without copying it (it is handed across components)."""
    a.setflags(write=False)
    return a


@dataclass(frozen=True, kw_only=True, slots=True, eq=False)
class WorkspaceBox:
    """An axis-aligned box in the follower base frame that every follower target is clamped into.

    Attributes:
        lo: (3,) lower corner [m].
        hi: (3,) upper corner [m]; strictly greater than ``lo`` on every axis.
    """

    lo: FloatArray
    hi: FloatArray

    def __post_init__(self) -> None:
        lo = _array("WorkspaceBox.lo", self.lo, (3,))
        hi = _array("WorkspaceBox.hi", self.hi, (3,))
        for i in range(3):
            if not hi[i] > lo[i]:
                raise MappingError(
                    f"WorkspaceBox has no volume: hi must exceed lo on every axis, got "
                    f"lo[{i}]={float(lo[i])!r} and hi[{i}]={float(hi[i])!r} on axis {_AXES[i]}"
                )
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @property
    def volume(self) -> float:
        """Volume of the box [m^3]."""
        return float(np.prod(self.hi - self.lo))

    def clamp(self, p: ArrayLike, out: FloatArray | None = None) -> FloatArray:
        """The point of the box nearest to ``p`` (3,) [m]: ``p`` itself when inside, else on a face.

        ``out``: a float64 (3,) array to write the result into (it may be ``p`` itself).
        """
        # Per-axis clipping is the Euclidean projection onto an axis-aligned box; minimum/maximum
        # rather than np.clip for its call overhead (see the module docstring).
        a = np.maximum(np.asarray(p, dtype=np.float64), self.lo, out=out)
        return np.minimum(a, self.hi, out=a)

    def contains(self, p: ArrayLike, tol: float = 0.0) -> bool:
        """True when ``p`` (3,) [m] lies in the box widened by ``tol`` [m] on every side (NaN: False)."""
        a = np.asarray(p, dtype=np.float64)
        return bool(np.all(a >= self.lo - tol) and np.all(a <= self.hi + tol))


@dataclass(frozen=True, kw_only=True, slots=True, eq=False)
class WorkspaceMap:
    """The scaled position map ``x_f = alpha * R (x_l - c_l) + c_t`` and its inverse.

    Attributes:
        alpha: scale from leader to follower motion [-]; 2.0 for coarse transport, 0.5 for fine work.
        c_l: (3,) centre of the leader workspace, leader base frame [m].
        c_t: (3,) centre of the task workspace, follower base frame [m]; moves when alpha changes.
        alignment: (3, 3) rotation ``R`` from the leader base frame to the follower base frame;
            stored as the nearest exact rotation.
        box: box in the follower base frame that targets are clamped into; None: no clamp.
        c_t_config: (3,) the configured task-workspace centre [m]; defaults to ``c_t`` and is kept
            through :meth:`with_alpha`, so :attr:`drift` measures how far re-anchoring has moved.
    """

    alpha: float
    c_l: FloatArray
    c_t: FloatArray
    alignment: FloatArray = field(default_factory=lambda: np.eye(3))
    box: WorkspaceBox | None = None
    c_t_config: FloatArray | None = None
    _fwd: FloatArray = field(init=False, repr=False, compare=False)  # alpha * R
    _inv: FloatArray = field(init=False, repr=False, compare=False)  # R^T / alpha

    def __post_init__(self) -> None:
        alpha = _alpha("WorkspaceMap.alpha", self.alpha)
        c_t = _array("WorkspaceMap.c_t", self.c_t, (3,))
        rot = _rotation("WorkspaceMap.alignment", self.alignment)
        if self.box is not None and not isinstance(self.box, WorkspaceBox):
            raise MappingError(f"WorkspaceMap.box must be a WorkspaceBox or None, got {self.box!r}")
        c_t_config = c_t if self.c_t_config is None else _array("WorkspaceMap.c_t_config", self.c_t_config, (3,))
        object.__setattr__(self, "alpha", alpha)
        object.__setattr__(self, "c_l", _array("WorkspaceMap.c_l", self.c_l, (3,)))
        object.__setattr__(self, "c_t", c_t)
        object.__setattr__(self, "alignment", rot)
        object.__setattr__(self, "c_t_config", c_t_config)
        object.__setattr__(self, "_fwd", readonly(alpha * rot))
        object.__setattr__(self, "_inv", readonly(rot.T / alpha))

    def to_follower(self, x_l: ArrayLike) -> FloatArray:
        """Follower target (3,) [m] of leader position ``x_l`` (3,) [m], not clamped into the box."""
        x_f: FloatArray = self._fwd.dot(np.asarray(x_l, dtype=np.float64) - self.c_l) + self.c_t  # (.dot is typed Any)
        return x_f

    def clamp(self, x_f: ArrayLike) -> FloatArray:
        """``x_f`` (3,) [m] clamped into the box (a copy of ``x_f`` when there is no box)."""
        if self.box is None:
            return np.array(x_f, dtype=np.float64)
        return self.box.clamp(x_f)

    def target(self, x_l: ArrayLike) -> FloatArray:
        """What the follower is sent for leader position ``x_l`` (3,) [m]: the mapped point, clamped."""
        x_f = self.to_follower(x_l)
        if self.box is not None:
            self.box.clamp(x_f, out=x_f)  # in place: x_f is our own fresh array
        return x_f

    def to_leader(self, x_f: ArrayLike) -> FloatArray:
        """Leader position (3,) [m] that maps to follower position ``x_f`` (3,) [m]."""
        x_l: FloatArray = self._inv.dot(np.asarray(x_f, dtype=np.float64) - self.c_t) + self.c_l
        return x_l

    def with_alpha(self, alpha: float, x_l: ArrayLike) -> WorkspaceMap:
        """A copy with scale ``alpha`` whose (unclamped) target for ``x_l`` (3,) [m] does not move.

        ``c_t' = x_f - alpha' * R (x_l - c_l)`` with ``x_f = to_follower(x_l)``; ``c_t_config`` is
        kept, so :attr:`drift` of the copy shows how far the task centre has wandered.
        """
        alpha_new = _alpha("WorkspaceMap.alpha", alpha)
        r_d = self.alignment @ (_array("WorkspaceMap.with_alpha x_l", x_l, (3,)) - self.c_l)
        c_t = self.alpha * r_d + self.c_t - alpha_new * r_d
        return replace(self, alpha=alpha_new, c_t=c_t)

    @property
    def drift(self) -> float:
        """Distance of ``c_t`` from the configured ``c_t_config`` [m]."""
        return float(np.linalg.norm(self.c_t - cast(FloatArray, self.c_t_config)))  # set in __post_init__

    def recentred(self) -> WorkspaceMap:
        """A copy with ``c_t`` back at ``c_t_config`` (zero drift); the target jumps by the drift."""
        return replace(self, c_t=cast(FloatArray, self.c_t_config))  # set in __post_init__


@dataclass(frozen=True, kw_only=True, slots=True, eq=False)
class OrientationMap:
    """The unscaled orientation map ``R_f = alignment @ R_l @ offset`` and its inverse.

    A hand rotation about a leader-base axis ``w`` turns the follower about ``alignment @ w`` in its
    base frame, whatever the offset, because the offset multiplies on the right (in the body frame).

    Attributes:
        alignment: (3, 3) rotation from the leader base frame to the follower base frame (the same
            as the position map's); stored as the nearest exact rotation.
        offset: (3, 3) rotation from the leader handle frame to the follower end-effector frame,
            re-anchored at takeover by :meth:`anchored`.
    """

    alignment: FloatArray = field(default_factory=lambda: np.eye(3))
    offset: FloatArray = field(default_factory=lambda: np.eye(3))
    _alignment_t: FloatArray = field(init=False, repr=False, compare=False)
    _offset_t: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        alignment = _rotation("OrientationMap.alignment", self.alignment)
        offset = _rotation("OrientationMap.offset", self.offset)
        object.__setattr__(self, "alignment", alignment)
        object.__setattr__(self, "offset", offset)
        # Contiguous transposes, so the inverse map does not pay for strided views every tick.
        object.__setattr__(self, "_alignment_t", readonly(alignment.T))
        object.__setattr__(self, "_offset_t", readonly(offset.T))

    def to_follower(self, r_l: ArrayLike) -> FloatArray:
        """Follower orientation (3, 3) for leader handle orientation ``r_l`` (3, 3)."""
        r_f: FloatArray = self.alignment.dot(np.asarray(r_l, dtype=np.float64)).dot(self.offset)
        return r_f

    def to_leader(self, r_f: ArrayLike) -> FloatArray:
        """Leader handle orientation (3, 3) that maps to follower orientation ``r_f`` (3, 3)."""
        r_l: FloatArray = self._alignment_t.dot(np.asarray(r_f, dtype=np.float64)).dot(self._offset_t)
        return r_l

    def anchored(self, r_l: ArrayLike, r_f_current: ArrayLike) -> OrientationMap:
        """A copy whose offset maps ``r_l`` onto ``r_f_current``, so takeover does not turn the follower.

        Args:
            r_l: (3, 3) leader handle orientation at takeover, leader base frame.
            r_f_current: (3, 3) follower end-effector orientation to keep, follower base frame.

        Raises:
            MappingError: when either is not a rotation.
        """
        r_l = _rotation("OrientationMap.anchored r_l", r_l)
        r_f = _rotation("OrientationMap.anchored r_f_current", r_f_current)
        return replace(self, offset=(self.alignment @ r_l).T @ r_f)


@dataclass(frozen=True, kw_only=True, slots=True, eq=False)
class LeaderFollowerMap:
    """Position and orientation maps together, mapping whole poses.

    Attributes:
        position: the scaled position map.
        orientation: the orientation map; its alignment must equal the position map's.
    """

    position: WorkspaceMap
    orientation: OrientationMap

    def __post_init__(self) -> None:
        if not isinstance(self.position, WorkspaceMap):
            raise MappingError(f"LeaderFollowerMap.position must be a WorkspaceMap, got {self.position!r}")
        if not isinstance(self.orientation, OrientationMap):
            raise MappingError(f"LeaderFollowerMap.orientation must be an OrientationMap, got {self.orientation!r}")
        diff = float(np.max(np.abs(self.position.alignment - self.orientation.alignment)))
        if diff > _ALIGNMENT_MATCH_TOL:
            raise MappingError(
                "LeaderFollowerMap: position.alignment and orientation.alignment differ by "
                f"{diff:.3g} (max entry), more than {_ALIGNMENT_MATCH_TOL:g}; both must be the same rotation"
            )

    def to_follower(self, pose: Pose) -> Pose:
        """Follower target pose for a leader handle pose: position clamped into the box."""
        return Pose(
            _frozen(self.position.target(pose.position)),
            _frozen(self.orientation.to_follower(pose.rotation)),
        )

    def to_leader(self, pose: Pose) -> Pose:
        """Leader handle pose that maps to a follower pose (no clamp on the leader side)."""
        return Pose(
            _frozen(self.position.to_leader(pose.position)),
            _frozen(self.orientation.to_leader(pose.rotation)),
        )

    def with_alpha(self, alpha: float, x_l: ArrayLike) -> LeaderFollowerMap:
        """A copy with the position scale changed at leader position ``x_l`` (3,) [m] without a jump."""
        return replace(self, position=self.position.with_alpha(alpha, x_l))

    def anchored(self, r_l: ArrayLike, r_f: ArrayLike) -> LeaderFollowerMap:
        """A copy whose orientation offset keeps the follower at ``r_f`` (3, 3) for handle ``r_l`` (3, 3)."""
        return replace(self, orientation=self.orientation.anchored(r_l, r_f))
