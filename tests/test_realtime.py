"""Real-time scheduling of the control loop and the physics, background work that yields, and the
collector kept out of the tick (copilot.realtime).

The refusal is simulated (``os.sched_setscheduler`` raising PermissionError, as it does without
root, CAP_SYS_NICE or an rtprio limit). Where this test run may use SCHED_FIFO (root), the policy
is read back from the kernel, in this process and in the physics child.
"""

from __future__ import annotations

import asyncio
import errno
import gc
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from copilot.config import CopilotConfig, LoopConfig, config_from_dict
from copilot.errors import ConfigError
from copilot.messages import now_ns
from copilot.realtime import (
    HOW_TO_GRANT,
    RealtimeRefused,
    RealtimeSection,
    SlackCollector,
    background_threads,
    cpu_plan,
    request_realtime,
)

RESET = getattr(os, "SCHED_RESET_ON_FORK", 0)


def _may_rt() -> bool:
    """Whether this process may use SCHED_FIFO (root, CAP_SYS_NICE or an rtprio limit)."""
    if os.geteuid() == 0:
        return True
    try:
        import resource

        return resource.getrlimit(resource.RLIMIT_RTPRIO)[0] > 0
    except (ImportError, AttributeError, OSError):
        return False


needs_rt = pytest.mark.skipif(not _may_rt(), reason="SCHED_FIFO is not permitted for this user")


def _refuse(*args: object) -> None:
    raise PermissionError(errno.EPERM, os.strerror(errno.EPERM))


def _policy(pid: int = 0) -> int:
    return os.sched_getscheduler(pid) & ~RESET


# ------------------------------------------------------------------------------ the refusal
def test_auto_falls_back_with_one_warning_line_naming_the_fix(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(os, "sched_setscheduler", _refuse)
    monkeypatch.setattr("copilot.realtime._WARNED", set())
    before = _policy()
    lines: list[str] = []
    status = request_realtime("auto", 50, what="control loop", warn=lines.append)
    again = request_realtime("auto", 50, what="control loop", warn=lines.append)
    assert status.realtime is False and again.realtime is False
    assert "SCHED_FIFO refused" in (status.reason or "")
    assert len(lines) == 1 and "\n" not in lines[0]  # once per process, one line
    assert lines[0].startswith("control loop: SCHED_FIFO refused") and HOW_TO_GRANT in lines[0]
    assert "limits.conf" in lines[0] and "CAP_SYS_NICE" in lines[0]
    assert _policy() == before


def test_required_raises_with_the_how_to(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(os, "sched_setscheduler", _refuse)
    with pytest.raises(RealtimeRefused) as err:
        request_realtime("required", 50, warn=None)
    assert isinstance(err.value, ConfigError)
    assert "required" in str(err.value) and "rtprio" in str(err.value)


def test_off_asks_for_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    called: list[object] = []
    monkeypatch.setattr(os, "sched_setscheduler", lambda *a: called.append(a))
    status = request_realtime("off", 50, warn=lambda line: called.append(line))
    assert called == [] and status.reason == "off" and status.realtime is False


def test_bad_settings_are_config_errors() -> None:
    for kwargs in (
        {"realtime": "yes"},
        {"priority": 0},
        {"priority": 100},
        {"priority": True},
        {"affinity": "all"},
        {"mlockall": "yes"},
    ):
        with pytest.raises(ConfigError):
            LoopConfig(**kwargs)  # type: ignore[arg-type]
    cfg = config_from_dict({"loops": {"realtime": "required", "priority": 70, "mlockall": True}})
    assert (cfg.loops.realtime, cfg.loops.priority, cfg.loops.mlockall) == ("required", 70, True)
    with pytest.raises(ConfigError, match=r"\[loops\] realtime"):
        config_from_dict({"loops": {"realtime": "always"}}, "x.toml")


def test_cpu_plan_pins_only_where_cores_are_spare() -> None:
    assert cpu_plan("auto", (0, 1)) == cpu_plan("auto", (0, 1, 2)) == cpu_plan("off", tuple(range(8)))
    assert cpu_plan("auto", (0, 1)).control == ()
    plan = cpu_plan("auto", tuple(range(8)))
    assert plan.control == (7,) and plan.physics == (6,) and plan.background == tuple(range(6))
    assert 1 <= background_threads() <= max(1, len(os.sched_getaffinity(0)) - 1)
    assert background_threads(64) == background_threads() and background_threads(1) == 1


def test_a_controller_run_reports_the_refusal_in_its_stats(monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    from copilot.app.run import run_headless

    monkeypatch.setattr(os, "sched_setscheduler", _refuse)
    monkeypatch.setattr("copilot.realtime._WARNED", set())
    cfg = replace(CopilotConfig(), follower=replace(CopilotConfig().follower, driver="kinematic"))
    _, stats = asyncio.run(run_headless(cfg, 0.5, scenario=False, log=lambda s: None))
    assert stats["loops"]["control"]["realtime"] is False
    assert stats["realtime"]["control"]["realtime"] is False
    assert "refused" in stats["realtime"]["control"]["reason"]
    warnings = [ln for ln in capsys.readouterr().err.splitlines() if "SCHED_FIFO" in ln]
    assert len(warnings) == 1 and warnings[0].startswith("copilot: warning: control loop: SCHED_FIFO refused")


def test_required_refusal_stops_the_run_before_any_tick(monkeypatch: pytest.MonkeyPatch) -> None:
    from copilot.app.session import build_session

    monkeypatch.setattr(os, "sched_setscheduler", _refuse)
    base = CopilotConfig()
    cfg = replace(base, follower=replace(base.follower, driver="kinematic"), loops=replace(base.loops, realtime="required"))
    session = build_session(cfg)
    with pytest.raises(RealtimeRefused):
        asyncio.run(session.controller.run(1.0))
    assert session.controller.meters["control"].ticks == 0
    assert not session.controller.follower.connected


# ------------------------------------------------------------------------------ granted (root)
@needs_rt
def test_the_section_gives_sched_fifo_and_puts_the_policy_back() -> None:
    before, prio = _policy(), os.sched_getparam(0).sched_priority
    with RealtimeSection("required", 41) as status:
        assert status.realtime and status.policy == "fifo" and status.priority == 41
        assert _policy() == os.SCHED_FIFO and os.sched_getparam(0).sched_priority == 41
        # Reset on fork: a thread started now runs at the normal policy.
        import threading

        seen: list[int] = []
        t = threading.Thread(target=lambda: seen.append(_policy()))
        t.start()
        t.join()
        assert seen == [os.SCHED_OTHER]
    assert _policy() == before and os.sched_getparam(0).sched_priority == prio


@needs_rt
def test_the_control_loop_thread_runs_sched_fifo_during_a_run() -> None:
    from copilot.app.run import run_headless

    seen: list[tuple[int, int]] = []

    async def probe(session) -> None:  # on the event loop's thread, which runs the control loop
        c = session.controller
        deadline = time.monotonic() + 10.0
        while c.meters["control"].ticks < 50 and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        seen.append((_policy(), os.sched_getparam(0).sched_priority))

    base = CopilotConfig()
    cfg = replace(base, follower=replace(base.follower, driver="kinematic"), loops=replace(base.loops, priority=45))
    before = _policy()
    _, stats = asyncio.run(run_headless(cfg, 1.0, scenario=False, log=lambda s: None, extra=probe))
    assert seen == [(os.SCHED_FIFO, 45)]
    assert stats["loops"]["control"]["realtime"] is True and stats["realtime"]["control"]["priority"] == 45
    assert _policy() == before  # restored once the run is over


@needs_rt
def test_the_physics_process_steps_at_sched_fifo() -> None:
    pytest.importorskip("mujoco")
    from sim.mujoco_follower import MujocoFollower
    from sim.mujoco_scene import SceneConfig
    from tests.conftest import robot

    follower = MujocoFollower(robot("panda"), scene=SceneConfig(table_top_z=-0.5), scheduling="required", priority=43)

    async def scenario() -> tuple[int, int]:
        await follower.connect()
        try:
            pid = follower.process.pid  # type: ignore[union-attr]
            return _policy(pid), os.sched_getparam(pid).sched_priority  # its main thread steps
        finally:
            await follower.close()

    assert asyncio.run(scenario()) == (os.SCHED_FIFO, 43)
    status = follower.realtime_status
    assert status is not None and status.realtime and status.priority == 43


# ------------------------------------------------------------------------------ yielding
def test_background_work_yields_batch_and_niced() -> None:
    code = (
        "import os; from copilot.realtime import yield_background; n = os.nice(0); "
        "got = yield_background(7, policy='batch'); "
        "print(os.sched_getscheduler(0), os.nice(0) - n, got['policy'])"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=Path(__file__).resolve().parents[1],
        check=True,
    ).stdout.split()
    assert out == [str(os.SCHED_BATCH), "7", "batch"]


def test_the_benchmark_finetune_trains_in_a_yielding_process(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    from policy.finetune import BackgroundFinetune

    ft = BackgroundFinetune(tmp_path, steps=100_000, nice=6)
    with ft:
        pid = ft._proc.pid  # type: ignore[union-attr]
        assert _policy(pid) == os.SCHED_BATCH
        assert os.getpriority(os.PRIO_PROCESS, pid) - os.getpriority(os.PRIO_PROCESS, 0) >= 6
        deadline = time.monotonic() + 120.0
        while ft.steps_done() < 10 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert ft.steps_done() >= 10, ft.error
    assert ft._proc is None


# ------------------------------------------------------------------------------ the collector
def test_the_collector_runs_only_in_the_slack() -> None:
    enabled = gc.isenabled()
    c = SlackCollector(margin_ns=200_000, force_after=5)
    c.start()
    try:
        assert not gc.isenabled()
        threshold = gc.get_threshold()[0]
        junk = []
        for _ in range(threshold + 50):  # cycles only the collector frees
            a: list = []
            a.append(a)
            junk.append(a)
        del junk, a
        now = now_ns()
        assert c.after(now, now + 100_000) == -1  # due, but the deadline is too close
        assert c.collections == [0, 0, 0]
        assert c.after(now, now + 5_000_000) == 0 and c.collections[0] == 1
        assert gc.get_count()[0] < threshold
        # A due collection that never finds slack is forced after force_after ticks.
        for _ in range(2 * threshold):
            b: list = []
            b.append(b)
        assert gc.get_count()[0] > threshold
        results = [c.after(now, now) for _ in range(5)]
        assert results[:4] == [-1] * 4 and results[4] == 0 and c.forced == 1
    finally:
        c.stop()
    assert gc.isenabled() == enabled


# ------------------------------------------------------------------------------ the benchmark
def test_bench_loop_reports_quiet_and_loaded_in_one_object() -> None:
    from copilot.app.bench_loop import CpuHogs, process_cpu_s, run_loop_bench_pair

    base = CopilotConfig()
    cfg = replace(base, follower=replace(base.follower, driver="kinematic"))
    out = run_loop_bench_pair(0.5, load=1, cfg=cfg)
    keys = {"hz", "period_ms_p50", "period_ms_p99", "period_ms_max", "overruns", "realtime"}
    assert keys <= set(out["quiet"]) and keys <= set(out["loaded"])
    assert out["loaded"]["load"]["kind"] == "cpu_hogs" and out["loaded"]["load"]["processes"] == 1
    assert out["quiet"]["hz"] > 0 and out["loaded"]["hz"] > 0
    assert isinstance(out["loaded"]["realtime"], bool)
    # The hogs really spin, and are gone afterwards (the conftest checks for leaked children too).
    with CpuHogs(1) as hogs:
        deadline = time.monotonic() + 30.0
        while hogs.cpu_s() < 0.05 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert hogs.cpu_s() >= 0.05
        pid = hogs._procs[0].pid
    assert process_cpu_s(pid) == 0.0  # no such process any more
