"""The recorder: demonstrations and takeover clips, sampled from the bus on one clock.

At ``rate_hz`` (30 Hz by default) the recorder takes one :class:`~copilot.recording.episode.Step`:
the latest value of every topic it records (follower command, follower and leader state, map,
the policy's proposal, one frame per camera), each keeping its own timestamp. The step goes to
every open file:

- a **demo** is opened and closed by the operator (``RECORD_START``, ``RECORD_STOP``,
  ``RECORD_TOGGLE`` on the operator topic);
- a **clip** opens at each takeover (mode POLICY -> TELEOP) and closes when the person lets go
  (any mode change away from TELEOP: a hand-back, a stop). It starts with up to ``pre_steps``
  steps of the policy segment before the takeover, flagged ``pre_intervention``.

Nothing here blocks: a step is a handful of reference copies, and the files are written by a
:class:`~copilot.recording.writer.WriterThread` behind a bounded queue whose overflow is counted
and published. A write error (unwritable directory, full disk) stops the recording: the open files
are closed or discarded, the error goes out on ``bus.recorder`` and ``bus.faults``, and the
controller is not touched. ``RECORD_START`` re-arms the recorder after an error.

:class:`CameraFeed` publishes the frames of a set of cameras on ``bus.camera``.
"""

from __future__ import annotations

import asyncio
import hashlib
import importlib
import importlib.metadata
import uuid
from collections import deque
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from copilot.bus import Bus
from copilot.clock import MONOTONIC, Clock
from copilot.config import CameraConfig, RecordingConfig
from copilot.devices import Camera
from copilot.errors import ConfigError, CopilotError
from copilot.kinematics import RobotModel
from copilot.messages import (
    CameraFrame,
    Fault,
    Mode,
    ModeChange,
    OperatorAction,
    OperatorCommand,
    RecorderStatus,
)
from copilot.recording.episode import CameraSpec, EpisodeMeta, Kinematics, Step
from copilot.recording.space import check_space, estimated_rate
from copilot.recording.writer import WriterEvent, WriterThread
from copilot.timing import PeriodicTimer

__all__ = ["Recorder", "RecorderCounters", "CameraFeed", "CAMERA_SOURCES", "make_camera", "software_version"]

POLICY_FRESH_NS = 250_000_000  # a policy proposal older than this is "none" (NaN) [ns]
FRAME_FRESH_NS = 500_000_000  # a frame older than this is a missing frame (zeros, stamp 0) [ns]
STATUS_PERIOD_NS = 1_000_000_000  # the status is published on change and at least this often [ns]
_JOIN_TIMEOUT_S = 30.0  # longest wait for the writer to finish its queue at close [s]


def software_version() -> str:
    """copilot's installed version ("unknown" when run from a bare source tree)."""
    try:
        return importlib.metadata.version("copilot")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _sha256(path: Path) -> str:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return ""


class RecorderCounters:
    """Running totals of a recorder (read by the stats and the benchmark).

    Attributes:
        steps: steps sampled while a file was open.
        missed: recording ticks skipped while a file was open because the event loop was late
            (the files show the gap in ``time_ns``).
        dropped: steps dropped because the writer's queue was full.
        missing_frames: camera samples recorded as missing (no frame, or a stale one), all cameras.
        missing_by_camera: the same per camera name (every recorded camera has an entry).
        demos, clips: files closed this session.
        discarded: files closed without a step of their own (deleted).
        failures: files that failed to write.
        truncated: files closed early by a full disk (valid, marked ``truncated``).
        refused: recording starts refused for lack of disk space.
        files: the closed files, in order.
    """

    def __init__(self) -> None:
        self.steps = 0
        self.missed = 0
        self.dropped = 0
        self.missing_frames = 0
        self.missing_by_camera: dict[str, int] = {}
        self.demos = 0
        self.clips = 0
        self.discarded = 0
        self.failures = 0
        self.truncated = 0
        self.refused = 0
        self.files: list[Path] = []


class Recorder:
    """Records demos and takeover clips from the bus.

    Args:
        bus: the controller's bus (the recorder only reads it and publishes its status).
        cfg: the recording settings.
        follower_model, leader_model: the robots (names, URDF hashes, joint order, FK of the poses).
        cameras: the cameras whose frames (from ``bus.camera``) are recorded with each step.
        clock: the time source.
        root: overrides ``cfg.dir``; files go to ``<root>/<task>/{demos,clips}``.
        sim: the files say they were recorded in simulation.
        session_id: identifies this run in every file (default: a new random id).
    """

    def __init__(
        self,
        bus: Bus,
        cfg: RecordingConfig,
        *,
        follower_model: RobotModel,
        leader_model: RobotModel,
        cameras: Sequence[CameraSpec] = (),
        clock: Clock = MONOTONIC,
        root: str | Path | None = None,
        sim: bool = False,
        session_id: str | None = None,
    ) -> None:
        self.bus = bus
        self.cfg = cfg
        self.clock = clock
        self.root = Path(root if root is not None else cfg.dir) / cfg.task
        self.cameras = tuple(cameras)
        self.session_id = session_id or uuid.uuid4().hex
        self.counters = RecorderCounters()
        self.counters.missing_by_camera = {cam.name: 0 for cam in self.cameras}
        self._base = dict(
            task=cfg.task,
            leader_robot=leader_model.name,
            follower_robot=follower_model.name,
            leader_urdf_sha256=_sha256(leader_model.urdf_path),
            follower_urdf_sha256=_sha256(follower_model.urdf_path),
            follower_joint_names=tuple(follower_model.joint_names),
            leader_dof=leader_model.dof,
            session_id=self.session_id,
            software_version=software_version(),
            rate_hz=cfg.rate_hz,
            pre_steps=cfg.pre_steps,
            cameras=self.cameras,
            sim=sim,
        )
        self.writer = WriterThread(Kinematics(follower_model, leader_model), queue_size=cfg.queue_size)
        self._mode_sub = bus.mode.subscribe(maxsize=256)
        self._op_sub = bus.operator.subscribe(maxsize=256)
        self._cam_sub = bus.camera.subscribe(maxsize=max(8, 4 * len(self.cameras)))
        self._ft_sub = bus.finetune.subscribe(maxsize=64)
        latest = bus.mode.latest()
        self._mode = latest.mode if latest is not None else Mode.HOLD
        self._frames: dict[str, CameraFrame] = {}
        self._ring: deque[Step] = deque(maxlen=max(1, cfg.pre_steps))
        self._next_id = 0
        self._demo: int | None = None
        self._clip: int | None = None
        self._drops: dict[int, int] = {}
        self._error = ""
        self._clips_since_finetune = 0
        self._finetune_state = ""
        self._written = (0, 0)  # bytes and steps of the files closed so far (the measured rate)
        self._disk_full = False  # recording stopped by a full disk: starts are checked until space is back
        self._space_said = ""  # the last space warning or refusal published (said once, not every step)
        self._last_status: RecorderStatus | None = None
        self._last_status_ns = 0
        self._started = False
        self._closed = False

    # ------------------------------------------------------------------ public
    @property
    def recording(self) -> bool:
        """Whether a demo or a clip is open."""
        return self._demo is not None or self._clip is not None

    @property
    def error(self) -> str:
        """The last recording error ("" when healthy)."""
        return self._error

    def start(self) -> None:
        """Start the writer thread (``run`` does it; call it when driving ``step`` yourself)."""
        if not self._started:
            self._started = True
            self.writer.start()

    async def run(self) -> None:
        """Sample at ``rate_hz`` until cancelled; then close every file (``aclose``)."""
        self.start()
        try:
            # Off the control loop's millisecond grid, so the two do not wake at the same instant.
            with PeriodicTimer(1.0 / self.cfg.rate_hz, phase=0.43) as timer:
                while True:
                    late = await timer.tick() - 1
                    if self.recording:
                        self.counters.missed += late
                    self.step()
        finally:
            await self.aclose()

    def step(self, t_ns: int | None = None) -> Step:
        """One recording step at ``t_ns`` (default: now): apply events, sample, route. Cheap."""
        t = self.clock.now_ns() if t_ns is None else t_ns
        self._writer_events(t)
        self._finetune_events()
        for op in self._op_sub.drain():
            self._operator(op, t)
        for change in self._mode_sub.drain():
            self._mode_change(change, t)
        step = self._sample(t)
        self._route(step)
        self._publish_status(t)
        return step

    def start_demo(self) -> bool:
        """Open a demo (clears a previous error); False if one is open already, or if the disk
        has too little space (the reason goes out on ``bus.faults`` and in the status)."""
        if self._closed or self._demo is not None:
            return False
        if not self._space_ok("record refused"):
            return False
        self._error = ""
        self._disk_full = False
        self._demo = self._open("demo")
        return True

    def _rate(self) -> float:
        """Bytes per second this recording writes: measured from the files closed so far, else estimated [B/s]."""
        size, steps = self._written
        if steps > 0:
            return size / steps * self.cfg.rate_hz
        return estimated_rate(self.cameras, self.cfg.rate_hz)

    def _space_ok(self, what: str) -> bool:
        """Check the free space before a file opens: refuse below the floor (said once), warn when
        little is left (said once per message)."""
        chk = check_space(self.root, min_free_mb=self.cfg.min_free_mb, rate_bytes_s=self._rate())
        if chk.ok and not chk.message:
            self._space_said = ""
            return True
        if chk.ok:
            if chk.message != self._space_said:
                self._space_said = chk.message
                self.bus.faults.publish(Fault(self.clock.now_ns(), "recorder", chk.message))
            return True
        self.counters.refused += 1
        reason = f"{what}: {chk.message}"
        if self._disk_full:
            reason += f" (recording stopped: {self._error})"
        self._error = reason
        self.bus.faults.publish(Fault(self.clock.now_ns(), "recorder", reason))
        self._publish_status(self.clock.now_ns(), force=True)
        return False

    def stop_demo(self, reason: str = "operator") -> bool:
        """Close the open demo; False if none is open."""
        if self._demo is None:
            return False
        self._close(self._demo, reason)
        self._demo = None
        return True

    def status(self, t_ns: int | None = None) -> RecorderStatus:
        """The recorder's status now."""
        kinds = "+".join(k for k, e in (("demo", self._demo), ("clip", self._clip)) if e is not None)
        c = self.counters
        return RecorderStatus(
            t_ns=self.clock.now_ns() if t_ns is None else t_ns,
            recording=self.recording,
            kind=kinds,
            demos=c.demos,
            clips=c.clips,
            clips_since_finetune=self._clips_since_finetune,
            queue_depth=self.writer.depth,
            dropped=c.dropped,
            error=self._error,
        )

    async def aclose(self, reason: str = "shutdown") -> None:
        """Close the open files, let the writer finish its queue, and publish the final status."""
        if self._closed:
            return
        self._closed = True
        for episode in (self._clip, self._demo):
            if episode is not None:
                self._close(episode, reason)
        self._clip = self._demo = None
        if self._started:
            self.writer.stop()
            done = await asyncio.to_thread(self.writer.join, _JOIN_TIMEOUT_S)
            if not done:
                self._fail(self.clock.now_ns(), f"the writer did not finish within {_JOIN_TIMEOUT_S:.0f} s")
        self._writer_events(self.clock.now_ns())
        for sub in (self._mode_sub, self._op_sub, self._cam_sub, self._ft_sub):
            sub.close()
        self._publish_status(self.clock.now_ns(), force=True)

    # ------------------------------------------------------------------ events
    def _operator(self, op: OperatorCommand, t: int) -> None:
        a = op.action
        if a is OperatorAction.RECORD_TOGGLE:
            a = OperatorAction.RECORD_STOP if self._demo is not None else OperatorAction.RECORD_START
        if a is OperatorAction.RECORD_START:
            self.start_demo()
        elif a is OperatorAction.RECORD_STOP:
            self.stop_demo(f"operator ({op.origin})")

    def _mode_change(self, change: ModeChange, t: int) -> None:
        self._mode = change.mode
        if self._clip is not None and change.mode is not Mode.TELEOP:
            self._close(self._clip, change.reason)
            self._clip = None
        if change.previous is Mode.POLICY and change.mode is Mode.TELEOP and not self._error and not self._closed:
            if self._space_ok("clip not recorded"):
                self._clip = self._open("clip", pre=tuple(self._ring))
        if change.mode is Mode.POLICY:
            self._ring.clear()  # pre-intervention steps come from this policy segment only

    def _finetune_events(self) -> None:
        for st in self._ft_sub.drain():
            if st.state == "running" and self._finetune_state != "running":
                self._clips_since_finetune = 0
            self._finetune_state = st.state

    def _writer_events(self, t: int) -> None:
        for ev in self.writer.events():
            self._writer_event(ev, t)

    def _writer_event(self, ev: WriterEvent, t: int) -> None:
        c = self.counters
        self._drops.pop(ev.episode, None)
        if ev.what == "closed" and ev.path is not None:
            c.files.append(ev.path)
            try:
                self._written = (self._written[0] + ev.path.stat().st_size, self._written[1] + ev.steps)
            except OSError:
                pass  # moved away already: the estimate stays as it was
            if ev.kind == "demo":
                c.demos += 1
            else:
                c.clips += 1
                self._clips_since_finetune += 1
            if ev.disk_full:
                c.truncated += 1
                if self._demo == ev.episode:
                    self._demo = None
                if self._clip == ev.episode:
                    self._clip = None
                self._disk_full = True
                self._fail(t, ev.error)
        elif ev.what == "discarded":
            c.discarded += 1
        elif ev.what == "failed":
            c.failures += 1
            if self._demo == ev.episode:
                self._demo = None
            if self._clip == ev.episode:
                self._clip = None
            self._fail(t, ev.error)

    def _fail(self, t: int, error: str) -> None:
        """Stop recording: close what is open, say why on the bus; the controller goes on."""
        first = not self._error
        self._error = error
        for episode in (self._clip, self._demo):
            if episode is not None:
                self._close(episode, "recording error")
        self._clip = self._demo = None
        if first:
            self.bus.faults.publish(Fault(t, "recorder", f"recording stopped: {error}"))
        self._publish_status(t, force=True)

    # ------------------------------------------------------------------ steps
    def _open(self, kind: str, pre: tuple[Step, ...] = ()) -> int:
        episode = self._next_id
        self._next_id += 1
        self._drops[episode] = 0
        mp = self.bus.map_state.latest()
        meta = EpisodeMeta(
            kind=kind,
            alpha=mp.alpha if mp is not None else float("nan"),
            start_time=datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z"),
            **self._base,  # type: ignore[arg-type]
        )
        self.writer.open(episode, self.root, meta, pre)
        return episode

    def _close(self, episode: int, reason: str) -> None:
        self.writer.close(episode, reason=reason, dropped=self._drops.get(episode, 0))

    def _sample(self, t: int) -> Step:
        b = self.bus
        for frame in self._cam_sub.drain():
            self._frames[frame.camera] = frame
        frames = tuple(self._frame(cam.name, t) for cam in self.cameras)
        policy = b.policy_command.latest()
        if policy is not None and t - policy.t_ns > POLICY_FRESH_NS:
            policy = None
        return Step(
            t_ns=t,
            mode=self._mode,
            command=b.follower_command.latest(),
            follower=b.follower_state.latest(),
            leader=b.leader_state.latest(),
            map=b.map_state.latest(),
            policy=policy,
            frames=frames,
        )

    def _frame(self, name: str, t: int) -> CameraFrame | None:
        frame = self._frames.get(name)
        if frame is None or t - frame.t_ns > FRAME_FRESH_NS:
            return None
        return frame

    def _route(self, step: Step) -> None:
        if step.command is None or step.follower is None:
            return  # the controller has not forwarded a command yet: no action to record
        episodes = tuple(e for e in (self._demo, self._clip) if e is not None)
        if episodes:
            c = self.counters
            c.steps += 1
            for cam, frame in zip(self.cameras, step.frames):
                if frame is None:
                    c.missing_frames += 1
                    c.missing_by_camera[cam.name] += 1
            if not self.writer.append(step, episodes):
                c.dropped += 1
                for e in episodes:
                    self._drops[e] += 1
        if self._clip is None and self._mode is Mode.POLICY and self.cfg.pre_steps > 0:
            self._ring.append(step)

    def _publish_status(self, t: int, *, force: bool = False) -> None:
        st = self.status(t)
        last = self._last_status
        changed = last is None or (st.recording, st.kind, st.demos, st.clips, st.dropped, st.error) != (
            last.recording,
            last.kind,
            last.demos,
            last.clips,
            last.dropped,
            last.error,
        )
        if force or changed or t - self._last_status_ns >= STATUS_PERIOD_NS:
            self.bus.recorder.publish(st)
            self._last_status, self._last_status_ns = st, t


class CameraFeed:
    """Connects cameras and publishes each new frame on ``bus.camera``.

    Args:
        bus: where frames go.
        cameras: the cameras (connected by :meth:`run`, closed when it ends).
        clock: the time source for faults.
        poll_factor: how many times per frame period each camera is polled; 2 keeps a frame's
            delay on the bus under half a period.
    """

    def __init__(self, bus: Bus, cameras: Sequence[Camera], *, clock: Clock = MONOTONIC, poll_factor: float = 2.0) -> None:
        if poll_factor < 1.0:
            raise CopilotError(f"poll_factor must be >= 1, got {poll_factor}")
        self.bus = bus
        self.cameras = list(cameras)
        self.clock = clock
        self.poll_factor = poll_factor
        self.published = {c.name: 0 for c in self.cameras}
        self.failed: dict[str, str] = {}

    @property
    def specs(self) -> tuple[CameraSpec, ...]:
        """What the recorder records of these cameras."""
        return tuple(CameraSpec(name=c.name, width=c.width, height=c.height) for c in self.cameras)

    async def run(self) -> None:
        """Connect, then publish new frames until cancelled; closes the cameras at the end."""
        live = []
        try:
            for cam in self.cameras:
                try:
                    await cam.connect()
                    live.append(cam)
                except CopilotError as err:
                    self._fault(cam, f"cannot connect: {err}")
            if not live:
                return
            fps = max(c.fps for c in live)
            last_seq: dict[str, int] = {}
            with PeriodicTimer(1.0 / (fps * self.poll_factor), phase=0.71) as timer:
                while live:
                    await timer.tick()
                    for cam in list(live):
                        try:
                            frame = await cam.read()
                        except CopilotError as err:
                            self._fault(cam, f"stopped: {err}")
                            live.remove(cam)
                            continue
                        if last_seq.get(cam.name) != frame.seq:
                            last_seq[cam.name] = frame.seq
                            self.published[cam.name] += 1
                            self.bus.camera.publish(frame)
        finally:
            for cam in self.cameras:
                await cam.close()

    def _fault(self, cam: Camera, reason: str) -> None:
        self.failed[cam.name] = reason
        self.bus.faults.publish(Fault(self.clock.now_ns(), f"camera:{cam.name}", reason))


# A camera source's scheme -> (module, class), imported only when chosen (as copilot.registry does).
CAMERA_SOURCES: dict[str, tuple[str, str]] = {
    "pattern": ("drivers.camera", "PatternCamera"),
    "opencv": ("drivers.camera", "OpenCVCamera"),
    "mujoco": ("sim.mujoco_camera", "MujocoCamera"),
}


def _scheme(source: str) -> tuple[str, str]:
    """("opencv", "0") for "opencv:0", "0" or "/videos/a.mp4"; ("pattern", "") for "pattern"."""
    head, sep, rest = source.partition(":")
    if sep and head in CAMERA_SOURCES and "://" not in source:
        return head, rest
    if not sep and source in CAMERA_SOURCES:
        return source, ""
    return "opencv", source  # a device index, a file path or a stream URL


def make_camera(cfg: CameraConfig, *, clock: Clock = MONOTONIC, **options: Any) -> Camera:
    """The camera ``cfg.source`` names, unconnected.

    ``options``: ``follower``, the simulated follower a ``mujoco:`` camera renders (connected
    before the camera); other sources ignore it.
    """
    scheme, arg = _scheme(cfg.source)
    module, cls = CAMERA_SOURCES[scheme]
    try:
        factory: Callable[..., Camera] = getattr(importlib.import_module(module), cls)
    except ModuleNotFoundError as err:
        raise ConfigError(
            f"camera {cfg.name!r}: source {cfg.source!r} needs {module}, which is not available ({err}); "
            f"sources: {', '.join(sorted(CAMERA_SOURCES))}, or a device index or video path"
        ) from err
    size = dict(width=cfg.width, height=cfg.height, fps=cfg.fps, clock=clock)
    if scheme == "pattern":
        noise = int(arg) if arg.strip().isdigit() else 8
        return factory(cfg.name, noise=noise, **size)
    if scheme == "opencv":
        if not arg:
            raise ConfigError(f"camera {cfg.name!r}: opencv needs a device index or a video path (opencv:0)")
        return factory(cfg.name, arg, **size)
    # A render camera is named after the scene's camera (its frames carry that name).
    if arg and arg != cfg.name:
        raise ConfigError(f"camera {cfg.name!r}: a mujoco camera is named after the scene's camera; use name = {arg!r}")
    follower = options.get("follower")
    if follower is None:
        raise ConfigError(f"camera {cfg.name!r}: source {cfg.source!r} renders the simulation: give it the follower")
    return factory(follower, cfg.name, width=cfg.width, height=cfg.height, fps=cfg.fps)
