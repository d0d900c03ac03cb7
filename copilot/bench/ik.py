"""``copilot bench ik``: IK success, accuracy and time on any URDF.

Tracking: target = FK(q) for q uniform within the limits, warm start q + U(-0.05, 0.05) rad per
joint (what one control tick sees, with margin). Cold: start from the middle of the joint ranges,
at most 300 iterations in all, random restarts allowed. Success: within 0.1 mm and 0.1 deg.

Both modes time ``RobotModel.ik``, the call users make, on whichever solver the model runs
(``backend``: ``compiled``, or ``pinocchio`` with ``COPILOT_IK_BACKEND=pinocchio``). ``compile``
says what the compiled code cost this process before the first solve: ``load_s`` is the import of
``copilot.ik_compiled`` (numba's import plus compiling the kernels, or loading them from numba's
on-disk cache: ``cache_hits`` / ``compiled`` count the signatures each way), ``first_solve_us`` the
first solve after it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from copilot.bench import percentiles_us
from copilot.geometry import rotation_angle
from copilot.kinematics import IKOptions, RobotModel

__all__ = ["IKBenchConfig", "run_ik_bench"]

SUCCESS_POS_M = 1e-4
SUCCESS_ROT_RAD = np.deg2rad(0.1)


@dataclass(frozen=True, kw_only=True)
class IKBenchConfig:
    """Settings of the IK benchmark.

    Attributes:
        samples: targets per mode.
        noise: half-width of the uniform warm-start noise in tracking [rad].
        cold_budget: iteration cap of a cold solve over all restarts.
        seed: RNG seed of the target draws.
    """

    samples: int = 2000
    noise: float = 0.05
    cold_budget: int = 300
    seed: int = 0


def _errors(robot: RobotModel, q: np.ndarray, target_p: np.ndarray, target_r: np.ndarray) -> tuple[float, float]:
    pose = robot.fk(q)
    return float(np.linalg.norm(pose.position - target_p)), rotation_angle(pose.rotation, target_r)


def _mode(robot: RobotModel, cfg: IKBenchConfig, cold: bool) -> dict[str, float]:
    rng = np.random.default_rng(cfg.seed + int(cold))
    options = IKOptions()
    times, pos_errs, rot_errs, ok = [], [], [], 0
    middle = robot.limits.middle()
    for i in range(cfg.samples):
        q = robot.random_q(rng)
        target = robot.fk(q)
        if cold:
            t0 = time.perf_counter()
            res = robot.ik(target, middle, options, restarts=cfg.cold_budget, iter_budget=cfg.cold_budget, seed=i)
        else:
            q0 = q + rng.uniform(-cfg.noise, cfg.noise, robot.dof)
            t0 = time.perf_counter()
            res = robot.ik(target, q0, options)
        times.append(time.perf_counter() - t0)
        pe, re = _errors(robot, res.q, target.position, target.rotation)
        if not robot.limits.contains(res.q):
            raise AssertionError(f"IK returned a solution outside the joint limits: {res.q}")
        pos_errs.append(pe)
        rot_errs.append(re)
        ok += pe <= SUCCESS_POS_M and re <= SUCCESS_ROT_RAD
    p50, p99 = percentiles_us(times)
    return {
        "success_rate": round(ok / cfg.samples, 4),
        "pos_err_mm_p99": round(float(np.percentile(pos_errs, 99)) * 1e3, 4),
        "rot_err_deg_p99": round(float(np.rad2deg(np.percentile(rot_errs, 99))), 4),
        "time_us_p50": p50,
        "time_us_p99": p99,
    }


def run_ik_bench(urdf: str, ee_frame: str, cfg: IKBenchConfig | None = None) -> dict[str, object]:
    """Run both modes on one robot and return the benchmark's JSON object."""
    cfg = cfg or IKBenchConfig()
    robot = RobotModel(urdf, ee_frame)
    # One untimed warm-up solve so that first-call costs do not land in the p99 (it is reported).
    target = robot.fk(robot.limits.middle())
    t0 = time.perf_counter()
    robot.ik(target, robot.limits.middle())
    first_us = (time.perf_counter() - t0) * 1e6
    compile_info: dict[str, object] = {"first_solve_us": round(first_us, 1)}
    if robot.ik_backend == "compiled":
        import copilot.ik_compiled as compiled

        hits, misses = compiled.cache_hits()
        compile_info |= {"load_s": round(compiled.LOAD_SECONDS, 3), "cache_hits": hits, "compiled": misses}
    return {
        "robot": robot.name,
        "dof": robot.dof,
        "samples": cfg.samples,
        "backend": robot.ik_backend,
        "compile": compile_info,
        "tracking": _mode(robot, cfg, cold=False),
        "cold": _mode(robot, cfg, cold=True),
    }
