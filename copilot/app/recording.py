"""The recorder and its cameras beside a session's controller (``copilot run --record DIR``, the console)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from pathlib import Path
from typing import Any

from copilot.app.session import SIMULATED_FOLLOWERS, Session
from copilot.config import CopilotConfig

__all__ = ["SessionRecording", "recording_cameras"]


def recording_cameras(cfg: CopilotConfig) -> tuple[Any, ...]:
    """The cameras a recording session of ``cfg`` runs (``CameraConfig`` objects): ``[recording]
    cameras``, or on a simulated follower its agent and wrist views (MuJoCo render cameras of a
    MuJoCo follower, generated patterns otherwise)."""
    import importlib.util

    from copilot.config import CameraConfig

    cams = cfg.recording.cameras
    if not cams and cfg.follower.driver in SIMULATED_FOLLOWERS:
        rendered = cfg.follower.driver == "mujoco" and importlib.util.find_spec("sim.mujoco_camera") is not None
        source = "mujoco" if rendered else "pattern"
        cams = tuple(
            CameraConfig(name=n, source=f"{source}:{n}" if source == "mujoco" else source) for n in ("agentview", "wrist")
        )
    return tuple(cams)


class SessionRecording:
    """The recorder and its cameras for a session (``copilot run --record DIR``; the console can
    use it too): ``tasks()`` starts them next to the controller, ``stats()`` reports.

    Without cameras in ``cfg.recording``, a simulated follower's agent and wrist views are
    recorded (MuJoCo render cameras of a MuJoCo follower, generated patterns otherwise) and a real
    follower's run is recorded without images. The files say whether they were recorded in
    simulation.
    """

    def __init__(self, session: Session, cfg: CopilotConfig, root: str | Path, log: Callable[[str], None]) -> None:
        from copilot.recording.recorder import CameraFeed, Recorder, make_camera

        c = session.controller
        cams = recording_cameras(cfg)
        simulated = cfg.follower.driver in SIMULATED_FOLLOWERS
        self.cameras = cams
        self._follower = c.follower
        self._bus, self._log = c.bus, log
        self._stopping = c.stopping
        self._task = session.task
        self.feed = CameraFeed(c.bus, [make_camera(cam, follower=c.follower) for cam in cams])
        self.recorder = Recorder(
            c.bus,
            cfg.recording,
            follower_model=c.pipeline.follower,
            leader_model=c.pipeline.leader,
            cameras=self.feed.specs,
            root=root,
            sim=simulated,
        )
        if cams:
            c.runner.policy.attach(c.bus)  # a policy that sees cameras takes their latest frames
        names = ", ".join(f"{k.name}={k.source}" for k in cams) or "none"
        log(f"recording to {self.recorder.root} (cameras: {names})")

    def tasks(self) -> list[asyncio.Task[None]]:
        # A task on the table records its object state beside each step (sim.console_task).
        task = self._task
        rec = task.record(self.recorder) if task is not None else self.recorder.run()
        return [asyncio.create_task(self._feed()), asyncio.create_task(rec), asyncio.create_task(self._say())]

    async def _say(self) -> None:
        """Tell the operator at once what the recorder says (a full disk, a refused start, little
        space left): the run goes on, and the summary at the end is too late to act on."""
        sub = self._bus.faults.subscribe(maxsize=64)
        try:
            while True:
                fault = await sub.get()
                if fault.source == "recorder":
                    self._log(f"recorder: {fault.reason}")
        finally:
            sub.close()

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
            "truncated": k.truncated,  # files closed early by a full disk (valid, marked truncated)
            "refused": k.refused,  # starts refused for lack of disk space
            "queue_peak": r.writer.peak_depth,
            "error": r.error,
            # Per camera: the recorded steps that have no frame of it (none came, or the last one
            # was older than the recorder's freshness limit); ``steps`` is the number of samples.
            "cameras": [
                {"name": cam.name, "source": cam.source, "missing_frames": k.missing_by_camera.get(cam.name, 0)}
                for cam in self.cameras
            ],
            "camera_faults": dict(self.feed.failed),
            "files": [str(f) for f in k.files],
        }
