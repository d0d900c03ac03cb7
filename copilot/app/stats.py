"""The figures a run reports about itself (``copilot run --stats-json``), in one documented layout."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from copilot.controller import Controller
from copilot.jsonio import write_json

__all__ = ["run_stats", "write_stats", "LEADER_LINK_COUNTERS"]

LEADER_LINK_COUNTERS = ("frames_ok", "frames_bad_crc", "bytes_skipped", "seq_gaps", "reconnects")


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
    rt = controller.realtime
    physics = getattr(controller.follower, "realtime_status", None)
    loops["control"]["realtime"] = bool(rt is not None and rt.realtime)
    mapping = m.mapping_ns.values()
    latency = m.latency_ns.values()
    tracking = m.tracking_m.values()
    return {
        "loops": loops,
        # How the OS schedules the loop and the physics it reads (copilot.realtime); gc: the
        # collections made in the control loop's slack.
        "realtime": {
            "control": None if rt is None else rt.as_dict(),
            "physics": None if physics is None else physics.as_dict(),
            "gc": controller.gc.as_dict(),
        },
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
        # The leader link's health in one fixed layout (zeros for a leader without a link).
        "leader": {k: int(controller.leader.counters.get(k, 0)) for k in LEADER_LINK_COUNTERS},
        "policy": {
            "name": controller.runner.policy.name,
            "queries": controller.runner.queries,
            "errors": controller.runner.errors,
            "last_error": controller.runner.last_error or None,
        },
        # The live fine-tune's last word (None: none ran): its state and what it said.
        "finetune": None if (ft := controller.bus.finetune.latest()) is None else {"state": ft.state, "message": ft.message},
    }


def write_stats(stats: dict[str, Any], path: str | Path) -> None:
    """Write the statistics as strict JSON (non-finite figures as null), atomically."""
    write_json(path, stats)
