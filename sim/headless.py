"""``copilot run --sim --headless``: the controller on simulated devices through a scenario.

The scenario exercises everything the controller does: teleop along a trajectory, an alpha change
from 2.0 to 0.5 in mid-motion, a hand-back to POLICY, a takeover back to TELEOP, a stop (HOLD) and a
resume. Its statistics (``--stats-json``) are the figures the controller reports about itself.
"""

from __future__ import annotations

import asyncio
import gc
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Awaitable, Callable

import numpy as np

from copilot.config import CopilotConfig
from copilot.controller import Controller
from copilot.kinematics import RobotModel, reference_leader_urdf
from copilot.messages import OperatorAction
from copilot.policy import make_policy
from copilot.registry import make_follower, make_leader
from sim.leader import ScriptedHand

__all__ = ["Session", "build_session", "scenario_steps", "run_headless", "run_stats"]


@dataclass
class Session:
    """A controller wired to simulated devices, with the scripted hand that moves the leader."""

    controller: Controller
    hand: ScriptedHand


def build_session(cfg: CopilotConfig, *, hand: ScriptedHand | None = None, stats_window: int = 20_000) -> Session:
    """Models, devices, policy and controller for ``cfg`` (simulated leader and follower)."""
    leader_model = RobotModel(cfg.leader.urdf or reference_leader_urdf(), cfg.leader.ee_frame)
    follower_model = RobotModel(cfg.follower.urdf, cfg.follower.ee_frame)
    hand = hand or ScriptedHand(speed=0.2)
    leader = make_leader(cfg, leader_model, operator=hand)
    follower = make_follower(cfg, follower_model)
    kwargs = {"checkpoint": cfg.policy.checkpoint} if cfg.policy.kind == "act" else {}
    policy = make_policy(cfg.policy.kind, **kwargs)
    controller = Controller(
        cfg,
        leader=leader,
        follower=follower,
        leader_model=leader_model,
        follower_model=follower_model,
        policy=policy,
        stats_window=stats_window,
    )
    return Session(controller, hand)


Step = tuple[float, str, Callable[[Session], None]]


def scenario_steps(duration_s: float) -> list[Step]:
    """The scripted run, with times scaled to ``duration_s`` (designed for 10 s)."""
    k = duration_s / 10.0

    def op(action: OperatorAction, value: float | None = None) -> Callable[[Session], None]:
        return lambda s: s.controller.send(action, value, origin="scenario")

    def hand(engaged: bool, action: OperatorAction) -> Callable[[Session], None]:
        def f(s: Session) -> None:
            s.hand.engage(engaged)
            s.controller.send(action, origin="scenario")

        return f

    return [
        (0.05 * k, "resume into TELEOP", op(OperatorAction.RESUME)),
        (2.5 * k, "alpha 2.0 -> 0.5 in mid-motion", op(OperatorAction.SET_ALPHA, 0.5)),
        (4.0 * k, "hand back to POLICY", hand(False, OperatorAction.HAND_BACK)),
        (6.0 * k, "take over to TELEOP", hand(True, OperatorAction.TAKE_OVER)),
        (7.5 * k, "stop (HOLD)", op(OperatorAction.HOLD)),
        (8.5 * k, "resume", op(OperatorAction.RESUME)),
    ]


async def _play(session: Session, steps: list[Step], log: Callable[[str], None]) -> None:
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    for t, label, action in steps:
        await asyncio.sleep(max(0.0, t0 + t - loop.time()))
        log(f"[{t:6.2f} s] {label}")
        action(session)


def _pct(values: np.ndarray, q: float, scale: float) -> float:
    return round(float(np.percentile(values, q)) * scale, 4) if values.size else 0.0


def run_stats(controller: Controller) -> dict[str, Any]:
    """The run statistics in the documented layout."""
    m = controller.metrics
    loops = {}
    for name, meter in controller.meters.items():
        st = meter.stats()
        loops[name] = {
            "hz": round(meter.rate_since_start(), 2),
            "period_ms_p50": round(st.period_ms_p50, 4),
            "period_ms_p99": round(st.period_ms_p99, 4),
            "period_ms_max": round(st.period_ms_max, 4),
            "overruns": st.overruns,
            "ticks": st.ticks,
            "work_ms_p99": round(st.work_ms_p99, 4),
        }
    mapping = m.mapping_ns.values()
    latency = m.latency_ns.values()
    tracking = m.tracking_m.values()
    return {
        "loops": loops,
        "mapping_us_p50": _pct(mapping, 50, 1e-3),
        "mapping_us_p99": _pct(mapping, 99, 1e-3),
        "latency_ms_p99": _pct(latency, 99, 1e-6),
        "tracking_err_mm_p50": _pct(tracking, 50, 1e3),
        "tracking_err_mm_p99": _pct(tracking, 99, 1e3),
        "switches": [
            {
                "from": s.previous.value,
                "to": s.mode.value,
                "t_s": round(s.t_s, 3),
                "max_joint_step_rad": round(s.max_joint_step_rad, 6),
                "ee_jump_mm": round(s.ee_jump_mm, 4),
                "reason": s.reason,
            }
            for s in m.switches
        ],
        "alpha_changes": [
            {"from": a.previous, "to": a.alpha, "t_s": round(a.t_s, 3), "target_jump_mm": a.target_jump_mm}
            for a in m.alpha_changes
        ],
        "holds": [{"reason": r, "t_s": round(t, 3)} for r, t in m.holds],
        "faults": [{"source": s, "reason": r, "t_s": round(t, 3)} for s, r, t in m.faults],
        "devices": {"leader": controller.leader.counters, "follower": controller.follower.counters},
        "policy": {"name": controller.runner.policy.name, "queries": controller.runner.queries, "errors": controller.runner.errors},
    }


async def run_headless(
    cfg: CopilotConfig,
    duration_s: float = 10.0,
    *,
    scenario: bool = True,
    log: Callable[[str], None] = print,
    extra: Callable[[Session], Awaitable[None]] | None = None,
) -> tuple[Session, dict[str, Any]]:
    """Run the controller for ``duration_s`` (with the scenario) and return its statistics."""
    window = int(cfg.loops.control_hz * (duration_s + 5))
    session = build_session(cfg, stats_window=window)
    tasks = []
    # The collector's pauses are the largest source of missed ticks; freeze what set-up allocated.
    gc.collect()
    gc.freeze()
    if scenario:
        tasks.append(asyncio.create_task(_play(session, scenario_steps(duration_s), log)))
    else:
        session.controller.send(OperatorAction.RESUME, origin="headless")
    if extra is not None:
        tasks.append(asyncio.create_task(extra(session)))
    try:
        await session.controller.run(duration_s)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        gc.unfreeze()
    return session, run_stats(session.controller)


def write_stats(stats: dict[str, Any], path: str | Path) -> None:
    """Write the statistics as JSON."""
    Path(path).write_text(json.dumps(stats, indent=2) + "\n")
