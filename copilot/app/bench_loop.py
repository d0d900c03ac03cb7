"""``copilot bench loop``: the control loop at 1 kHz on the simulated devices, teleop only.

With ``load`` > 0 the loop runs twice, quiet and then beside ``load`` CPU-hog processes (at the
normal priority, as any other program on the machine); with ``during_finetune`` the second run
has a real fine-tune beside it instead (:class:`policy.finetune.BackgroundFinetune`, yielding as
a live fine-tune does). Both runs are reported in one JSON object (``quiet``, ``loaded``).
"""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import tempfile
import time
from typing import Any, cast

from copilot.app.run import run_headless
from copilot.config import CopilotConfig

__all__ = ["run_loop_bench", "run_loop_bench_pair", "CpuHogs"]

HOG = "while True: pass"


def run_loop_bench(duration_s: float = 10.0, cfg: CopilotConfig | None = None) -> dict[str, Any]:
    """Run the controller in TELEOP for ``duration_s`` and report the control loop's figures."""
    cfg = cfg or CopilotConfig()
    _, stats = asyncio.run(run_headless(cfg, duration_s, scenario=False, log=lambda s: None))
    c = stats["loops"]["control"]
    rt = stats["realtime"]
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
        "realtime": c["realtime"],
        "physics_realtime": bool(rt["physics"] and rt["physics"]["realtime"]),
        "gc": rt["gc"],
    }


class CpuHogs:
    """``n`` processes that spin at the normal priority until closed (a context manager)."""

    def __init__(self, n: int) -> None:
        self.n = n
        self._procs: list[subprocess.Popen[bytes]] = []

    def __enter__(self) -> CpuHogs:
        for _ in range(self.n):
            self._procs.append(subprocess.Popen([sys.executable, "-c", HOG], stdin=subprocess.DEVNULL))
        return self

    def __exit__(self, *exc: object) -> None:
        for p in self._procs:
            p.kill()
        for p in self._procs:
            p.wait(10.0)
        self._procs.clear()

    def cpu_s(self) -> float:
        """CPU time the hogs have used so far [s] (from /proc; 0 where it cannot be read)."""
        return sum(process_cpu_s(p.pid) for p in self._procs)


def process_cpu_s(pid: int | None) -> float:
    """CPU time process ``pid`` has used, all its threads [s] (from /proc; 0 where it cannot be read)."""
    if pid is None:
        return 0.0
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime
    except (OSError, IndexError, ValueError):
        return 0.0


def run_loop_bench_pair(
    duration_s: float = 10.0, *, load: int = 0, during_finetune: bool = False, cfg: CopilotConfig | None = None
) -> dict[str, Any]:
    """The loop quiet, then under ``load`` CPU hogs or beside a real fine-tune; both in one dict."""
    cfg = cfg or CopilotConfig()
    out: dict[str, Any] = {"duration_s": duration_s, "realtime_mode": cfg.loops.realtime}
    out["quiet"] = run_loop_bench(duration_s, cfg)
    if during_finetune:
        from policy.finetune import BackgroundFinetune

        with tempfile.TemporaryDirectory(prefix="copilot-bench-ft-") as tmp:
            ft = BackgroundFinetune(tmp)
            with ft:
                before, cpu0 = ft.steps_done(), process_cpu_s(ft.pid)
                t0 = time.monotonic()
                loaded = run_loop_bench(duration_s, cfg)
                wall = time.monotonic() - t0
                steps = ft.steps_done() - before
                loaded["load"] = {
                    "kind": "finetune",
                    "finetune_steps": steps,
                    "finetune_steps_per_s": round(steps / wall, 2),
                    "finetune_cpu_pct": round(100.0 * (process_cpu_s(ft.pid) - cpu0) / wall, 1),
                    "finetune_error": ft.error,
                }
    elif load > 0:
        with CpuHogs(load) as hogs:
            t0 = time.monotonic()
            loaded = run_loop_bench(duration_s, cfg)
            wall = time.monotonic() - t0
            loaded["load"] = {
                "kind": "cpu_hogs",
                "processes": load,
                "hog_cpu_pct": round(100.0 * hogs.cpu_s() / wall, 1) if wall > 0 else 0.0,
            }
    else:
        return cast("dict[str, Any]", out["quiet"]) | {"realtime_mode": cfg.loops.realtime}
    out["loaded"] = loaded
    return out
