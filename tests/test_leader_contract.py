"""One contract for every leader: the simulated leader and the serial leader on the firmware emulator.

A new leader (the CAN leader) joins by adding a factory to ``LEADERS`` below: a function that takes
the operator's hand and returns an unconnected leader.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable

import numpy as np
import pytest

from copilot.config import CopilotConfig, LeaderConfig
from copilot.devices import Leader
from copilot.errors import DeviceError
from copilot.geometry import is_rotation
from copilot.messages import LeaderCommand, LeaderState, vec
from drivers.leader.calibration import Calibration, record_calibration
from sim.emulators.emulated_leader import emulated_leader
from sim.emulators.leader import EmulatorConfig, LeaderEmulator
from sim.leader import ScriptedHand, SimLeader
from tests.conftest import robot, serial_config

_CAL: dict[str, Calibration] = {}


def _emulated_calibration() -> Calibration:
    """One calibration of the emulated device (same seed, same device), recorded once."""
    if "cal" not in _CAL:
        with LeaderEmulator(robot("leader"), None, EmulatorConfig.for_leader(serial_config())) as emu:
            _CAL["cal"] = record_calibration(serial_config(), port=emu.port, duration_s=0.2)
    return _CAL["cal"]


def sim(hand: ScriptedHand) -> Leader:
    return SimLeader(robot("leader"), hand, np.asarray(LeaderConfig().home))


def serial_on_emulator(hand: ScriptedHand) -> Leader:
    """The serial driver as configured by default: its port reader in a process of its own."""
    return emulated_leader(CopilotConfig(), robot("leader"), operator=hand, calibration=_emulated_calibration())


def serial_thread_on_emulator(hand: ScriptedHand) -> Leader:
    """The serial driver with its port reader in a thread of this process (``reader = "thread"``)."""
    cfg = CopilotConfig(leader=LeaderConfig(driver="emulated", serial=serial_config(reader="thread")))
    return emulated_leader(cfg, robot("leader"), operator=hand, calibration=_emulated_calibration())


def can_on_emulator(hand: ScriptedHand) -> Leader:
    """The CAN leader on emulated MIT motors (python-can's virtual bus); its handle board is the
    hand itself, through a simulated leader's samples (orientation, trigger, buttons)."""
    import uuid
    import weakref

    from copilot.registry import make_leader
    from drivers.can_motors.bus import CanSettings
    from drivers.can_motors.config import CanLeaderConfig
    from drivers.can_motors.factory import leader_joint_motors
    from drivers.can_motors.leader import DeviceOrientation
    from sim.emulators.can_motors import EmulatorConfig as MotorEmulatorConfig
    from sim.emulators.can_motors import JointPhysics, MotorEmulator

    model = robot("leader")
    bus = CanSettings(interface="virtual", channel=f"contract-{uuid.uuid4().hex[:8]}")
    lc = LeaderConfig(driver="can", can=CanLeaderConfig(bus=bus, motor_ids=(1, 2, 3)))
    cfg = CopilotConfig(leader=lc)
    emu = MotorEmulator(
        leader_joint_motors(cfg, model),
        settings=bus,
        model=model,
        q0=lc.home,
        physics=JointPhysics(inertia=0.002, viscous=0.01, coulomb=0.02),
        config=MotorEmulatorConfig(brakes=True),
    ).start()
    leader = make_leader(cfg, model, orientation=DeviceOrientation(SimLeader(model, hand, np.asarray(lc.home))))
    weakref.finalize(leader, emu.stop)  # the emulated motors live as long as the leader under test
    return leader


LEADERS: dict[str, Callable[[ScriptedHand], Leader]] = {
    "sim": sim,
    "serial-emulated": serial_on_emulator,
    "serial-emulated-thread": serial_thread_on_emulator,
    "can-emulated": can_on_emulator,
}


@pytest.fixture(params=sorted(LEADERS))
def make(request: pytest.FixtureRequest) -> Callable[[ScriptedHand], Leader]:
    return LEADERS[request.param]


def check_state(s: LeaderState, dof: int) -> None:
    assert s.q.shape == (dof,) and s.dq.shape == (dof,)
    assert np.all(np.isfinite(s.q)) and np.all(np.isfinite(s.dq))
    assert not s.q.flags.writeable and not s.dq.flags.writeable
    assert s.orientation is not None and is_rotation(s.orientation, tol=1e-6)
    assert not s.orientation.flags.writeable
    assert 0.0 <= s.gripper <= 1.0 and isinstance(s.buttons, int)
    assert abs(time.monotonic_ns() - s.t_ns) < 100_000_000


def hold_command(model_q: np.ndarray, target: np.ndarray, gravity: np.ndarray, kp: float = 8.0) -> LeaderCommand:
    n = target.size
    return LeaderCommand(time.monotonic_ns(), vec(target), vec(np.full(n, kp)), vec(np.full(n, 0.25)), vec(gravity), False)


class TestLeaderContract:
    def test_refuses_use_before_connect_and_after_close(self, make: Callable[[ScriptedHand], Leader]) -> None:
        async def main() -> None:
            leader = make(ScriptedHand())
            with pytest.raises(DeviceError, match="before connect"):
                await leader.read()
            await leader.connect()
            await leader.connect()  # idempotent
            assert leader.connected
            await leader.close()
            await leader.close()  # idempotent
            with pytest.raises(DeviceError, match="before connect"):
                await leader.read()

        asyncio.run(main())

    def test_states_are_fresh_valid_read_only_and_new(self, make: Callable[[ScriptedHand], Leader]) -> None:
        async def main() -> None:
            async with make(ScriptedHand()) as leader:
                first = await leader.read()
                check_state(first, leader.dof)
                await asyncio.sleep(0.05)
                later = await leader.read()
                check_state(later, leader.dof)
                assert later.seq > first.seq and later.t_ns > first.t_ns
                assert isinstance(leader.counters, dict)
                assert all(isinstance(v, int) for v in leader.counters.values())

        asyncio.run(main())

    def test_read_and_command_return_at_once(self, make: Callable[[ScriptedHand], Leader]) -> None:
        async def main() -> None:
            async with make(ScriptedHand()) as leader:
                model = robot("leader")
                times = []
                for _ in range(50):
                    t0 = time.perf_counter()
                    s = await leader.read()
                    await leader.command(hold_command(s.q, s.q, model.gravity(s.q), kp=0.0))
                    times.append(time.perf_counter() - t0)
                    await asyncio.sleep(0.001)
                assert float(np.median(times)) < 0.002  # no waiting for the device, ever

        asyncio.run(main())

    def test_rejects_a_command_of_the_wrong_size(self, make: Callable[[ScriptedHand], Leader]) -> None:
        async def main() -> None:
            async with make(ScriptedHand()) as leader:
                s = await leader.read()
                bad = LeaderCommand(0, vec(s.q[:-1]), vec(s.q[:-1]), vec(s.q[:-1]), vec(s.q[:-1]), False)
                with pytest.raises(DeviceError, match="joints"):
                    await leader.command(bad)

        asyncio.run(main())

    def test_stiff_pd_moves_a_released_handle_to_the_mirror_target(self, make: Callable[[ScriptedHand], Leader]) -> None:
        async def main() -> None:
            model = robot("leader")
            async with make(ScriptedHand(engaged=False)) as leader:
                s = await leader.read()
                target = np.asarray(s.q) + np.array([0.15, -0.1, 0.12])
                t0 = time.monotonic()
                while time.monotonic() - t0 < 0.8:
                    s = await leader.read()
                    await leader.command(hold_command(s.q, target, model.gravity(s.q)))
                    await asyncio.sleep(0.001)
                assert np.max(np.abs(s.q - target)) < 0.03, s.q - target
                assert np.max(np.abs(s.dq)) < 0.5

        asyncio.run(main())

    def test_trigger_reaches_the_state(self, make: Callable[[ScriptedHand], Leader]) -> None:
        async def main() -> None:
            hand = ScriptedHand(engaged=True)
            async with make(hand) as leader:
                s = await leader.read()
                await leader.command(hold_command(s.q, s.q, robot("leader").gravity(s.q), kp=0.0))
                hand.gripper = 0.7
                await asyncio.sleep(0.05)
                assert math.isclose((await leader.read()).gripper, 0.7, abs_tol=1e-4)

        asyncio.run(main())
