"""The leader's firmware emulator in a process of its own (``copilot run --leader emulated``)."""

from __future__ import annotations

import asyncio
import json
import os
import threading
import time
from pathlib import Path

import pytest

from copilot.config import CopilotConfig
from sim.emulators.emulated_leader import emulated_leader
from sim.emulators.leader_process import EmulatorProcess
from sim.leader import ScriptedHand
from tests.conftest import robot


def _emulator_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name == "leader-emulator"]


def test_the_serial_driver_streams_from_the_emulator_process_and_the_hand_follows() -> None:
    hand = ScriptedHand(speed=0.2)
    leader = emulated_leader(CopilotConfig(), robot("leader"), operator=hand, process=True)
    emu = leader.emulator
    assert isinstance(emu, EmulatorProcess)

    async def main() -> None:
        await leader.connect()
        try:
            proc = emu.process
            assert proc is not None and proc.is_alive() and proc.pid != os.getpid()
            assert _emulator_threads() == []  # the firmware does not run in this process
            first = await leader.read()
            deadline = time.monotonic() + 30.0
            state = first
            while state.t_ns == first.t_ns and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
                state = await leader.read()
            assert state.t_ns > first.t_ns  # states keep coming through the port
            truth = await asyncio.to_thread(emu.truth)
            assert truth.q.shape == (3,)
            # What the scenario does to its hand reaches the hand in the device.
            assert await asyncio.to_thread(emu.operator_state) == (True, 0.0)
            hand.engage(False)
            hand.gripper = 0.5
            await leader.read()  # the driver sends what changed
            deadline = time.monotonic() + 10.0
            seen = await asyncio.to_thread(emu.operator_state)
            while seen != (False, 0.5) and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
                seen = await asyncio.to_thread(emu.operator_state)
            assert seen == (False, 0.5)
        finally:
            await leader.close()
        assert emu.process is None and not proc.is_alive()
        assert emu.stats.state_frames > 0  # its counters come back with the stop
        assert leader.counters["frames_ok"] > 0

    asyncio.run(main())


def test_copilot_run_puts_the_emulator_in_a_process_of_its_own(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from copilot.cli import main

    cfg = tmp_path / "kinematic.toml"
    cfg.write_text('[follower]\ndriver = "kinematic"\n')
    out = tmp_path / "stats.json"
    seen: list[bool] = []
    import sim.emulators.emulated_leader as factory

    real = factory.EmulatorProcess

    class Spy(real):  # type: ignore[misc, valid-type]
        def start(self, *a, **k):  # noqa: ANN001, ANN002, ANN003
            seen.append(True)
            return super().start(*a, **k)

    monkeypatch.setattr(factory, "EmulatorProcess", Spy)
    assert (
        main(
            [
                "run",
                "--sim",
                "--headless",
                "--leader",
                "emulated",
                "--config",
                str(cfg),
                "--duration",
                "2",
                "--stats-json",
                str(out),
            ]
        )
        == 0
    )
    assert seen == [True]
    stats = json.loads(out.read_text())
    assert stats["leader"]["frames_ok"] > 50 and stats["devices"]["leader"]["reader_errors"] == 0
    assert isinstance(stats["loops"]["control"]["realtime"], bool)
