"""The serial leader with its port reader in a process of its own, on the firmware emulator (a pty).

What thread mode guarantees must hold across the process boundary: states that match the device,
every command frame delivered and numbered in one sequence (the final torques-off included),
faults and counters visible to the owner, start-up errors re-raised as themselves, and a reader
process that dies leaving a stale state (the controller holds) instead of a hang.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import os
import signal
import time
from collections.abc import Callable

import numpy as np
import pytest

from copilot.errors import CalibrationError, ConnectionLost
from copilot.geometry import rotation_angle
from copilot.messages import LeaderCommand, vec
from drivers.leader.calibration import Calibration, record_calibration
from drivers.leader.factory import serial_driver
from drivers.leader.protocol import CommandFrame, CommandMode
from drivers.leader.reader_process import COUNTERS, SerialLeaderProcess
from drivers.leader.serial_leader import SerialLeader
from sim.emulators.leader import EmulatorConfig, FaultProfile, LeaderEmulator, StillHand
from tests.conftest import robot, serial_config


async def settle(cond: Callable[[], bool], timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "condition not met in time"
        await asyncio.sleep(0.005)


def emulator(**kw: object) -> LeaderEmulator:
    return LeaderEmulator(robot("leader"), StillHand(), EmulatorConfig.for_leader(serial_config(), **kw))  # type: ignore[arg-type]


async def calibrate(emu: LeaderEmulator) -> Calibration:
    return await asyncio.to_thread(record_calibration, serial_config(), port=emu.port, duration_s=0.2)


class Recorder:
    """The emulator's decoder, wrapped: every command frame the device got, in order."""

    def __init__(self, emu: LeaderEmulator) -> None:
        self.frames: list[CommandFrame] = []
        self._inner = emu._decoder
        emu._decoder = self  # type: ignore[assignment]

    @property
    def stats(self) -> object:
        return self._inner.stats

    def restart(self) -> None:
        self._inner.restart()

    def feed(self, data: bytes) -> list[object]:
        out = self._inner.feed(data)
        self.frames += [f for f in out if isinstance(f, CommandFrame)]
        return out  # type: ignore[return-value]


def test_the_configuration_chooses_where_the_reader_runs() -> None:
    cal = Calibration(
        device_id=1,
        joints=3,
        zero_counts=(0, 0, 0),
        reference_pose=(0.0, 0.3, -0.5),
        imu_alignment=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
        gravity=(0.0, 0.0, 9.81),
    )
    assert isinstance(serial_driver(robot("leader"), serial_config(), cal, port="/dev/null"), SerialLeaderProcess)
    assert type(serial_driver(robot("leader"), serial_config(reader="thread"), cal, port="/dev/null")) is SerialLeader
    with pytest.raises(Exception, match="reader: must be one of process, thread"):
        serial_config(reader="fiber")


def test_states_commands_and_counters_cross_the_process_boundary() -> None:
    async def main() -> None:
        model = robot("leader")
        with emulator() as emu:
            cal = await calibrate(emu)
            rec = Recorder(emu)
            leader = SerialLeaderProcess(model, serial_config(), cal, port=emu.port)
            await leader.connect()
            assert leader.link_up and leader.info is not None and leader.info.device_id == emu.cfg.device_id
            emu.undock()
            kp, kd = vec(np.zeros(3)), vec(np.full(3, 0.02))
            t0, states, sent = time.monotonic(), set(), 0
            while time.monotonic() - t0 < 0.6:
                s = await leader.read()
                assert await leader.read() is s or (await leader.read()).seq >= s.seq  # no copy without news
                states.add(s.seq)
                await leader.command(LeaderCommand(0, s.q, kp, kd, vec(model.gravity(s.q)), False))
                sent += 1
                await asyncio.sleep(0.001)
            s, truth = await leader.read(), emu.truth()
            assert len(states) > 50 and not s.q.flags.writeable and s.orientation is not None
            assert np.allclose(s.q, truth.q, atol=2 * 2 * math.pi / 16384 + 0.01)
            assert math.degrees(rotation_angle(s.orientation, truth.rotation)) < 1.0
            await leader.close()
            assert not leader.connected
        c = leader.counters  # the last status stays readable after close
        assert set(COUNTERS) <= set(c) and c["reader_errors"] == 0 and c["frames_bad_crc"] == 0
        assert c["commands_sent"] == sent + 1 and c["commands_dropped"] == 0  # + the torques-off
        seqs = [f.seq for f in rec.frames]
        # One numbering for the device: the owner's frames, then the child's own torques-off.
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))) and len(seqs) == sent + 1
        assert rec.frames[-1].mode == CommandMode.OFF and not emu.truth().torque_on
        cpu = leader.cpu_seconds()
        assert cpu["reader"] > 0 and cpu["reader_process"] >= cpu["reader"] and cpu["command"] > 0

    asyncio.run(main())


def test_a_lost_port_is_seen_by_the_owner_and_the_child_reconnects() -> None:
    async def main() -> None:
        with emulator(faults=FaultProfile(disconnect_at_s=0.4, disconnect_for_s=0.4)) as emu:
            cal = await calibrate(emu)
            emu._t0_ns = time.monotonic_ns() + 3600 * 10**9  # the fault clock starts once connected
            leader = SerialLeaderProcess(robot("leader"), serial_config(), cal, port=emu.port)
            await leader.connect()
            emu._t0_ns = time.monotonic_ns()
            await settle(lambda: not leader.link_up, timeout=5.0)
            stale = await leader.read()
            await asyncio.sleep(0.1)
            assert (await leader.read()) is stale  # nothing new while the port is gone
            await settle(lambda: leader.counters["reconnects"] == 1 and leader.link_up, timeout=10.0)
            deadline = time.monotonic() + 2.0
            while time.monotonic_ns() - (await leader.read()).t_ns > 20_000_000:  # fresh states again
                assert time.monotonic() < deadline, "no fresh state after the reconnect"
                await asyncio.sleep(0.005)
            assert leader.counters["link_losses"] == 1 and leader.last_error
            await leader.close()

    asyncio.run(main())


def test_start_up_errors_come_back_as_themselves() -> None:
    async def main() -> None:
        with emulator() as emu:
            cal = await calibrate(emu)
            other = dataclasses.replace(cal, device_id=cal.device_id + 1)
            with pytest.raises(CalibrationError, match="device"):
                await SerialLeaderProcess(robot("leader"), serial_config(), other, port=emu.port).connect()
        with pytest.raises(ConnectionLost, match="no-such-port"):
            await SerialLeaderProcess(robot("leader"), serial_config(), cal, port="/dev/no-such-port").connect()

    asyncio.run(main())


def test_a_dead_reader_process_leaves_a_stale_state_and_says_so() -> None:
    async def main() -> None:
        with emulator() as emu:
            cal = await calibrate(emu)
            leader = SerialLeaderProcess(robot("leader"), serial_config(), cal, port=emu.port, realtime="auto", priority=30)
            await leader.connect()
            proc = leader._process
            assert proc is not None and proc.pid is not None
            # The reader thread runs one priority below the control loop's, where permitted.
            policies = {os.sched_getscheduler(int(t)): int(t) for t in os.listdir(f"/proc/{proc.pid}/task")}
            if os.geteuid() == 0:
                assert os.SCHED_FIFO in policies and os.sched_getparam(policies[os.SCHED_FIFO]).sched_priority == 29
            os.kill(proc.pid, signal.SIGKILL)
            last = await leader.read()
            deadline = time.monotonic() + 5.0
            while leader.link_up:  # the owner looks once the state has been silent for a while
                assert time.monotonic() < deadline, "the owner never noticed"
                last = await leader.read()
                await asyncio.sleep(0.01)
            assert "exited (code -9)" in leader.last_error
            assert (await leader.read()) is (await leader.read())  # stale: the controller's watchdog holds
            await leader.command(LeaderCommand(0, last.q, last.q, last.q, last.q, False))  # dropped, not raised
            assert leader.counters["commands_dropped"] >= 1
            await leader.close()

    asyncio.run(main())
