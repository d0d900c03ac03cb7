"""The serial leader on its firmware emulator, referenced by name (``emulated``) from ``copilot.registry``.

The real serial driver (:class:`drivers.leader.serial_leader.SerialLeader`) against the firmware
emulator on a pseudo-terminal, so that ``copilot run --sim --headless --leader emulated`` runs the
real serial stack in simulation. With ``process=True`` (what ``copilot run`` asks for) the emulator
runs in a process of its own (:class:`sim.emulators.leader_process.EmulatorProcess`), as the
firmware runs on a microcontroller of its own; by default in this process's threads (tests and the
experiment, which reach into it).
"""

from __future__ import annotations

import asyncio
import os
from typing import Any

from copilot.child import start_off_loop
from copilot.config import CopilotConfig
from copilot.devices import Leader
from copilot.kinematics import RobotModel
from copilot.messages import LeaderCommand, LeaderState
from drivers.leader.calibration import Calibration, load_calibration, record_calibration
from drivers.leader.config import SerialLeaderConfig, serial_settings
from drivers.leader.factory import serial_driver
from drivers.leader.reader_process import SerialLeaderProcess
from drivers.leader.serial_leader import SerialLeader
from sim.emulators.leader import EmulatorConfig, LeaderEmulator, fault_profile
from sim.emulators.leader_process import EmulatorProcess
from sim.leader import OperatorModel, ScriptedHand

__all__ = ["emulated_leader", "EmulatedLeader"]


class EmulatedLeader(Leader):
    """The serial driver on an emulated device: the emulator starts in ``connect``, stops in ``close``.

    Args:
        model: the leader's model.
        config: the ``[leader]`` section (the emulator is built to match it).
        emulator: the emulated device (not started): in this process, or in a process of its own.
        calibration: the device's calibration; None records one against the emulator at connect,
            while it sits in its cradle, exactly as ``copilot calibrate leader`` does.
        realtime, priority: the control loop's ``[loops]`` settings, for the driver's reader process.

    Attributes:
        driver: the serial driver once connected (its reader where ``[leader.serial] reader`` says).
    """

    name = "emulated-leader"

    def __init__(
        self,
        model: RobotModel,
        config: SerialLeaderConfig,
        emulator: LeaderEmulator | EmulatorProcess,
        calibration: Calibration | None = None,
        *,
        realtime: str = "off",
        priority: int = 50,
    ) -> None:
        super().__init__()
        self.realtime, self.priority = realtime, priority
        self.model = model
        self.dof = model.dof
        self.cfg = config
        self.emulator = emulator
        self.calibration = calibration
        self.driver: SerialLeader | SerialLeaderProcess | None = None

    async def _connect(self) -> None:
        emu = self.emulator
        if isinstance(emu, EmulatorProcess):
            await start_off_loop(emu.start, emu.stop)  # spawning takes seconds: off the loop
            port = emu.port
        else:
            port = emu.start()
        try:
            if self.calibration is None:
                self.calibration = await asyncio.to_thread(record_calibration, self.cfg, port=port, duration_s=0.5)
            self.driver = serial_driver(
                self.model, self.cfg, self.calibration, port=port, realtime=self.realtime, priority=self.priority
            )
            await self.driver.connect()
        except BaseException:
            await self._stop_emulator()
            raise

    async def _stop_emulator(self) -> None:
        if isinstance(self.emulator, EmulatorProcess):
            await asyncio.shield(asyncio.to_thread(self.emulator.stop))  # joins a process: off the loop
        else:
            self.emulator.stop()

    async def _close(self) -> None:
        try:
            if self.driver is not None:
                await self.driver.close()
        finally:
            await self._stop_emulator()

    async def _read(self) -> LeaderState:
        assert self.driver is not None
        emu = self.emulator
        if isinstance(emu, EmulatorProcess):
            emu.sync_operator()  # the scenario's engage / let go reaches the hand in the device
        return await self.driver.read()

    async def _command(self, cmd: LeaderCommand) -> None:
        assert self.driver is not None
        await self.driver.command(cmd)

    @property
    def counters(self) -> dict[str, int]:
        """The driver's counters (what a real device would show)."""
        return self.driver.counters if self.driver is not None else {}


def emulated_leader(
    cfg: CopilotConfig,
    model: RobotModel,
    *,
    operator: OperatorModel | None = None,
    faults: str | None = None,
    calibration: Calibration | None = None,
    link: str | os.PathLike[str] | None = None,
    seed: int = 0,
    process: bool = False,
    **_: Any,
) -> EmulatedLeader:
    """The serial leader on an emulated device moved by ``operator`` (a scripted hand by default).

    Args:
        faults: a fault profile name ("none", "noisy", "disconnect").
        calibration: skip recording one at connect (the emulator with the same seed is the same device).
        link: the emulated port's path (default: a temporary one).
        seed: the emulator's random seed.
        process: run the emulator in a process of its own (the operator is pickled into it and
            kept in step with this one's ``engaged`` and ``gripper``).
    """
    lc = serial_settings(cfg.leader)  # the emulated device is a serial leader ([leader.serial])
    if lc.calibration and calibration is None:
        calibration = load_calibration(lc.calibration, joints=model.dof)
    emu_cfg = EmulatorConfig.for_leader(lc, faults=fault_profile(faults), seed=seed)
    hand = operator or ScriptedHand()
    emulator: LeaderEmulator | EmulatorProcess
    if process:
        emulator = EmulatorProcess(
            model,
            hand,
            emu_cfg,
            link=None if link is None else str(link),
            realtime=cfg.loops.realtime,
            priority=cfg.loops.priority,
        )
    else:
        emulator = LeaderEmulator(model, hand, emu_cfg, link=link)
    return EmulatedLeader(model, lc, emulator, calibration, realtime=cfg.loops.realtime, priority=cfg.loops.priority)
