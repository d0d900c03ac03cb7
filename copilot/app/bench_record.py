"""``copilot bench record --load N`` and ``copilot bench soak --minutes N``: the recording run as a lab
uses it (the scripted scenario on the simulated setup, both MuJoCo cameras, the recorder on).

- :func:`run_record_load_bench`: the scenario recorded quiet, then beside ``load`` CPU hogs (as
  ``bench loop --load`` starts them), both in one JSON object with the targets of issue 35
  (:data:`TARGETS`) and whether each run met them.
- :func:`run_soak`: the scenario recorded once a minute for ``minutes`` minutes in one process,
  and per minute the process's resident memory, its open descriptors, the loop's rate and p99,
  dropped steps and missing frames; the summary says how much memory and how many descriptors
  grew after the first minute and how the last minute's p99 compares with the first's.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from copilot.app.bench_loop import CpuHogs
from copilot.app.run import run_headless
from copilot.config import CopilotConfig

__all__ = ["run_record_load_bench", "run_soak", "TARGETS", "SOAK_TARGETS", "record_run"]

# What a recording run beside the load must hold (issue 35, item 2).
TARGETS = {"hz_min": 995.0, "period_ms_p99_max": 1.3, "tracking_err_mm_p99_max": 3.0, "missing_frames_pct_max": 1.0}
# What a 30-minute soak must hold (issue 35, item 3).
SOAK_TARGETS = {"rss_growth_mb_max": 20.0, "fd_growth_max": 0, "dropped_max": 0, "p99_change_pct_max": 10.0}


def record_run(duration_s: float, cfg: CopilotConfig | None = None, root: str | Path | None = None) -> dict[str, Any]:
    """One scripted scenario of ``duration_s``, recorded with the simulated setup's cameras; its figures."""
    cfg = cfg or CopilotConfig()
    tmp = None if root is not None else tempfile.mkdtemp(prefix="copilot-bench-rec-")
    where = Path(root if root is not None else tmp)  # type: ignore[arg-type]
    try:
        _, stats = asyncio.run(run_headless(cfg, duration_s, scenario=True, record=where, log=lambda s: None))
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    c = stats["loops"]["control"]
    r = stats["recording"]
    cams = {cam["name"]: int(cam["missing_frames"]) for cam in r["cameras"]}
    samples = r["steps"] * max(1, len(cams))
    return {
        "duration_s": duration_s,
        "hz": c["hz"],
        "period_ms_p50": c["period_ms_p50"],
        "period_ms_p99": c["period_ms_p99"],
        "period_ms_max": c["period_ms_max"],
        "overruns": c["overruns"],
        "tracking_err_mm_p99": stats["tracking_err_mm_p99"],
        "realtime": c["realtime"],
        "steps_recorded": r["steps"],
        "steps_missed": r["missed"],
        "steps_dropped": r["dropped"],
        "missing_frames": cams,
        "missing_frames_pct": round(100.0 * sum(cams.values()) / samples, 2) if samples else 0.0,
        "demos": r["demos"],
        "clips": r["clips"],
        "recording_error": r["error"],
    }


def _meets(run: dict[str, Any]) -> dict[str, bool]:
    return {
        "hz": run["hz"] >= TARGETS["hz_min"],
        "period_ms_p99": run["period_ms_p99"] <= TARGETS["period_ms_p99_max"],
        "tracking_err_mm_p99": run["tracking_err_mm_p99"] <= TARGETS["tracking_err_mm_p99_max"],
        "missing_frames_pct": run["missing_frames_pct"] <= TARGETS["missing_frames_pct_max"],
    }


def run_record_load_bench(duration_s: float = 30.0, *, load: int = 2, cfg: CopilotConfig | None = None) -> dict[str, Any]:
    """The recorded scenario quiet, then beside ``load`` CPU hogs (0: quiet only); one dict."""
    out: dict[str, Any] = {"duration_s": duration_s, "load": load, "targets": TARGETS}
    quiet = record_run(duration_s, cfg)
    out["quiet"] = quiet | {"meets": _meets(quiet)}
    if load > 0:
        with CpuHogs(load) as hogs:
            t0 = time.monotonic()
            loaded = record_run(duration_s, cfg)
            wall = time.monotonic() - t0
            loaded["load"] = {"kind": "cpu_hogs", "processes": load, "hog_cpu_pct": round(100.0 * hogs.cpu_s() / wall, 1)}
        out["loaded"] = loaded | {"meets": _meets(loaded)}
    return out


def _rss_mb() -> float:
    """This process's resident memory [MB] (VmRSS; 0 where /proc cannot be read)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return round(int(line.split()[1]) / 1024.0, 2)
    except OSError:
        pass
    return 0.0


def _fds() -> int:
    """Open descriptors of this process (files, sockets, pipes, shared memory)."""
    try:
        return len(os.listdir("/proc/self/fd"))
    except OSError:
        return -1


def run_soak(
    minutes: int, *, cfg: CopilotConfig | None = None, minute_s: float = 60.0, progress: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """The recorded scenario once per ``minute_s`` for ``minutes`` rounds, in this process; per round
    the figures and the process's memory and descriptors after it, then the summary and targets."""
    rounds = []
    base = {"rss_mb": _rss_mb(), "fds": _fds()}
    with tempfile.TemporaryDirectory(prefix="copilot-soak-") as tmp:
        for i in range(minutes):
            run = record_run(minute_s, cfg, root=Path(tmp) / f"m{i:03d}")
            shutil.rmtree(Path(tmp) / f"m{i:03d}", ignore_errors=True)  # the disk is not what is soaked
            row = {
                "minute": i + 1,
                "rss_mb": _rss_mb(),
                "fds": _fds(),
                "hz": run["hz"],
                "period_ms_p99": run["period_ms_p99"],
                "overruns": run["overruns"],
                "steps_recorded": run["steps_recorded"],
                "steps_dropped": run["steps_dropped"],
                "missing_frames_pct": run["missing_frames_pct"],
                "recording_error": run["recording_error"],
            }
            rounds.append(row)
            if progress is not None:
                progress(
                    f"soak minute {i + 1}/{minutes}: rss {row['rss_mb']} MB, fds {row['fds']}, p99 {row['period_ms_p99']} ms"
                )
    first, last = rounds[0], rounds[-1]
    summary = {
        "rss_growth_mb_after_first": round(last["rss_mb"] - first["rss_mb"], 2),
        "fd_growth_after_first": last["fds"] - first["fds"],
        "dropped_total": sum(r["steps_dropped"] for r in rounds),
        "missing_frames_pct_mean": round(sum(r["missing_frames_pct"] for r in rounds) / len(rounds), 2),
        "p99_first_ms": first["period_ms_p99"],
        "p99_last_ms": last["period_ms_p99"],
        "p99_change_pct": round(100.0 * (last["period_ms_p99"] / first["period_ms_p99"] - 1.0), 1)
        if first["period_ms_p99"]
        else 0.0,
        "errors": [r["recording_error"] for r in rounds if r["recording_error"]],
    }
    meets = {
        "rss_growth": summary["rss_growth_mb_after_first"] <= SOAK_TARGETS["rss_growth_mb_max"],
        "fd_growth": summary["fd_growth_after_first"] <= SOAK_TARGETS["fd_growth_max"],
        "dropped": summary["dropped_total"] <= SOAK_TARGETS["dropped_max"],
        "p99_change": abs(summary["p99_change_pct"]) <= SOAK_TARGETS["p99_change_pct_max"],
    }
    return {
        "minutes": minutes,
        "minute_s": minute_s,
        "before": base,
        "per_minute": rounds,
        "summary": summary,
        "targets": SOAK_TARGETS,
        "meets": meets,
    }
