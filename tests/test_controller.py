"""The controller on simulated devices: modes, bumpless switches, safety, the watchdog, NaN, faults.

These tests drive ``Controller.tick`` directly on a simulated clock shared with the devices (one
call per 1 ms of simulated time), so they check behaviour deterministically whatever the machine's
load; the timing figures come from ``copilot bench loop``.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable

import numpy as np
import pytest

from copilot.clock import SimClock
from copilot.config import CopilotConfig, MapConfig, SafetyConfig
from copilot.controller import Controller
from copilot.errors import ConnectionLost
from copilot.kinematics import RobotModel
from copilot.messages import Mode, OperatorAction, Source
from copilot.policy import Observation, Policy, PolicyOutput, make_policy
from sim.kinematic_follower import KinematicFollower
from sim.leader import ScriptedHand, SimLeader
from tests.conftest import robot

TICK_S = 0.001


class NanPolicy(Policy):
    name = "nan"

    def act(self, obs: Observation) -> PolicyOutput:
        return PolicyOutput(np.full(obs.q.shape, np.nan), 0.0)


def make(
    cfg: CopilotConfig | None = None, policy: Policy | None = None
) -> tuple[Controller, SimLeader, KinematicFollower, ScriptedHand]:
    cfg = cfg or CopilotConfig()
    lm: RobotModel = robot("leader")
    fm: RobotModel = robot("panda")
    # 0.2 m/s at the hand, 0.4 m/s at the follower with alpha 2: 0.4 mm per 1 ms tick of ordinary
    # motion, under the 1 mm per tick that counts as a jump.
    hand = ScriptedHand(speed=0.2)
    clock = SimClock()
    leader = SimLeader(lm, hand, np.asarray(cfg.leader.home), clock=clock)
    follower = KinematicFollower(fm, cfg.follower.home, tau_s=0.005, clock=clock)
    c = Controller(
        cfg,
        leader=leader,
        follower=follower,
        leader_model=lm,
        follower_model=fm,
        policy=policy or make_policy("replay"),
        clock=clock,
    )
    return c, leader, follower, hand


async def start(c: Controller) -> None:
    await c.leader.connect()
    await c.follower.connect()
    c._seed_from_follower(await c.follower.read())


async def ticks(c: Controller, n: int, each: Callable[[], Awaitable[None]] | None = None) -> list:
    """Run n ticks 1 ms of simulated time apart, querying the policy every 10 ticks."""
    out = []
    for k in range(n):
        c.clock.advance(TICK_S)
        if k % 10 == 0 and c._last_follower is not None:
            await c.runner.query(c._last_follower)
        out.append(await c.tick())
        if each is not None:
            await each()
    return out


def steps_ok(c: Controller, cmds: list) -> tuple[float, float]:
    """Max per-tick joint step (checked against the velocity clamp) and max per-tick ee step [mm]."""
    qs = np.array([cmd.q for cmd in cmds])
    dq = np.abs(np.diff(qs, axis=0))
    assert np.all(dq <= c._dq_max + 1e-12), "a joint moved faster than its per-tick limit"
    fm = c._mirror_model
    ee = np.array([fm.fk(q).position for q in qs])
    return float(dq.max(initial=0.0)), float(np.linalg.norm(np.diff(ee, axis=0), axis=1).max(initial=0.0) * 1e3)


def realtime(policy: Policy) -> Controller:
    """A controller on the monotonic clock with the simulated leader and the kinematic Panda."""
    from copilot.clock import MONOTONIC

    cfg = CopilotConfig()
    lm, fm = robot("leader"), robot("panda")
    return Controller(
        cfg,
        leader=SimLeader(lm, ScriptedHand(), np.asarray(cfg.leader.home)),
        follower=KinematicFollower(fm, cfg.follower.home),
        leader_model=lm,
        follower_model=fm,
        policy=policy,
        clock=MONOTONIC,
    )


def test_starts_in_hold_and_resume_enters_teleop() -> None:
    async def main() -> None:
        c, *_ = make()
        await start(c)
        assert c.mode is Mode.HOLD
        cmds = await ticks(c, 5)
        assert all(cmd.source is Source.HOLD for cmd in cmds)
        c.send(OperatorAction.RESUME)
        cmds = await ticks(c, 50)
        assert c.mode is Mode.TELEOP
        assert cmds[-1].source is Source.HUMAN
        steps_ok(c, cmds)
        assert c.bus.teleop_command.count >= 50
        assert c.bus.leader_command.latest().friction_comp is True

    asyncio.run(main())


def test_bumpless_switches_both_ways() -> None:
    async def main() -> None:
        c, leader, follower, hand = make()
        await start(c)
        c.send(OperatorAction.RESUME)
        await ticks(c, 400)  # a teleop segment for the replay policy
        hand.engage(False)
        c.send(OperatorAction.HAND_BACK)
        to_policy = await ticks(c, 400)
        assert c.mode is Mode.POLICY
        _, ee_step = steps_ok(c, to_policy)
        assert ee_step <= 1.0
        # The leader mirrors the follower with the stiff gains and no friction compensation.
        lcmd = c.bus.leader_command.latest()
        assert lcmd.friction_comp is False and lcmd.kp[0] == c.cfg.gains.policy_kp
        hand.engage(True)
        c.send(OperatorAction.TAKE_OVER)
        to_teleop = await ticks(c, 400)
        assert c.mode is Mode.TELEOP
        _, ee_step = steps_ok(c, to_teleop)
        assert ee_step <= 1.0
        switches = [(s.previous, s.mode) for s in c.metrics.switches]
        assert (Mode.TELEOP, Mode.POLICY) in switches and (Mode.POLICY, Mode.TELEOP) in switches
        assert all(s.ee_jump_mm <= 1.0 for s in c.metrics.switches)

    asyncio.run(main())


def test_mirror_moves_the_leader_to_the_follower() -> None:
    async def main() -> None:
        c, leader, follower, hand = make()
        await start(c)
        c.send(OperatorAction.RESUME)
        await ticks(c, 300)
        hand.engage(False)
        c.send(OperatorAction.HAND_BACK)
        await ticks(c, 600)
        # Where the mirror puts the handle and where the follower is agree through the map.
        fs = await follower.read()
        handle = c.pipeline.leader.fk(leader._q).position
        expect = c.mapping.to_leader(c._mirror_model.fk(fs.q)).position
        assert np.linalg.norm(handle - expect) < 5e-3

    asyncio.run(main())


def test_stop_holds_pose_and_resume_has_no_jump() -> None:
    async def main() -> None:
        c, *_ = make()
        await start(c)
        c.send(OperatorAction.RESUME)
        await ticks(c, 200)
        c.send(OperatorAction.HOLD)
        held = await ticks(c, 200)  # the hand keeps moving; the follower must not
        assert c.mode is Mode.HOLD
        qs = np.array([cmd.q for cmd in held[1:]])
        assert np.ptp(qs, axis=0).max() == 0.0
        assert c.bus.holds.latest().reason.startswith("operator stop")
        c.send(OperatorAction.RESUME)
        after = await ticks(c, 400)
        assert c.mode is Mode.TELEOP
        _, ee_step = steps_ok(c, [held[-1], *after])
        assert ee_step <= 1.0

    asyncio.run(main())


def test_watchdog_holds_on_stale_leader_and_only_operator_resumes() -> None:
    async def main() -> None:
        c, leader, *_ = make()
        await start(c)
        c.send(OperatorAction.RESUME)
        await ticks(c, 50)
        leader.freeze()
        t_frozen = c.clock.now_ns()
        while c.mode is not Mode.HOLD:
            await ticks(c, 1)
            assert c.clock.now_ns() - t_frozen < 5e8
        latency_ms = (c.clock.now_ns() - t_frozen) * 1e-6
        assert 50.0 <= latency_ms <= 52.0  # watchdog 50 ms, checked every 1 ms tick
        assert "leader data stale" in c.bus.holds.latest().reason
        c.send(OperatorAction.RESUME)  # refused: still stale
        await ticks(c, 3)
        assert c.mode is Mode.HOLD
        assert "cannot resume" in c.bus.faults.latest().reason
        leader.freeze(False)
        await ticks(c, 20)
        assert c.mode is Mode.HOLD  # fresh data alone does not leave HOLD
        c.send(OperatorAction.RESUME)
        await ticks(c, 5)
        assert c.mode is Mode.TELEOP

    asyncio.run(main())


@pytest.mark.parametrize("where", ["leader", "follower", "policy"])
def test_nan_anywhere_holds(where: str) -> None:
    async def main() -> None:
        c, leader, follower, hand = make(policy=NanPolicy() if where == "policy" else None)
        await start(c)
        c.send(OperatorAction.RESUME)
        await ticks(c, 30)
        if where == "leader":
            leader.inject_nan()
        elif where == "follower":
            follower.nan = True
        else:
            c.send(OperatorAction.HAND_BACK)
        cmds = await ticks(c, 30)
        assert c.mode is Mode.HOLD
        assert "NaN" in c.bus.holds.latest().reason
        assert all(np.all(np.isfinite(cmd.q)) for cmd in cmds)

    asyncio.run(main())


def test_driver_fault_holds() -> None:
    async def main() -> None:
        c, leader, follower, hand = make()
        await start(c)
        c.send(OperatorAction.RESUME)
        await ticks(c, 20)
        follower.fault = "reflex: joint 4 torque limit"
        await ticks(c, 2)
        assert c.mode is Mode.HOLD
        assert "reflex" in c.bus.holds.latest().reason

    asyncio.run(main())


def test_a_device_that_raises_holds_and_the_loop_keeps_running() -> None:
    """A driver whose link is gone may raise from read/command: HOLD, one fault, no crash."""

    async def main() -> None:
        c, leader, follower, hand = make()
        await start(c)
        c.send(OperatorAction.RESUME)
        await ticks(c, 20)
        assert c.mode is Mode.TELEOP
        real_read, real_command = follower._read, follower._command

        async def lost(*_: object) -> None:
            raise ConnectionLost("kinematic: the RT process died")

        follower._read, follower._command = lost, lost  # type: ignore[method-assign]
        cmds = await ticks(c, 50)
        assert c.mode is Mode.HOLD and "follower lost" in c.bus.holds.latest().reason
        cmds += await ticks(c, 5)
        faults = [f for f in c.metrics.faults if f[0] == "follower"]
        assert [f[1] for f in faults] == [
            "read failed: kinematic: the RT process died",
            "command failed: kinematic: the RT process died",
        ]  # once each
        assert all(np.array_equal(cmd.q, cmds[0].q) for cmd in cmds)  # held where it was
        c.send(OperatorAction.RESUME)  # cannot resume on a lost device
        await ticks(c, 5)
        assert c.mode is Mode.HOLD
        follower._read, follower._command = real_read, real_command  # the link is back
        await ticks(c, 5)
        c.send(OperatorAction.RESUME)
        await ticks(c, 5)
        assert c.mode is Mode.TELEOP

    asyncio.run(main())


def test_far_target_never_exceeds_limits_or_box() -> None:
    async def main() -> None:
        # A task centre far outside the Panda's reach and a huge alpha: the box and the IK must cope.
        cfg = CopilotConfig(map=MapConfig(alpha=40.0, c_t=(3.0, 2.0, 2.5)), safety=SafetyConfig(velocity_scale=0.5))
        c, *_ = make(cfg)
        await start(c)
        c.send(OperatorAction.RESUME)
        cmds = await ticks(c, 400)
        lim = c.pipeline.follower.limits
        box = c.mapping.position.box
        for cmd in cmds:
            assert lim.contains(cmd.q)
            assert np.all(np.isfinite(cmd.q))
            if cmd.ee_target is not None:
                assert box.contains(cmd.ee_target.position, tol=1e-9)
        steps_ok(c, cmds)

    asyncio.run(main())


def test_alpha_change_keeps_target() -> None:
    async def main() -> None:
        c, *_ = make()
        await start(c)
        c.send(OperatorAction.RESUME)
        await ticks(c, 100)
        c.send(OperatorAction.SET_ALPHA, 0.5)
        await ticks(c, 5)
        c.send(OperatorAction.SET_ALPHA, 2.0)
        await ticks(c, 5)
        c.send(OperatorAction.SET_ALPHA, -1.0)
        await ticks(c, 2)
        assert [a.alpha for a in c.metrics.alpha_changes] == [0.5, 2.0]
        assert all(a.target_jump_mm <= 0.1 for a in c.metrics.alpha_changes)
        assert "alpha must be" in c.bus.faults.latest().reason
        assert c.bus.map_state.latest().alpha == 2.0

    asyncio.run(main())


def test_force_feedback_is_clamped() -> None:
    async def main() -> None:
        c, leader, follower, hand = make()
        await start(c)
        c.send(OperatorAction.RESUME)
        follower.ee_force = np.array([0.0, 0.0, -200.0])
        await ticks(c, 5)
        force = c.bus.leader_command.latest().force
        assert np.linalg.norm(force) == pytest.approx(c.cfg.gains.force_max_n)
        assert force[2] < 0

    asyncio.run(main())


def test_policy_background_services_run_beside_the_loops() -> None:
    """A policy's services (ACT's live fine-tuner) run while the controller runs, and stop with it."""
    seen: list[str] = []

    class ServicePolicy(Policy):
        name = "service"

        def act(self, obs: Observation) -> PolicyOutput:
            return PolicyOutput(np.array(obs.q), 0.0)

        def background(self, bus, cfg):  # type: ignore[no-untyped-def]
            async def watch() -> None:
                seen.append("started")
                try:
                    await asyncio.sleep(3600)
                finally:
                    seen.append("stopped")

            return [watch()]

    c = realtime(ServicePolicy())
    asyncio.run(c.run(0.2))
    assert seen == ["started", "stopped"]


def test_apply_waits_for_the_loop_and_returns_its_refusals() -> None:
    """``apply`` returns once the running loop applied a command: the refusal, or nothing."""
    c = realtime(make_policy("replay"))

    async def main() -> None:
        run = asyncio.create_task(c.run())
        try:
            await asyncio.wait_for(c.ticking(), 30.0)
            assert c.meters["control"].ticks > 0
            assert await c.apply(OperatorAction.TAKE_OVER, timeout_s=10.0) == ["take over ignored in HOLD"]
            assert await c.apply(OperatorAction.SET_ALPHA, float("nan"), timeout_s=10.0) == [
                "alpha must be a finite number > 0, got nan"
            ]
            deadline = asyncio.get_running_loop().time() + 30.0
            while (refused := await c.apply(OperatorAction.RESUME, timeout_s=10.0)) and (
                asyncio.get_running_loop().time() < deadline  # the first states can be stale a while
            ):
                await asyncio.sleep(0.01)
            assert refused == [] and c.mode is Mode.TELEOP
            seen: list[int] = []
            assert await c.applied(lambda: seen.append(c.meters["control"].ticks), timeout_s=10.0) == []
            assert c.meters["control"].ticks >= seen[0] + 2  # two ticks later the loop had applied it
        finally:
            c.stop()
            await asyncio.wait_for(run, 30.0)

    asyncio.run(main())
