"""The Franka driver with its RT loop in a process of its own, on the fake pylibfranka.

The RT process builds the fake from ``"sim.emulators.franka:FakeFranka"`` and JSON keyword
arguments; faults are scripted through them (``reflexes``, ``connection_lost_at``, ``reachable``,
``realtime_kernel``), since a test cannot reach the object in the other process. The Hand's own
process builds another fake from the same spec and drives its ``FakeGripper``. Timing bounds are
loose: the test machine is small and loaded.
"""

from __future__ import annotations

import asyncio
import multiprocessing
import os
import signal
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from copilot.config import CopilotConfig, FollowerConfig, load_config
from copilot.errors import ConfigError, ConnectionLost, DeviceError, DriverUnavailable
from copilot.messages import FollowerCommand, FollowerState, Source
from copilot.registry import make_follower
from drivers.franka.config import FrankaConfig
from drivers.franka.gripper import GripperStatus
from drivers.franka.process import LOST_AFTER_S, SILENT_S, BackendSpec, FrankaProcessFollower
from drivers.franka.robot import FrankaFollower
from sim.emulators.franka import FakeFranka
from tests.conftest import robot

ROOT = Path(__file__).resolve().parents[1]
HOME = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])
TARGET = HOME + np.array([0.15, 0.1, -0.1, 0.15, 0.2, -0.15, 0.2])
FAKE = "sim.emulators.franka:FakeFranka"


def make(cfg: FrankaConfig | None = None, watchdog_s: float = 0.05, **fake: Any) -> FrankaProcessFollower:
    cfg = cfg or FrankaConfig(ip="172.16.0.2", gripper=False)
    return FrankaProcessFollower(
        robot("panda"), cfg, backend=FAKE, backend_kwargs={"q0": HOME.tolist(), **fake}, watchdog_s=watchdog_s
    )


def cmd(q: np.ndarray, gripper: float = 0.0, source: Source = Source.HUMAN) -> FollowerCommand:
    return FollowerCommand(time.monotonic_ns(), np.asarray(q, dtype=np.float64), gripper, source)


async def stream(
    f: FrankaProcessFollower,
    q: np.ndarray | Callable[[float], np.ndarray],
    seconds: float,
    source: Source = Source.HUMAN,
    faults: list[str] | None = None,
    until: Callable[[], bool] | None = None,
    gripper: float = 0.0,
) -> FollowerState:
    """Command every ~2 ms for ``seconds`` (or until ``until()``); collects the faults read."""
    t0 = time.monotonic()
    while (t := time.monotonic() - t0) < seconds and not (until is not None and until()):
        await f.command(cmd(q(t) if callable(q) else q, gripper=gripper, source=source))
        s = await f.read()
        if faults is not None and s.fault:
            faults.append(s.fault)
        await asyncio.sleep(0.002)
    return await f.read()


async def until(pred: Callable[[], bool], timeout: float, what: str) -> None:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        await asyncio.sleep(0.005)


def run(main: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(main())


def alive_children() -> list[str]:
    return [p.name for p in multiprocessing.active_children()]


# -------------------------------------------------------------------------- the basics
def test_connects_tracks_a_command_and_reports_the_state() -> None:
    async def main() -> None:
        f = make(FrankaConfig(ip="x", gripper_speed=0.2))
        assert f.process is None  # constructing touched nothing
        await f.connect()
        try:
            proc = f.process
            assert proc is not None and proc.is_alive() and proc.pid != os.getpid()
            s0 = await f.read()
            assert s0.fault is None and s0.ee_force is not None and s0.ee_force.shape == (3,)
            np.testing.assert_allclose(s0.q, HOME, atol=1e-9)
            t0 = time.monotonic()
            while time.monotonic() - t0 < 1.2:
                await f.command(cmd(TARGET, gripper=0.5))
                await asyncio.sleep(0.002)
            s = await f.read()
            assert np.max(np.abs(s.q - TARGET)) < 1e-3, s.q - TARGET
            assert s.t_ns > s0.t_ns and not s.q.flags.writeable
            await until(lambda: abs((f.last_state or s).gripper - 0.5) < 0.01, 10.0, "the fingers at half")
            c = f.counters
            assert c["cycles"] > 500 and c["reflexes"] == 0 and c["permanent_fault"] == 0, c
            assert c["commands"] > 100 and c["gripper_commands"] == 1 and f.fault is None
        finally:
            await f.close()
        assert f.finished_cleanly and f.process is not None and f.process.exitcode == 0
        with pytest.raises(DeviceError, match="before connect"):
            await f.read()

    run(main)


def test_a_stale_command_makes_the_rt_process_hold() -> None:
    """The watchdog judges the parent's arrival stamps in the child: one monotonic clock."""

    async def main() -> None:
        f = make(watchdog_s=0.15)
        await f.connect()
        try:
            await stream(f, lambda t: HOME + 0.3 * t, 0.5)
            holds = f.counters["stale_holds"]
            q_last = (await f.read()).q.copy()
            await until(lambda: f.counters["stale_holds"] == holds + 1, 5.0, "the hold")
            await asyncio.sleep(0.6)
            s1 = await f.read()
            await asyncio.sleep(0.3)
            s2 = await f.read()
            assert np.max(np.abs(s2.q - s1.q)) < 1e-6 and np.max(np.abs(s2.dq)) < 1e-3
            assert np.max(np.abs(s2.q - q_last)) < 0.05  # near where the stream stopped
            s = await stream(f, TARGET, 1.0)
            assert np.max(np.abs(s.q - TARGET)) < 1e-3 and f.counters["reflexes"] == 0
        finally:
            await f.close()

    run(main)


# ----------------------------------------------------------------- reflexes and recovery
def test_a_reflex_is_a_fault_then_recovered_and_held_until_resumed() -> None:
    async def main() -> None:
        # The fake aborts the motion with a reflex at its 700th cycle, while the stream runs.
        f = make(FrankaConfig(ip="x", gripper=False, fault_latch_s=0.3), reflexes=[[700, "joint_reflex"]])
        await f.connect()
        try:
            faults: list[str] = []
            await stream(f, TARGET, 15.0, faults=faults, until=lambda: f.counters["recoveries"] == 1)
            assert f.counters["reflexes"] == 1 and f.counters["recoveries"] == 1
            assert faults and "reflex" in faults[0] and "joint_reflex" in faults[0], faults
            q_after = (await f.read()).q.copy()
            # The controller holds (HOLD commands): the driver keeps the measured pose, the latch ends.
            s = await stream(f, HOME, 5.0, source=Source.HOLD, until=lambda: f.fault is None)
            assert s.fault is None and np.max(np.abs(s.q - q_after)) < 1e-6
            # The operator resumed: commands from the human channel are followed again.
            s = await stream(f, HOME, 1.2)
            assert np.max(np.abs(s.q - HOME)) < 1e-3 and f.counters["permanent_fault"] == 0
        finally:
            await f.close()
        assert f.finished_cleanly

    run(main)


def test_a_lost_connection_is_a_permanent_fault() -> None:
    async def main() -> None:
        f = make(connection_lost_at=500)
        await f.connect()
        try:
            await until(lambda: f.counters["permanent_fault"] == 1, 10.0, "the permanent fault")
            s = await f.read()
            assert s.fault is not None and "connection lost" in s.fault and "NetworkException" in s.fault
            await asyncio.sleep(LOST_AFTER_S + 0.2)
            assert (await f.read()).fault == s.fault  # reported by a live child: no ConnectionLost
            assert f.process is not None and f.process.is_alive()
        finally:
            await f.close()
        assert not f.finished_cleanly and f.process.exitcode == 0

    run(main)


# --------------------------------------------------------------------- a dead RT process
def test_a_killed_rt_process_is_a_permanent_fault_then_connection_lost() -> None:
    async def main() -> None:
        f = make()
        await f.connect()
        try:
            await stream(f, TARGET, 0.2)
            assert f.process is not None and f.process.pid is not None
            os.kill(f.process.pid, signal.SIGKILL)
            await until(lambda: f.fault is not None, 10.0, "the fault")
            s = await f.read()
            assert "RT process exited (code -9)" in (s.fault or "")
            assert f.counters["permanent_fault"] == 1
            await f.command(cmd(TARGET))  # shared memory only: no error, nobody reads it
            t0 = time.monotonic()
            with pytest.raises(ConnectionLost, match="RT process exited"):
                while time.monotonic() - t0 < LOST_AFTER_S + 10.0:
                    await f.read()
                    await asyncio.sleep(0.01)
            assert time.monotonic() - t0 > 0.5 * LOST_AFTER_S  # the fault stood first
        finally:
            await f.close()  # nothing left to stop: no error
        assert alive_children() == []

    run(main)


def test_a_silent_rt_process_is_a_permanent_fault() -> None:
    async def main() -> None:
        f = make()
        await f.connect()
        pid = f.process.pid if f.process is not None else None
        assert pid is not None
        try:
            os.kill(pid, signal.SIGSTOP)
            t0 = time.monotonic()
            await until(lambda: f.fault is not None, SILENT_S + 10.0, "the fault")
            assert time.monotonic() - t0 > 0.5 * SILENT_S
            assert "stopped publishing" in (f.fault or "") and f.counters["permanent_fault"] == 1
        finally:
            os.kill(pid, signal.SIGKILL)  # a stopped process would only answer close() after a timeout
            os.kill(pid, signal.SIGCONT)
            await f.close()

    run(main)


# ----------------------------------------------------------------------- the clean stop
def test_close_decelerates_finishes_the_motion_in_the_child_and_joins_it() -> None:
    async def main() -> None:
        f = make()
        await f.connect()
        await stream(f, lambda t: HOME + 0.4 * t, 0.4)  # moving at 0.4 rad/s
        q_close = (await f.read()).q.copy()
        proc = f.process
        await f.close()
        assert proc is not None and not proc.is_alive() and proc.exitcode == 0
        assert f.finished_cleanly and f.counters["reflexes"] == 0
        last = f.last_state
        assert last is not None and last.fault is None
        assert np.max(np.abs(last.q - q_close)) < 0.05  # braked where it was, no jump
        assert np.max(np.abs(last.dq)) < 1e-6  # at rest when the motion finished
        assert alive_children() == []

    run(main)


# ------------------------------------------------------------------------- connect errors
def test_connect_errors_come_back_with_their_type_and_message() -> None:
    async def main() -> None:
        f = make(reachable=False)
        with pytest.raises(ConnectionLost, match="cannot reach the robot at '172.16.0.2'.*FCI"):
            await f.connect()
        assert not f.connected
        f = make(realtime_kernel=False)
        with pytest.raises(DeviceError, match="real-time kernel.*realtime = false"):
            await f.connect()
        f = make(connection_lost_at=0)  # connected, then the first packet never comes
        with pytest.raises(DeviceError, match="the control loop did not start: franka: connection lost"):
            await f.connect()
        f = FrankaProcessFollower(robot("panda"), FrankaConfig(ip="x"), backend="no_such_module:Robot")
        with pytest.raises(DriverUnavailable, match="cannot import the backend 'no_such_module:Robot'"):
            await f.connect()
        assert alive_children() == []

    run(main)


def test_backend_specs_are_checked_on_construction() -> None:
    model, cfg = robot("panda"), FrankaConfig(ip="x")
    with pytest.raises(ConfigError, match="'pylibfranka' or 'package.module:factory'"):
        FrankaProcessFollower(model, cfg, backend="sim.emulators.franka.FakeFranka")
    with pytest.raises(ConfigError, match="JSON values"):
        FrankaProcessFollower(model, cfg, backend=FAKE, backend_kwargs={"q0": HOME})  # an array, not a list
    with pytest.raises(ConfigError, match="takes no arguments"):
        FrankaProcessFollower(model, cfg, backend_kwargs={"x": 1})
    with pytest.raises(ConfigError, match="backend object needs FrankaFollower"):
        FrankaProcessFollower(model, cfg, backend=FakeFranka())  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="7 joints"):
        FrankaProcessFollower(robot("ur5"), cfg)
    assert BackendSpec.of(FAKE, {"q0": [0.0] * 7}).kwargs == {"q0": [0.0] * 7}


# ------------------------------------------------------------- the event loop never waits
async def _loop_ticks(f: FrankaFollower | FrankaProcessFollower, seconds: float) -> np.ndarray:
    """The gaps between the event loop's ticks of ``asyncio.sleep(0.001)`` while the RT loop runs [ms]."""
    await f.connect()
    try:
        gaps: list[float] = []
        prev = t_start = time.perf_counter()
        while prev - t_start < seconds:
            await f.command(cmd(HOME))
            await f.read()
            await asyncio.sleep(0.001)
            now = time.perf_counter()
            gaps.append(now - prev)
            prev = now
        return np.array(gaps) * 1e3
    finally:
        await f.close()


def test_the_event_loop_keeps_its_rate_while_the_rt_process_runs() -> None:
    """With a readOnce that holds the GIL (pylibfranka 0.21's), the RT thread stalls the event loop;
    the RT process does not.

    Typical figures on a 2-core machine: the thread mode's ticks come about every 3 ms (the
    driver's own numpy hands the GIL over once per cycle) with stalls of hundreds of ms, 3-7x
    fewer ticks than asked for; the process mode's every 1.25 ms, p99 about 2 ms.
    """

    async def main() -> None:
        cfg = FrankaConfig(ip="x", gripper=False)
        thread = FrankaFollower(robot("panda"), cfg, backend=FakeFranka(HOME, hold_gil=True))
        in_thread = await _loop_ticks(thread, 1.0)
        in_process = await _loop_ticks(make(cfg, hold_gil=True), 1.0)
        # Bounds 20x above the process mode's typical figures: a loaded machine stays below them.
        assert np.median(in_process) < 25.0, np.median(in_process)
        assert np.percentile(in_process, 99) < 50.0, np.percentile(in_process, 99)
        # And the fake does reproduce what the process is for: the RT thread makes the loop late
        # (only the direction is checked; the effect is 2-3x on the median, 3-7x on the mean).
        assert np.median(in_thread) > np.median(in_process), (np.median(in_thread), np.median(in_process))
        assert np.mean(in_thread) > np.mean(in_process), (np.mean(in_thread), np.mean(in_process))

    run(main)


# ------------------------------------------------------------ the Hand in its own process
def _hand(f: FrankaProcessFollower) -> GripperStatus:
    status = f.gripper_status
    assert status is not None, "no gripper process"
    return status


def test_the_hand_runs_in_its_own_process_acts_on_the_newest_goal_and_stops_with_close() -> None:
    async def main() -> None:
        # A 4 cm move takes 0.8 s at 5 cm/s; an object of 3 cm stops a grasp.
        f = make(FrankaConfig(ip="x", gripper_speed=0.05), object_width=0.03)
        await f.connect()
        try:
            hand, rt = f.gripper_process, f.process
            assert hand is not None and rt is not None and hand.is_alive()
            assert len({hand.pid, rt.pid, os.getpid()}) == 3
            s = _hand(f)
            assert s.alive and s.max_width == pytest.approx(0.08) and s.opening == pytest.approx(0.0)
            assert (await f.read()).gripper == pytest.approx(0.0)
            # Half closed, and while that move runs two more goals: only the newest (a grasp) is
            # acted on once the move is over; the one in between is dropped.
            await f.command(cmd(HOME, gripper=0.5))
            await until(lambda: _hand(f).busy, 10.0, "the move")
            await f.command(cmd(HOME, gripper=0.2))
            await f.command(cmd(HOME, gripper=1.0))
            await stream(f, HOME, 15.0, gripper=1.0, until=lambda: _hand(f).grasped)
            s = _hand(f)
            assert s.grasped and s.commands == 2 and s.errors == 0 and f.gripper_error == "", s
            assert s.width == pytest.approx(0.03, abs=1e-6)
            assert (await f.read()).gripper == pytest.approx(1.0 - 0.03 / 0.08, abs=0.01)  # on the state
            c = f.counters
            assert c["gripper_commands"] == 2 and c["gripper_errors"] == 0 and c["reflexes"] == 0, c
            # Opening (a 1 s move), then close: the Hand's process interrupts it and ends.
            await f.command(cmd(HOME, gripper=0.0))
            await until(lambda: _hand(f).busy, 10.0, "the opening move")
        finally:
            await f.close()
        assert f.finished_cleanly and hand.exitcode == 0 and rt.exitcode == 0
        assert alive_children() == []
        s = _hand(f)  # the last status stays readable
        assert not s.alive and not s.busy and s.errors == 0
        assert s.opening > 0.05, s  # stopped before the fingers were open: the move was interrupted

    run(main)


def test_a_dead_gripper_process_is_a_hand_error_and_the_arm_keeps_tracking() -> None:
    async def main() -> None:
        f = make(FrankaConfig(ip="x"))
        await f.connect()
        try:
            hand = f.gripper_process
            assert hand is not None and hand.pid is not None
            os.kill(hand.pid, signal.SIGKILL)
            await until(lambda: "gripper process exited (code -9)" in f.gripper_error, 10.0, "the Hand error")
            c = f.counters
            assert c["gripper_errors"] == 1 and c["permanent_fault"] == 0, c
            assert not _hand(f).alive
            # The arm is not lost with the Hand: it follows, no fault; a gripper goal does not wait.
            s = await stream(f, TARGET, 1.5, gripper=1.0)
            assert s.fault is None and np.max(np.abs(s.q - TARGET)) < 1e-3, s.q - TARGET
            assert f.process is not None and f.process.is_alive() and f.counters["gripper_errors"] == 1
        finally:
            await f.close()  # no error: the Hand's death was reported already
        assert f.finished_cleanly and f.process.exitcode == 0 and alive_children() == []
        assert f.counters["gripper_errors"] == 1 and "exited" in f.gripper_error

    run(main)


async def _missed_during_a_finger_move(cfg: FrankaConfig) -> int:
    """Robot packets the RT loop missed while the fake Hand's 0.5 s move held its GIL."""
    f = make(cfg, gripper_hold_gil=True)
    await f.connect()
    try:
        await stream(f, HOME, 10.0, until=lambda: f.counters["gripper_commands"] == 1)  # open: no travel
        await stream(f, HOME, 0.1)
        missed = f.counters["missed_cycles"]
        await stream(f, HOME, 20.0, gripper=0.5, until=lambda: abs(_gripper(f) - 0.5) < 0.01)
        assert f.counters["gripper_commands"] == 2 and f.fault is None
        return f.counters["missed_cycles"] - missed
    finally:
        await f.close()


def _gripper(f: FrankaProcessFollower) -> float:
    state = f.last_state
    return state.gripper if state is not None else 0.0


def test_a_finger_move_that_holds_the_gil_does_not_stall_the_rt_loop() -> None:
    """pylibfranka's Hand calls hold the GIL like its readOnce: a worker thread in the RT process
    stops the loop for the whole move (each of its ~500 cycles is a missed packet, which the
    robot punishes with communication_constraints_violation); the Hand's own process does not."""

    async def main() -> None:
        speed = 0.08  # a 4 cm move: 0.5 s
        in_rt = await _missed_during_a_finger_move(FrankaConfig(ip="x", gripper_speed=speed, gripper_process=False))
        own = await _missed_during_a_finger_move(FrankaConfig(ip="x", gripper_speed=speed))
        assert in_rt > 250, in_rt  # the loop could not run for most of the move
        assert own < in_rt / 2, (own, in_rt)  # only the direction is checked: the machine is loaded

    run(main)


def test_gripper_process_must_be_a_boolean(tmp_path: Path) -> None:
    assert FrankaConfig().gripper_process and load_config(ROOT / "configs" / "panda.toml").follower.franka.gripper
    p = tmp_path / "setup.toml"
    p.write_text("[follower.franka]\ngripper_process = 1\n")
    with pytest.raises(ConfigError, match=r"\[follower.franka\] gripper_process: must be true or false"):
        load_config(p)


# ----------------------------------------------------------------- configuration, factory
def test_the_factory_picks_the_rt_process_for_named_backends() -> None:
    cfg = load_config(ROOT / "configs" / "panda.toml")
    assert cfg.follower.franka.rt_process
    model = robot("panda")
    assert isinstance(make_follower(cfg, model), FrankaProcessFollower)  # pylibfranka, imported there
    f = make_follower(cfg, model, backend=FAKE)
    assert isinstance(f, FrankaProcessFollower) and f.backend == BackendSpec(FAKE)
    assert f.watchdog_ns == int(cfg.safety.watchdog_ms * 1e6)
    assert isinstance(make_follower(cfg, model, backend=FakeFranka()), FrankaFollower)  # an object: a thread
    thread_cfg = CopilotConfig(
        follower=FollowerConfig(driver="franka", franka=FrankaConfig(ip="x", rt_process=False)),
    )
    f = make_follower(thread_cfg, model, backend=FAKE)
    assert isinstance(f, FrankaFollower) and isinstance(f._backend_given, FakeFranka)  # noqa: SLF001
    assert f.gripper_backend == BackendSpec(FAKE)  # the Hand's own process imports it by name too

    async def main() -> None:
        g = make_follower(cfg, model, backend=BackendSpec.of(FAKE, {"q0": list(cfg.follower.home)}))
        await g.connect()
        try:
            np.testing.assert_allclose((await g.read()).q, cfg.follower.home, atol=1e-9)
        finally:
            await g.close()

    run(main)


def test_rt_process_must_be_a_boolean(tmp_path: Path) -> None:
    p = tmp_path / "setup.toml"
    p.write_text('[follower.franka]\nrt_process = "yes"\n')
    with pytest.raises(ConfigError, match=r"\[follower.franka\] rt_process: must be true or false"):
        load_config(p)
