"""Kinematics of any serial arm from its URDF and an end-effector frame, on Pinocchio.

The arm chain is the set of joints that move the end-effector frame. Every other joint (a Panda's
fingers, a gripper's jaw) is locked at its reference value, left out of IK and reported in
:attr:`RobotModel.gripper_joints`. Joint vectors handed in and out are arm joint angles [rad] (or
displacements [m] for prismatic joints), one value per degree of freedom, in chain order.

Nothing here depends on a robot's name: the chain, limits and inertias come from the URDF alone.

IK and end-effector FK run compiled (``copilot.ik_compiled``, numba): the whole solve, every
iteration and restart, is machine code on a serial chain read from the Pinocchio model. The
Pinocchio-based solver below is the reference the compiled one is tested against, and it runs
instead when the environment variable ``COPILOT_IK_BACKEND`` is ``pinocchio``, or when numba cannot
be imported or compile (``auto``, the default: one warning says why, :attr:`RobotModel.ik_backend`
says which runs); ``COPILOT_IK_BACKEND=compiled`` makes that a :class:`KinematicsError` instead.

A :class:`RobotModel` owns one Pinocchio ``Data`` buffer and its work buffers, so it is not
thread-safe; use :meth:`RobotModel.copy` to give each thread its own.
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, cast

import eigenpy
import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from copilot.errors import FrameNotFoundError, KinematicsError, URDFError
from copilot.geometry import Pose, readonly

if TYPE_CHECKING:
    from copilot.ik_compiled import CompiledChain

__all__ = [
    "IKOptions",
    "IKResult",
    "JointLimits",
    "RobotModel",
    "example_robot_data_dir",
    "reference_leader_urdf",
    "resolve_urdf",
]

FloatArray = NDArray[np.float64]
BACKEND_ENV = "COPILOT_IK_BACKEND"
BACKENDS = ("auto", "compiled", "pinocchio")
# Range used for sampling and mid-range starts when a joint has no finite limit [rad].
_UNBOUNDED_SPAN = np.pi


def example_robot_data_dir() -> Path:
    """The ``robots/`` folder of the installed ``example-robot-data`` package."""
    prefix = Path(pin.__file__).resolve()
    for parent in prefix.parents:
        cand = parent / "share" / "example-robot-data" / "robots"
        if cand.is_dir():
            return cand
    raise URDFError("example-robot-data is not installed: pip install example-robot-data")


def reference_leader_urdf() -> Path:
    """The URDF of the paper's 3-DoF tabletop leader shipped with copilot (handle frame ``handle``)."""
    return Path(__file__).with_name("robots") / "reference_leader.urdf"


_COMPILED: ModuleType | None = None
_COMPILED_FAILURE: str = ""


def _compiled_module() -> ModuleType:
    """``copilot.ik_compiled``, imported (compiled, or loaded from numba's cache) on first use.

    Raises:
        KinematicsError: numba is missing or cannot compile the kernels (the reason is kept, so a
            second model does not try again).
    """
    global _COMPILED, _COMPILED_FAILURE
    if _COMPILED is None:
        if _COMPILED_FAILURE:
            raise KinematicsError(_COMPILED_FAILURE)
        try:
            import copilot.ik_compiled as compiled
        except Exception as err:  # ImportError, or a numba compilation error of any class
            _COMPILED_FAILURE = f"the compiled IK is unavailable ({type(err).__name__}: {err})"
            raise KinematicsError(_COMPILED_FAILURE) from err
        _COMPILED = compiled
    return _COMPILED


def _backend_setting() -> str:
    value = os.environ.get(BACKEND_ENV, "auto").strip().lower() or "auto"
    if value not in BACKENDS:
        raise KinematicsError(f"{BACKEND_ENV}={value!r}: expected one of {', '.join(BACKENDS)}")
    return value


def resolve_urdf(path: str | os.PathLike[str]) -> Path:
    """A URDF path as given, or relative to example-robot-data's ``robots/`` folder."""
    p = Path(path).expanduser()
    if p.is_file():
        return p
    if not p.is_absolute():
        with contextlib.suppress(URDFError):
            cand = example_robot_data_dir() / p
            if cand.is_file():
                return cand
    raise URDFError(f"{path}: no such URDF file (also looked under example-robot-data's robots/)")


@contextlib.contextmanager
def _captured_stderr() -> Iterator[list[str]]:
    """Capture what C++ code writes to file descriptor 2 (urdfdom prints its parse errors there)."""
    out: list[str] = []
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        saved = os.dup(2)
        try:
            os.dup2(tmp.fileno(), 2)
            yield out
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            out.append(tmp.read().decode(errors="replace"))


def _parse_reason(text: str) -> str:
    """The urdfdom error lines, without the source-file locations."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip().startswith("Error:")]
    return "; ".join(ln.removeprefix("Error:").strip() for ln in lines) or text.strip()


def _load_urdf(path: Path) -> pin.Model:
    try:
        ET.parse(path)
    except ET.ParseError as err:
        raise URDFError(f"{path}: not well-formed XML: {err}") from err
    with _captured_stderr() as err_text:
        try:
            model = pin.buildModelFromUrdf(str(path))
        except (ValueError, RuntimeError) as err:
            failure: Exception | None = err
        else:
            failure = None
    if failure is not None:
        raise URDFError(f"{path}: URDF does not parse: {_parse_reason(err_text[0]) or failure}") from failure
    return model


def _frame_id(model: pin.Model, name: str) -> int:
    """Id of a frame by name; a link (BODY frame) wins when a joint has the same name."""
    ids = [i for i, f in enumerate(model.frames) if f.name == name]
    bodies = [i for i in ids if model.frames[i].type == pin.FrameType.BODY]
    return (bodies or ids)[0]


@dataclass(frozen=True, slots=True)
class JointLimits:
    """Limits of the arm joints, read from the URDF.

    Attributes:
        lower: (n,) lower position limits [rad or m]; -inf where the joint is unbounded.
        upper: (n,) upper position limits [rad or m]; +inf where the joint is unbounded.
        velocity: (n,) velocity limits [rad/s or m/s].
        effort: (n,) effort limits [N m or N].
    """

    lower: FloatArray
    upper: FloatArray
    velocity: FloatArray
    effort: FloatArray

    def clip(self, q: ArrayLike) -> FloatArray:
        """``q`` clamped into the position limits."""
        return np.minimum(np.maximum(np.asarray(q, dtype=np.float64), self.lower), self.upper)

    def contains(self, q: ArrayLike, tol: float = 0.0) -> bool:
        """True when every joint of ``q`` is within its limits (widened by ``tol``)."""
        a = np.asarray(q, dtype=np.float64)
        return bool(np.all(a >= self.lower - tol) and np.all(a <= self.upper + tol))

    def middle(self) -> FloatArray:
        """The middle of each joint's range (0 for an unbounded joint)."""
        lo, hi = self.sampling_bounds()
        return 0.5 * (lo + hi)

    def sampling_bounds(self) -> tuple[FloatArray, FloatArray]:
        """Finite bounds for sampling: the limits, with +-pi where a joint is unbounded."""
        lo = np.where(np.isfinite(self.lower), self.lower, -_UNBOUNDED_SPAN)
        hi = np.where(np.isfinite(self.upper), self.upper, _UNBOUNDED_SPAN)
        return lo, hi


@dataclass(frozen=True, kw_only=True, slots=True)
class IKOptions:
    """Damped-least-squares IK settings.

    Attributes:
        pos_weight: weight of the position error in the task norm [1/m].
        rot_weight: weight of the orientation error in the task norm [1/rad]; 0.2 means 1 rad of
            orientation error counts like 0.2 m of position error.
        pos_tol: convergence tolerance on the position error [m].
        rot_tol: convergence tolerance on the orientation error [rad].
        max_iters: iteration cap of one attempt.
        damping: base damping lambda^2 added to J J^T, in task units squared; keeps steps finite.
        singular_damping: extra damping lambda^2 at an exact singularity, in task units squared; it
            fades in as the reciprocal condition number of J W J^T falls below ``singular_threshold``
            (Nakamura & Hanafusa's scheme).
        singular_threshold: reciprocal condition number of J W J^T below which damping grows.
        max_step: largest joint change of one iteration [rad or m]; keeps far starts stable.
        posture_gain: gain of the null-space pull towards the posture (redundant arms only); it
            acts on the first step of each solve, i.e. once per control tick.
        posture_step: cap on the size of one posture pull [rad]; its second-order effect on the
            task (about length * step^2) stays far below ``pos_tol``.
        stall_iters: stop an attempt after this many iterations without 0.1 % progress.
        restart_candidates: random configurations drawn for each restart; the restart starts from
            the one whose end-effector pose is nearest the target (weighted task error, from FK
            alone: no iteration is spent on the others).
    """

    pos_weight: float = 1.0
    rot_weight: float = 0.2
    pos_tol: float = 2e-5
    rot_tol: float = 2e-4
    max_iters: int = 50
    damping: float = 1e-12
    singular_damping: float = 1e-6
    singular_threshold: float = 1e-5
    max_step: float = 0.6
    posture_gain: float = 0.05
    posture_step: float = 2e-3
    stall_iters: int = 5
    restart_candidates: int = 16

    def __post_init__(self) -> None:
        for name in ("pos_weight", "pos_tol", "rot_tol", "max_step", "posture_step"):
            if not getattr(self, name) > 0.0:
                raise KinematicsError(f"IKOptions.{name} must be > 0, got {getattr(self, name)}")
        for name in ("rot_weight", "damping", "singular_damping", "singular_threshold", "posture_gain"):
            if not getattr(self, name) >= 0.0:
                raise KinematicsError(f"IKOptions.{name} must be >= 0, got {getattr(self, name)}")
        if self.max_iters < 1 or self.stall_iters < 1 or self.restart_candidates < 1:
            raise KinematicsError("IKOptions.max_iters, stall_iters and restart_candidates must be >= 1")


@dataclass(frozen=True, slots=True)
class IKResult:
    """Outcome of one IK solve.

    Attributes:
        q: (n,) best joint solution found, always within the joint limits [rad or m].
        converged: whether both errors fell below the tolerances.
        pos_err: remaining position error [m].
        rot_err: remaining orientation error [rad] (0 for position-only targets).
        iterations: iterations spent, over all attempts.
    """

    q: FloatArray
    converged: bool
    pos_err: float
    rot_err: float
    iterations: int

    @property
    def residual(self) -> tuple[float, float]:
        """(position error [m], orientation error [rad])."""
        return (self.pos_err, self.rot_err)


@dataclass(slots=True)
class _Attempt:
    q: FloatArray
    pos_err: float = np.inf
    rot_err: float = 0.0
    cost: float = np.inf
    iterations: int = 0
    converged: bool = False
    e2: FloatArray = field(default_factory=lambda: np.full(6, np.inf))


@dataclass(slots=True)
class _JointSpace:
    """Map between arm angles (nv values) and Pinocchio's configuration (nq values).

    Continuous joints are stored by Pinocchio as (cos, sin); every other joint is one value.
    """

    nq: int
    trivial: bool
    angle_idx: NDArray[np.intp] = field(default_factory=lambda: np.zeros(0, np.intp))
    q_idx: NDArray[np.intp] = field(default_factory=lambda: np.zeros(0, np.intp))
    circ_v: NDArray[np.intp] = field(default_factory=lambda: np.zeros(0, np.intp))
    circ_q: NDArray[np.intp] = field(default_factory=lambda: np.zeros(0, np.intp))

    @staticmethod
    def of(model: pin.Model) -> _JointSpace:
        space = _JointSpace(nq=model.nq, trivial=model.nq == model.nv)
        plain_v: list[int] = []
        plain_q: list[int] = []
        circ_v: list[int] = []
        circ_q: list[int] = []
        for j in range(1, model.njoints):
            jm = model.joints[j]
            if jm.nq == jm.nv:
                plain_v += range(jm.idx_v, jm.idx_v + jm.nv)
                plain_q += range(jm.idx_q, jm.idx_q + jm.nq)
            elif jm.nq == 2 and jm.nv == 1:
                circ_v.append(jm.idx_v)
                circ_q.append(jm.idx_q)
            else:
                raise KinematicsError(
                    f"joint {model.names[j]!r} ({jm.shortname()}) has {jm.nv} degrees of freedom: "
                    "only revolute, continuous and prismatic joints are supported in an arm"
                )
        space.angle_idx, space.q_idx = np.array(plain_v, np.intp), np.array(plain_q, np.intp)
        space.circ_v, space.circ_q = np.array(circ_v, np.intp), np.array(circ_q, np.intp)
        return space

    def to_pin(self, angles: FloatArray) -> FloatArray:
        if self.trivial:
            return angles
        q = np.empty(self.nq)
        q[self.q_idx] = angles[self.angle_idx]
        a = angles[self.circ_v]
        q[self.circ_q] = np.cos(a)
        q[self.circ_q + 1] = np.sin(a)
        return q

    def from_pin(self, q: FloatArray, nv: int) -> FloatArray:
        if self.trivial:
            return np.array(q, dtype=np.float64)
        angles = np.empty(nv)
        angles[self.angle_idx] = q[self.q_idx]
        angles[self.circ_v] = np.arctan2(q[self.circ_q + 1], q[self.circ_q])
        return angles


# RobotModel._weights: w, w as a column, w * w, 1 / tol^2, damping * I, and the options they came from.
_Weights = tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, IKOptions]


class RobotModel:
    """A serial arm built from a URDF and the name of its end-effector frame.

    Args:
        urdf: path to the URDF, or a path relative to example-robot-data's ``robots/`` folder.
        ee_frame: name of the end-effector frame (a link or a fixed joint in the URDF).
        locked: optional values [rad or m] for joints outside the arm chain, by name; the others
            are locked at their neutral value clamped into limits.

    Raises:
        URDFError: the file does not exist or does not parse.
        FrameNotFoundError: ``ee_frame`` is not in the URDF (the message lists those that are).
        KinematicsError: no joint moves the frame, or a joint type is not supported.
    """

    def __init__(self, urdf: str | os.PathLike[str], ee_frame: str, *, locked: dict[str, float] | None = None) -> None:
        self.urdf_path = resolve_urdf(urdf)
        full = _load_urdf(self.urdf_path)
        self.name: str = full.name
        if not full.existFrame(ee_frame):
            names = [f.name for f in full.frames if f.name != "universe"]
            raise FrameNotFoundError(ee_frame, names, str(self.urdf_path))
        chain = set(full.supports[full.frames[_frame_id(full, ee_frame)].parentJoint]) - {0}
        if not chain:
            raise KinematicsError(f"frame {ee_frame!r} in {self.urdf_path} is not moved by any joint")
        other = [j for j in range(1, full.njoints) if j not in chain]
        self.gripper_joints: tuple[str, ...] = tuple(full.names[j] for j in other)
        q_ref = self._locked_reference(full, locked or {})
        self._model = pin.buildReducedModel(full, other, q_ref) if other else full
        self._setup(ee_frame)

    def _setup(self, ee_frame: str, backend: str | None = None) -> None:
        m = self._model
        self.ee_frame = ee_frame
        self._data = m.createData()
        self._fid = _frame_id(m, ee_frame)
        self._space = _JointSpace.of(m)
        self.dof: int = m.nv
        self.joint_names: tuple[str, ...] = tuple(m.names[j] for j in range(1, m.njoints))
        lower = np.full(m.nv, -np.inf)
        upper = np.full(m.nv, np.inf)
        if self._space.trivial:
            lower, upper = m.lowerPositionLimit.copy(), m.upperPositionLimit.copy()
        else:
            lower[self._space.angle_idx] = m.lowerPositionLimit[self._space.q_idx]
            upper[self._space.angle_idx] = m.upperPositionLimit[self._space.q_idx]
        # URDFs without a <limit> give +-max float; treat those as unbounded.
        lower[lower < -1e10] = -np.inf
        upper[upper > 1e10] = np.inf
        self.limits = JointLimits(readonly(lower), readonly(upper), readonly(m.velocityLimit), readonly(m.effortLimit))
        self._lo, self._hi = self.limits.lower, self.limits.upper
        self._weight_cache: dict[tuple[int, bool], _Weights] = {}
        self._chain: CompiledChain | None = None
        self._setup_backend(backend)
        self.posture = self.limits.middle()

    def _setup_backend(self, backend: str | None) -> None:
        """Choose the compiled or the Pinocchio solver (``backend`` None: from the environment)."""
        setting = backend or _backend_setting()
        self.ik_backend: str = "pinocchio"
        self.ik_backend_reason: str = f"{BACKEND_ENV}=pinocchio" if setting == "pinocchio" else ""
        self._chain = None
        if setting == "pinocchio":
            return
        try:
            compiled = _compiled_module()
            chain = compiled.CompiledChain.of(self._model, self._fid, self._lo, self._hi)
        except KinematicsError as err:
            if setting == "compiled":
                raise KinematicsError(f"{self.name}: {BACKEND_ENV}=compiled, but {err}") from err
            self.ik_backend_reason = str(err)
            warnings.warn(f"{self.name}: IK and FK run on the slower Pinocchio solver: {err}", RuntimeWarning, stacklevel=3)
            return
        n = self.dof
        self._kc = compiled
        self._chain = chain
        # The compiled solver's input: target position, rotation (row-major), warm start, posture;
        # written through fixed views (cheaper than slicing on every call).
        self._vec = np.zeros(12 + 2 * n)
        self._vec_p = self._vec[0:3]
        self._vec_r = self._vec[3:12].reshape(3, 3)
        self._vec_q = self._vec[12 : 12 + n]
        self._vec_posture = self._vec[12 + n :]
        self._state = np.empty(compiled.STATE_SIZE)
        self._work = np.zeros(compiled.work_size(self._model.njoints - 1, n))
        self._no_starts = np.empty((0, n))
        self._fk_q = np.empty(n)
        self._fk_r = np.empty((3, 3))  # fk_position's scratch rotation
        self._sampling = self.limits.sampling_bounds()
        self._opt_cache: dict[int, tuple[FloatArray, IKOptions]] = {}
        self.ik_backend = "compiled"

    @staticmethod
    def _locked_reference(full: pin.Model, locked: dict[str, float]) -> FloatArray:
        q: FloatArray = pin.neutral(full)
        q = np.minimum(np.maximum(q, full.lowerPositionLimit), full.upperPositionLimit)
        for name, value in locked.items():
            if not full.existJointName(name):
                names = [full.names[j] for j in range(1, full.njoints)]
                raise FrameNotFoundError(name, names, "joints")
            jm = full.joints[full.getJointId(name)]
            q[jm.idx_q] = value
        return q

    # The compiled solver's buffers (views into one another) and module are rebuilt on unpickling.
    _TRANSIENT = (
        "_kc",
        "_chain",
        "_vec",
        "_vec_p",
        "_vec_r",
        "_vec_q",
        "_vec_posture",
        "_state",
        "_work",
        "_no_starts",
        "_fk_q",
        "_sampling",
        "_opt_cache",
    )

    def __getstate__(self) -> dict[str, object]:
        return {k: v for k, v in self.__dict__.items() if k not in self._TRANSIENT}

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        reason = self.ik_backend_reason
        self._setup_backend("pinocchio" if self.ik_backend == "pinocchio" else "compiled")
        self.ik_backend_reason = reason
        self.posture = self._posture

    def copy(self) -> RobotModel:
        """An independent model with its own Pinocchio buffer (for use from another thread)."""
        twin = object.__new__(RobotModel)
        twin.urdf_path, twin.name, twin.gripper_joints = self.urdf_path, self.name, self.gripper_joints
        twin._model = self._model
        twin._setup(self.ee_frame, "pinocchio" if self.ik_backend == "pinocchio" else "compiled")
        twin.ik_backend_reason = self.ik_backend_reason
        twin.posture = self.posture
        return twin

    @property
    def posture(self) -> FloatArray:
        """(n,) joint values [rad or m] that a redundant arm's null-space pull draws towards
        (read-only; the middle of the ranges unless set)."""
        return self._posture

    @posture.setter
    def posture(self, value: ArrayLike) -> None:
        try:
            posture = readonly(value, (self.dof,))
        except ValueError as err:
            raise KinematicsError(f"{self.name}: posture must be {self.dof} joint values: {err}") from err
        self._posture = posture
        if self._chain is not None:
            self._vec_posture[...] = posture

    # ------------------------------------------------------------------ queries
    @property
    def pin_model(self) -> pin.Model:
        """The reduced Pinocchio model of the arm chain (read it, do not modify it)."""
        return self._model

    def frame_names(self) -> list[str]:
        """Every frame name of the (reduced) model."""
        return [f.name for f in self._model.frames if f.name != "universe"]

    def _q(self, q: ArrayLike) -> FloatArray:
        a = np.asarray(q, dtype=np.float64)
        if a.shape != (self.dof,):
            raise KinematicsError(f"{self.name}: expected {self.dof} joint values, got shape {a.shape}")
        return a

    def _fk_input(self, q: ArrayLike) -> FloatArray:
        """``q`` copied into the compiled FK's own contiguous input buffer (shape checked)."""
        # The per-tick caller hands a float64 (n,) array: one check instead of _q's asarray.
        if not (type(q) is np.ndarray and q.shape == self._fk_q.shape):
            q = self._q(q)
        self._fk_q[...] = q
        return self._fk_q

    def fk(self, q: ArrayLike) -> Pose:
        """End-effector pose in the base frame at joints ``q``."""
        if self._chain is not None:
            p, r = np.empty(3), np.empty((3, 3))
            self._kc.fk_into(self._chain.chain, self._chain.topo, self._fk_input(q), p, r)
            p.setflags(write=False)
            r.setflags(write=False)
            return Pose(p, r)
        qp = self._space.to_pin(self._q(q))
        pin.forwardKinematics(self._model, self._data, qp)
        m = pin.updateFramePlacement(self._model, self._data, self._fid)
        return Pose.of(m.translation, m.rotation)

    def fk_position(self, q: ArrayLike) -> FloatArray:
        """End-effector origin (3,) in the base frame at joints ``q`` [m], read-only.

        :meth:`fk` without the rotation handed out: a leader that measures its handle's orientation
        with an IMU needs only this on every tick.
        """
        if self._chain is not None:
            p = np.empty(3)
            self._kc.fk_into(self._chain.chain, self._chain.topo, self._fk_input(q), p, self._fk_r)
            p.setflags(write=False)
            return p
        return self.fk(q).position

    def frame_pose(self, q: ArrayLike, frame: str) -> Pose:
        """Pose of any frame of the model at joints ``q``."""
        if not self._model.existFrame(frame):
            raise FrameNotFoundError(frame, self.frame_names(), str(self.urdf_path))
        qp = self._space.to_pin(self._q(q))
        pin.forwardKinematics(self._model, self._data, qp)
        m = pin.updateFramePlacement(self._model, self._data, _frame_id(self._model, frame))
        return Pose.of(m.translation, m.rotation)

    def jacobian(self, q: ArrayLike, local: bool = False) -> FloatArray:
        """(6, n) frame Jacobian of the end effector, rows (v [m/s], omega [rad/s]).

        With ``local=False`` (default) both are expressed in the base frame and ``v`` is the velocity
        of the frame origin (Pinocchio's LOCAL_WORLD_ALIGNED); with ``local=True`` in the frame itself.
        """
        ref = pin.LOCAL if local else pin.LOCAL_WORLD_ALIGNED
        qp = self._space.to_pin(self._q(q))
        return np.array(pin.computeFrameJacobian(self._model, self._data, qp, self._fid, ref))

    def gravity(self, q: ArrayLike) -> FloatArray:
        """(n,) joint torques that hold the arm still against gravity [N m or N] (RNEA)."""
        qp = self._space.to_pin(self._q(q))
        return np.array(pin.computeGeneralizedGravity(self._model, self._data, qp))

    def random_q(self, rng: np.random.Generator) -> FloatArray:
        """Joint values drawn uniformly within the (sampling) limits."""
        lo, hi = self.limits.sampling_bounds()
        return rng.uniform(lo, hi)

    # ---------------------------------------------------------------------- IK
    def ik(
        self,
        target: Pose,
        q0: ArrayLike,
        options: IKOptions | None = None,
        *,
        restarts: int = 0,
        iter_budget: int | None = None,
        seed: int = 0,
    ) -> IKResult:
        """Joints that put the end effector at ``target`` (position and orientation).

        Damped least squares, warm-started from ``q0``, limits enforced at every iteration, the
        posture kept in the null space. While the solve has not converged, up to ``restarts`` more
        attempts start from random configurations (drawn with ``seed``; each from the nearest to
        the target of ``options.restart_candidates`` draws), within ``iter_budget`` iterations in
        all when it is given. The best solution over all attempts is returned; it is within limits
        even when the target is unreachable.
        """
        if self._chain is not None:
            return self._solve_compiled(target.position, target.rotation, q0, options or _DEFAULT, restarts, iter_budget, seed)
        return self._solve(target.position, target.rotation, q0, options or _DEFAULT, restarts, iter_budget, seed)

    def ik_position(
        self,
        position: ArrayLike,
        q0: ArrayLike,
        options: IKOptions | None = None,
        *,
        restarts: int = 0,
        iter_budget: int | None = None,
        seed: int = 0,
    ) -> IKResult:
        """Joints that put the end-effector origin at ``position`` [m]; orientation is free."""
        p = np.asarray(position, dtype=np.float64)
        if self._chain is not None:
            return self._solve_compiled(p, None, q0, options or _DEFAULT, restarts, iter_budget, seed)
        return self._solve(p, None, q0, options or _DEFAULT, restarts, iter_budget, seed)

    def _solve(
        self,
        p_t: FloatArray,
        r_t: FloatArray | None,
        q0: ArrayLike,
        opts: IKOptions,
        restarts: int,
        iter_budget: int | None,
        seed: int,
    ) -> IKResult:
        q0a = self._q(q0)
        # One sum per input: NaN or inf anywhere makes it non-finite (cheaper than isfinite().all()).
        if p_t.shape != (3,) or not math.isfinite(p_t.sum()) or (r_t is not None and not math.isfinite(r_t.sum())):
            raise KinematicsError(f"{self.name}: IK target must be finite, got {p_t} / {r_t}")
        if not math.isfinite(q0a.sum()):
            raise KinematicsError(f"{self.name}: IK warm start must be finite, got {q0a}")
        budget = iter_budget if iter_budget is not None else opts.max_iters * (1 + restarts)
        best = self._attempt(p_t, r_t, np.minimum(np.maximum(q0a, self._lo), self._hi), opts, budget)
        total = best.iterations
        rng: np.random.Generator | None = None
        for _ in range(restarts):
            if best.converged or total >= budget:
                break
            rng = rng or np.random.default_rng(seed)
            candidates = [self.random_q(rng) for _ in range(opts.restart_candidates)]
            start = candidates[int(np.argmin([self._start_cost(p_t, r_t, c, opts) for c in candidates]))]
            trial = self._attempt(p_t, r_t, start, opts, budget - total)
            total += trial.iterations
            if trial.converged or trial.cost < best.cost:
                best = trial
        best.q.setflags(write=False)  # a fresh array owned by the attempt: safe to freeze
        return IKResult(best.q, best.converged, best.pos_err, best.rot_err, total)

    def _solve_compiled(
        self,
        p_t: FloatArray,
        r_t: FloatArray | None,
        q0: ArrayLike,
        opts: IKOptions,
        restarts: int,
        iter_budget: int | None,
        seed: int,
    ) -> IKResult:
        """:meth:`_solve` in compiled code: one call for the warm-started attempt and each batch of
        restarts (their random starts are drawn here, the same stream as the Pinocchio solver's).

        This runs twice a control tick (teleop and mirror), so the common case, a tracking solve
        without restarts, costs a few attribute lookups and copies around the one compiled call.
        """
        if p_t.shape != (3,) or (r_t is not None and r_t.shape != (3, 3)):
            raise KinematicsError(f"{self.name}: IK target must be a finite (3,) position and (3, 3) rotation, got {p_t} / {r_t}")
        vec_q = self._vec_q
        if not (type(q0) is np.ndarray and q0.shape == vec_q.shape):
            q0 = self._q(q0)
        cached = self._opt_cache.get(id(opts))
        opt = cached[0] if cached is not None else self._opt_vector(opts)
        self._vec_p[...] = p_t
        full = r_t is not None
        if full:
            self._vec_r[...] = r_t
        vec_q[...] = q0
        budget = iter_budget if iter_budget is not None else opts.max_iters * (1 + restarts)
        q = np.empty(self.dof)
        # The compiled backend is chosen only once its chain is built (_setup_backend).
        chain = cast("CompiledChain", self._chain)
        status, converged, pos_err, rot_err, iters, _ = self._kc.solve(
            chain.chain, chain.topo, chain.lim, opt, self._vec, full, True, self._no_starts, budget, q, self._state, self._work
        )
        if status:
            if status == 1:
                raise KinematicsError(f"{self.name}: IK target must be finite, got {p_t} / {r_t}")
            raise KinematicsError(f"{self.name}: IK warm start must be finite, got {q0}")
        if restarts > 0 and not converged and iters < budget:
            converged, pos_err, rot_err, iters = self._restarts_compiled(opt, full, opts, restarts, budget, seed, q, iters)
        q.setflags(write=False)
        return IKResult(q, converged, pos_err, rot_err, iters)

    def _opt_vector(self, o: IKOptions) -> FloatArray:
        """The compiled solver's option vector for ``o``, cached by the options object's identity."""
        if len(self._opt_cache) > 16:
            self._opt_cache.clear()
        vec_o: FloatArray = self._kc.opt_vector(
            o.pos_weight,
            o.rot_weight,
            o.pos_tol,
            o.rot_tol,
            o.damping,
            o.singular_damping,
            o.singular_threshold,
            o.max_step,
            o.posture_gain,
            o.posture_step,
            o.stall_iters,
            o.max_iters,
            o.restart_candidates,
        )
        self._opt_cache[id(o)] = (vec_o, o)  # keeps o alive: its id stays unique
        return vec_o

    def _restarts_compiled(
        self, opt: FloatArray, full: bool, opts: IKOptions, restarts: int, budget: int, seed: int, q: FloatArray, iters: int
    ) -> tuple[bool, float, float, int]:
        """The restarts after an unconverged warm-started attempt; ``q`` holds the best solution."""
        chain = cast("CompiledChain", self._chain)
        rng = np.random.default_rng(seed)
        lo, hi = self._sampling
        converged, pos_err, rot_err, done = False, 0.0, 0.0, 0
        while not converged and done < restarts and iters < budget:
            # Row by row the same draws as one random_q() per candidate.
            rows = min(restarts - done, _RESTART_BATCH) * opts.restart_candidates
            starts = rng.uniform(lo, hi, size=(rows, self.dof))
            _, converged, pos_err, rot_err, iters, used = self._kc.solve(
                chain.chain, chain.topo, chain.lim, opt, self._vec, full, False, starts, budget, q, self._state, self._work
            )
            done += used
        return converged, pos_err, rot_err, iters

    def _attempt(self, p_t: FloatArray, r_t: FloatArray | None, q: FloatArray, o: IKOptions, budget: int) -> _Attempt:
        # The hot path of every control tick: few numpy calls, squared norms, in-place updates.
        model, data, fid, space = self._model, self._data, self._fid, self._space
        lo, hi = self._lo, self._hi
        full = r_t is not None
        m = 6 if full else 3
        w, wcol, w2, inv_tol2, damp = self._weights(o, full)[:5]
        posture = self.dof > m and o.posture_gain > 0.0
        best = _Attempt(q=q)
        e = np.empty(m)
        blocked: NDArray[np.bool_] | None = None
        stall = 0
        prev_cost = np.inf
        max_iters = min(o.max_iters, budget)
        for it in range(1, max_iters + 1):
            jac = pin.computeFrameJacobian(model, data, space.to_pin(q), fid, pin.LOCAL_WORLD_ALIGNED)
            frame = data.oMf[fid]  # updated by the LOCAL_WORLD_ALIGNED Jacobian
            e[:3] = p_t - frame.translation
            if full:
                e[3:] = pin.log3(r_t @ frame.rotation.T)
            else:
                jac = jac[:3]
            e2 = e * e
            # Converged inside the tolerance ellipsoid, which lies inside the tolerance box.
            best.iterations = it
            if e2 @ inv_tol2 < 1.0:
                best.q, best.e2, best.converged = q, e2, True
                break
            e *= w
            cost = float(e2 @ w2)
            if cost < best.cost:
                best.q, best.cost, best.e2 = q, cost, e2
            stall = stall + 1 if cost > 0.999 * prev_cost else 0
            if stall >= o.stall_iters or it == max_iters:
                break
            prev_cost = min(prev_cost, cost)
            jac *= wcol
            if blocked is not None:
                # A joint pinned at a limit rejoins once the error gradient points back inside.
                grad = jac.T @ e
                blocked &= ((q <= lo) & (grad < 0.0)) | ((q >= hi) & (grad > 0.0))
                jac[:, blocked] = 0.0
            # One bounded posture nudge per attempt (its first step): enough to keep a redundant
            # arm's self-motion near the posture over many control ticks, and cheap.
            dq = self._dls_step(jac, e, damp, o, q, posture and it == 1)
            step2 = float(dq @ dq)
            if step2 > o.max_step**2:
                dq *= o.max_step / np.sqrt(step2)
            q_new = q + dq
            q = np.minimum(np.maximum(q_new, lo), hi)
            hit = q != q_new
            if blocked is not None:
                blocked |= hit
            elif hit.any():
                blocked = hit
        e2 = best.e2
        best.pos_err = float(np.sqrt(e2[0] + e2[1] + e2[2]))
        best.rot_err = float(np.sqrt(e2[3] + e2[4] + e2[5])) if full else 0.0
        return best

    def _start_cost(self, p_t: FloatArray, r_t: FloatArray | None, q: FloatArray, o: IKOptions) -> float:
        """The weighted squared task error at ``q`` (an attempt's cost), from FK alone."""
        pin.forwardKinematics(self._model, self._data, self._space.to_pin(q))
        frame = pin.updateFramePlacement(self._model, self._data, self._fid)
        d = p_t - frame.translation
        cost = float(d @ d) * o.pos_weight**2
        if r_t is not None:
            w = pin.log3(r_t @ frame.rotation.T)
            cost += float(w @ w) * o.rot_weight**2
        return cost

    def _weights(self, o: IKOptions, full: bool) -> _Weights:
        key = (id(o), full)
        cached = self._weight_cache.get(key)
        if cached is None:
            if full:
                w = np.array([o.pos_weight] * 3 + [o.rot_weight] * 3)
                inv_tol2 = np.array([o.pos_tol**-2] * 3 + [o.rot_tol**-2] * 3)
            else:
                w, inv_tol2 = np.full(3, o.pos_weight), np.full(3, o.pos_tol**-2)
            if len(self._weight_cache) > 16:
                self._weight_cache.clear()
            # Keyed by identity (hashing a dataclass costs more than the lookup saves); the
            # options object is kept alive inside the entry so that its id cannot be reused.
            cached = (w, w[:, None].copy(), w * w, inv_tol2, o.damping * np.eye(w.size), o)
            self._weight_cache[key] = cached
        return cached

    def _dls_step(
        self, jac: FloatArray, e: FloatArray, damp: FloatArray, o: IKOptions, q: FloatArray, posture: bool
    ) -> FloatArray:
        """One damped least-squares step, with the null-space posture pull when ``posture``."""
        a = jac @ jac.T
        a += damp
        ldlt = eigenpy.LDLT(a)
        # The reciprocal condition number of J W J^T measures the distance to a singularity: as it
        # falls the damping grows smoothly (Nakamura & Hanafusa), and elsewhere steps stay full
        # Gauss-Newton steps with quadratic convergence.
        rcond = ldlt.rcond()
        if rcond < o.singular_threshold:
            lam2 = o.singular_damping * (1.0 - max(rcond, 0.0) / o.singular_threshold) ** 2
            a += lam2 * (_EYE6 if a.shape[0] == 6 else _EYE3)
            ldlt = eigenpy.LDLT(a)
        if not posture:
            return cast(FloatArray, jac.T @ ldlt.solve(e))  # eigenpy is untyped
        # Null-space posture pull: dq = pull + J^+ (e - J pull) moves towards the posture only in
        # directions that leave the task unchanged. A null-space motion is exact only to first
        # order, so the pull is capped (its second-order effect stays far below the tolerance).
        pull = o.posture_gain * (self.posture - q)
        size2 = float(pull @ pull)
        if size2 > o.posture_step**2:
            pull *= o.posture_step / math.sqrt(size2)
        return cast(FloatArray, pull + jac.T @ ldlt.solve(e - jac @ pull))


_EYE6, _EYE3 = np.eye(6), np.eye(3)
_RESTART_BATCH = 16  # restarts' candidates drawn per call of the compiled solver
_DEFAULT = IKOptions()
