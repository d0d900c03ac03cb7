"""The Franka driver on a real robot (opt in: ``pytest --hardware tests/test_franka_hardware.py``).

Needs ``pip install 'copilot[franka]'``, a robot with FCI activated and its brakes open, and:

* ``COPILOT_FRANKA_IP``: the robot's FCI address (the tests skip without it);
* ``COPILOT_FRANKA_REALTIME=0`` to run on a kernel without PREEMPT_RT (first tests only);
* ``COPILOT_FRANKA_GRIPPER=0`` without a Franka Hand;
* ``COPILOT_FRANKA_PUSH=1`` to run the force-sign check, which waits for a person to lift the hand.

The arm moves (the wrist by 0.1 rad, slowly): follow the checklist in ``docs/hardware.md`` and
keep the user stop in hand.
"""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import Awaitable, Callable

import numpy as np
import pytest

from copilot.messages import FollowerCommand, Source
from drivers.franka.config import FrankaConfig
from drivers.franka.robot import FrankaFollower
from tests.conftest import robot

pytestmark = pytest.mark.hardware

IP = os.environ.get("COPILOT_FRANKA_IP", "")


def _flag(name: str, default: str) -> bool:
    return os.environ.get(name, default).strip().lower() not in ("0", "false", "no", "")


def follower() -> FrankaFollower:
    if not IP:
        pytest.skip("set COPILOT_FRANKA_IP to the robot's FCI address")
    pytest.importorskip("pylibfranka")
    cfg = FrankaConfig(
        ip=IP,
        realtime=_flag("COPILOT_FRANKA_REALTIME", "1"),
        gripper=_flag("COPILOT_FRANKA_GRIPPER", "1"),
        # Slow limits for tests on a real arm.
        max_velocity=(0.5,) * 7,
        max_acceleration=(2.0,) * 7,
        max_jerk=(1000.0,) * 7,
    )
    return FrankaFollower(robot("panda"), cfg)


def cmd(q: np.ndarray, gripper: float = 0.0) -> FollowerCommand:
    return FollowerCommand(time.monotonic_ns(), np.asarray(q, dtype=np.float64), gripper, Source.HUMAN)


async def stream(f: FrankaFollower, q: Callable[[float], np.ndarray], seconds: float, gripper: float = 0.0) -> None:
    t0 = time.monotonic()
    while (t := time.monotonic() - t0) < seconds:
        await f.command(cmd(q(t), gripper))
        await asyncio.sleep(0.002)


def run(f: FrankaFollower, body: Callable[[FrankaFollower], Awaitable[None]]) -> None:
    async def main() -> None:
        await f.connect()
        try:
            await body(f)
        finally:
            await f.close()

    asyncio.run(main())


def test_connects_and_reads_a_sane_state_at_1_khz() -> None:
    f = follower()

    async def body(f: FrankaFollower) -> None:
        s = await f.read()
        assert s.fault is None, s.fault
        assert f.model.limits.contains(s.q, tol=1e-3), s.q
        assert np.max(np.abs(s.dq)) < 0.05
        assert s.ee_force is not None and np.all(np.isfinite(s.ee_force)) and np.linalg.norm(s.ee_force) < 20.0
        c0, t0 = f.counters["cycles"], time.monotonic()
        await stream(f, lambda t: s.q, 1.0)
        rate = (f.counters["cycles"] - c0) / (time.monotonic() - t0)
        assert rate > 950, rate
        stats = f.meter.stats(last=900)
        assert stats.period_ms_p99 < 2.0, stats
        assert f.counters["missed_cycles"] < 0.01 * f.counters["cycles"], f.counters

    run(f, body)


def test_the_event_loop_keeps_its_rate_while_the_rt_loop_runs() -> None:
    """The RT thread must leave the interpreter to the event loop between robot packets.

    pylibfranka 0.21's ``readOnce`` does not release the GIL while it waits for the robot's packet
    (docs/hardware.md, "The GIL"); if this fails, that is why.
    """
    f = follower()

    async def body(f: FrankaFollower) -> None:
        q0 = np.array((await f.read()).q)
        gaps: list[float] = []
        t_prev = time.perf_counter()
        t_end = t_prev + 2.0
        while (t := time.perf_counter()) < t_end:
            gaps.append(t - t_prev)
            t_prev = t
            await f.command(cmd(q0))
            await asyncio.sleep(0.001)
        p99 = float(np.percentile(np.array(gaps) * 1e3, 99))
        assert p99 < 3.0, f"event-loop ticks p99 {p99:.2f} ms (asyncio.sleep(0.001) alone gives about 1-2 ms)"

    run(f, body)


def test_holds_still_on_its_own_pose_and_moves_the_wrist_smoothly() -> None:
    f = follower()

    async def body(f: FrankaFollower) -> None:
        q0 = np.array((await f.read()).q)
        await stream(f, lambda t: q0, 2.0)
        s = await f.read()
        assert np.max(np.abs(s.q - q0)) < 1e-3 and s.fault is None
        wrist = np.zeros(7)
        wrist[6] = 0.1
        await stream(f, lambda t: q0 + wrist * min(1.0, t / 2.0), 3.0)
        s = await f.read()
        assert np.max(np.abs(s.q - (q0 + wrist))) < 5e-3, s.q - q0
        await stream(f, lambda t: q0 + wrist * max(0.0, 1.0 - t / 2.0), 3.0)
        s = await f.read()
        assert np.max(np.abs(s.q - q0)) < 5e-3 and s.fault is None
        assert f.counters["reflexes"] == 0

    run(f, body)


def test_a_stale_command_holds_the_pose() -> None:
    f = follower()

    async def body(f: FrankaFollower) -> None:
        q0 = np.array((await f.read()).q)
        ramp = np.zeros(7)
        ramp[6] = 0.05  # [rad/s]
        await stream(f, lambda t: q0 + ramp * t, 1.0)
        await asyncio.sleep(0.5)  # no commands: the driver holds
        s1 = await f.read()
        await asyncio.sleep(0.5)
        s2 = await f.read()
        assert f.counters["stale_holds"] == 1
        assert np.max(np.abs(s2.q - s1.q)) < 1e-3
        assert abs(s2.q[6] - (q0[6] + 0.05)) < 0.02
        await stream(f, lambda t: q0 + ramp * max(0.0, 1.0 - t), 1.5)  # back

    run(f, body)


def test_gripper_opens_and_closes() -> None:
    if not _flag("COPILOT_FRANKA_GRIPPER", "1"):
        pytest.skip("COPILOT_FRANKA_GRIPPER=0: no Franka Hand")
    f = follower()

    async def body(f: FrankaFollower) -> None:
        q0 = np.array((await f.read()).q)
        for goal in (0.0, 0.5, 0.0):
            await stream(f, lambda t: q0, 2.0, gripper=goal)
            assert abs((await f.read()).gripper - goal) < 0.05, (goal, f.gripper_error)
        assert f.counters["gripper_errors"] == 0, f.gripper_error

    run(f, body)


def test_the_force_on_the_hand_has_the_right_sign() -> None:
    if not _flag("COPILOT_FRANKA_PUSH", "0"):
        pytest.skip("COPILOT_FRANKA_PUSH=1 runs this check: lift the hand upwards with about 10 N")
    f = follower()

    async def body(f: FrankaFollower) -> None:
        q0 = np.array((await f.read()).q)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 20.0:
            await stream(f, lambda t: q0, 0.05)
            force = (await f.read()).ee_force
            assert force is not None
            if np.linalg.norm(force) > 8.0:
                assert force[2] > 0.7 * np.linalg.norm(force), force  # up, in the base frame
                return
        pytest.fail("no push of more than 8 N within 20 s")

    run(f, body)


def test_close_is_a_clean_stop_and_reconnect_finds_the_same_pose() -> None:
    f = follower()

    async def main() -> None:
        await f.connect()
        q0 = np.array((await f.read()).q)
        await stream(f, lambda t: q0, 0.5)
        await f.close()
        assert f.finished_cleanly and f.counters["reflexes"] == 0
        await f.connect()
        try:
            assert np.max(np.abs((await f.read()).q - q0)) < 2e-3
        finally:
            await f.close()

    asyncio.run(main())
