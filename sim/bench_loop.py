"""``copilot bench loop``: the control loop at 1 kHz on the simulated devices, teleop only."""

from __future__ import annotations

import asyncio
from typing import Any

from copilot.config import CopilotConfig
from sim.headless import run_headless

__all__ = ["run_loop_bench"]


def run_loop_bench(duration_s: float = 10.0, cfg: CopilotConfig | None = None) -> dict[str, Any]:
    """Run the controller in TELEOP for ``duration_s`` and report the control loop's figures."""
    cfg = cfg or CopilotConfig()
    _, stats = asyncio.run(run_headless(cfg, duration_s, scenario=False, log=lambda s: None))
    c = stats["loops"]["control"]
    return {
        "duration_s": duration_s,
        "hz": c["hz"],
        "period_ms_p50": c["period_ms_p50"],
        "period_ms_p99": c["period_ms_p99"],
        "period_ms_max": c["period_ms_max"],
        "overruns": c["overruns"],
        "work_ms_p99": c["work_ms_p99"],
        "latency_ms_p99": stats["latency_ms_p99"],
        "tracking_err_mm_p99": stats["tracking_err_mm_p99"],
    }
