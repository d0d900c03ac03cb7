"""Serial-chain forward kinematics, Jacobian and damped-least-squares IK compiled with numba.

:class:`copilot.kinematics.RobotModel` builds a :class:`CompiledChain` from its reduced Pinocchio
model and runs every IK solve (all iterations and restarts) and every FK through the functions here,
so that one iteration costs arithmetic rather than some fifteen Python and binding calls. Pinocchio
stays the reference: the chain is read from the Pinocchio model (joint placements, motion
subspaces, the end-effector frame's placement) and the tests compare FK and Jacobians with
Pinocchio's to 1e-10, and the IK with the Pinocchio-based solver kept in ``copilot.kinematics``.

The solver is the same algorithm as ``RobotModel._attempt_pin`` line by line: limits clamped at every
iteration with the active set (a joint pinned at a limit rejoins once the error gradient points back
inside), damping that fades in as the reciprocal condition number of J W J^T falls (Nakamura &
Hanafusa), one bounded null-space posture pull per attempt on redundant arms, the step cap, the
stall test, restarts within an iteration budget, each from the nearest of a few random candidates. The reciprocal condition
number is the exact 1-norm one (Eigen's ``LDLT.rcond`` estimates the same quantity).

The functions are compiled with explicit signatures when this module is first imported, and cached on
disk (``cache=True``, in ``__pycache__`` beside this file, or ``NUMBA_CACHE_DIR``): a second process
loads the machine code instead of compiling it. :data:`LOAD_SECONDS` is what the import cost this
process and :func:`cache_hits` says whether it came from the cache. Every array handed in must be
C-contiguous, writable and of the signature's dtype (the wrappers in ``copilot.kinematics`` copy into
such buffers): a mismatch is a ``TypeError``, never a silent recompilation in a control tick.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Literal, TypedDict

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from copilot.errors import KinematicsError

__all__ = [
    "CompiledChain",
    "NotCompilable",
    "LOAD_SECONDS",
    "cache_hits",
    "fk_into",
    "jacobian_into",
    "log3_into",
    "solve",
    "work_size",
    "opt_vector",
    "OPT_SIZE",
    "STATE_SIZE",
]

_T0 = time.perf_counter()

from numba import njit  # noqa: E402  (timed: the import is part of what a process pays)

# Joint kinds in topo[:, 2].
_REV_X, _REV_Y, _REV_Z, _REV_AXIS, _PRISMATIC = 0, 1, 2, 3, 4
# chain row layout: rotation of the placement (row-major, 9), its translation (3), joint axis (3).
CHAIN_COLS = 15
# opt layout (see opt_vector).
OPT_SIZE = 27
# state layout: converged, cost, e2 (6), iterations in all, attempts from starts, status, errors.
STATE_SIZE = 13


class NotCompilable(KinematicsError):
    """The Pinocchio model holds a joint the compiled chain does not model (the Pinocchio solver runs)."""


@dataclass(frozen=True, slots=True)
class CompiledChain:
    """The arm chain as plain arrays for the compiled functions.

    Attributes:
        chain: (nj + 1, 15) per joint: placement in the parent joint's frame (rotation row-major,
            translation [m]) and the unit joint axis in the joint's frame; the last row is the
            end-effector frame's placement in its parent joint's frame.
        topo: (nj + 1, 4) per joint: parent row (-1: the base), velocity index, kind (0-2: revolute
            about the joint frame's x, y, z axis; 3: revolute about ``axis``; 4: prismatic along
            ``axis``), 1 when it moves the end-effector frame; last row: the frame's parent row.
        lim: (2, n) lower and upper position limits [rad or m] (+-inf where unbounded).
    """

    chain: NDArray[np.float64]
    topo: NDArray[np.int64]
    lim: NDArray[np.float64]

    @staticmethod
    def of(model: pin.Model, frame_id: int, lower: NDArray[np.float64], upper: NDArray[np.float64]) -> CompiledChain:
        """The chain of a Pinocchio model whose joints each have one degree of freedom.

        Raises:
            NotCompilable: a joint is neither a revolute (bounded or continuous) nor a prismatic one.
        """
        nj = model.njoints - 1
        data = model.createData()
        pin.forwardKinematics(model, data, pin.neutral(model))
        chain = np.zeros((nj + 1, CHAIN_COLS))
        topo = np.zeros((nj + 1, 4), np.int64)
        for j in range(1, model.njoints):
            jm = model.joints[j]
            if jm.nv != 1:
                raise NotCompilable(f"joint {model.names[j]!r} ({jm.shortname()}) has {jm.nv} degrees of freedom")
            s = np.array(data.joints[j].S, dtype=np.float64).reshape(6)
            lin, ang = s[:3], s[3:]
            if np.allclose(lin, 0.0, atol=0.0) and abs(np.linalg.norm(ang) - 1.0) < 1e-12:
                axis = ang
                aligned = [k for k in range(3) if axis[k] == 1.0]
                kind = aligned[0] if aligned else _REV_AXIS
            elif np.allclose(ang, 0.0, atol=0.0) and abs(np.linalg.norm(lin) - 1.0) < 1e-12:
                axis, kind = lin, _PRISMATIC
            else:
                raise NotCompilable(f"joint {model.names[j]!r} ({jm.shortname()}) has motion subspace {s}")
            placement = model.jointPlacements[j]
            chain[j - 1, :9] = placement.rotation.reshape(9)
            chain[j - 1, 9:12] = placement.translation
            chain[j - 1, 12:15] = axis
            topo[j - 1, :3] = (model.parents[j] - 1, jm.idx_v, kind)
        frame = model.frames[frame_id]
        chain[nj, :9] = frame.placement.rotation.reshape(9)
        chain[nj, 9:12] = frame.placement.translation
        topo[nj, 0] = frame.parentJoint - 1
        for j in model.supports[frame.parentJoint]:
            if j > 0:
                topo[j - 1, 3] = 1
        lim = np.ascontiguousarray(np.stack([lower, upper]), dtype=np.float64)
        return CompiledChain(chain, topo, lim)


# ------------------------------------------------------------------------------------------ kernels
# The helpers are inlined into the entry points (numba IR inlining): no calls, no reference counting
# inside an iteration. ``error_model="numpy"``: divisions follow IEEE rules instead of raising.
# The kernels' array types (the signatures' f8 / i8 arrays) and the work arrays of _work.
_F8 = NDArray[np.float64]
_I8 = NDArray[np.int64]
_Work = tuple[_F8, ...]


class _JitOptions(TypedDict, total=False):
    """The njit options used here, typed so that ``njit(**options)`` matches numba's signature."""

    cache: bool
    nogil: bool
    error_model: Literal["python", "numpy"]
    inline: Literal["never", "always"]


_JIT: _JitOptions = {"cache": True, "nogil": True, "error_model": "numpy"}
_INLINE: _JitOptions = {**_JIT, "inline": "always"}


@njit(**_INLINE)
def _joints(chain: _F8, topo: _I8, q: _F8, rw: _F8, pw: _F8) -> None:  # pragma: no cover - compiled
    """Placement of every joint in the base frame: rotations ``rw`` (nj, 3, 3), origins ``pw`` (nj, 3)."""
    nj = topo.shape[0] - 1
    for j in range(nj):
        par = topo[j, 0]
        if par < 0:
            for a in range(3):
                for b in range(3):
                    rw[j, a, b] = chain[j, 3 * a + b]
                pw[j, a] = chain[j, 9 + a]
        else:
            for a in range(3):
                r0, r1, r2 = rw[par, a, 0], rw[par, a, 1], rw[par, a, 2]
                for b in range(3):
                    rw[j, a, b] = r0 * chain[j, b] + r1 * chain[j, 3 + b] + r2 * chain[j, 6 + b]
                pw[j, a] = pw[par, a] + r0 * chain[j, 9] + r1 * chain[j, 10] + r2 * chain[j, 11]
        th = q[topo[j, 1]]
        kind = topo[j, 2]
        if kind <= _REV_Z:
            c, s = math.cos(th), math.sin(th)
            i1, i2 = (kind + 1) % 3, (kind + 2) % 3
            for a in range(3):
                u, v = rw[j, a, i1], rw[j, a, i2]
                rw[j, a, i1] = c * u + s * v
                rw[j, a, i2] = c * v - s * u
        elif kind == _REV_AXIS:
            x, y, z = chain[j, 12], chain[j, 13], chain[j, 14]
            c, s = math.cos(th), math.sin(th)
            t = 1.0 - c
            # Rodrigues: R = c I + s [a]x + (1 - c) a a^T
            m00, m01, m02 = c + t * x * x, t * x * y - s * z, t * x * z + s * y
            m10, m11, m12 = t * x * y + s * z, c + t * y * y, t * y * z - s * x
            m20, m21, m22 = t * x * z - s * y, t * y * z + s * x, c + t * z * z
            for a in range(3):
                r0, r1, r2 = rw[j, a, 0], rw[j, a, 1], rw[j, a, 2]
                rw[j, a, 0] = r0 * m00 + r1 * m10 + r2 * m20
                rw[j, a, 1] = r0 * m01 + r1 * m11 + r2 * m21
                rw[j, a, 2] = r0 * m02 + r1 * m12 + r2 * m22
        else:
            for a in range(3):
                pw[j, a] += th * (rw[j, a, 0] * chain[j, 12] + rw[j, a, 1] * chain[j, 13] + rw[j, a, 2] * chain[j, 14])


@njit(**_INLINE)
def _frame(chain: _F8, topo: _I8, rw: _F8, pw: _F8, r_out: _F8, p_out: _F8) -> None:  # pragma: no cover - compiled
    """The end-effector frame's rotation ``r_out`` (3, 3) and origin ``p_out`` (3,) from the joints."""
    f = topo.shape[0] - 1
    par = topo[f, 0]
    for a in range(3):
        if par < 0:
            for b in range(3):
                r_out[a, b] = chain[f, 3 * a + b]
            p_out[a] = chain[f, 9 + a]
        else:
            r0, r1, r2 = rw[par, a, 0], rw[par, a, 1], rw[par, a, 2]
            for b in range(3):
                r_out[a, b] = r0 * chain[f, b] + r1 * chain[f, 3 + b] + r2 * chain[f, 6 + b]
            p_out[a] = pw[par, a] + r0 * chain[f, 9] + r1 * chain[f, 10] + r2 * chain[f, 11]


@njit(**_INLINE)
def _jacobian(chain: _F8, topo: _I8, rw: _F8, pw: _F8, p_ee: _F8, jac: _F8, m: int) -> None:  # pragma: no cover - compiled
    """First ``m`` rows of the (6, n) LOCAL_WORLD_ALIGNED frame Jacobian (v [m/s], omega [rad/s])."""
    nj = topo.shape[0] - 1
    for j in range(nj):
        col = topo[j, 1]
        if topo[j, 3] == 0:
            for a in range(m):
                jac[a, col] = 0.0
            continue
        kind = topo[j, 2]
        if kind <= _REV_Z:
            wx, wy, wz = rw[j, 0, kind], rw[j, 1, kind], rw[j, 2, kind]
        else:
            x, y, z = chain[j, 12], chain[j, 13], chain[j, 14]
            wx = rw[j, 0, 0] * x + rw[j, 0, 1] * y + rw[j, 0, 2] * z
            wy = rw[j, 1, 0] * x + rw[j, 1, 1] * y + rw[j, 1, 2] * z
            wz = rw[j, 2, 0] * x + rw[j, 2, 1] * y + rw[j, 2, 2] * z
        if kind == _PRISMATIC:
            jac[0, col], jac[1, col], jac[2, col] = wx, wy, wz
            if m == 6:
                jac[3, col] = jac[4, col] = jac[5, col] = 0.0
        else:
            dx, dy, dz = p_ee[0] - pw[j, 0], p_ee[1] - pw[j, 1], p_ee[2] - pw[j, 2]
            jac[0, col] = wy * dz - wz * dy
            jac[1, col] = wz * dx - wx * dz
            jac[2, col] = wx * dy - wy * dx
            if m == 6:
                jac[3, col], jac[4, col], jac[5, col] = wx, wy, wz


@njit(**_INLINE)
def _log3(r: _F8, out: _F8) -> None:  # pragma: no cover - compiled
    """Rotation vector (axis * angle [rad], angle in [0, pi]) of ``r``, through its unit quaternion.

    Shepperd's branch choice keeps it accurate everywhere, the half-turn included.
    """
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 + r[0, 0] - r[1, 1] - r[2, 2], 1e-300))
        w, x, y, z = (r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 + r[1, 1] - r[0, 0] - r[2, 2], 1e-300))
        w, x, y, z = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 + r[2, 2] - r[0, 0] - r[1, 1], 1e-300))
        w, x, y, z = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    nv = math.sqrt(x * x + y * y + z * z)
    f = 2.0 * math.atan2(nv, w) / nv if nv > 0.0 else 2.0
    out[0], out[1], out[2] = f * x, f * y, f * z


@njit(**_INLINE)
def _ldl(a: _F8, m: int, low: _F8, rd: _F8, inv: _F8) -> float:  # pragma: no cover - compiled
    """LDL^T of the symmetric (m, m) top-left of ``a``: unit lower ``low``, reciprocal pivots ``rd``
    (0 for a zero pivot: that direction gets no step, as in Eigen's LDLT). Returns the reciprocal
    1-norm condition number 1 / (|A|_1 |A^-1|_1), 0 when A is not positive definite."""
    pd = True
    for j in range(m):
        v = a[j, j]
        for k in range(j):
            v -= low[j, k] * low[j, k] / rd[k] if rd[k] != 0.0 else 0.0
        if not v > 0.0:
            pd = False
        r = 1.0 / v if abs(v) > 1e-300 else 0.0
        rd[j] = r
        for i in range(j + 1, m):
            u = a[i, j]
            for k in range(j):
                u -= low[i, k] * low[j, k] / rd[k] if rd[k] != 0.0 else 0.0
            low[i, j] = u * r
    if not pd:
        return 0.0
    norm_a = 0.0
    for j in range(m):
        col = 0.0
        for i in range(m):
            col += abs(a[i, j])
        norm_a = max(norm_a, col)
    # inv: the inverse of L (unit lower triangular); A^-1 = inv^T D^-1 inv.
    for c in range(m):
        inv[c, c] = 1.0
        for i in range(c + 1, m):
            v = -low[i, c]
            for k in range(c + 1, i):
                v -= low[i, k] * inv[k, c]
            inv[i, c] = v
    norm_inv = 0.0
    for j in range(m):
        col = 0.0
        for i in range(m):
            s = 0.0
            for k in range(max(i, j), m):
                s += inv[k, i] * inv[k, j] * rd[k]
            col += abs(s)
        norm_inv = max(norm_inv, col)
    if norm_a == 0.0 or norm_inv == 0.0:
        return 0.0
    return 1.0 / (norm_a * norm_inv)


@njit(**_INLINE)
def _ldl_solve(low: _F8, rd: _F8, m: int, x: _F8) -> None:  # pragma: no cover - compiled
    """Solve L D L^T y = x in place."""
    for i in range(m):
        v = x[i]
        for k in range(i):
            v -= low[i, k] * x[k]
        x[i] = v
    for i in range(m):
        x[i] *= rd[i]
    for i in range(m - 1, -1, -1):
        v = x[i]
        for k in range(i + 1, m):
            v -= low[k, i] * x[k]
        x[i] = v


@njit(**_JIT)
def _attempt(  # pragma: no cover - compiled
    chain: _F8, topo: _I8, lim: _F8, opt: _F8, vec: _F8, full: bool, q: _F8, budget: int, q_best: _F8, e2_best: _F8, w: _Work
) -> tuple[bool, float, int]:
    """One damped-least-squares attempt from ``q`` (modified); the best iterate into ``q_best``.

    ``w`` holds the work arrays (see :func:`_work`). Returns (converged, cost of the best iterate,
    iterations spent).
    """
    rw, pw, r_ee, p_ee, r_err, jac, a, low, inv, rd, e, e2, x, dq, pull, rot, blocked = w
    n = q.size
    m = 6 if full else 3
    max_iters = min(int(opt[25]), budget)
    stall_iters = int(opt[24])
    posture_on = n > m and opt[22] > 0.0
    any_blocked = False
    for k in range(n):
        q_best[k] = q[k]
        blocked[k] = 0.0
    for i in range(6):
        e2_best[i] = np.inf if (i < 3 or full) else 0.0
    best_cost = np.inf
    prev_cost = np.inf
    stall = 0
    converged = False
    iters = 0
    for it in range(1, max_iters + 1):
        _joints(chain, topo, q, rw, pw)
        _frame(chain, topo, rw, pw, r_ee, p_ee)
        for i in range(3):
            e[i] = vec[i] - p_ee[i]
        if full:
            # r_t @ r_ee^T, the target rotation held row-major in vec[3:12]
            for i in range(3):
                for k in range(3):
                    r_err[i, k] = vec[3 + 3 * i] * r_ee[k, 0] + vec[4 + 3 * i] * r_ee[k, 1] + vec[5 + 3 * i] * r_ee[k, 2]
            _log3(r_err, rot)
            e[3], e[4], e[5] = rot[0], rot[1], rot[2]
        inside = 0.0
        for i in range(m):
            e2[i] = e[i] * e[i]
            inside += e2[i] * opt[12 + i]
        iters = it
        # Converged inside the tolerance ellipsoid, which lies inside the tolerance box.
        if inside < 1.0:
            for k in range(n):
                q_best[k] = q[k]
            for i in range(m):
                e2_best[i] = e2[i]
            converged = True
            break
        cost = 0.0
        for i in range(m):
            e[i] *= opt[i]
            cost += e2[i] * opt[6 + i]
        if cost < best_cost:
            best_cost = cost
            for k in range(n):
                q_best[k] = q[k]
            for i in range(m):
                e2_best[i] = e2[i]
        stall = stall + 1 if cost > 0.999 * prev_cost else 0
        if stall >= stall_iters or it == max_iters:
            break
        prev_cost = min(prev_cost, cost)
        _jacobian(chain, topo, rw, pw, p_ee, jac, m)
        for i in range(m):
            for k in range(n):
                jac[i, k] *= opt[i]
        if any_blocked:
            # A joint pinned at a limit rejoins once the error gradient points back inside.
            for k in range(n):
                if blocked[k] != 0.0:
                    g = 0.0
                    for i in range(m):
                        g += jac[i, k] * e[i]
                    pinned = (q[k] <= lim[0, k] and g < 0.0) or (q[k] >= lim[1, k] and g > 0.0)
                    blocked[k] = 1.0 if pinned else 0.0
                    if pinned:
                        for i in range(m):
                            jac[i, k] = 0.0
        # A = J W J^T + damping I, more damping as its reciprocal condition number falls.
        for i in range(m):
            for k in range(i, m):
                s = 0.0
                for c in range(n):
                    s += jac[i, c] * jac[k, c]
                a[i, k] = s
                a[k, i] = s
            a[i, i] += opt[18]
        rcond = _ldl(a, m, low, rd, inv)
        if rcond < opt[20]:
            lam2 = opt[19] * (1.0 - max(rcond, 0.0) / opt[20]) ** 2
            for i in range(m):
                a[i, i] += lam2
            _ldl(a, m, low, rd, inv)
        # One bounded null-space posture pull per attempt (its first step), on redundant arms:
        # dq = pull + J^+ (e - J pull) moves towards the posture only where the task is unchanged.
        with_pull = posture_on and it == 1
        if with_pull:
            size2 = 0.0
            for k in range(n):
                pull[k] = opt[22] * (vec[12 + n + k] - q[k])
                size2 += pull[k] * pull[k]
            if size2 > opt[23] * opt[23]:
                f = opt[23] / math.sqrt(size2)
                for k in range(n):
                    pull[k] *= f
        for i in range(m):
            v = e[i]
            if with_pull:
                for k in range(n):
                    v -= jac[i, k] * pull[k]
            x[i] = v
        _ldl_solve(low, rd, m, x)
        step2 = 0.0
        for k in range(n):
            v = pull[k] if with_pull else 0.0
            for i in range(m):
                v += jac[i, k] * x[i]
            dq[k] = v
            step2 += v * v
        if step2 > opt[21] * opt[21]:
            f = opt[21] / math.sqrt(step2)
            for k in range(n):
                dq[k] *= f
        for k in range(n):
            q_new = q[k] + dq[k]
            qc = min(max(q_new, lim[0, k]), lim[1, k])
            q[k] = qc
            if qc != q_new:
                blocked[k] = 1.0
                any_blocked = True
    return converged, best_cost, iters


def work_size(nj: int, n: int) -> int:
    """Length of the flat work buffer :func:`solve` carves its arrays from (nj joints, n dof)."""
    return nj * 12 + 9 + 3 + 9 + 6 * n + 3 * 36 + 6 * 5 + 3 + 7 * n


@njit(**_INLINE)
def _start_cost(chain: _F8, topo: _I8, opt: _F8, vec: _F8, full: bool, q: _F8, w: _Work) -> float:  # pragma: no cover - compiled
    """The weighted squared task error at ``q`` (the attempt's cost), from FK alone."""
    rw, pw, r_ee, p_ee, r_err, rot = w[0], w[1], w[2], w[3], w[4], w[15]
    _joints(chain, topo, q, rw, pw)
    _frame(chain, topo, rw, pw, r_ee, p_ee)
    cost = 0.0
    for i in range(3):
        d = vec[i] - p_ee[i]
        cost += d * d * opt[6 + i]
    if full:
        for i in range(3):
            for k in range(3):
                r_err[i, k] = vec[3 + 3 * i] * r_ee[k, 0] + vec[4 + 3 * i] * r_ee[k, 1] + vec[5 + 3 * i] * r_ee[k, 2]
        _log3(r_err, rot)
        for i in range(3):
            cost += rot[i] * rot[i] * opt[9 + i]
    return cost


@njit(**_INLINE)
def _work(buf: _F8, nj: int, n: int) -> tuple[_Work, _F8, _F8, _F8]:  # pragma: no cover - compiled
    """Views into ``buf`` (no allocation in a control tick)."""
    o = 0
    rw = buf[o : o + 9 * nj].reshape((nj, 3, 3))
    o += 9 * nj
    pw = buf[o : o + 3 * nj].reshape((nj, 3))
    o += 3 * nj
    r_ee = buf[o : o + 9].reshape((3, 3))
    o += 9
    p_ee = buf[o : o + 3]
    o += 3
    r_err = buf[o : o + 9].reshape((3, 3))
    o += 9
    jac = buf[o : o + 6 * n].reshape((6, n))
    o += 6 * n
    a = buf[o : o + 36].reshape((6, 6))
    o += 36
    low = buf[o : o + 36].reshape((6, 6))
    o += 36
    inv = buf[o : o + 36].reshape((6, 6))
    o += 36
    rd = buf[o : o + 6]
    e = buf[o + 6 : o + 12]
    e2 = buf[o + 12 : o + 18]
    x = buf[o + 18 : o + 24]
    e2_try = buf[o + 24 : o + 30]
    o += 30
    rot = buf[o : o + 3]
    o += 3
    dq = buf[o : o + n]
    pull = buf[o + n : o + 2 * n]
    blocked = buf[o + 2 * n : o + 3 * n]
    q = buf[o + 3 * n : o + 4 * n]
    q_try = buf[o + 4 * n : o + 5 * n]
    return (rw, pw, r_ee, p_ee, r_err, jac, a, low, inv, rd, e, e2, x, dq, pull, rot, blocked), e2_try, q, q_try


@njit(
    "Tuple((i8, b1, f8, f8, i8, i8))"
    "(f8[:, ::1], i8[:, ::1], f8[:, ::1], f8[::1], f8[::1], b1, b1, f8[:, ::1], i8, f8[::1], f8[::1], f8[::1])",
    **_JIT,
)
def solve(  # pragma: no cover - compiled
    chain: _F8,
    topo: _I8,
    lim: _F8,
    opt: _F8,
    vec: _F8,
    full: bool,
    first: bool,
    starts: _F8,
    budget: int,
    q_best: _F8,
    state: _F8,
    buf: _F8,
) -> tuple[int, bool, float, float, int, int]:
    """A whole IK solve: the attempt from the warm start (when ``first``), then one per row of
    ``starts`` while unconverged and within ``budget`` iterations in all.

    Args:
        vec: (12 + 2 n) target position [m], target rotation (row-major), warm start, posture.
        starts: (k, n) candidate starts of further attempts (random draws within the sampling
            bounds), ``restart_candidates`` rows per attempt: it starts from the one of lowest cost.
        q_best: (n,) the best solution so far (out; in as well when not ``first``).
        state: (13) converged, cost, e2 (6), iterations, attempts run from ``starts``, status
            (0 ok, 1 non-finite target, 2 non-finite warm start), position error [m], orientation
            error [rad]; out, and in as well when not ``first``.
        buf: (work_size(nj, n)) scratch space.

    Returns:
        (status, converged, position error [m], orientation error [rad], iterations in all,
        attempts run from ``starts``); status 0 is ok, 1 a non-finite target, 2 a non-finite warm
        start (nothing was solved).
    """
    n = q_best.size
    w, e2, q, q_try = _work(buf, topo.shape[0] - 1, n)
    if first:
        state[9] = 0.0
        state[10] = 0.0
        for i in range(12 if full else 3):
            if not math.isfinite(vec[i]):
                state[10] = 1.0
                return 1, False, np.inf, np.inf, 0, 0
        for k in range(n):
            v = vec[12 + k]
            if not math.isfinite(v):
                state[10] = 2.0
                return 2, False, np.inf, np.inf, 0, 0
            q[k] = min(max(v, lim[0, k]), lim[1, k])
        conv, cost, its = _attempt(chain, topo, lim, opt, vec, full, q, budget, q_best, e2, w)
        state[0] = 1.0 if conv else 0.0
        state[1] = cost
        for i in range(6):
            state[2 + i] = e2[i]
        state[8] = its
    used = 0
    pick = int(opt[26])
    row = 0
    while state[0] == 0.0 and row + pick <= starts.shape[0] and state[8] < budget:
        # Each restart starts from the candidate nearest the target (FK only, no iteration spent).
        best_row, best_start = row, np.inf
        for r in range(row, row + pick):
            c = _start_cost(chain, topo, opt, vec, full, starts[r], w)
            if c < best_start:
                best_row, best_start = r, c
        row += pick
        for k in range(n):
            q[k] = starts[best_row, k]
        used += 1
        conv, cost, its = _attempt(chain, topo, lim, opt, vec, full, q, budget - int(state[8]), q_try, e2, w)
        state[8] += its
        if conv or cost < state[1]:
            state[0] = 1.0 if conv else 0.0
            state[1] = cost
            for i in range(6):
                state[2 + i] = e2[i]
            for k in range(n):
                q_best[k] = q_try[k]
    state[9] = used
    state[11] = math.sqrt(state[2] + state[3] + state[4])
    state[12] = math.sqrt(state[5] + state[6] + state[7]) if full else 0.0
    return 0, state[0] != 0.0, state[11], state[12], int(state[8]), used


@njit("void(f8[:, ::1], i8[:, ::1], f8[::1], f8[::1], f8[:, ::1])", **_JIT)
def fk_into(chain: _F8, topo: _I8, q: _F8, p_out: _F8, r_out: _F8) -> None:  # pragma: no cover - compiled
    """End-effector origin ``p_out`` (3,) [m] and rotation ``r_out`` (3, 3) at joints ``q``."""
    nj = topo.shape[0] - 1
    rw = np.empty((nj, 3, 3))
    pw = np.empty((nj, 3))
    _joints(chain, topo, q, rw, pw)
    _frame(chain, topo, rw, pw, r_out, p_out)


@njit("void(f8[:, ::1], i8[:, ::1], f8[::1], f8[:, ::1])", **_JIT)
def jacobian_into(chain: _F8, topo: _I8, q: _F8, jac: _F8) -> None:  # pragma: no cover - compiled
    """(6, n) LOCAL_WORLD_ALIGNED Jacobian of the end-effector frame at joints ``q`` into ``jac``."""
    nj = topo.shape[0] - 1
    rw = np.empty((nj, 3, 3))
    pw = np.empty((nj, 3))
    r_ee = np.empty((3, 3))
    p_ee = np.empty(3)
    _joints(chain, topo, q, rw, pw)
    _frame(chain, topo, rw, pw, r_ee, p_ee)
    _jacobian(chain, topo, rw, pw, p_ee, jac, 6)


@njit("void(f8[:, ::1], f8[::1])", **_JIT)
def log3_into(r: _F8, out: _F8) -> None:  # pragma: no cover - compiled
    """Rotation vector (axis * angle [rad]) of the rotation ``r`` (3, 3) into ``out`` (3,)."""
    _log3(r, out)


LOAD_SECONDS: float = time.perf_counter() - _T0
# The entry points (their callees, _attempt included, are compiled and cached inside them).
_KERNELS = (solve, fk_into, jacobian_into, log3_into)


def cache_hits() -> tuple[int, int]:
    """(signatures loaded from the on-disk cache, signatures compiled) in this process."""
    hits = sum(sum(k.stats.cache_hits.values()) for k in _KERNELS)
    misses = sum(sum(k.stats.cache_misses.values()) for k in _KERNELS)
    return hits, misses


def opt_vector(
    pos_weight: float,
    rot_weight: float,
    pos_tol: float,
    rot_tol: float,
    damping: float,
    singular_damping: float,
    singular_threshold: float,
    max_step: float,
    posture_gain: float,
    posture_step: float,
    stall_iters: int,
    max_iters: int,
    restart_candidates: int,
) -> NDArray[np.float64]:
    """The IK settings as the compiled solver reads them (see ``IKOptions`` for units)."""
    v = np.zeros(OPT_SIZE)
    w = np.array([pos_weight] * 3 + [rot_weight] * 3)
    v[0:6] = w
    v[6:12] = w * w
    v[12:18] = [pos_tol**-2] * 3 + [rot_tol**-2] * 3
    v[18:27] = (
        damping,
        singular_damping,
        singular_threshold,
        max_step,
        posture_gain,
        posture_step,
        stall_iters,
        max_iters,
        restart_candidates,
    )
    return v
