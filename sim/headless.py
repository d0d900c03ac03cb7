"""``copilot run --sim --headless``: the controller on simulated devices through a scenario.

The scenario exercises everything the controller does: teleop along a trajectory, an alpha change
from 2.0 to 0.5 in mid-motion, a hand-back to POLICY, a takeover back to TELEOP, a stop (HOLD) and a
resume. Its statistics (``--stats-json``) are the figures the controller reports about itself.
"""

from __future__ import annotations

import asyncio
import gc
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from copilot.config import CopilotConfig
from copilot.controller import Controller
from copilot.jsonio import write_json
from copilot.kinematics import RobotModel, reference_leader_urdf
from copilot.messages import OperatorAction
from copilot.policy import policy_from_config
from copilot.registry import make_follower, make_leader
from sim.leader import ScriptedHand

__all__ = ["Session", "SessionRecording", "build_session", "scenario_steps", "run_headless", "run_stats"]


@dataclass
class Session:
    """A controller wired to simulated devices, with the scripted hand that moves the leader."""

    controller: Controller
    hand: ScriptedHand


def build_session(
    cfg: CopilotConfig,
    *,
    hand: ScriptedHand | None = None,
    stats_window: int = 20_000,
    leader_options: dict[str, Any] | None = None,
) -> Session:
    """Models, devices, policy and controller for ``cfg`` (simulated leader and follower).

    ``leader_options`` go to the leader's factory (the emulated leader takes ``faults``).
    """
    leader_model = RobotModel(cfg.leader.urdf or reference_leader_urdf(), cfg.leader.ee_frame)
    follower_model = RobotModel(cfg.follower.urdf, cfg.follower.ee_frame)
    hand = hand or ScriptedHand(speed=0.2)
    leader = make_leader(cfg, leader_model, operator=hand, **(leader_options or {}))
    follower = make_follower(cfg, follower_model)
    policy = policy_from_config(cfg.policy)
    controller = Controller(
        cfg,
        leader=leader,
        follower=follower,
        leader_model=leader_model,
        follower_model=follower_model,
        policy=policy,
        stats_window=stats_window,
    )
    return Session(controller, hand)


Step = tuple[float, str, Callable[[Session], None]]


def scenario_steps(duration_s: float, *, record: bool = False) -> list[Step]:
    """The scripted run, with times scaled to ``duration_s`` (designed for 10 s).

    With ``record``, a demo is recorded from the first resume to the hand-back (the takeover's
    clip is the recorder's own doing).
    """
    k = duration_s / 10.0

    def op(action: OperatorAction, value: float | None = None) -> Callable[[Session], None]:
        return lambda s: s.controller.send(action, value, origin="scenario")

    def hand(engaged: bool, action: OperatorAction) -> Callable[[Session], None]:
        def f(s: Session) -> None:
            s.hand.engage(engaged)
            s.controller.send(action, origin="scenario")

        return f

    steps = [
        (0.05 * k, "resume into TELEOP", op(OperatorAction.RESUME)),
        (2.5 * k, "alpha 2.0 -> 0.5 in mid-motion", op(OperatorAction.SET_ALPHA, 0.5)),
        (4.0 * k, "hand back to POLICY", hand(False, OperatorAction.HAND_BACK)),
        (6.0 * k, "take over to TELEOP", hand(True, OperatorAction.TAKE_OVER)),
        (7.5 * k, "stop (HOLD)", op(OperatorAction.HOLD)),
        (8.5 * k, "resume", op(OperatorAction.RESUME)),
    ]
    if record:
        steps.insert(1, (0.05 * k, "start recording a demo", op(OperatorAction.RECORD_START)))
        steps.insert(4, (4.0 * k, "stop the demo", op(OperatorAction.RECORD_STOP)))
    return steps


REFUSAL_WAIT_S = 0.5  # longest wait for the controller to apply a step before printing it [s]
RESUME_RETRY_S = 2.0  # a resume refused for a passing reason (stale data at start-up) is tried again this long [s]
RESUME_RETRY_EVERY_S = 0.05  # [s]


async def _play(session: Session, steps: list[Step], log: Callable[[str], None]) -> None:
    """Play ``steps``; each is printed once the controller has applied it, as done or as refused
    with the controller's reason (a fault from the operator's side, e.g. a take-over in HOLD).

    A refused resume is tried again for up to ``RESUME_RETRY_S``, as a person would press the key
    again (each refusal is printed): on a loaded machine the devices' first states can be stale.
    """
    loop = asyncio.get_running_loop()
    c = session.controller
    # The scenario's clock starts with the controller's first tick, as the run's duration does:
    # connecting the devices can take a while on a loaded machine.
    meter = c.meters["control"]
    while meter.ticks == 0 and not c.stopping.is_set():
        await asyncio.sleep(0.005)
    faults = c.bus.faults.subscribe(maxsize=256)

    async def apply(action: Callable[[Session], None]) -> list[str]:
        faults.drain()
        ticks = meter.ticks
        action(session)
        # The command is applied at the start of the next tick: two ticks later it has been.
        deadline = loop.time() + REFUSAL_WAIT_S
        while meter.ticks < ticks + 2 and loop.time() < deadline and not c.stopping.is_set():
            await asyncio.sleep(0.001)
        return [f.reason for f in faults.drain() if f.source == "operator"]

    try:
        t0 = loop.time()
        for t, label, action in steps:
            await asyncio.sleep(max(0.0, t0 + t - loop.time()))
            refused = await apply(action)
            give_up = loop.time() + RESUME_RETRY_S
            while (
                refused
                and all(r.startswith("cannot resume") for r in refused)
                and loop.time() < give_up
                and not c.stopping.is_set()
            ):
                log(f"[{t:6.2f} s] {label}: refused: {'; '.join(refused)}; trying again")
                await asyncio.sleep(RESUME_RETRY_EVERY_S)
                refused = await apply(action)
            log(f"[{t:6.2f} s] {label}" + (f": refused: {'; '.join(refused)}" if refused else ""))
    finally:
        faults.close()


LEADER_LINK_COUNTERS = ("frames_ok", "frames_bad_crc", "bytes_skipped", "seq_gaps", "reconnects")


def _pct(values: np.ndarray, q: float, scale: float) -> float:
    return round(float(np.percentile(values, q)) * scale, 4) if values.size else 0.0


def run_stats(controller: Controller) -> dict[str, Any]:
    """The run statistics in the documented layout."""
    m = controller.metrics
    loops = {}
    for name, meter in controller.meters.items():
        st = meter.stats()
        loops[name] = {
            "hz": round(meter.rate_since_start(), 2),
            "period_ms_p50": round(st.period_ms_p50, 4),
            "period_ms_p99": round(st.period_ms_p99, 4),
            "period_ms_max": round(st.period_ms_max, 4),
            "overruns": st.overruns,
            "ticks": st.ticks,
            "work_ms_p99": round(st.work_ms_p99, 4),
        }
    rt = controller.realtime
    physics = getattr(controller.follower, "realtime_status", None)
    loops["control"]["realtime"] = bool(rt is not None and rt.realtime)
    mapping = m.mapping_ns.values()
    latency = m.latency_ns.values()
    tracking = m.tracking_m.values()
    return {
        "loops": loops,
        # How the OS schedules the loop and the physics it reads (copilot.realtime); gc: the
        # collections made in the control loop's slack.
        "realtime": {
            "control": None if rt is None else rt.as_dict(),
            "physics": None if physics is None else physics.as_dict(),
            "gc": controller.gc.as_dict(),
        },
        "mapping_us_p50": _pct(mapping, 50, 1e-3),
        "mapping_us_p99": _pct(mapping, 99, 1e-3),
        "latency_ms_p99": _pct(latency, 99, 1e-6),
        "tracking_err_mm_p50": _pct(tracking, 50, 1e3),
        "tracking_err_mm_p99": _pct(tracking, 99, 1e3),
        "switches": [
            {
                "from": s.previous.value,
                "to": s.mode.value,
                "t_s": round(s.t_s, 3),
                "max_joint_step_rad": round(s.max_joint_step_rad, 6),
                "ee_jump_mm": round(s.ee_jump_mm, 4),
                "reason": s.reason,
            }
            for s in m.switches
        ],
        "alpha_changes": [
            {"from": a.previous, "to": a.alpha, "t_s": round(a.t_s, 3), "target_jump_mm": a.target_jump_mm}
            for a in m.alpha_changes
        ],
        "holds": [{"reason": r, "t_s": round(t, 3)} for r, t in m.holds],
        "faults": [{"source": s, "reason": r, "t_s": round(t, 3)} for s, r, t in m.faults],
        "devices": {"leader": controller.leader.counters, "follower": controller.follower.counters},
        # The leader link's health in one fixed layout (zeros for a leader without a link).
        "leader": {k: int(controller.leader.counters.get(k, 0)) for k in LEADER_LINK_COUNTERS},
        "policy": {
            "name": controller.runner.policy.name,
            "queries": controller.runner.queries,
            "errors": controller.runner.errors,
        },
    }


async def run_headless(
    cfg: CopilotConfig,
    duration_s: float = 10.0,
    *,
    scenario: bool = True,
    log: Callable[[str], None] = print,
    extra: Callable[[Session], Awaitable[None]] | None = None,
    record: str | Path | None = None,
    leader_options: dict[str, Any] | None = None,
    stop: asyncio.Event | None = None,
) -> tuple[Session, dict[str, Any]]:
    """Run the controller for ``duration_s`` (with the scenario) and return its statistics.

    With ``record`` (a directory), demos and takeover clips are recorded there (``cfg.recording``
    gives the rest) and the statistics gain ``"recording"``. ``leader_options`` go to the leader's
    factory (``{"faults": "noisy"}`` for the emulated leader). Setting ``stop`` ends the run early
    the safe way (HOLD, every open file closed, the devices stopped), figures as for a full run.
    """
    window = int(cfg.loops.control_hz * (duration_s + 5))
    session = build_session(cfg, stats_window=window, leader_options=leader_options)
    tasks = []
    recording = SessionRecording(session, cfg, record, log) if record is not None else None
    if recording is not None:
        tasks += recording.tasks()
    # The collector's pauses are the largest source of missed ticks; freeze what set-up allocated.
    gc.collect()
    gc.freeze()
    if scenario:
        steps = scenario_steps(duration_s, record=recording is not None)
        tasks.append(asyncio.create_task(_play(session, steps, log)))
    else:
        session.controller.send(OperatorAction.RESUME, origin="headless")
    if extra is not None:
        tasks.append(asyncio.create_task(extra(session)))
    if stop is not None:
        tasks.append(asyncio.create_task(_stop_on(stop, session.controller)))
    try:
        await session.controller.run(duration_s)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        gc.unfreeze()
    stats = run_stats(session.controller)
    if recording is not None:
        stats["recording"] = recording.stats()
    return session, stats


async def _stop_on(event: asyncio.Event, controller: Controller) -> None:
    await event.wait()
    controller.stop()


class SessionRecording:
    """The recorder and its cameras for a session (``copilot run --record DIR``; the console can
    use it too): ``tasks()`` starts them next to the controller, ``stats()`` reports.

    Without cameras in ``cfg.recording``, the simulation's agent and wrist views are recorded:
    MuJoCo render cameras where ``sim.mujoco_camera`` exists, generated patterns otherwise.
    """

    def __init__(self, session: Session, cfg: CopilotConfig, root: str | Path, log: Callable[[str], None]) -> None:
        import importlib.util

        from copilot.config import CameraConfig
        from copilot.recording.recorder import CameraFeed, Recorder, make_camera

        c = session.controller
        cams = cfg.recording.cameras
        if not cams:
            source = "mujoco" if importlib.util.find_spec("sim.mujoco_camera") is not None else "pattern"
            cams = tuple(
                CameraConfig(name=n, source=f"{source}:{n}" if source == "mujoco" else source) for n in ("agentview", "wrist")
            )
        self.cameras = cams
        self._follower = c.follower
        self._stopping = c.stopping
        self.feed = CameraFeed(c.bus, [make_camera(cam, follower=c.follower) for cam in cams])
        self.recorder = Recorder(
            c.bus,
            cfg.recording,
            follower_model=c.pipeline.follower,
            leader_model=c.pipeline.leader,
            cameras=self.feed.specs,
            root=root,
            sim=True,
        )
        log(f"recording to {self.recorder.root} (cameras: {', '.join(f'{k.name}={k.source}' for k in cams)})")

    def tasks(self) -> list[asyncio.Task[None]]:
        return [asyncio.create_task(self._feed()), asyncio.create_task(self.recorder.run())]

    async def _feed(self) -> None:
        follower = self._follower
        while not follower.connected:  # render cameras need the follower's scene
            await asyncio.sleep(0.01)
        feed = asyncio.create_task(self.feed.run())
        stopping = asyncio.create_task(self._stopping.wait())
        try:
            # Close the cameras as soon as the controller stops, before it closes the follower
            # whose scene they render.
            await asyncio.wait({feed, stopping}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in (feed, stopping):
                t.cancel()
            await asyncio.gather(feed, stopping, return_exceptions=True)

    def stats(self) -> dict[str, Any]:
        r = self.recorder
        k = r.counters
        return {
            "dir": str(r.root),
            "demos": k.demos,
            "clips": k.clips,
            "steps": k.steps,
            "missed": k.missed,
            "dropped": k.dropped,
            "missing_frames": k.missing_frames,
            "discarded": k.discarded,
            "queue_peak": r.writer.peak_depth,
            "error": r.error,
            "cameras": [{"name": cam.name, "source": cam.source} for cam in self.cameras],
            "camera_faults": dict(self.feed.failed),
            "files": [str(f) for f in k.files],
        }


def write_stats(stats: dict[str, Any], path: str | Path) -> None:
    """Write the statistics as strict JSON (non-finite figures as null), atomically."""
    write_json(path, stats)
