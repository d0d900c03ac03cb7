"""The CAN leader and the CAN arm against the motor emulator on python-can's virtual bus.

Every test runs the real drivers, the real python-can virtual bus and the emulator's own thread.
Time is a :class:`SimClock` shared by the drivers and the emulator: each step first waits (in real
time) until the motors have answered the previous commands, then moves simulated time on, so the
physics is the same however loaded the machine is.
"""

from __future__ import annotations

import asyncio
import json
import time
import uuid
from typing import Any

import can
import numpy as np
import pytest

from copilot.clock import SimClock
from copilot.config import CopilotConfig, config_from_dict
from copilot.controller import Controller
from copilot.errors import ConfigError, ConnectionLost, DeviceError, DeviceTimeout
from copilot.kinematics import RobotModel
from copilot.messages import FollowerCommand, LeaderCommand, Mode, OperatorAction, Source, vec
from copilot.policy import make_policy
from copilot.registry import make_follower, make_leader
from drivers.can_motors.arm import CanArm, CanArmConfig
from drivers.can_motors.bus import CanSettings, MotorBus, bus_load, frame_bits, joint_motors
from drivers.can_motors.factory import leader_joint_motors
from drivers.can_motors.leader import CanLeader, DeviceOrientation, FixedOrientation
from drivers.can_motors.mit import MOTOR_MODELS, MitCommand, MotorReply, pack_reply
from sim.emulators.can_motors import EmulatorConfig, JointPhysics, MotorEmulator
from sim.kinematic_follower import KinematicFollower
from sim.leader import ScriptedHand, SimLeader
from tests.conftest import robot

DT = 0.001
Z1 = ("z1_description/urdf/z1.urdf", "gripperStator")
Z1_HOME = (0.0, 1.2, -1.4, 0.2, 0.0, 0.0)
LEADER_PHYSICS = JointPhysics(inertia=0.002, viscous=0.01, coulomb=0.02)
Z1_PHYSICS = [JointPhysics(inertia=i, viscous=0.05, coulomb=0.05) for i in (0.05, 0.08, 0.04, 0.01, 0.005, 0.003)]


def channel() -> str:
    return f"test-can-{uuid.uuid4().hex[:10]}"


def run(coro: Any) -> Any:
    return asyncio.run(coro)


async def step(clock: SimClock, *buses: MotorBus, n: int = 1) -> None:
    """Advance simulated time by n ticks, each after the motors answered the last commands."""
    for _ in range(n):
        for b in buses:
            await asyncio.to_thread(b.wait_for_replies, 0.5)
        clock.advance(DT)


# ---------------------------------------------------------------------------- the leader
def leader_cfg(ch: str, **extra: Any) -> CopilotConfig:
    table = {"driver": "can", "can": {"bus": {"interface": "virtual", "channel": ch}, "motor_ids": [1, 2, 3], **extra}}
    return config_from_dict({"leader": table})


def leader_rig(
    clock: SimClock,
    *,
    external: Any = None,
    emu_config: EmulatorConfig | None = None,
    orientation: Any = None,
    idle_s: float = 0.02,
    **extra: Any,
) -> tuple[CopilotConfig, RobotModel, MotorEmulator, CanLeader]:
    lm = robot("leader")
    cfg = leader_cfg(channel(), **extra)
    emu = MotorEmulator(
        leader_joint_motors(cfg, lm),
        settings=cfg.leader.can.bus,
        model=lm,
        q0=cfg.leader.home,
        physics=LEADER_PHYSICS,
        external=external,
        config=emu_config,
        clock=clock,
    )
    leader = make_leader(cfg, lm, clock=clock, orientation=orientation)
    assert isinstance(leader, CanLeader)
    leader.idle_s = idle_s
    return cfg, lm, emu, leader


def test_leader_enables_reads_tracks_and_disables_on_close() -> None:
    async def main() -> None:
        clock = SimClock()
        rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        cfg, lm, emu, leader = leader_rig(clock, orientation=FixedOrientation(rot, clock))
        with emu:
            assert not any(emu.motor(i).enabled for i in (1, 2, 3))
            await leader.connect()
            assert all(emu.motor(i).enabled for i in (1, 2, 3))
            s = await leader.read()
            q_true, _ = emu.joint_state()
            assert np.allclose(s.q, q_true, atol=1e-3)
            assert np.array_equal(s.orientation, rot)
            # Mirror a trajectory with the stiff gains and gravity compensation: the joints follow.
            errs = []
            for k in range(1200):
                t = k * DT
                target = np.asarray(cfg.leader.home) + np.array(
                    [0.4 * np.sin(2.0 * t), 0.2 * np.sin(3.0 * t), 0.2 * np.sin(2.5 * t)]
                )
                s = await leader.read()
                await leader.command(
                    LeaderCommand(clock.now_ns(), vec(target), vec([8.0] * 3), vec([0.25] * 3), vec(lm.gravity(s.q)))
                )
                await step(clock, leader.motors)
                if k > 300:
                    errs.append(np.abs(emu.joint_state()[0] - target).max())
            assert max(errs) < 0.04, max(errs)
            # The sample is what the motors report: fresh, with the reply counts as sequence.
            s = await leader.read()
            assert clock.now_ns() - s.t_ns <= 2 * DT * 1e9
            c = leader.counters
            assert c["commands"] == 1200 and c["commands_sent"] == 3600 and c["frames_ok"] >= 3600
            assert c["frames_bad"] == c["unknown_ids"] == c["reply_timeouts"] == 0
            await leader.close()
            assert not any(emu.motor(i).enabled for i in (1, 2, 3))
            assert not leader.motors.is_open

    run(main())


def test_leader_maps_joints_friction_and_torque_limits() -> None:
    async def main() -> None:
        clock = SimClock()
        # Joint 2 runs through a 2:1 belt, reversed, zeroed at 0.5 rad.
        cfg, lm, emu, leader = leader_rig(
            clock,
            joint_signs=[1, -1, 1],
            gear_ratio=[1.0, 2.0, 1.0],
            offsets=[0.0, 0.5, 0.0],
            torque_limits=[0.5, 0.5, 0.5],
            friction_coulomb=[0.1, 0.1, 0.1],
            friction_viscous=[0.0, 0.0, 0.0],
        )
        with emu:
            await leader.connect()
            s = await leader.read()
            assert np.allclose(s.q, emu.joint_state()[0], atol=1e-3)  # the map undoes sign, gear and offset
            target = np.array([0.1, 0.7, -0.3])
            await leader.command(
                LeaderCommand(clock.now_ns(), vec(target), vec([4.0] * 3), vec([0.1] * 3), vec([0.2, 3.0, -3.0]))
            )
            await step(clock, leader.motors)
            sp = [emu.motor(i).setpoint for i in (1, 2, 3)]
            res = MOTOR_MODELS["DM4310"].resolution()
            assert sp[1].p_des == pytest.approx(-2.0 * (0.7 - 0.5), abs=res["p"])
            assert sp[1].kp == pytest.approx(4.0 / 4.0, abs=res["kp"])  # joint stiffness / gear^2
            assert sp[0].t_ff == pytest.approx(0.2, abs=res["t"])
            assert sp[1].t_ff == pytest.approx(-0.5 / 2.0, abs=res["t"])  # clamped to 0.5 N m at the joint
            assert sp[2].t_ff == pytest.approx(-0.5, abs=res["t"])
            # Friction compensation only when asked, in the direction of motion, not at rest.
            emu.set_joint(emu.joint_state()[0], dq=[0.0, 0.0, 1.0])
            await leader.command(LeaderCommand(clock.now_ns(), vec(target), vec([0.0] * 3), vec([0.0] * 3), vec([0.0] * 3)))
            await step(clock, leader.motors)
            s = await leader.read()
            await leader.command(
                LeaderCommand(clock.now_ns(), vec(target), vec([0.0] * 3), vec([0.0] * 3), vec([0.0] * 3), friction_comp=True)
            )
            await step(clock, leader.motors)
            sp = [emu.motor(i).setpoint for i in (1, 2, 3)]
            assert abs(s.dq[0]) < res["v"] and s.dq[2] > 0.9
            assert sp[0].t_ff == pytest.approx(0.0, abs=res["t"])  # at rest (below one velocity step): nothing
            assert sp[2].t_ff == pytest.approx(0.1 * np.tanh((s.dq[2] - res["v"]) / 0.05), abs=res["t"])
            # A NaN never becomes a set-point: that joint is only damped.
            await leader.command(
                LeaderCommand(clock.now_ns(), vec([np.nan, 0.7, -0.3]), vec([4.0] * 3), vec([0.1] * 3), vec([0.0] * 3))
            )
            await step(clock, leader.motors)
            sp0 = emu.motor(1).setpoint
            assert sp0.kp == 0.0 and abs(sp0.t_ff) <= res["t"] and sp0.kd == pytest.approx(0.1, abs=res["kd"])
            assert leader.counters["bad_commands"] == 1
            await leader.close()

    run(main())


def test_heartbeat_drops_torque_and_the_leader_falls() -> None:
    async def main() -> None:
        clock = SimClock()
        cfg, lm, emu, leader = leader_rig(clock, idle_s=0.0)  # the host sends nothing at all
        with emu:
            await leader.connect()
            home = np.asarray(cfg.leader.home)
            for _ in range(200):
                s = await leader.read()
                await leader.command(
                    LeaderCommand(clock.now_ns(), vec(home), vec([8.0] * 3), vec([0.25] * 3), vec(lm.gravity(s.q)))
                )
                await step(clock, leader.motors)
            held = emu.joint_state()[0]
            assert np.abs(held - home).max() < 0.02
            # No more commands: 90 ms later the torque is still on, after 100 ms it is off.
            for _ in range(9):
                clock.advance(0.010)
                emu.sync()
            assert all(emu.motor(i).torque_on for i in (1, 2, 3))
            for _ in range(3):
                clock.advance(0.010)
                emu.sync()
            assert not any(emu.motor(i).torque_on for i in (1, 2, 3))
            assert emu.counters["heartbeat_trips"] == 3
            for _ in range(30):
                clock.advance(0.010)
                emu.sync()
            fallen = emu.joint_state()[0]
            assert np.abs(fallen - held).max() > 0.1  # gravity won once the torque was gone
            # The next command brings the torque back.
            await leader.command(LeaderCommand(clock.now_ns(), vec(home), vec([8.0] * 3), vec([0.25] * 3), vec([0.0] * 3)))
            await step(clock, leader.motors)
            assert all(emu.motor(i).torque_on for i in (1, 2, 3))
            await leader.close()

    run(main())


def test_set_zero_makes_the_present_pose_the_reference() -> None:
    async def main() -> None:
        clock = SimClock()
        cfg, lm, emu, leader = leader_rig(clock, emu_config=EmulatorConfig(brakes=True))
        with emu:
            await leader.connect()
            emu.set_joint([0.3, 0.5, -0.2])  # someone moves the leader (torque off: a disable is answered)
            leader.motors.disable()
            await asyncio.to_thread(leader.motors.wait_for_replies, 0.5)
            assert np.allclose((await leader.read()).q, [0.3, 0.5, -0.2], atol=2e-3)
            await leader.set_zero()  # declares this pose the reference pose (cfg.leader.home here)
            s = await leader.read()
            assert np.allclose(s.q, cfg.leader.home, atol=1e-3)
            assert all(emu.motor(i).position == pytest.approx(0.0, abs=1e-9) for i in (1, 2, 3))
            await leader.close()
        with pytest.raises(DeviceError, match="before connect"):
            await leader.set_zero()

    run(main())


def test_the_leader_floats_while_the_controller_pauses() -> None:
    async def main() -> None:
        clock = SimClock()
        cfg, lm, emu, leader = leader_rig(clock)
        with emu:
            await leader.connect()
            home = vec(cfg.leader.home)
            for _ in range(100):
                s = await leader.read()
                await leader.command(LeaderCommand(clock.now_ns(), home, vec([8.0] * 3), vec([0.25] * 3), vec(lm.gravity(s.q))))
                await step(clock, leader.motors)
            held = emu.joint_state()[0]
            for _ in range(40):  # 200 ms of simulated time without a command
                clock.advance(0.005)
                await asyncio.sleep(0.004)  # real time for the idle thread to wake
            # The idle sender runs on a real-time period: on a loaded machine it may lag the
            # simulated clock, so wait (with a deadline, the clock held) for its next round.
            deadline = time.monotonic() + 10.0
            while True:
                await asyncio.to_thread(leader.motors.wait_for_replies, 0.05)
                emu.sync()
                s = await leader.read()
                fresh = (clock.now_ns() - s.t_ns) * 1e-6 < 25.0
                if (fresh and leader.counters["idle_rounds"] >= 5) or time.monotonic() > deadline:
                    break
                await asyncio.sleep(0.005)
            assert leader.counters["idle_rounds"] >= 5 and emu.counters["heartbeat_trips"] == 0
            sp = emu.motor(2).setpoint
            assert sp.kp == 0.0 and sp.t_ff == pytest.approx(lm.gravity(s.q)[1], abs=0.01)  # gravity only
            assert np.abs(emu.joint_state()[0] - held).max() < 0.02  # it floats where it was left
            assert (clock.now_ns() - s.t_ns) * 1e-6 < 25.0  # and its samples stay fresh
            await leader.close()

    run(main())


def test_a_silent_motor_makes_the_leader_stale_and_is_counted() -> None:
    async def main() -> None:
        clock = SimClock()
        cfg, lm, emu, leader = leader_rig(clock)
        with emu:
            await leader.connect()
            home = vec(cfg.leader.home)
            cmd = lambda: LeaderCommand(clock.now_ns(), home, vec([8.0] * 3), vec([0.25] * 3), vec([0.0] * 3))  # noqa: E731
            for _ in range(20):
                await leader.command(cmd())
                await step(clock, leader.motors)
            emu.mute(2)
            t_mute = clock.now_ns()
            for _ in range(60):
                await leader.command(cmd())
                await asyncio.to_thread(leader.motors.wait_for_replies, 0.05, [1, 3])
                clock.advance(DT)
            s = await leader.read()
            assert s.t_ns <= t_mute  # as old as motor 2's last reply
            assert (clock.now_ns() - s.t_ns) * 1e-6 > cfg.safety.watchdog_ms
            assert leader.counters["reply_timeouts"] >= 58
            emu.mute(2, False)
            await leader.command(cmd())
            await step(clock, leader.motors)
            assert clock.now_ns() - (await leader.read()).t_ns <= 2 * DT * 1e9
            await leader.close()

    run(main())


def test_connect_fails_cleanly_when_a_motor_does_not_answer() -> None:
    async def main() -> None:
        clock = SimClock()
        cfg, lm, emu, leader = leader_rig(clock)
        with emu:
            emu.mute(3)
            leader.enable_timeout_s = 0.1
            with pytest.raises(DeviceTimeout, match=r"no reply within 100 ms from motor\(s\) 3 on virtual"):
                await leader.connect()
            assert not leader.connected and not leader.motors.is_open
            assert not emu.motor(1).enabled  # the motors that did answer were disabled again

    run(main())


def test_fault_injection_is_counted_and_survived() -> None:
    async def main() -> None:
        clock = SimClock()
        cfg, lm, emu, leader = leader_rig(clock, emu_config=EmulatorConfig(drop_replies=0.2, corrupt_ids=0.1, seed=3))
        with emu:
            leader.enable_timeout_s = 0.05
            for _ in range(20):  # the enable's own replies may be dropped: retry as an operator would
                try:
                    await leader.connect()
                    break
                except DeviceTimeout:
                    pass
            assert leader.connected
            home = vec(cfg.leader.home)
            for _ in range(200):
                s = await leader.read()
                await leader.command(LeaderCommand(clock.now_ns(), home, vec([8.0] * 3), vec([0.25] * 3), vec(lm.gravity(s.q))))
                await asyncio.to_thread(leader.motors.wait_for_replies, 0.002)
                clock.advance(DT)
            c, e = leader.counters, emu.counters
            assert c["unknown_ids"] == e["ids_corrupted"] > 0
            assert c["reply_timeouts"] > 0.2 * 600
            assert c["frames_ok"] == e["replies"] - e["ids_corrupted"]
            s = await leader.read()
            assert np.abs(np.asarray(s.q) - np.asarray(home)).max() < 0.05  # still servoing on what gets through
            await leader.close()

    run(main())


def test_orientation_from_another_device() -> None:
    async def main() -> None:
        clock = SimClock()
        lm = robot("leader")
        hand = ScriptedHand(engaged=True)
        board = SimLeader(lm, hand, [0.0, 0.3, -0.5], clock=clock)
        cfg, lm, emu, leader = leader_rig(clock, orientation=DeviceOrientation(board))
        with emu:
            await leader.connect()
            assert board.connected
            await step(clock, leader.motors, n=50)
            s = await leader.read()
            b = await board.read()
            assert np.array_equal(s.orientation, b.orientation)
            assert not np.allclose(s.orientation, np.eye(3))
            await leader.close()
            assert not board.connected

    run(main())


def test_the_handle_board_on_the_serial_stack() -> None:
    """The IMU on its serial link: the serial leader's driver and EKF against the firmware emulator
    on a pseudo-terminal, the joints from the CAN motors (real time, both emulators in threads)."""
    from sim.emulators.emulated_leader import emulated_leader

    lm = robot("leader")
    cfg = leader_cfg(channel())
    board = emulated_leader(cfg, lm)  # the serial device; only its orientation, trigger, buttons are used
    emu = MotorEmulator(
        leader_joint_motors(cfg, lm),
        settings=cfg.leader.can.bus,
        model=lm,
        q0=[0.2, 0.3, -0.5],
        physics=LEADER_PHYSICS,
        config=EmulatorConfig(brakes=True),
    )
    leader = make_leader(cfg, lm, orientation=DeviceOrientation(board))

    async def main() -> None:
        with emu:
            async with leader:
                await asyncio.sleep(0.3)
                await leader.command(LeaderCommand(0, vec([0.2, 0.3, -0.5]), vec([8.0] * 3), vec([0.25] * 3), vec([0.0] * 3)))
                await asyncio.sleep(0.01)
                s = await leader.read()
                truth = board.emulator.truth()
                err = np.degrees(np.arccos(np.clip((np.trace(truth.rotation.T @ s.orientation) - 1) / 2, -1, 1)))
                assert err < 3.0, err
                assert s.q[0] == pytest.approx(0.2, abs=1e-3)  # the joints are the CAN motors'
                assert leader.counters["imu_frames_ok"] > 100
            assert not board.connected

    run(main())


def test_leader_construction_opens_nothing_and_close_leaves_nothing_running() -> None:
    """What tests/test_leader_contract.py (where the CAN leader runs too) does not check."""
    import threading

    lm = robot("leader")
    cfg = leader_cfg(channel())
    emu = MotorEmulator(
        leader_joint_motors(cfg, lm),
        settings=cfg.leader.can.bus,
        model=lm,
        q0=cfg.leader.home,
        physics=LEADER_PHYSICS,
        config=EmulatorConfig(brakes=True),
    )
    leader = make_leader(cfg, lm)
    assert not leader.connected and not leader.motors.is_open and leader.dof == 3

    async def main() -> None:
        await leader.connect()
        await asyncio.sleep(0.05)  # the receive and idle threads run
        assert leader.counters["idle_rounds"] >= 1
        await leader.close()
        async with leader:  # again, as a context manager
            assert leader.connected
        assert not leader.connected

    with emu:
        before = {t.ident for t in threading.enumerate()}
        run(main())
        left = [t.name for t in threading.enumerate() if t.ident not in before]
        assert not left, f"threads still running after close: {left}"


# ---------------------------------------------------------------------------- the arm
def z1_table(ch: str, **extra: Any) -> dict[str, Any]:
    joints = {f"joint{i}": {"id": i, "motor": "DM8009" if i <= 3 else "DM4310"} for i in range(1, 7)}
    for i in (4, 5, 6):
        joints[f"joint{i}"].update(kp=15.0, kd=0.5)
    return {"interface": "virtual", "channel": ch, "kp": 60.0, "kd": 2.0, "stale_ms": 20.0, "joints": joints, **extra}


def arm_rig(
    clock: SimClock, *, driver_table: dict[str, Any] | None = None, q0: Any = Z1_HOME
) -> tuple[CopilotConfig, RobotModel, MotorEmulator, CanArm]:
    """The Z1 on emulated motors; ``driver_table`` is what the driver is told (default: the truth)."""
    fm = RobotModel(*Z1)
    truth = z1_table(channel())
    table = truth if driver_table is None else {**driver_table, "channel": truth["channel"]}
    cfg = config_from_dict({"follower": {"driver": "can", "urdf": Z1[0], "ee_frame": Z1[1], "home": list(Z1_HOME), "can": table}})
    joints = [j.motor_map() for j in CanArmConfig.from_table(truth).joints]
    emu = MotorEmulator(
        joints, settings=CanArmConfig.from_table(truth).settings, model=fm, q0=q0, physics=Z1_PHYSICS, clock=clock
    )
    arm = make_follower(cfg, fm, clock=clock)
    assert isinstance(arm, CanArm)
    return cfg, fm, emu, arm


def test_arm_holds_on_enable_tracks_and_disables_on_close() -> None:
    async def main() -> None:
        clock = SimClock()
        cfg, fm, emu, arm = arm_rig(clock)
        assert arm.joint_names == fm.joint_names
        with emu:
            await arm.connect()
            assert all(emu.motor(i).enabled and emu.motor(i).torque_on for i in range(1, 7))
            start = emu.joint_state()[0]
            for _ in range(300):  # holding where it is: no jump, gravity compensated
                fs = await arm.read()
                await arm.command(FollowerCommand(clock.now_ns(), fs.q, 0.0, Source.HOLD))
                await step(clock, arm.motors)
            assert np.abs(emu.joint_state()[0] - start).max() < 0.01
            errs = []
            home = np.asarray(Z1_HOME)
            for k in range(1500):
                t = k * DT
                target = home + 0.3 * np.sin(2.0 * t) * np.array([1.0, 0.5, -0.5, 1.0, 1.0, 1.0])
                await arm.read()
                await arm.command(FollowerCommand(clock.now_ns(), vec(target), 0.0, Source.HUMAN))
                await step(clock, arm.motors)
                fs = await arm.read()
                assert fs.fault is None
                if k > 300:
                    errs.append(np.abs(np.asarray(fs.q) - target).max())
            assert max(errs) < 0.015, max(errs)  # gravity compensated: without it joint3 sags 0.13 rad
            assert arm.counters["reply_timeouts"] == 0
            # A target beyond the URDF limits is clipped before it reaches the motor.
            beyond = home.copy()
            beyond[2] = 1.0  # joint3's upper limit is 0
            await arm.command(FollowerCommand(clock.now_ns(), vec(beyond), 0.0, Source.HUMAN))
            await step(clock, arm.motors)
            assert emu.motor(3).setpoint.p_des <= fm.limits.upper[2] + 1e-3
            await arm.close()
            assert not any(emu.motor(i).enabled for i in range(1, 7))

    run(main())


def test_arm_stale_motor_is_a_fault() -> None:
    async def main() -> None:
        clock = SimClock()
        cfg, fm, emu, arm = arm_rig(clock)
        with emu:
            await arm.connect()
            q = vec(Z1_HOME)
            for _ in range(20):
                await arm.command(FollowerCommand(clock.now_ns(), q, 0.0, Source.HOLD))
                await step(clock, arm.motors)
            assert (await arm.read()).fault is None
            emu.mute(4)
            for k in range(30):
                await arm.command(FollowerCommand(clock.now_ns(), q, 0.0, Source.HOLD))
                await asyncio.to_thread(arm.motors.wait_for_replies, 0.05, [1, 2, 3, 5, 6])
                clock.advance(DT)
                fs = await arm.read()
                if k < 18:
                    assert fs.fault is None
            assert fs.fault is not None and "no reply from joint4 (motor 4)" in fs.fault
            emu.mute(4, False)
            await arm.command(FollowerCommand(clock.now_ns(), q, 0.0, Source.HOLD))
            await step(clock, arm.motors)
            assert (await arm.read()).fault is None
            await arm.close()

    run(main())


@pytest.mark.parametrize("keepalive_ms", [10.0, 0.0])
def test_arm_keepalive_holds_the_pose_while_the_controller_pauses(keepalive_ms: float) -> None:
    async def main() -> None:
        clock = SimClock()
        cfg, fm, emu, arm = arm_rig(clock, driver_table={**z1_table(""), "keepalive_ms": keepalive_ms})
        with emu:
            await arm.connect()
            q = vec(Z1_HOME)
            for _ in range(100):
                await arm.command(FollowerCommand(clock.now_ns(), q, 0.0, Source.HOLD))
                await step(clock, arm.motors)
            held = emu.joint_state()[0]
            for _ in range(50):  # 250 ms of simulated time without a command
                clock.advance(0.005)
                await asyncio.sleep(0.004)  # real time for the keep-alive thread to wake
            emu.sync()
            await asyncio.to_thread(arm.motors.wait_for_replies, 0.05)
            fs = await arm.read()
            moved = np.abs(emu.joint_state()[0] - held).max()
            if keepalive_ms:
                assert arm.counters["idle_rounds"] >= 10 and emu.counters["heartbeat_trips"] == 0
                assert moved < 0.01 and fs.fault is None
            else:
                assert arm.counters["idle_rounds"] == 0 and emu.counters["heartbeat_trips"] == 6
                assert moved > 0.1 and "no reply from" in fs.fault  # torque dropped, the arm fell
            await arm.close()

    run(main())


def test_arm_refuses_to_enable_torque_with_a_wrong_offset() -> None:
    async def main() -> None:
        clock = SimClock()
        wrong = z1_table("")
        wrong["joints"]["joint3"]["sign"] = -1  # a motor mounted the other way round than configured
        cfg, fm, emu, arm = arm_rig(clock, driver_table=wrong)
        with emu:
            with pytest.raises(DeviceError, match=r"joint 'joint3' reads .* outside its URDF limits"):
                await arm.connect()
            assert not arm.connected
            assert emu.motor(3).setpoint is None and not emu.motor(3).enabled  # never a set-point

    run(main())


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda t: t.update(bitrat=5), r"\[follower.can\] bitrat: unknown key; valid keys: interface"),
        (lambda t: t["joints"]["joint2"].pop("id"), r"\[follower.can\] joints.joint2.id: required"),
        (lambda t: t["joints"]["joint2"].update(motor="AK99"), r"joints.joint2.motor: unknown motor model 'AK99'; known: AK10-9"),
        (lambda t: t["joints"]["joint2"].update(gain=3), r"\[follower.can\] joints.joint2.gain: unknown key; valid keys: id"),
        (lambda t: t["joints"]["joint2"].update(id=1), r"motor ids must be unique, repeated: 1"),
        (lambda t: t["joints"]["joint2"].update(kp=-1), r"joints.joint2.kp: must be a finite number >= 0"),
        (lambda t: t["joints"]["joint2"].update(sign=2), r"joint2: sign must be \+1 or -1"),
        (lambda t: t.update(stale_ms=0), r"\[follower.can\] stale_ms: must be a finite number > 0"),
        (lambda t: t.update(bitrate=-1), r"\[follower.can\] bitrate: must be a positive integer"),
        (lambda t: t.pop("joints"), r"\[follower.can\] joints: required"),
    ],
)
def test_arm_config_errors_name_the_key(change: Any, match: str) -> None:
    table = z1_table("x")
    change(table)
    with pytest.raises(ConfigError, match=match):
        CanArmConfig.from_table(table)


def test_arm_joint_map_must_match_the_urdf() -> None:
    fm = RobotModel(*Z1)
    table = z1_table("x")
    table["joints"]["elbow"] = table["joints"].pop("joint3")
    cfg = CanArmConfig.from_table(table)
    bus = MotorBus(cfg.motor_limits(), cfg.settings)
    with pytest.raises(ConfigError, match=r"joints.elbow: not an arm joint of 'z1_description'; arm joints: joint1, joint2"):
        CanArm(bus, cfg, fm)
    table = z1_table("x")
    del table["joints"]["joint6"]
    cfg = CanArmConfig.from_table(table)
    with pytest.raises(ConfigError, match=r"joints: no motor for joint6"):
        CanArm(MotorBus(cfg.motor_limits(), cfg.settings), cfg, fm)
    # A transmission whose motor cannot report the whole joint range is refused.
    table = z1_table("x")
    table["joints"]["joint1"]["gear"] = 6.0  # +-2.62 rad at the joint is +-15.7 rad at the motor
    cfg = CanArmConfig.from_table(table)
    with pytest.raises(ConfigError, match=r"joint 'joint1': URDF range .* exceeds what joint1 \(motor 1\) can report"):
        CanArm(MotorBus(cfg.motor_limits(), cfg.settings), cfg, fm)
    with pytest.raises(ConfigError, match=r"\[follower.can\]"):
        config_from_dict({"follower": {"driver": "can"}})


# ---------------------------------------------------------------------------- the motor bus
def test_motor_bus_counts_what_it_cannot_use_and_leaves_an_injected_bus_open() -> None:
    ch = channel()
    lim = MOTOR_MODELS["AK60-6"]
    other = can.Bus(interface="virtual", channel=ch)
    injected = can.Bus(interface="virtual", channel=ch)
    bus = MotorBus({1: lim, 2: lim}, CanSettings(interface="virtual", channel=ch), bus=injected)
    try:
        bus.open()
        good = pack_reply(MotorReply(motor_id=2, position=1.0, velocity=0.0, torque=0.0), lim)
        other.send(can.Message(arbitration_id=0, data=good, is_extended_id=False))
        other.send(
            can.Message(
                arbitration_id=0,
                data=pack_reply(MotorReply(motor_id=9, position=0, velocity=0, torque=0), lim),
                is_extended_id=False,
            )
        )
        other.send(can.Message(arbitration_id=0, data=b"\x01\x02", is_extended_id=False))
        other.send(can.Message(arbitration_id=0x141, data=good, is_extended_id=False))
        other.send(can.Message(arbitration_id=0, data=good, is_extended_id=True))
        for _ in range(200):
            c = bus.counters
            if c["frames_ok"] + c["unknown_ids"] + c["frames_bad"] + c["foreign"] >= 5:
                break
            other.recv(timeout=0.005)
        assert (c["frames_ok"], c["unknown_ids"], c["frames_bad"], c["foreign"]) == (1, 1, 1, 2)
        assert bus.latest(2).reply.position == pytest.approx(1.0, abs=1e-3) and bus.latest(1) is None
        with pytest.raises(ConfigError, match="motor id 5 is not on this bus; motors: 1, 2"):
            bus.enable([5])
        bus.enable()
        frames = [other.recv(timeout=1.0) for _ in range(2)]
        assert sorted(m.arbitration_id for m in frames) == [1, 2]
        assert all(bytes(m.data) == b"\xff" * 7 + b"\xfc" for m in frames)
    finally:
        bus.close()
    injected.send(can.Message(arbitration_id=1, data=b"\x00"))  # still open: whoever made it closes it
    injected.shutdown()
    other.shutdown()


def test_the_emulator_survives_a_failing_hand() -> None:
    def broken(t: float, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        raise RuntimeError("the hand model broke")

    lim = MOTOR_MODELS["AK60-6"]
    ch = channel()
    joints = joint_motors([1], [lim])
    with MotorEmulator(joints, settings=CanSettings(interface="virtual", channel=ch), external=broken) as emu:
        with MotorBus({1: lim}, CanSettings(interface="virtual", channel=ch)) as bus:
            bus.enable()
            bus.send_commands({1: MitCommand(kp=5.0)})
            assert bus.wait_for_replies(0.5) == []
            assert emu.counters["errors"] > 0 and "the hand model broke" in emu.last_error


def test_motor_bus_open_errors() -> None:
    lim = MOTOR_MODELS["AK60-6"]
    with pytest.raises(ConfigError, match=r"interface: unknown python-can interface 'cannn'; valid: canalystii"):
        MotorBus({1: lim}, CanSettings(interface="cannn", channel="x")).open()
    with pytest.raises(ConnectionLost, match=r"cannot open CAN interface 'socketcan' channel 'no-such-can9'"):
        MotorBus({1: lim}, CanSettings(interface="socketcan", channel="no-such-can9")).open()
    with pytest.raises(ConfigError, match="must be in 1..15 .* and differ from host_id 0"):
        MotorBus({16: lim}, CanSettings(id_bits=4))
    with pytest.raises(ConfigError, match="bitrate: must be a positive integer"):
        CanSettings(bitrate=0)


def test_leader_config_can_fields() -> None:
    def load(**table: Any) -> CopilotConfig:
        return config_from_dict({"leader": {"driver": "can", "can": {"motor_ids": [1, 2, 3], **table}}})

    with pytest.raises(ConfigError, match=r"\[leader.can\] motor_ids: one motor id per joint \(3\) is required"):
        load(motor_ids=[1, 2])
    with pytest.raises(ConfigError, match=r"\[leader.can\] motor_ids: must be unique"):
        load(motor_ids=[1, 2, 2])
    with pytest.raises(ConfigError, match=r"\[leader.can\] motors: one name for all joints or one per joint"):
        load(motors=["DM4310", "DM4310"])
    with pytest.raises(ConfigError, match=r"\[leader.can\] offsets: must be 3 finite numbers"):
        load(offsets=[0.0])
    with pytest.raises(ConfigError, match=r"\[leader.can\] bus.bitrate: must be a positive integer"):
        load(bus={"bitrate": 0})
    with pytest.raises(ConfigError, match=r"\[leader.can\] bus.interfac: unknown key; valid keys: interface"):
        load(bus={"interfac": "virtual"})
    with pytest.raises(ConfigError, match=r"can: driver 'can' needs a \[leader.can\] table"):
        config_from_dict({"leader": {"driver": "can"}})
    cfg = load(motors=["AK99"])
    with pytest.raises(ConfigError, match=r"\[leader.can\] motors: unknown motor model 'AK99'"):
        make_leader(cfg, robot("leader"))
    # Without offsets the motors were zeroed at the reference pose (home when none is set).
    joints = leader_joint_motors(load(), robot("leader"))
    assert [j.offset for j in joints] == list(CopilotConfig().leader.home)
    assert [j.name for j in joints] == list(robot("leader").joint_names)


def test_bus_load_and_the_rate_limit() -> None:
    assert frame_bits(8) == 111
    assert bus_load(6, 1000.0, 1_000_000) == pytest.approx(1.332)
    assert bus_load(3, 1000.0, 1_000_000) == pytest.approx(0.666)
    table = {**z1_table("x"), "max_rate_hz": 0.0}
    cfg = config_from_dict({"follower": {"driver": "can", "urdf": Z1[0], "ee_frame": Z1[1], "home": list(Z1_HOME), "can": table}})
    with pytest.raises(
        ConfigError, match=r"\[follower.can\] max_rate_hz: 6 motors at 1000 Hz need 133% of a 1 Mbit/s bus.*at most 676 Hz"
    ):
        make_follower(cfg, RobotModel(*Z1))
    # 500 Hz: every other 1 kHz tick goes out, the newest target each time.
    clock = SimClock()
    lim = MOTOR_MODELS["AK60-6"]
    bus = MotorBus({1: lim}, CanSettings(interface="virtual", channel=channel(), max_rate_hz=500.0), clock=clock)
    with bus:
        sent = []
        for _ in range(10):
            sent.append(bus.send_commands({1: MitCommand()}))
            clock.advance(DT)
    assert sent == [1, 0] * 5 and bus.counters["rounds_skipped"] == 5


def test_the_example_config_drives_its_arm() -> None:
    """configs/can_arm.toml, with its bus swapped for a virtual one, against emulated motors."""
    import tomllib
    from pathlib import Path

    doc = tomllib.loads((Path(__file__).parents[1] / "configs" / "can_arm.toml").read_text())
    doc["follower"]["can"].update(interface="virtual", channel=channel())
    cfg = config_from_dict(doc, "can_arm.toml")
    fm = RobotModel(cfg.follower.urdf, cfg.follower.ee_frame)
    assert fm.dof == 6
    arm = make_follower(cfg, fm)
    assert isinstance(arm, CanArm) and [j.motor_id for j in arm.joints] == [1, 2, 3, 4, 5, 6]
    assert arm.joints[4].sign == -1 and arm.arm[1].kp == 80.0 and arm.arm[5].kd == 0.3
    assert fm.limits.contains(cfg.follower.home)
    emu = MotorEmulator(
        list(arm.joints),
        settings=arm.config.settings,
        model=fm,
        q0=cfg.follower.home,
        physics=Z1_PHYSICS,
        config=EmulatorConfig(brakes=True),
    )

    async def main() -> None:
        with emu:
            async with arm:
                await asyncio.sleep(0.05)  # the keep-alive holds the pose
                fs = await arm.read()
                assert fs.fault is None and np.allclose(fs.q, cfg.follower.home, atol=0.02)
                assert arm.counters["idle_rounds"] >= 2

    run(main())


# ---------------------------------------------------------------------------- the controller
def test_controller_teleop_from_the_can_leader() -> None:
    """The controller runs on the CAN leader (a hand holds the handle) and a kinematic Panda."""
    clock = SimClock()
    home = np.array(CopilotConfig().leader.home)

    def hand(t: float, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        goal = home + np.array([0.4 * np.sin(2.0 * t), 0.15 * np.sin(3.0 * t), 0.0])
        return 2.0 * (goal - q) - 0.05 * dq  # the person's grip: a spring to where the hand goes

    cfg, lm, emu, leader = leader_rig(clock, external=hand)
    fm = robot("panda")
    follower = KinematicFollower(fm, cfg.follower.home, tau_s=0.005, clock=clock)
    c = Controller(
        cfg, leader=leader, follower=follower, leader_model=lm, follower_model=fm, policy=make_policy("replay"), clock=clock
    )
    ticks = {"n": 0}
    modes: list[Mode] = []

    async def advance(dt: float) -> None:
        if leader.connected:  # motor 2 is silent from tick 700 on: wait only for those that answer
            await asyncio.to_thread(leader.motors.wait_for_replies, 0.5, [1, 3] if ticks["n"] >= 700 else None)
        ticks["n"] += 1
        if ticks["n"] == 700:
            modes.append(c.mode)
            emu.mute(2)

    async def main() -> None:
        q_follow0 = np.array(follower._q)
        c.send(OperatorAction.RESUME)
        with emu:
            await c.run_lockstep(0.8, advance)
        return q_follow0

    q_follow0 = run(main())
    assert modes[0] is Mode.TELEOP  # the person drove until motor 2 went silent, then:
    assert len(c.metrics.holds) == 1 and "leader data stale" in c.metrics.holds[0][0]
    assert 0.700 + 0.050 <= c.metrics.holds[0][1] <= 0.700 + 0.053  # the watchdog's 50 ms after the last reply
    assert c.mode is Mode.HOLD
    # Before that, the person drove the follower through the leader.
    assert c.bus.teleop_command.count >= 690
    assert np.abs(np.array(follower._q) - q_follow0).max() > 0.05
    # The leader got the controller's torques: gravity held the arm up while the hand swung the yaw.
    e = emu.counters
    assert e["setpoints"] >= 3 * 690 and e["heartbeat_trips"] == 0
    assert not any(emu.motor(i).enabled for i in (1, 2, 3))  # shutdown disabled the motors


def test_controller_drives_the_can_arm_and_holds_on_its_fault() -> None:
    clock = SimClock()
    cfg, fm, emu, arm = arm_rig(clock)
    lm = robot("leader")
    hand = ScriptedHand(speed=0.1)
    full = CopilotConfig(follower=cfg.follower)
    leader = SimLeader(lm, hand, np.asarray(full.leader.home), clock=clock)
    c = Controller(
        full, leader=leader, follower=arm, leader_model=lm, follower_model=fm, policy=make_policy("replay"), clock=clock
    )
    errs: list[float] = []
    ticks = {"n": 0}

    async def advance(dt: float) -> None:
        if arm.connected:  # motor 3 is silent from tick 900 on: wait only for those that answer
            await asyncio.to_thread(arm.motors.wait_for_replies, 0.5, [1, 2, 4, 5, 6] if ticks["n"] >= 900 else None)
        ticks["n"] += 1
        if 400 < ticks["n"] < 900 and c._last_follower is not None:
            errs.append(float(np.abs(np.asarray(c._last_follower.q) - c._last_q).max()))
        if ticks["n"] == 900:
            emu.mute(3)

    async def main() -> None:
        c.send(OperatorAction.RESUME)
        with emu:
            await c.run_lockstep(1.0, advance)

    run(main())
    assert c.bus.teleop_command.count >= 850
    assert max(errs) < 0.012, max(errs)  # the arm follows the forwarded targets
    faults = [h for h in c.metrics.holds if "follower fault" in h[0]]
    assert faults and "no reply from joint3 (motor 3)" in faults[0][0]
    # stale_ms (20 ms) after motor 3's last reply, which came up to one 500 Hz round before the mute.
    assert 0.900 + 0.018 <= faults[0][1] <= 0.900 + 0.024
    assert not any(emu.motor(i).enabled for i in range(1, 7))


# ---------------------------------------------------------------------------- the CLI
def test_cli_emulate_motors(capsys: pytest.CaptureFixture[str]) -> None:
    from copilot.cli import main

    assert (
        main(["emulate", "motors", "--ids", "1,2,3", "--interface", "virtual", "--channel", channel(), "--duration", "0.05"]) == 0
    )
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(out["motors"]) == {"1", "2", "3"} and out["counters"]["replies"] == 0
    assert (
        main(
            [
                "emulate",
                "motors",
                "--ids",
                "1",
                "--interface",
                "virtual",
                "--channel",
                "x",
                "--motor",
                "AK99",
                "--duration",
                "0.01",
            ]
        )
        == 2
    )
    assert "unknown motor model 'AK99'" in capsys.readouterr().err
