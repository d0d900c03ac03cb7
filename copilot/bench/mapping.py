"""``copilot bench mapping``: one full teleop-and-mirror tick for the default pair.

The reference leader's handle moves along a smooth closed path at about 0.2 m/s, sampled at 1 kHz,
with a slowly turning IMU orientation. Each tick runs, as the controller does: leader FK, the map,
follower IK (tracking, warm-started), follower FK, the inverse map, leader IK (the mirror). The
round trip is the distance between the leader's handle and where the mirror puts it back.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import cast

import numpy as np

from copilot.bench import percentiles_us
from copilot.kinematics import RobotModel, reference_leader_urdf
from copilot.mapping import LeaderFollowerMap, OrientationMap, WorkspaceMap
from copilot.pipeline import KinematicPipeline

__all__ = ["MappingBenchConfig", "run_mapping_bench", "default_pipeline"]

# A comfortable leader pose (handle forward and up) and the Franka "ready" pose.
LEADER_HOME = np.array([0.0, 0.3, -0.5])
PANDA_HOME = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])


@dataclass(frozen=True, kw_only=True)
class MappingBenchConfig:
    """Settings of the mapping benchmark.

    Attributes:
        ticks: number of 1 ms ticks timed.
        alpha: workspace scale [-].
        amplitude: half-size of the handle's path [m].
        speed: handle speed along the path [m/s].
        seed: RNG seed for the IMU wobble.
    """

    ticks: int = 5000
    alpha: float = 2.0
    amplitude: float = 0.04
    speed: float = 0.2
    seed: int = 0


def default_pipeline(alpha: float = 2.0) -> tuple[KinematicPipeline, np.ndarray, np.ndarray]:
    """The reference leader driving the Panda, centred at both home poses; with the two home q."""
    leader = RobotModel(reference_leader_urdf(), "handle")
    panda = RobotModel("panda_description/urdf/panda.urdf", "panda_hand")
    c_l = leader.fk(LEADER_HOME).position
    home = panda.fk(PANDA_HOME)
    position = WorkspaceMap(alpha=alpha, c_l=c_l, c_t=home.position)
    orientation = OrientationMap().anchored(np.eye(3), home.rotation)
    mapping = LeaderFollowerMap(position=position, orientation=orientation)
    return KinematicPipeline(leader, panda, mapping), LEADER_HOME.copy(), PANDA_HOME.copy()


def _path(cfg: MappingBenchConfig, c: np.ndarray, n: int) -> np.ndarray:
    """A Lissajous figure in the leader workspace, traversed at about ``cfg.speed``."""
    a = cfg.amplitude
    # Arc length of one period of (a sin t, a sin 2t, a/2 sin 3t) is about 6.9 a.
    period_s = 6.9 * a / cfg.speed
    t = np.arange(n) * 1e-3 * 2 * np.pi / period_s
    return cast(np.ndarray, c + np.stack([a * np.sin(t), a * np.sin(2 * t), 0.5 * a * np.sin(3 * t)], axis=1))


def _imu(n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """A handle orientation that turns slowly (+-0.3 rad about a wandering axis)."""
    import pinocchio as pin

    axis = rng.normal(size=3)
    out = []
    for k in range(n):
        w = 0.3 * np.sin(2 * np.pi * k / 4000.0) * axis / np.linalg.norm(axis)
        out.append(pin.exp3(w))
    return out


def run_mapping_bench(cfg: MappingBenchConfig | None = None) -> dict[str, object]:
    """Time ``cfg.ticks`` full ticks and return the benchmark's JSON object."""
    cfg = cfg or MappingBenchConfig()
    pipe, q_l, q_f = default_pipeline(cfg.alpha)
    rng = np.random.default_rng(cfg.seed)
    # Where the hand is on each tick: IK of the path on the leader (not timed; the device gives q_l).
    hand = _path(cfg, pipe.leader.fk(q_l).position, cfg.ticks)
    leader_qs = []
    for p in hand:
        q_l = pipe.leader.ik_position(p, q_l).q
        leader_qs.append(q_l)
    imu = _imu(cfg.ticks, rng)
    times, roundtrip, unconverged = [], [], 0
    q_mirror = leader_qs[0]
    for k in range(cfg.ticks):
        t0 = time.perf_counter()
        _, res = pipe.teleop(leader_qs[k], imu[k], q_f)
        mirror = pipe.mirror(res.q, q_mirror)
        times.append(time.perf_counter() - t0)
        q_f, q_mirror = res.q, mirror.ik.q
        unconverged += not res.converged
        back = pipe.leader.fk(q_mirror).position
        roundtrip.append(np.linalg.norm(back - pipe.leader.fk(leader_qs[k]).position))
    p50, p99 = percentiles_us(times)
    return {
        "leader": pipe.leader.name,
        "follower": pipe.follower.name,
        "backend": pipe.follower.ik_backend,
        "ticks": cfg.ticks,
        "alpha": cfg.alpha,
        "tick_us_p50": p50,
        "tick_us_p99": p99,
        "roundtrip_mm_p50": round(float(np.percentile(roundtrip, 50)) * 1e3, 6),
        "roundtrip_mm_p99": round(float(np.percentile(roundtrip, 99)) * 1e3, 6),
        "follower_ik_unconverged": unconverged,
    }
