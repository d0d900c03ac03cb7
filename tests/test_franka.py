"""The Franka driver's logic on the fake pylibfranka: threading, holding, reflexes, force, gripper, stop.

The fake (``sim.emulators.franka``) runs a simulated Panda at 1 kHz on the driver's RT thread and
makes the checks the robot makes on a command stream (start pose, limits, velocity, acceleration
and jerk, torque rate), so a driver that sends a discontinuous stream fails these tests with the
reflex the real robot would raise.
"""

from __future__ import annotations

import asyncio
import sys
import threading
import time
from collections.abc import Awaitable, Callable
from pathlib import Path

import numpy as np
import pytest

from copilot.config import load_config
from copilot.errors import ConfigError, ConnectionLost, DeviceError, DriverUnavailable
from copilot.kinematics import RobotModel
from copilot.messages import FollowerCommand, FollowerState, Source
from copilot.registry import make_follower
from drivers.franka.config import FrankaConfig
from drivers.franka.gripper import BackendSpec, GripperProcess, _GripperWorker
from drivers.franka.robot import FrankaFollower, JointReference, external_force
from sim.emulators import franka as franka_fake
from sim.emulators.franka import (
    PANDA_DDDQ_MAX,
    PANDA_DDQ_MAX,
    PANDA_DQ_MAX,
    ControlException,
    FakeFranka,
    JointPositions,
)
from tests.conftest import robot

ROOT = Path(__file__).resolve().parents[1]
HOME = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])
# A target reached by moving every joint (all well inside the limits).
TARGET = HOME + np.array([0.15, 0.1, -0.1, 0.15, 0.2, -0.15, 0.2])


def panda() -> RobotModel:
    return robot("panda")


def make(cfg: FrankaConfig | None = None, fake: FakeFranka | None = None, **kw: object) -> tuple[FrankaFollower, FakeFranka]:
    fake = fake or FakeFranka(HOME)
    cfg = cfg or FrankaConfig(ip="172.16.0.2", gripper_speed=0.2)
    return FrankaFollower(panda(), cfg, backend=fake, **kw), fake  # type: ignore[arg-type]


def cmd(q: np.ndarray, gripper: float = 0.0, source: Source = Source.HUMAN) -> FollowerCommand:
    return FollowerCommand(time.monotonic_ns(), np.asarray(q, dtype=np.float64), gripper, source)


async def stream(
    f: FrankaFollower,
    q: np.ndarray | Callable[[float], np.ndarray],
    seconds: float,
    gripper: float = 0.0,
    source: Source = Source.HUMAN,
) -> None:
    """Send commands every ~2 ms for ``seconds`` (a function of the elapsed time or a fixed target)."""
    t0 = time.monotonic()
    while (t := time.monotonic() - t0) < seconds:
        await f.command(cmd(q(t) if callable(q) else q, gripper, source))
        await asyncio.sleep(0.002)


async def until(pred: Callable[[], bool], timeout: float, what: str) -> float:
    """Wait (without blocking the loop) until ``pred()``; returns the time it took [s]."""
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        await asyncio.sleep(0.002)
    return time.monotonic() - t0


def run(main: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(main())


# ----------------------------------------------------------------------- the reference
def test_reference_is_continuous_within_limits_and_does_not_overshoot() -> None:
    cfg = FrankaConfig()
    ref = JointReference(HOME, cfg.max_velocity, cfg.max_acceleration, cfg.max_jerk)
    goal = HOME + 1.0
    qs = np.array([HOME, HOME, HOME] + [ref.step(goal, None, 0.001).copy() for _ in range(3000)])  # from rest
    v = np.diff(qs, axis=0) / 1e-3
    a = np.diff(v, axis=0) / 1e-3
    j = np.diff(a, axis=0) / 1e-3
    assert np.all(np.abs(v) <= np.asarray(cfg.max_velocity) + 1e-9)
    assert np.all(np.abs(a) <= np.asarray(cfg.max_acceleration) + 1e-6)
    assert np.all(np.abs(j) <= np.asarray(cfg.max_jerk) + 1e-3)
    assert np.max(qs - goal) < 1e-9  # no overshoot
    assert np.max(np.abs(qs[-1] - goal)) < 1e-9 and ref.at_rest()


def test_reference_tracks_a_moving_target_with_its_velocity() -> None:
    cfg = FrankaConfig()
    ref = JointReference(HOME, cfg.max_velocity, cfg.max_acceleration, cfg.max_jerk)
    err = []
    for k in range(4000):
        t = k * 1e-3
        target = HOME + 0.3 * np.sin(np.pi * t)
        ref.step(target, np.full(7, 0.3 * np.pi * np.cos(np.pi * t)), 1e-3)
        if t > 2.0:
            err.append(np.max(np.abs(ref.q - target)))
    assert max(err) < 3e-3  # the velocity feed-forward removes the lag


# -------------------------------------------------------------------------- connecting
def test_connect_configures_the_robot_and_reads_its_state() -> None:
    async def main() -> None:
        cfg = FrankaConfig(ip="10.0.0.2", lower_torque_thresholds=(10.0,) * 7, joint_impedance=(1000.0,) * 7)
        f, fake = make(cfg)
        assert fake.robot is None  # constructing touched nothing
        await f.connect()
        try:
            robot_ = fake.robot
            assert robot_ is not None and robot_.address == "10.0.0.2"
            assert robot_.collision_behavior is not None
            assert robot_.collision_behavior[0] == [10.0] * 7
            assert robot_.collision_behavior[3] == list(cfg.upper_force_thresholds)
            assert np.all(robot_.joint_impedance == 1000.0)
            assert robot_.mode is franka_fake.RobotMode.Move  # the control loop runs
            s = await f.read()
            assert isinstance(s, FollowerState) and s.fault is None
            np.testing.assert_allclose(s.q, HOME, atol=1e-9)
            assert s.ee_force is not None and s.ee_force.shape == (3,)
            assert f.rt_thread is not None and f.rt_thread.is_alive()
        finally:
            await f.close()

    run(main)


def test_connect_errors_are_clear() -> None:
    async def main() -> None:
        f, _ = make(fake=FakeFranka(HOME, reachable=False))
        with pytest.raises(ConnectionLost, match="cannot reach the robot at '172.16.0.2'.*FCI"):
            await f.connect()
        assert not f.connected
        f, _ = make(fake=FakeFranka(HOME, realtime_kernel=False))
        with pytest.raises(DeviceError, match="real-time kernel.*realtime = false"):
            await f.connect()
        f, _ = make(FrankaConfig(ip="x", realtime=False), fake=FakeFranka(HOME, realtime_kernel=False))
        await f.connect()  # realtime = false accepts the non-RT kernel
        await f.close()

    run(main)


def test_missing_pylibfranka_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pylibfranka", None)  # import pylibfranka now fails
    f = FrankaFollower(panda(), FrankaConfig(ip="x"))
    with pytest.raises(DriverUnavailable, match=r"pip install 'copilot\[franka\]'"):
        asyncio.run(f.connect())
    assert isinstance(DriverUnavailable("x"), ImportError)


def test_only_a_seven_joint_model_is_accepted() -> None:
    with pytest.raises(ConfigError, match="7 joints.*shoulder_pan_joint"):
        FrankaFollower(robot("ur5"), FrankaConfig(ip="x"), backend=FakeFranka())


# -------------------------------------------------------------------- tracking commands
@pytest.mark.parametrize("mode", ["position", "impedance"])
def test_tracks_commands_without_violating_the_robots_limits(mode: str) -> None:
    async def main() -> None:
        f, fake = make(FrankaConfig(ip="x", control_mode=mode, gripper=False))
        await f.connect()
        try:
            await stream(f, TARGET, 1.2)
            s = await f.read()
            tol = 1e-3 if mode == "position" else 0.02
            assert np.max(np.abs(s.q - TARGET)) < tol, s.q - TARGET
            # A far jump of the target still gives a stream the robot accepts (no reflex).
            far = np.clip(HOME + np.array([1.0, 0.6, -1.0, 0.8, 1.2, 0.8, -1.5]), f._lo, f._hi)  # noqa: SLF001
            await stream(f, far, 1.8)
            s = await f.read()
            assert np.max(np.abs(s.q - far)) < 5 * tol, s.q - far
            assert f.counters["reflexes"] == 0 and s.fault is None, (s.fault, fake.robot.history)
            assert f.counters["cycles"] > 1000  # it ran at (about) the robot's rate all along
        finally:
            await f.close()

    run(main)


def test_commands_are_clamped_to_the_joint_limits_and_checked() -> None:
    async def main() -> None:
        f, fake = make(FrankaConfig(ip="x", gripper=False, joint_margin=0.02))
        with pytest.raises(DeviceError, match="before connect"):
            await f.command(cmd(HOME))
        await f.connect()
        try:
            with pytest.raises(DeviceError, match="6 joint values, expected 7"):
                await f.command(cmd(HOME[:6]))
            with pytest.raises(DeviceError, match="not finite"):
                await f.command(cmd(np.full(7, np.nan)))
            beyond = HOME.copy()
            beyond[3] = 0.5  # joint 4's upper limit is -0.0698: a 2 rad move to the clamped target
            highest = -np.inf
            t0 = time.monotonic()
            while time.monotonic() - t0 < 6.0:
                await stream(f, beyond, 0.1)
                s = await f.read()
                highest = max(highest, float(s.q[3]))
                if abs(s.q[3] - (-0.0698 - 0.02)) < 1e-3 and abs(s.dq[3]) < 1e-3:
                    break
            assert s.q[3] == pytest.approx(-0.0698 - 0.02, abs=1e-3)
            assert highest <= -0.0698 - 0.02 + 1e-3  # never beyond the clamped limit
            assert f.counters["reflexes"] == 0
        finally:
            await f.close()

    run(main)


# ------------------------------------------------------------------- the watchdog: hold
def test_a_stale_command_makes_the_driver_hold_its_pose() -> None:
    async def main() -> None:
        # A watchdog well above the event loop's stalls on a loaded test machine.
        f, fake = make(FrankaConfig(ip="x", gripper=False), watchdog_s=0.15)
        await f.connect()
        try:
            # A ramp at 0.3 rad/s on every joint, then the commands stop.
            await stream(f, lambda t: HOME + 0.3 * t, 0.5)
            holds = f.counters["stale_holds"]
            q_last = (await f.read()).q.copy()
            await asyncio.sleep(0.6)
            s1 = await f.read()
            await asyncio.sleep(0.3)
            s2 = await f.read()
            assert f.counters["stale_holds"] == holds + 1
            assert np.max(np.abs(s2.q - s1.q)) < 1e-6  # it holds
            assert np.max(np.abs(s2.dq)) < 1e-3
            # ... near where the stream stopped: at most the extrapolation and the braking distance.
            assert np.max(np.abs(s2.q - q_last)) < 0.05
            assert f.counters["reflexes"] == 0
            # Fresh commands are followed again.
            await stream(f, TARGET, 1.0)
            assert np.max(np.abs((await f.read()).q - TARGET)) < 1e-3
        finally:
            await f.close()

    run(main)


# ----------------------------------------------------------------- reflexes and recovery
def test_reflex_is_a_fault_then_recovered_and_the_driver_holds_until_resumed() -> None:
    async def main() -> None:
        f, fake = make(FrankaConfig(ip="x", gripper=False, fault_latch_s=0.3))
        await f.connect()
        try:
            await stream(f, TARGET, 0.8)
            assert fake.robot is not None
            fake.robot.trigger_reflex("joint_reflex")
            await until(lambda: f._state is not None and f._state.fault is not None, 5.0, "the fault")  # noqa: SLF001
            s = await f.read()
            assert "reflex" in s.fault and "joint_reflex" in s.fault
            await until(lambda: f.counters["recoveries"] == 1, 10.0, "the recovery")
            assert f.counters["reflexes"] == 1
            q_after = (await f.read()).q.copy()
            # While the controller holds (HOLD commands elsewhere), the driver keeps the measured pose.
            await stream(f, HOME, 0.2, source=Source.HOLD)
            s = await f.read()
            assert s.fault is not None  # still latched
            await stream(f, HOME, 0.3, source=Source.HOLD)
            s = await f.read()
            assert s.fault is None  # the latch is over; the controller stays in HOLD until a resume
            assert np.max(np.abs(s.q - q_after)) < 1e-6
            # The operator resumed: commands come from the human channel and are followed.
            await stream(f, HOME, 1.0)
            assert np.max(np.abs((await f.read()).q - HOME)) < 1e-3
            assert fake.robot.history == ["start position", "reflex joint_reflex", "start position"]
        finally:
            await f.close()

    run(main)


def test_a_failed_recovery_is_a_permanent_fault_until_reconnect() -> None:
    async def main() -> None:
        f, fake = make(FrankaConfig(ip="x", gripper=False, fault_latch_s=0.05))
        await f.connect()
        fake.recovery_failures = 1
        assert fake.robot is not None
        fake.robot.trigger_reflex()
        await until(lambda: f.counters["permanent_fault"] == 1, 10.0, "the permanent fault")
        await asyncio.sleep(0.2)  # well past the latch
        s = await f.read()
        assert s.fault is not None and "recovery failed" in s.fault
        assert f.counters["recovery_failures"] == 1
        assert f.rt_thread is not None and not f.rt_thread.is_alive()
        await f.close()
        await f.connect()  # the robot is still in Reflex: connecting recovers it
        try:
            assert (await f.read()).fault is None
            await stream(f, TARGET, 1.0)
            assert np.max(np.abs((await f.read()).q - TARGET)) < 1e-3
        finally:
            await f.close()

    run(main)


@pytest.mark.parametrize("auto_recovery", [True, False])
def test_recoveries_are_bounded(auto_recovery: bool) -> None:
    async def main() -> None:
        f, fake = make(FrankaConfig(ip="x", gripper=False, auto_recovery=auto_recovery, max_recoveries=1))
        await f.connect()
        try:
            assert fake.robot is not None
            fake.robot.trigger_reflex()
            if auto_recovery:
                await until(lambda: f.counters["recoveries"] == 1, 10.0, "the first recovery")
                await until(lambda: fake.robot is not None and fake.robot.mode is franka_fake.RobotMode.Move, 10.0, "restart")
                fake.robot.trigger_reflex()
            await until(lambda: f.counters["permanent_fault"] == 1, 10.0, "the permanent fault")
            fault = (await f.read()).fault
            assert fault is not None
            assert ("recoveries within" in fault) if auto_recovery else ("automatic recovery is off" in fault)
            assert f.counters["reflexes"] == (2 if auto_recovery else 1)
        finally:
            await f.close()

    run(main)


def test_too_much_force_is_a_cartesian_reflex() -> None:
    async def main() -> None:
        cfg = FrankaConfig(ip="x", gripper=False, upper_force_thresholds=(30.0, 30.0, 30.0, 50.0, 50.0, 50.0))
        f, fake = make(cfg)
        await f.connect()
        try:
            fake.external_force = np.array([0.0, 0.0, 25.0])
            await asyncio.sleep(0.05)
            assert (await f.read()).fault is None
            fake.external_force = np.array([0.0, 0.0, 35.0])
            await until(lambda: f.counters["reflexes"] == 1, 5.0, "the reflex")
            fake.external_force = np.zeros(3)
            await until(lambda: f.counters["recoveries"] == 1, 10.0, "the recovery")
            assert "cartesian_reflex" in (f._latched or "")  # noqa: SLF001
        finally:
            await f.close()

    run(main)


def test_the_controller_holds_on_a_reflex_and_only_the_operator_resumes() -> None:
    """End to end at wall-clock rate: teleop, a reflex, HOLD, the recovery, a resume."""
    from copilot.config import CopilotConfig, FollowerConfig, SafetyConfig
    from copilot.controller import Controller
    from copilot.messages import Mode, OperatorAction
    from copilot.policy import make_policy
    from sim.leader import ScriptedHand, SimLeader

    async def main() -> None:
        franka = FrankaConfig(ip="x", gripper=False, fault_latch_s=0.2)
        # A watchdog that a loaded test machine's stalls do not trip.
        cfg = CopilotConfig(follower=FollowerConfig(driver="franka", franka=franka), safety=SafetyConfig(watchdog_ms=250))
        lm, fm = robot("leader"), panda()
        fake = FakeFranka(np.asarray(cfg.follower.home))
        follower = make_follower(cfg, fm, backend=fake)
        leader = SimLeader(lm, ScriptedHand(speed=0.05), np.asarray(cfg.leader.home))
        c = Controller(cfg, leader=leader, follower=follower, leader_model=lm, follower_model=fm, policy=make_policy("replay"))

        async def resume(what: str) -> None:
            t0 = time.monotonic()
            while c.mode is not Mode.TELEOP:
                assert time.monotonic() - t0 < 5.0, f"no {what}: {c.bus.faults.latest()}"
                c.send(OperatorAction.RESUME)
                await asyncio.sleep(0.1)

        task = asyncio.create_task(c.run(duration_s=20.0))
        try:
            await until(lambda: follower.connected and c.bus.mode.latest() is not None, 5.0, "the start")
            await resume("teleop")
            await asyncio.sleep(0.3)
            assert fake.robot is not None
            fake.robot.trigger_reflex("cartesian_reflex")
            await until(lambda: c.mode is Mode.HOLD, 10.0, "HOLD")
            await asyncio.sleep(0.05)
            reasons = [r for r, _ in c.metrics.holds]
            assert any("follower fault" in r and "cartesian_reflex" in r for r in reasons), reasons
            await until(lambda: follower.counters["recoveries"] == 1 and follower.fault is None, 5.0, "the recovery")
            await asyncio.sleep(0.2)
            assert c.mode is Mode.HOLD  # a recovered fault does not resume by itself
            await resume("teleop again")
            await asyncio.sleep(0.3)
            assert follower.counters["reflexes"] == 1 and (await follower.read()).fault is None
        finally:
            c.stop()
            await task
        assert fake.robot.history == ["start position", "reflex cartesian_reflex", "start position", "finish position"]

    run(main)


# ------------------------------------------------------------------------ external force
def test_external_force_is_the_force_on_the_hand_in_the_base_frame() -> None:
    model = panda()

    def fk(q: np.ndarray) -> np.ndarray:
        p = model.fk(q)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = p.rotation, p.position
        return T

    async def main() -> None:
        fake = FakeFranka(HOME, fk=fk)
        f, _ = make(FrankaConfig(ip="x", gripper=False, force_deadband=0.0), fake=fake)
        await f.connect()
        try:
            applied = np.array([3.0, -2.0, 10.0])  # pushing the hand up, a little forward and right
            fake.external_force = applied
            await asyncio.sleep(0.02)
            s = await f.read()
            np.testing.assert_allclose(s.ee_force, applied, atol=1e-9)
            # The stiffness-frame estimate rotated into the base frame says the same (a driver that
            # read K_F_ext_hat_K without rotating it would not).
            assert fake.robot is not None
            raw = fake.robot._state()  # noqa: SLF001
            R = fk(np.asarray(raw.q))[:3, :3]
            np.testing.assert_allclose(-(R @ np.asarray(raw.K_F_ext_hat_K[:3])), s.ee_force, atol=1e-9)
            assert not np.allclose(raw.K_F_ext_hat_K[:3], raw.O_F_ext_hat_K[:3])
        finally:
            await f.close()

    run(main)


def test_external_force_deadband_and_sign() -> None:
    w = np.array([0.0, 0.0, -5.0, 1.0, 1.0, 1.0])  # libfranka: the robot pushes down 5 N
    np.testing.assert_allclose(external_force(w), [0.0, 0.0, 5.0])
    np.testing.assert_allclose(external_force(w, sign=1.0), [0.0, 0.0, -5.0])
    np.testing.assert_allclose(external_force(w, deadband=2.0), [0.0, 0.0, 3.0])
    np.testing.assert_allclose(external_force(w, deadband=6.0), np.zeros(3))
    with pytest.raises(DeviceError, match="6 values"):
        external_force(np.zeros(3))


# ---------------------------------------------------------------------------- the gripper
def test_gripper_moves_grasps_and_never_blocks_the_arm() -> None:
    async def main() -> None:
        fake = FakeFranka(HOME, object_width=0.03)
        f, _ = make(FrankaConfig(ip="x", gripper_speed=0.1, gripper_deadband=0.05, grasp_threshold=0.9), fake=fake)
        await f.connect()
        try:
            hand = fake.gripper
            assert hand is not None and hand.calls == []
            assert (await f.read()).gripper == pytest.approx(0.0)
            # Half closed: a move to 4 cm that blocks the worker ~0.4 s, while the arm keeps its 1 kHz.
            cycles = f.counters["cycles"]
            t0 = time.monotonic()
            await stream(f, TARGET, 0.2, gripper=0.5)
            assert hand.calls == [("move", pytest.approx(0.04))]
            await stream(f, TARGET, 0.02, gripper=0.52)  # inside the deadband: no new command
            await until(lambda: abs(f._state.gripper - 0.5) < 0.01, 10.0, "the fingers at half")  # noqa: SLF001
            rate = (f.counters["cycles"] - cycles) / (time.monotonic() - t0)
            assert rate > 300, rate  # the RT loop kept cycling through the blocking move (~0 if it waited)
            assert len(hand.calls) == 1
            # Fully closed: a grasp, which stops on the 3 cm object.
            await stream(f, TARGET, 0.05, gripper=1.0)
            await until(lambda: f._state.gripper > 0.6, 10.0, "the grasp")  # noqa: SLF001
            assert hand.calls[-1] == ("grasp", 0.0)
            await until(lambda: hand.read_once().is_grasped, 10.0, "the grasp to end")
            await asyncio.sleep(0.15)  # a poll of the Hand's width
            assert (await f.read()).gripper == pytest.approx(1.0 - 0.03 / 0.08, abs=0.01)
            assert hand.read_once().is_grasped
            # Open again.
            await stream(f, TARGET, 0.05, gripper=0.0)
            await until(lambda: f._state.gripper < 0.01, 10.0, "the fingers open")  # noqa: SLF001
            assert hand.calls[-1] == ("move", pytest.approx(0.08))
            assert f.counters["gripper_errors"] == 0 and f.counters["gripper_commands"] == 3
        finally:
            await f.close()

    run(main)


def test_close_interrupts_a_running_gripper_move() -> None:
    async def main() -> None:
        f, fake = make(FrankaConfig(ip="x", gripper_speed=0.01))  # an 8 s move
        await f.connect()
        await stream(f, HOME, 0.05, gripper=1.0)
        await until(lambda: f._gripper is not None and f._gripper.busy, 5.0, "the move")  # noqa: SLF001
        t0 = time.monotonic()
        await f.close()
        assert time.monotonic() - t0 < 1.0

    run(main)


def test_the_hand_gets_a_process_of_its_own_in_thread_mode_too() -> None:
    """With a backend by name for the Hand, its GIL-holding moves (pylibfranka's) run in a process
    of their own and the RT thread keeps cycling; an injected object alone gets a worker thread."""

    async def main() -> None:
        spec = BackendSpec.of("sim.emulators.franka:FakeFranka", {"q0": HOME.tolist(), "gripper_hold_gil": True})
        f, fake = make(FrankaConfig(ip="x", gripper_speed=0.08), gripper_backend=spec)  # a 0.5 s move
        await f.connect()
        try:
            hand = f._gripper  # noqa: SLF001
            assert isinstance(hand, GripperProcess) and fake.gripper is None  # not this process's fake
            proc = hand.process
            assert proc is not None and proc.is_alive()
            await stream(f, TARGET, 0.05, gripper=0.0)
            await until(lambda: f.counters["gripper_commands"] == 1, 10.0, "the first goal")
            cycles, t0 = f.counters["cycles"], time.monotonic()
            await stream(f, TARGET, 0.05, gripper=0.5)
            await until(lambda: abs(f._state.gripper - 0.5) < 0.01, 10.0, "the fingers at half")  # noqa: SLF001
            rate = (f.counters["cycles"] - cycles) / (time.monotonic() - t0)
            assert rate > 300, rate  # a worker thread holding the GIL here would leave ~0 cycles
            assert f.counters["gripper_commands"] == 2 and f.counters["gripper_errors"] == 0
        finally:
            await f.close()
        assert proc.exitcode == 0
        g, _ = make(FrankaConfig(ip="x"))
        assert g.gripper_backend is None  # an object cannot cross: the worker thread
        await g.connect()
        try:
            assert isinstance(g._gripper, _GripperWorker)  # noqa: SLF001
        finally:
            await g.close()

    run(main)


# ----------------------------------------------------------------------- the clean stop
def test_close_decelerates_finishes_the_motion_and_keeps_the_pose() -> None:
    async def main() -> None:
        f, fake = make(FrankaConfig(ip="x", gripper=False))
        await f.connect()
        await stream(f, lambda t: HOME + 0.4 * t, 0.4)  # moving at 0.4 rad/s
        q_close = (await f.read()).q.copy()
        rt = f.rt_thread
        await f.close()
        assert fake.robot is not None
        assert f.finished_cleanly and f.counters["reflexes"] == 0
        assert fake.robot.history[-1] == "finish position"
        assert fake.robot.mode is franka_fake.RobotMode.Idle and fake.robot.active is None
        assert rt is not None and not rt.is_alive()
        assert not any(t.name.startswith("franka-") for t in threading.enumerate())
        q_end = fake.robot.q
        assert np.max(np.abs(q_end - q_close)) < 0.05  # braked where it was, no jump
        await asyncio.sleep(0.1)
        np.testing.assert_array_equal(fake.robot.q, q_end)  # and stays there
        with pytest.raises(DeviceError, match="before connect"):
            await f.read()

    run(main)


# ------------------------------------------------------------- the event loop never waits
def test_read_and_command_never_block_the_event_loop() -> None:
    async def main() -> None:
        fake = FakeFranka(HOME, recovery_time_s=0.3)
        f, _ = make(FrankaConfig(ip="x", gripper_speed=0.05), fake=fake)
        await f.connect()
        try:
            durations: list[float] = []

            async def hammer(seconds: float, gripper: float) -> None:
                t_end = time.monotonic() + seconds
                while time.monotonic() < t_end:
                    for _ in range(20):
                        t0 = time.perf_counter()
                        await f.read()
                        await f.command(cmd(TARGET, gripper))
                        durations.append(time.perf_counter() - t0)
                    await asyncio.sleep(0)

            await hammer(0.3, 0.0)  # the RT loop running
            await hammer(0.3, 0.6)  # plus a blocking gripper move
            assert fake.robot is not None
            fake.robot.trigger_reflex()
            await until(lambda: f.counters["reflexes"] == 1, 5.0, "the reflex")
            await hammer(0.2, 0.6)  # plus a blocking 0.3 s recovery
            d = np.array(durations) * 1e3
            assert d.size > 1000
            # A read or command that waited on the robot's cycle, the Hand or the recovery would
            # take about a millisecond or far more, most of the time. What remains are the moments
            # the interpreter hands the GIL to the RT thread (and an OS on a loaded machine), rare.
            assert np.median(d) < 0.05, np.median(d)
            assert np.percentile(d, 95) < 1.0, np.percentile(d, 95)
            assert np.mean(d > 1.0) < 0.02, np.mean(d > 1.0)
        finally:
            await f.close()

    run(main)


# --------------------------------------------------------------------- the fake itself
def test_the_fake_rejects_what_the_robot_rejects() -> None:
    """The fake is strict: a jump in the stream aborts the motion, as on the robot."""
    fake = FakeFranka(HOME)
    r = fake.Robot("x", fake.RealtimeConfig.kIgnore)
    ctrl = r.start_joint_position_control(fake.ControllerMode.JointImpedance)
    state, d = ctrl.readOnce()
    assert d.to_sec() == 0.0 and state.robot_mode is fake.RobotMode.Move
    ctrl.writeOnce(JointPositions(state.q))
    state, d = ctrl.readOnce()
    assert d.to_sec() >= 0.001
    jump = np.asarray(state.q) + 0.01  # 10 rad/s in one cycle
    ctrl.writeOnce(JointPositions(list(jump)))
    with pytest.raises(ControlException, match="joint_motion_generator_velocity_limits_violation"):
        ctrl.readOnce()
    assert r.mode is fake.RobotMode.Reflex
    with pytest.raises(ControlException, match="not possible"):
        r.start_joint_position_control(fake.ControllerMode.JointImpedance)
    r.automatic_error_recovery()
    assert r.mode is fake.RobotMode.Idle and not r.read_once().current_errors
    # The first command must be the measured pose; Torques do not fit a position motion.
    ctrl = r.start_joint_position_control(fake.ControllerMode.JointImpedance)
    state, _ = ctrl.readOnce()
    with pytest.raises(ControlException, match="wrong writeOnce"):
        ctrl.writeOnce(fake.Torques([0.0] * 7))
    ctrl.writeOnce(JointPositions(list(np.asarray(state.q) + 0.01)))
    with pytest.raises(ControlException, match="start_pose_invalid"):
        ctrl.readOnce()
    assert max(PANDA_DQ_MAX) < 3 and max(PANDA_DDQ_MAX) == 20 and max(PANDA_DDDQ_MAX) == 10000


def test_the_fakes_surface_is_pylibfranka_s() -> None:
    """Every name the driver uses exists in the real bindings with the same kind (when installed)."""
    real = pytest.importorskip("pylibfranka")
    fake = FakeFranka()
    for name in (
        "Robot",
        "Gripper",
        "JointPositions",
        "Torques",
        "ControllerMode",
        "RealtimeConfig",
        "RobotMode",
        "Errors",
        "Duration",
        "ControlException",
        "CommandException",
        "NetworkException",
        "RealtimeException",
        "InvalidOperationException",
        "FrankaException",
    ):
        assert hasattr(real, name) and hasattr(fake, name), name
    for cls in ("ControlException", "CommandException", "NetworkException", "RealtimeException"):
        assert issubclass(getattr(real, cls), RuntimeError) and issubclass(getattr(fake, cls), RuntimeError)
    assert not issubclass(real.FrankaException, RuntimeError) and not issubclass(fake.FrankaException, RuntimeError)
    robot_api = (
        "set_collision_behavior",
        "set_joint_impedance",
        "read_once",
        "load_model",
        "start_joint_position_control",
        "start_torque_control",
        "automatic_error_recovery",
        "stop",
    )
    for name in robot_api:
        assert hasattr(real.Robot, name) and hasattr(franka_fake.FakeRobot, name), name
    for name in ("readOnce", "writeOnce"):
        assert hasattr(real.ActiveControlBase, name) and hasattr(franka_fake.FakeActiveControl, name), name
    for name in ("homing", "move", "grasp", "read_once", "stop"):
        assert hasattr(real.Gripper, name) and hasattr(franka_fake.FakeGripper, name), name
    for name in ("coriolis", "gravity"):
        assert hasattr(real.Model, name) and hasattr(franka_fake.FakeModel, name), name
    for name in ("q", "dq", "tau_J", "O_F_ext_hat_K", "K_F_ext_hat_K", "O_T_EE", "current_errors", "last_motion_errors"):
        assert hasattr(real.RobotState, name), name
        assert name in franka_fake.FakeRobotState.__dataclass_fields__, name
    for name in ("width", "max_width", "is_grasped"):
        assert hasattr(real.GripperState, name) and name in franka_fake.FakeGripperState.__dataclass_fields__
    assert real.JointPositions([0.0] * 7).motion_finished is False
    assert real.ControllerMode.JointImpedance is not None and real.RealtimeConfig.kIgnore is not None


# ----------------------------------------------------------------- configuration, registry
def test_panda_config_and_registry_build_the_driver() -> None:
    cfg = load_config(ROOT / "configs" / "panda.toml")
    assert cfg.follower.driver == "franka" and cfg.follower.ee_frame == "panda_hand"
    fr = cfg.follower.franka
    assert fr.ip and fr.control_mode in ("position", "impedance")
    model = RobotModel(cfg.follower.urdf, cfg.follower.ee_frame)
    follower = make_follower(cfg, model, backend=FakeFranka(cfg.follower.home))
    assert isinstance(follower, FrankaFollower)
    assert follower.watchdog_ns == int(cfg.safety.watchdog_ms * 1e6)
    assert follower.joint_names == model.joint_names and follower.dof == 7

    async def main() -> None:
        await follower.connect()
        try:
            np.testing.assert_allclose((await follower.read()).q, cfg.follower.home, atol=1e-9)
        finally:
            await follower.close()

    run(main)


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ('driver = "franka"', r"\[follower.franka\] ip: required"),
        (
            'driver = "franka"\n[follower.franka]\nip = "x"\ncontrol_mode = "torque"',
            r"\[follower.franka\] control_mode: must be one of",
        ),
        ("[follower.franka]\nkp = [1, 2, 3]", r"\[follower.franka\] kp: must be 7 finite numbers"),
        (
            "[follower.franka]\nupper_torque_thresholds = [1, 1, 1, 1, 1, 1, 1]",
            r"\[follower.franka\] upper_torque_thresholds: must not be below",
        ),
        ("[follower.franka]\nmax_torque_rate = 2000", r"\[follower.franka\] max_torque_rate: the robot allows at most 1000"),
        ("[follower.franka]\nwrench_sign = 0", r"\[follower.franka\] wrench_sign: must be -1 or 1"),
        ('[follower.franka]\nrobot_ip = "x"', r"\[follower.franka\] robot_ip: unknown key; valid keys: ip, control_mode"),
    ],
)
def test_franka_config_errors_name_the_key(tmp_path: Path, table: str, message: str) -> None:
    p = tmp_path / "setup.toml"
    p.write_text(f"[follower]\n{table}\n")
    with pytest.raises(ConfigError, match=message) as info:
        load_config(p)
    assert str(info.value).startswith(f"{p}: [follower] ")
