"""One contract that every follower passes: the simulated ones, the Franka on its fake (RT thread and
RT process), the CAN arm.

Each implementation enters as one factory in ``FOLLOWERS``: it builds the follower unconnected and
says how time passes for it (simulated steps or wall-clock time), how closely it tracks a held
target, and how to tell that it is stopped after ``close``. Adding a follower is one entry.
"""

from __future__ import annotations

import asyncio
import math
import multiprocessing
import threading
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

import numpy as np
import pytest

from copilot.devices import Follower
from copilot.errors import DeviceError
from copilot.kinematics import RobotModel
from copilot.messages import FollowerCommand, FollowerState, Source
from tests.conftest import robot

PANDA_HOME = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785])


@dataclass
class Subject:
    """A follower under test and what the contract needs to know about it.

    Attributes:
        follower: the unconnected follower.
        model: the kinematic model of its URDF.
        home: (n,) where it starts [rad].
        advance: lets ``seconds`` of the follower's time pass (steps a simulation or sleeps).
        tolerance: how close it comes to a held target after ``settle_s`` [rad].
        settle_s: how long a target is held before tracking is checked [s].
        stopped: True when, after ``close``, nothing of the device runs any more.
    """

    follower: Follower
    model: RobotModel
    home: np.ndarray
    advance: Callable[[float], Awaitable[None]]
    tolerance: float
    settle_s: float
    stopped: Callable[[], bool]


async def _sleep(seconds: float) -> None:
    await asyncio.sleep(seconds)


def kinematic() -> Subject:
    from sim.kinematic_follower import KinematicFollower

    model = robot("panda")
    f = KinematicFollower(model, PANDA_HOME, tau_s=0.01)
    return Subject(f, model, PANDA_HOME, _sleep, tolerance=1e-3, settle_s=0.2, stopped=lambda: True)


def _mujoco_stopped(f: Follower) -> bool:
    # Realtime physics runs in a process (earlier: a thread); neither may outlive close().
    proc, thread = getattr(f, "process", None), getattr(f, "thread", None)
    return (proc is None or not proc.is_alive()) and (thread is None or not thread.is_alive())


def mujoco() -> Subject:
    pytest.importorskip("mujoco")
    from sim.mujoco_follower import MujocoFollower

    model = robot("panda")
    f = MujocoFollower(model, q0=PANDA_HOME, realtime=False)

    async def advance(seconds: float) -> None:
        await f.advance(seconds)

    return Subject(f, model, PANDA_HOME, advance, tolerance=2e-3, settle_s=1.0, stopped=lambda: _mujoco_stopped(f))


def mujoco_realtime() -> Subject:
    pytest.importorskip("mujoco")
    from sim.mujoco_follower import MujocoFollower

    model = robot("panda")
    f = MujocoFollower(model, q0=PANDA_HOME, realtime=True)
    return Subject(f, model, PANDA_HOME, _sleep, tolerance=2e-3, settle_s=1.0, stopped=lambda: _mujoco_stopped(f))


def franka_on_fake() -> Subject:
    from drivers.franka.config import FrankaConfig
    from drivers.franka.robot import FrankaFollower
    from sim.emulators.franka import FakeFranka, RobotMode

    model = robot("panda")
    fake = FakeFranka(PANDA_HOME)
    f = FrankaFollower(model, FrankaConfig(ip="fake", gripper_speed=0.2), backend=fake)

    def stopped() -> bool:
        r = fake.robot
        return r is not None and r.active is None and r.mode is RobotMode.Idle and f.rt_thread is None

    return Subject(f, model, PANDA_HOME, _sleep, tolerance=1e-3, settle_s=0.8, stopped=stopped)


def franka_process_on_fake() -> Subject:
    """The Franka driver with its RT loop in a process of its own, on the fake built there."""
    from drivers.franka.config import FrankaConfig
    from drivers.franka.process import FrankaProcessFollower

    model = robot("panda")
    f = FrankaProcessFollower(
        model,
        FrankaConfig(ip="fake", gripper_speed=0.2),
        backend="sim.emulators.franka:FakeFranka",
        backend_kwargs={"q0": PANDA_HOME.tolist()},
    )

    def stopped() -> bool:
        proc = f.process
        return proc is not None and not proc.is_alive() and proc.exitcode == 0 and f.finished_cleanly

    return Subject(f, model, PANDA_HOME, _sleep, tolerance=1e-3, settle_s=0.8, stopped=stopped)


def can_arm() -> Subject:
    """A Unitree Z1's URDF on emulated MIT-mode motors (with brakes) on python-can's virtual bus."""
    import uuid
    import weakref

    from drivers.can_motors.arm import CanArm, CanArmConfig
    from drivers.can_motors.bus import MotorBus
    from sim.emulators.can_motors import EmulatorConfig, JointPhysics, MotorEmulator

    model = robot("z1")
    home = np.array([0.0, 1.2, -1.4, 0.2, 0.0, 0.0])
    joints = {f"joint{i}": {"id": i, "motor": "DM8009" if i <= 3 else "DM4310"} for i in range(1, 7)}
    cfg = CanArmConfig.from_table(
        {"interface": "virtual", "channel": f"contract-{uuid.uuid4().hex[:8]}", "kp": 60.0, "kd": 2.0, "joints": joints}
    )
    emu = MotorEmulator(
        [j.motor_map() for j in cfg.joints],
        settings=cfg.settings,
        model=model,
        q0=home,
        physics=JointPhysics(inertia=0.02, viscous=0.05, coulomb=0.02),
        config=EmulatorConfig(brakes=True),
    ).start()
    f = CanArm(MotorBus(cfg.motor_limits(), cfg.settings), cfg, model)
    weakref.finalize(f, emu.stop)  # the emulated motors live as long as the arm under test

    def stopped() -> bool:
        return not f.motors.is_open and not any(emu.motor(j.motor_id).enabled for j in cfg.joints)

    return Subject(f, model, home, _sleep, tolerance=5e-3, settle_s=0.5, stopped=stopped)


# One entry per follower.
FOLLOWERS = [
    pytest.param(kinematic, id="kinematic"),
    pytest.param(mujoco, id="mujoco"),
    pytest.param(mujoco_realtime, id="mujoco-realtime"),
    pytest.param(franka_on_fake, id="franka-fake"),
    pytest.param(franka_process_on_fake, id="franka-process-fake"),
    pytest.param(can_arm, id="can-arm"),
]

Factory = Callable[[], Subject]


def _cmd(q: np.ndarray, gripper: float = 0.0) -> FollowerCommand:
    return FollowerCommand(time.monotonic_ns(), np.asarray(q, dtype=np.float64), gripper, Source.HUMAN)


def _run(main: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(main())


def _target(s: Subject) -> np.ndarray:
    """A target 0.1 rad from home on every joint, alternating in sign, inside the limits."""
    signs = np.where(np.arange(s.model.dof) % 2 == 0, 1.0, -1.0)
    lo, hi = s.model.limits.sampling_bounds()
    return np.clip(s.home + 0.1 * signs, lo + 0.05, hi - 0.05)


async def _hold(s: Subject, q: np.ndarray, seconds: float, gripper: float = 0.0) -> None:
    """Command ``q`` every 10 ms of the follower's time for ``seconds``."""
    for _ in range(max(1, int(round(seconds / 0.01)))):
        await s.follower.command(_cmd(q, gripper))
        await s.advance(0.01)


def _check_state(s: Subject, state: FollowerState) -> None:
    n = s.model.dof
    assert isinstance(state, FollowerState)
    assert isinstance(state.t_ns, int) and state.t_ns > 0
    for name in ("q", "dq"):
        a = getattr(state, name)
        assert isinstance(a, np.ndarray) and a.shape == (n,) and a.dtype == np.float64, name
        assert np.all(np.isfinite(a)), name
        assert not a.flags.writeable, f"{name} must be a read-only copy"
    assert isinstance(state.gripper, float) and 0.0 <= state.gripper <= 1.0 and math.isfinite(state.gripper)
    if state.ee_force is not None:
        f = state.ee_force
        assert f.shape == (3,) and np.all(np.isfinite(f)) and not f.flags.writeable
    assert state.fault is None, state.fault


# ------------------------------------------------------------------------------ the contract
@pytest.mark.parametrize("factory", FOLLOWERS)
def test_construction_touches_nothing_and_use_before_connect_raises(factory: Factory) -> None:
    s = factory()
    assert not s.follower.connected

    async def main() -> None:
        with pytest.raises(DeviceError, match="before connect"):
            await s.follower.read()
        with pytest.raises(DeviceError, match="before connect"):
            await s.follower.command(_cmd(s.home))

    _run(main)


@pytest.mark.parametrize("factory", FOLLOWERS)
def test_dof_and_joint_names_match_the_urdf(factory: Factory) -> None:
    s = factory()
    assert s.follower.dof == s.model.dof
    assert tuple(s.follower.joint_names) == s.model.joint_names


@pytest.mark.parametrize("factory", FOLLOWERS)
def test_a_connected_follower_keeps_the_contract(factory: Factory) -> None:
    """Idempotent connect and close, fresh finite states, length checks, tracking, reconnect."""
    s = factory()
    f = s.follower

    async def main() -> None:
        await f.connect()
        await f.connect()  # idempotent
        try:
            assert f.connected
            first = await f.read()
            _check_state(s, first)
            np.testing.assert_allclose(first.q, s.home, atol=s.tolerance)
            await s.advance(0.1)
            second = await f.read()
            _check_state(s, second)
            assert second.t_ns > first.t_ns
            # A command of the wrong length is refused.
            with pytest.raises(DeviceError):
                await f.command(_cmd(s.home[:-1]))
            with pytest.raises(DeviceError):
                await f.command(_cmd(np.concatenate([s.home, [0.0]])))
            # A held target is reached.
            target = _target(s)
            await _hold(s, target, s.settle_s)
            state = await f.read()
            _check_state(s, state)
            assert np.max(np.abs(state.q - target)) < s.tolerance, state.q - target
            assert state.t_ns > second.t_ns
        finally:
            await f.close()
            await f.close()  # idempotent
        assert not f.connected
        # Connecting again works and starts from where the arm is.
        await f.connect()
        try:
            _check_state(s, await f.read())
        finally:
            await f.close()

    _run(main)


@pytest.mark.parametrize("factory", FOLLOWERS)
def test_async_with_connects_and_closes(factory: Factory) -> None:
    s = factory()

    async def main() -> None:
        async with s.follower as f:
            assert f is s.follower and f.connected
            _check_state(s, await f.read())
        assert not s.follower.connected

    _run(main)


@pytest.mark.parametrize("factory", FOLLOWERS)
def test_close_leaves_the_device_stopped(factory: Factory) -> None:
    s = factory()
    before = {t.ident for t in threading.enumerate()}
    children = {p.pid for p in multiprocessing.active_children()}

    async def main() -> None:
        await s.follower.connect()
        await _hold(s, _target(s), 0.1, gripper=0.5)  # moving when it closes
        await s.follower.close()
        with pytest.raises(DeviceError):
            await s.follower.read()
        with pytest.raises(DeviceError):
            await s.follower.command(_cmd(s.home))

    _run(main)  # asyncio.run also ends the loop's worker threads
    assert s.stopped()
    deadline = time.monotonic() + 2.0
    while (left := [t.name for t in threading.enumerate() if t.ident not in before]) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not left, f"threads still running after close: {left}"
    procs = [p.name for p in multiprocessing.active_children() if p.pid not in children]
    assert not procs, f"processes still running after close: {procs}"
