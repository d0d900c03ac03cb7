"""``copilot run``: the controller headless on whatever the configuration names, and its figures.

On the simulated setup (a simulated or emulated leader and a simulated follower) the run plays the
scripted scenario (:mod:`sim.scenario`) by default. On real devices there is no scenario: the
controller starts in HOLD and the operator's commands come from a line protocol on stdin
(:mod:`copilot.app.commands`) or not at all, until a signal, ``quit`` or ``duration_s``.
"""

from __future__ import annotations

import asyncio
import gc
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import IO, Any

from copilot.app.commands import Command, read_commands
from copilot.app.recording import SessionRecording
from copilot.app.session import Session, build_session, is_simulated, session_config
from copilot.app.stats import run_stats
from copilot.config import CopilotConfig
from copilot.controller import Controller
from copilot.errors import ConfigError
from copilot.messages import Mode, OperatorAction

__all__ = ["run_headless", "SCENARIO_DURATION_S", "OPEN_RUN_WINDOW_S"]

SCENARIO_DURATION_S = 10.0  # the scenario's length when no duration is given [s]
OPEN_RUN_WINDOW_S = 300.0  # a run without a duration reports its loops' figures over this last window [s]


async def run_headless(
    cfg: CopilotConfig,
    duration_s: float | None = SCENARIO_DURATION_S,
    *,
    scenario: bool | None = None,
    resume: bool | None = None,
    log: Callable[[str], None] = print,
    extra: Callable[[Session], Coroutine[Any, Any, None]] | None = None,
    record: str | Path | None = None,
    task: str | None = None,
    demos: int = 0,
    leader_options: dict[str, Any] | None = None,
    follower_options: dict[str, Any] | None = None,
    commands: IO[str] | None = None,
    stop: asyncio.Event | None = None,
) -> tuple[Session, dict[str, Any]]:
    """Run the controller for ``duration_s`` (None: until ``stop`` or ``quit``) and return its statistics.

    Args:
        scenario: play the scripted scenario; None: on the simulated setup only.
        resume: without a scenario, resume into TELEOP at the start; None: on the simulated setup
            only (a real arm waits in HOLD for the operator's ``resume``).
        extra: a coroutine run beside the controller (benchmarks feed cameras with it).
        task: a task's objects on the table (``sim.console_task``), its scripted operator at the leader.
        demos: with ``task`` and ``record``, the scripted operator records this many
            demonstrations, one layout each, and the run ends (no scenario).
        record: a directory: demos and takeover clips are recorded there (``cfg.recording`` gives
            the rest) and the statistics gain ``"recording"``.
        leader_options, follower_options: to the drivers' factories (``{"faults": "noisy"}`` for
            the emulated leader, ``{"backend": ...}`` for the Franka).
        commands: the operator's line protocol (stdin), read on a thread of its own.
        stop: setting it ends the run early the safe way (HOLD, every open file closed, the devices
            stopped), figures as for a full run.

    Raises:
        ConfigError: the scenario asked of a setup that is not simulated (a scripted hand cannot
            move a real leader), or no way to end the run (no duration, no stop, no commands).
    """
    cfg = session_config(cfg, record=record, task=task)  # the fine-tune trains on what the run records
    simulated = is_simulated(cfg)
    scenario = simulated if scenario is None else scenario
    if scenario and not simulated:
        raise ConfigError(
            f"the scripted scenario needs the simulated setup (leader sim or emulated, follower mujoco or kinematic); "
            f"this configuration has leader {cfg.leader.driver!r} and follower {cfg.follower.driver!r}: run it without the scenario"
        )
    if demos:
        if task is None or record is None:
            raise ConfigError("--demos: the scripted operator records demos of a task: give --task NAME and --record DIR")
        scenario, resume = False, False
    if scenario and duration_s is None:
        duration_s = SCENARIO_DURATION_S
    if duration_s is None and stop is None and commands is None and not demos:
        raise ConfigError("a run without a duration needs a way to end: a stop event or the operator's commands")
    window_s = OPEN_RUN_WINDOW_S if duration_s is None else duration_s + 5.0
    session = build_session(
        cfg,
        stats_window=int(cfg.loops.control_hz * window_s),
        leader_options=leader_options,
        follower_options=follower_options,
        recording=record is not None,
        task=task,
    )
    c = session.controller
    tasks: list[asyncio.Task[Any]] = []
    recording = SessionRecording(session, cfg, record, log) if record is not None else None
    if recording is not None:
        tasks += recording.tasks()
    # The collector's pauses are the largest source of missed ticks; freeze what set-up allocated.
    gc.collect()
    gc.freeze()
    if scenario:
        from sim import scenario as scripted

        assert duration_s is not None and session.hand is not None  # a simulated leader has its hand
        steps = scripted.scenario_steps(duration_s, record=recording is not None)
        tasks.append(asyncio.create_task(scripted.play(c, session.hand, steps, log)))
    elif simulated if resume is None else resume:
        c.send(OperatorAction.RESUME, origin="headless")
    if session.task is not None and not scenario and session.hand is not None:
        tasks.append(asyncio.create_task(_hand_follows_mode(c, session.hand)))
    if demos:
        assert recording is not None
        tasks.append(asyncio.create_task(session.task.play_demos(c, demos, log, recording.recorder)))
    if commands is not None:
        tasks.append(asyncio.create_task(_operator_commands(c, commands, log)))
    if extra is not None:
        tasks.append(asyncio.create_task(extra(session)))
    if stop is not None:
        tasks.append(asyncio.create_task(_stop_on(stop, c)))
    try:
        await c.run(duration_s)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        gc.unfreeze()
    stats = run_stats(c)
    if recording is not None:
        stats["recording"] = recording.stats()
    return session, stats


COMMAND_WAIT_S = 1.0  # longest wait for the controller to apply an operator line before printing it [s]


async def _operator_commands(c: Controller, stream: IO[str], log: Callable[[str], None]) -> None:
    """Relay the operator's lines to the controller (``origin="stdin"``) once its loops run, one
    at a time, each printed once applied (or refused, with the controller's reason); ``quit``
    stops the run. Lines typed while the devices connect wait for the first tick."""
    queue: asyncio.Queue[Command | None] = asyncio.Queue()
    read_commands(
        stream,
        asyncio.get_running_loop(),
        queue.put_nowait,
        lambda msg: log(f"copilot run: {msg}"),
        lambda: queue.put_nowait(None),
    )
    await c.ticking()
    while not c.stopping.is_set():
        cmd = await queue.get()
        if cmd is None:
            log("copilot run: quit: stopping (HOLD, closing the open files, stopping the devices)")
            c.stop()
            return
        assert cmd.action is not None  # quit is the None above
        refused = await c.apply(cmd.action, cmd.value, origin="stdin", timeout_s=COMMAND_WAIT_S)
        what = cmd.action.value + ("" if cmd.value is None else f" {cmd.value:g}")
        log(f"copilot run: {what}" + (f": refused: {'; '.join(refused)}" if refused else ""))


async def _hand_follows_mode(c: Controller, hand: Any) -> None:
    """The task's stand-in grabs the handle in TELEOP and lets go otherwise, as in the console."""
    sub = c.bus.mode.subscribe(maxsize=64)
    try:
        async for mc in sub:
            hand.engage(mc.mode is Mode.TELEOP)
    finally:
        sub.close()


async def _stop_on(event: asyncio.Event, controller: Controller) -> None:
    await event.wait()
    controller.stop()
