"""The recorder: demos by operator command, clips at takeovers, one clock, the writer's queue, and
bad conditions (an unwritable directory, a full disk, kill -9 during a clip)."""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import re
import select
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from datetime import datetime
from pathlib import Path

import h5py
import numpy as np
import pytest

from copilot.bus import Bus
from copilot.cli import main
from copilot.config import CopilotConfig, FollowerConfig, RecordingConfig
from copilot.controller import Controller
from copilot.messages import (
    CameraFrame,
    FinetuneStatus,
    FollowerCommand,
    FollowerState,
    LeaderState,
    MapState,
    Mode,
    ModeChange,
    OperatorAction,
    OperatorCommand,
    Source,
    now_ns,
    vec,
)
from copilot.policy import make_policy
from copilot.recording.dataset import verify, verify_file
from copilot.recording.episode import CameraSpec
from copilot.recording.recorder import CameraFeed, Recorder
from copilot.recording.schema import FILE_ATTRS, STEP_DATASETS
from drivers.camera import PatternCamera, pattern_seq
from sim.factory import kinematic_follower, sim_leader
from sim.leader import ScriptedHand
from tests.conftest import robot

REPO = Path(__file__).resolve().parents[1]
PERIOD_NS = 33_333_333
CAM = CameraSpec(name="cam", width=32, height=24)


class Feeder:
    """Publishes what a controller publishes each tick, with known values for step ``k``."""

    def __init__(self, bus: Bus, cameras: tuple[CameraSpec, ...] = (CAM,), t0: int = 10**12) -> None:
        self.bus, self.cameras, self.t0 = bus, cameras, t0
        self.mode = Mode.HOLD
        self.noise: np.random.Generator | None = None  # incompressible images when set
        bus.map_state.publish(MapState(t0, 2.0, vec([0.5, 0.0, 0.4]), 0.0))

    def t(self, k: int) -> int:
        return self.t0 + k * PERIOD_NS

    def publish(self, k: int, source: Source) -> int:
        t = self.t(k)
        b = self.bus
        b.follower_state.publish(FollowerState(t - 2_000_000, vec(np.full(7, 0.01 * k)), vec(np.full(7, 0.1)), 0.2))
        b.leader_state.publish(
            LeaderState(t - 1_000_000, vec([0.0, 0.3, -0.5 + 0.001 * k]), vec(np.zeros(3)), vec(np.eye(3)).reshape(3, 3), 0.3)
        )
        b.follower_command.publish(FollowerCommand(t - 500_000, vec(np.full(7, 0.01 * k + 0.001)), 0.25, source))
        b.policy_command.publish(FollowerCommand(t - 3_000_000, vec(np.full(7, -0.02 * k)), 0.75, Source.POLICY))
        for cam in self.cameras:
            shape = (cam.height, cam.width, 3)
            img = np.full(shape, k % 251, np.uint8) if self.noise is None else self.noise.integers(0, 256, shape, np.uint8)
            img.setflags(write=False)
            b.camera.publish(CameraFrame(t - 4_000_000, cam.name, img, 1000 + k))
        return t

    def switch(self, k: int, mode: Mode, reason: str) -> None:
        self.bus.mode.publish(ModeChange(self.t(k), self.mode, mode, reason))
        self.mode = mode

    def op(self, k: int, action: OperatorAction) -> None:
        self.bus.operator.publish(OperatorCommand(self.t(k), action, origin="test"))


def make_recorder(bus: Bus, root: Path, **cfg: object) -> Recorder:
    rc = RecordingConfig(**{"task": "pick", "pre_steps": 0, **cfg})  # type: ignore[arg-type]
    return Recorder(
        bus, rc, follower_model=robot("panda"), leader_model=robot("leader"), cameras=(CAM,), root=root, session_id="session-1"
    )


def run_script(rec: Recorder, feeder: Feeder, script: list[tuple[int, Source, object]]) -> None:
    """Drive ``rec`` step by step: each entry (k, source, event) publishes, applies event, steps."""

    async def go() -> None:
        rec.start()
        for k, source, event in script:
            if callable(event):
                event(k)
            rec.step(feeder.publish(k, source) + 100_000)
        await rec.aclose()

    asyncio.run(go())


def test_demo_is_opened_and_closed_by_operator_commands(tmp_path: Path) -> None:
    bus = Bus()
    feeder = Feeder(bus)
    rec = make_recorder(bus, tmp_path)
    status = bus.recorder.subscribe()
    script = [(0, Source.HUMAN, None), (1, Source.HUMAN, lambda k: feeder.op(k, OperatorAction.RECORD_START))]
    script += [(k, Source.HUMAN, None) for k in range(2, 6)]
    script += [(6, Source.HUMAN, lambda k: feeder.op(k, OperatorAction.RECORD_TOGGLE)), (7, Source.HUMAN, None)]
    script += [
        (8, Source.HUMAN, lambda k: feeder.op(k, OperatorAction.RECORD_TOGGLE)),
        (9, Source.HUMAN, None),
        (10, Source.HUMAN, lambda k: feeder.op(k, OperatorAction.RECORD_STOP)),
    ]
    run_script(rec, feeder, script)
    demos = sorted((tmp_path / "pick" / "demos").iterdir())
    assert [d.name for d in demos] == ["demo_000001.hdf5", "demo_000002.hdf5"]
    assert rec.counters.demos == 2 and rec.counters.clips == 0
    with h5py.File(demos[0]) as h:
        assert set(FILE_ATTRS) <= set(h.attrs)
        assert h.attrs["kind"] == "demo" and h.attrs["task"] == "pick" and h.attrs["complete"]
        assert h.attrs["follower_robot"] == "panda" and h.attrs["session_id"] == "session-1"
        panda = robot("panda")
        assert h.attrs["follower_urdf_sha256"] == hashlib.sha256(panda.urdf_path.read_bytes()).hexdigest()
        assert json.loads(h.attrs["follower_joint_names"]) == list(panda.joint_names)
        assert json.loads(h.attrs["cameras"]) == ["cam"] and h.attrs["alpha"] == 2.0
        datetime.fromisoformat(h.attrs["start_time"].replace("Z", "+00:00"))
        # Steps 1..5: the start applies at step 1, the toggle at step 6 closes before sampling.
        np.testing.assert_array_equal(h["time_ns"][:], [feeder.t(k) + 100_000 for k in range(1, 6)])
        for spec in STEP_DATASETS:
            assert h[spec.name].shape[0] == 5, spec.name
        np.testing.assert_allclose(h["action/q"][:, 0], [0.01 * k + 0.001 for k in range(1, 6)])
        np.testing.assert_allclose(h["obs/q"][:, 3], [0.01 * k for k in range(1, 6)])
        assert h["intervention"][:].all() and not h["pre_intervention"][:].any()
        assert np.all(h["source"][:] == 0)
        assert h["images/cam"].shape == (5, 24, 32, 3) and h["images/cam"].dtype == np.uint8
        assert h["images/cam"].chunks == (1, 24, 32, 3) and h["images/cam"].compression == "gzip"
        np.testing.assert_array_equal(h["images/cam"][:, 0, 0, 0], [k % 251 for k in range(1, 6)])
    with h5py.File(demos[1]) as h:
        np.testing.assert_array_equal(h["time_ns"][:], [feeder.t(k) + 100_000 for k in (8, 9)])
    seen = status.drain()
    assert any(s.recording and s.kind == "demo" for s in seen)
    assert seen[-1].demos == 2 and not seen[-1].recording and seen[-1].error == ""


def test_step_keeps_each_source_timestamp_and_the_policy_proposal(tmp_path: Path) -> None:
    bus = Bus()
    feeder = Feeder(bus)
    rec = make_recorder(bus, tmp_path)
    run_script(rec, feeder, [(0, Source.HUMAN, lambda k: feeder.op(k, OperatorAction.RECORD_START)), (1, Source.HUMAN, None)])
    with h5py.File(tmp_path / "pick/demos/demo_000001.hdf5") as h:
        t = h["time_ns"][:]
        np.testing.assert_array_equal(h["stamps/follower_state"][:], t - 100_000 - 2_000_000)
        np.testing.assert_array_equal(h["stamps/leader_state"][:], t - 100_000 - 1_000_000)
        np.testing.assert_array_equal(h["stamps/follower_command"][:], t - 100_000 - 500_000)
        np.testing.assert_array_equal(h["stamps/policy_command"][:], t - 100_000 - 3_000_000)
        np.testing.assert_array_equal(h["stamps/cam"][:], t - 100_000 - 4_000_000)
        np.testing.assert_array_equal(h["frame_seq/cam"][:], [1000, 1001])
        np.testing.assert_allclose(h["policy/q"][1], np.full(7, -0.02))
        np.testing.assert_allclose(h["policy/gripper"][:], 0.75)
        np.testing.assert_allclose(h["map/c_t"][0], [0.5, 0.0, 0.4])
        # The poses are the FK of the recorded joints.
        pose = robot("panda").fk(h["obs/q"][1])
        np.testing.assert_allclose(h["obs/ee_pos"][1], pose.position, atol=1e-12)
        assert abs(np.linalg.norm(h["obs/ee_quat"][1]) - 1.0) < 1e-9
        np.testing.assert_allclose(h["leader/handle_pos"][1], robot("leader").fk(h["leader/q"][1]).position)


def test_stale_policy_and_frames_are_recorded_as_missing(tmp_path: Path) -> None:
    bus = Bus()
    feeder = Feeder(bus)
    rec = make_recorder(bus, tmp_path)

    async def go() -> None:
        rec.start()
        feeder.op(0, OperatorAction.RECORD_START)
        t = feeder.publish(0, Source.HUMAN)
        rec.step(t + 2_000_000_000)  # 2 s later: the proposal and the frame are stale
        await rec.aclose()

    asyncio.run(go())
    with h5py.File(tmp_path / "pick/demos/demo_000001.hdf5") as h:
        assert np.all(np.isnan(h["policy/q"][0])) and h["stamps/policy_command"][0] == 0
        assert h["stamps/cam"][0] == 0 and h["frame_seq/cam"][0] == -1
        assert not h["images/cam"][0].any() and h["images/cam"].attrs["missing_frames"] == 1
    assert rec.counters.missing_frames == 1


def takeover_script(feeder: Feeder, policy_steps: int = 10, teleop_steps: int = 5, end: Mode = Mode.POLICY) -> list:
    script: list = [(0, Source.POLICY, lambda k: feeder.switch(k, Mode.POLICY, "hand back"))]
    script += [(k, Source.POLICY, None) for k in range(1, policy_steps)]
    k0 = policy_steps
    script += [(k0, Source.HUMAN, lambda k: feeder.switch(k, Mode.TELEOP, "take over (button)"))]
    script += [(k, Source.HUMAN, None) for k in range(k0 + 1, k0 + teleop_steps)]
    k1 = k0 + teleop_steps
    src = Source.POLICY if end is Mode.POLICY else Source.HOLD
    script += [
        (k1, src, lambda k: feeder.switch(k, end, "hand back (button)" if end is Mode.POLICY else "operator stop")),
        (k1 + 1, src, None),
    ]
    return script


def test_clip_opens_at_takeover_with_labelled_pre_steps(tmp_path: Path) -> None:
    bus = Bus()
    feeder = Feeder(bus)
    rec = make_recorder(bus, tmp_path, pre_steps=4)
    run_script(rec, feeder, takeover_script(feeder))
    clips = sorted((tmp_path / "pick" / "clips").iterdir())
    assert [c.name for c in clips] == ["clip_000001.hdf5"]
    assert not (tmp_path / "pick" / "demos").exists()
    with h5py.File(clips[0]) as h:
        assert h.attrs["kind"] == "clip" and h.attrs["pre_steps"] == 4 and h.attrs["steps"] == 9
        assert h.attrs["end_reason"] == "hand back (button)"
        np.testing.assert_array_equal(h["pre_intervention"][:], [True] * 4 + [False] * 5)
        np.testing.assert_array_equal(h["intervention"][:], [False] * 4 + [True] * 5)
        np.testing.assert_array_equal(h["source"][:], [1] * 4 + [0] * 5)
        np.testing.assert_array_equal(h["mode"][:], [1] * 4 + [0] * 5)
        np.testing.assert_array_equal(h["time_ns"][:], [feeder.t(k) + 100_000 for k in range(6, 15)])
        # While the human drives, the policy's proposal is kept next to the action.
        np.testing.assert_allclose(h["policy/q"][4:, 0], [-0.02 * k for k in range(10, 15)])
    assert rec.counters.clips == 1 and verify(tmp_path)[1] == []


def test_a_stop_closes_the_clip_and_a_resume_opens_none(tmp_path: Path) -> None:
    bus = Bus()
    feeder = Feeder(bus)
    rec = make_recorder(bus, tmp_path, pre_steps=0)
    script = takeover_script(feeder, policy_steps=3, teleop_steps=3, end=Mode.HOLD)
    script += [(8, Source.HUMAN, lambda k: feeder.switch(k, Mode.TELEOP, "resume")), (9, Source.HUMAN, None)]
    run_script(rec, feeder, script)
    clips = sorted((tmp_path / "pick" / "clips").iterdir())
    assert len(clips) == 1
    with h5py.File(clips[0]) as h:
        assert h.attrs["steps"] == 3 and h.attrs["end_reason"] == "operator stop"


def test_a_takeover_released_at_once_leaves_no_clip(tmp_path: Path) -> None:
    bus = Bus()
    feeder = Feeder(bus)
    rec = make_recorder(bus, tmp_path, pre_steps=5)

    def both(k: int) -> None:
        feeder.switch(k, Mode.TELEOP, "take over")
        feeder.switch(k, Mode.POLICY, "hand back")

    script = [(0, Source.POLICY, lambda k: feeder.switch(k, Mode.POLICY, "x"))] + [(k, Source.POLICY, None) for k in range(1, 6)]
    run_script(rec, feeder, script + [(6, Source.POLICY, both), (7, Source.POLICY, None)])
    assert rec.counters.clips == 0 and rec.counters.discarded == 1
    assert list((tmp_path / "pick" / "clips").iterdir()) == []


def test_a_full_queue_drops_steps_counts_and_shows_them(tmp_path: Path) -> None:
    bus = Bus()
    feeder = Feeder(bus)
    rec = make_recorder(bus, tmp_path, queue_size=3)
    status = bus.recorder.subscribe()

    async def go() -> None:
        feeder.op(0, OperatorAction.RECORD_START)
        for k in range(8):  # the writer thread is not started yet: nothing drains the queue
            rec.step(feeder.publish(k, Source.HUMAN))
        assert rec.writer.depth == 3 and rec.counters.dropped == 5
        rec.start()
        await rec.aclose()

    asyncio.run(go())
    seen = status.drain()
    assert max(s.dropped for s in seen) == 5 and max(s.queue_depth for s in seen) == 3
    with h5py.File(tmp_path / "pick/demos/demo_000001.hdf5") as h:
        assert h.attrs["steps"] == 3 and h.attrs["dropped_steps"] == 5


def test_clips_since_finetune_resets_when_a_finetune_starts(tmp_path: Path) -> None:
    bus = Bus()
    feeder = Feeder(bus)
    rec = make_recorder(bus, tmp_path)
    status = bus.recorder.subscribe()
    script = takeover_script(feeder, 2, 2) + takeover_script(feeder, 2, 2)
    script = [(i, s, e) for i, (_, s, e) in enumerate(script)]

    async def go() -> None:
        rec.start()
        for k, source, event in script:
            if callable(event):
                event(k)
            rec.step(feeder.publish(k, source))
        for _ in range(200):  # let the writer report the two closed clips
            await asyncio.sleep(0.01)
            rec.step(feeder.publish(len(script), Source.POLICY))
            if rec.counters.clips == 2:
                break
        assert rec.status().clips_since_finetune == 2
        bus.finetune.publish(FinetuneStatus(feeder.t(99), "running"))
        rec.step(feeder.publish(len(script) + 1, Source.POLICY))
        await rec.aclose()

    asyncio.run(go())
    assert status.drain()[-1].clips_since_finetune == 0 and rec.counters.clips == 2


def test_an_unwritable_directory_stops_the_recording_with_an_error_on_the_bus(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-directory"
    blocker.write_text("a file where the recording directory should be")
    bus = Bus()
    feeder = Feeder(bus)
    rec = make_recorder(bus, blocker / "rec", pre_steps=2)
    faults = bus.faults.subscribe()

    async def go() -> None:
        rec.start()
        feeder.op(0, OperatorAction.RECORD_START)
        for k in range(300):
            rec.step(feeder.publish(k, Source.HUMAN))
            if rec.error:
                break
            await asyncio.sleep(0.005)
        assert rec.error and not rec.recording
        # Recording stays stopped: a takeover opens no clip until the operator re-arms.
        feeder.switch(400, Mode.POLICY, "hand back")
        rec.step(feeder.publish(401, Source.POLICY))
        feeder.switch(402, Mode.TELEOP, "take over")
        rec.step(feeder.publish(403, Source.HUMAN))
        assert not rec.recording
        await rec.aclose()

    asyncio.run(go())
    assert "not-a-directory" in rec.error and "Not a directory" in rec.error
    got = [f for f in faults.drain() if f.source == "recorder"]
    assert len(got) == 1 and got[0].reason.startswith("recording stopped:")
    assert bus.recorder.latest().error == rec.error
    assert rec.counters.failures == 1 and rec.counters.files == []


def test_the_controller_keeps_running_when_the_recording_fails(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    cfg = CopilotConfig(follower=FollowerConfig(driver="kinematic"))
    lm, fm = robot("leader"), robot("panda")
    controller = Controller(
        cfg,
        leader=sim_leader(cfg, lm, operator=ScriptedHand()),
        follower=kinematic_follower(cfg, fm),
        leader_model=lm,
        follower_model=fm,
        policy=make_policy("replay"),
    )
    rec = Recorder(controller.bus, RecordingConfig(task="t"), follower_model=fm, leader_model=lm, root=blocker / "rec")
    controller.send(OperatorAction.RESUME)
    controller.send(OperatorAction.RECORD_START)
    faults = controller.bus.faults.subscribe()

    at_error: list[int] = []

    async def watch() -> None:
        while not rec.error:
            await asyncio.sleep(0.005)
        at_error.append(controller.meters["control"].ticks)

    async def go() -> None:
        tasks = [asyncio.create_task(rec.run()), asyncio.create_task(watch())]
        await controller.run(2.0)
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    asyncio.run(go())
    assert rec.error and rec.counters.failures == 1
    assert controller.meters["control"].ticks - at_error[0] > 300  # it kept ticking after the error
    assert [h for h, _ in controller.metrics.holds] == ["shutdown"]  # no HOLD because of the recorder
    assert [f.source for f in faults.drain()] == ["recorder"]


def _child(code: str, tmp_path: Path) -> subprocess.Popen:
    script = tmp_path / "child.py"
    script.write_text(textwrap.dedent(code))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen(
        [sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO
    )


_CHILD_HEAD = """
import asyncio, json, sys, time
from pathlib import Path
from copilot.bus import Bus
from copilot.messages import Mode, OperatorAction, Source
from tests.test_recorder import Feeder, make_recorder, CAM
from copilot.recording.episode import CameraSpec
ROOT = Path(sys.argv[0]).parent / "rec"
"""


def test_kill_9_during_a_clip_leaves_closed_files_intact_and_nothing_that_looks_valid(tmp_path: Path) -> None:
    proc = _child(
        _CHILD_HEAD
        + """
async def go():
    bus = Bus()
    feeder = Feeder(bus)
    rec = make_recorder(bus, ROOT, pre_steps=3)
    rec.start()
    k = 0
    def step(source):
        nonlocal k
        rec.step(feeder.publish(k, source))
        k += 1
    feeder.op(k, OperatorAction.RECORD_START)
    for _ in range(6): step(Source.HUMAN)
    feeder.op(k, OperatorAction.RECORD_STOP)
    feeder.switch(k, Mode.POLICY, "hand back")
    for _ in range(5): step(Source.POLICY)
    feeder.switch(k, Mode.TELEOP, "take over")
    for _ in range(5): step(Source.HUMAN)
    feeder.switch(k, Mode.POLICY, "hand back")
    for _ in range(5): step(Source.POLICY)
    while rec.counters.demos + rec.counters.clips < 2:
        await asyncio.sleep(0.01)
        rec.step(feeder.publish(k, Source.POLICY))
    feeder.switch(k, Mode.TELEOP, "take over")   # the clip that will be killed
    while True:
        step(Source.HUMAN)
        if k == 40:
            print("READY", flush=True)
        await asyncio.sleep(0.002)
asyncio.run(go())
""",
        tmp_path,
    )
    try:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], 60.0)  # never hang the suite on the child
        line = proc.stdout.readline() if ready else ""
        assert line.strip() == "READY", proc.stderr.read() if proc.stderr else ""
        time.sleep(0.2)  # the writer is in the middle of the open clip
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    root = tmp_path / "rec" / "pick"
    finals = sorted(p.relative_to(root).as_posix() for p in root.rglob("*.hdf5"))
    assert finals == ["clips/clip_000001.hdf5", "demos/demo_000001.hdf5"]
    temps = list(root.rglob("*.hdf5.tmp"))
    assert [t.name for t in temps] == ["clip_000002.hdf5.tmp"]
    files, problems, incomplete = verify(root)
    assert problems == [] and len(files) == 2 and incomplete == temps
    assert main(["dataset", "verify", str(root)]) == 0
    # The half-written file, even renamed, does not pass for a whole one.
    fake = temps[0].with_name("clip_000002.hdf5")
    temps[0].rename(fake)
    assert verify_file(fake) != []


def test_a_full_disk_stops_the_recording_with_a_clear_error(tmp_path: Path) -> None:
    # RLIMIT_FSIZE makes every write past 300 kB fail as a full disk does (EFBIG instead of ENOSPC).
    proc = _child(
        _CHILD_HEAD
        + """
import resource, signal
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
async def go():
    bus = Bus()
    big = (CameraSpec(name="cam", width=320, height=240),)
    feeder = Feeder(bus, cameras=big)
    from copilot.config import RecordingConfig
    from copilot.recording.recorder import Recorder
    from tests.conftest import robot
    rec = Recorder(bus, RecordingConfig(task="pick"), follower_model=robot("panda"), leader_model=robot("leader"),
                   cameras=big, root=ROOT)
    faults = bus.faults.subscribe()
    rec.start()
    feeder.op(0, OperatorAction.RECORD_START)
    for k in range(3):
        rec.step(feeder.publish(k, Source.HUMAN))
    feeder.op(3, OperatorAction.RECORD_STOP)
    rec.step(feeder.publish(3, Source.HUMAN))
    while rec.counters.demos < 1:
        await asyncio.sleep(0.01)
        rec.step(feeder.publish(3, Source.HUMAN))
    resource.setrlimit(resource.RLIMIT_FSIZE, (300_000, 300_000))
    feeder.noise = __import__("numpy").random.default_rng(0)
    feeder.op(4, OperatorAction.RECORD_START)
    k = 4
    while not rec.error and k < 400:
        rec.step(feeder.publish(k, Source.HUMAN))
        k += 1
        await asyncio.sleep(0.005)
    ticks_after = 0
    for _ in range(5):
        rec.step(feeder.publish(k, Source.HUMAN)); k += 1; ticks_after += 1
    await rec.aclose()
    print(json.dumps({"error": rec.error, "faults": [f.reason for f in faults.drain()], "demos": rec.counters.demos,
                      "status_error": bus.recorder.latest().error, "after": ticks_after}))
asyncio.run(go())
""",
        tmp_path,
    )
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    res = json.loads(out.strip().splitlines()[-1])
    assert "File too large" in res["error"] and "demo_000002.hdf5.tmp" in res["error"]
    assert res["status_error"] == res["error"] and res["demos"] == 1 and res["after"] == 5
    assert res["faults"] == [f"recording stopped: {res['error']}"]
    root = tmp_path / "rec" / "pick"
    assert [p.name for p in root.rglob("*.hdf5*")] == ["demo_000001.hdf5"]  # the failed file is gone
    assert verify(root)[1] == []


def test_cameras_on_the_bus_are_recorded_frame_for_frame(tmp_path: Path) -> None:
    bus = Bus()
    cams = [PatternCamera("left", width=64, height=48, fps=30.0), PatternCamera("right", width=32, height=24, fps=30.0)]
    feed = CameraFeed(bus, cams)
    rec = Recorder(
        bus,
        RecordingConfig(task="pick"),
        follower_model=robot("panda"),
        leader_model=robot("leader"),
        cameras=feed.specs,
        root=tmp_path,
    )

    async def go() -> None:
        tasks = [asyncio.create_task(feed.run()), asyncio.create_task(rec.run())]
        await asyncio.sleep(0.3)
        bus.operator.publish(OperatorCommand(0, OperatorAction.RECORD_START))
        span["start"] = time.monotonic()
        for _ in range(60):  # a controller publishing at 100 Hz for 0.6 s
            t = now_ns()
            bus.follower_state.publish(FollowerState(t, vec(np.zeros(7)), vec(np.zeros(7))))
            bus.follower_command.publish(FollowerCommand(t, vec(np.zeros(7)), 0.0, Source.HUMAN))
            await asyncio.sleep(0.01)
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        span["end"] = time.monotonic()

    span: dict[str, float] = {}
    asyncio.run(go())
    (demo,) = (tmp_path / "pick" / "demos").iterdir()
    with h5py.File(demo) as h:
        n = h["time_ns"].shape[0]
        # 30 Hz over the recording's span: about 0.6 s, longer (and fewer steps than 100 Hz would
        # give) on a starved machine; never more than the sampler's rate allows.
        assert 5 <= n <= 30.0 * (span["end"] - span["start"]) + 4, (n, span)
        for name, shape in (("left", (48, 64, 3)), ("right", (24, 32, 3))):
            images, seq = h[f"images/{name}"][:], h[f"frame_seq/{name}"][:]
            stamps = h[f"stamps/{name}"][:]
            assert images.shape == (n, *shape)
            have = seq >= 0
            assert have.sum() >= 0.8 * n
            assert [pattern_seq(im) for im in images[have]] == list(seq[have])  # each image is the frame it says
            assert np.all(np.diff(stamps[have]) >= 0) and np.all(stamps[have] <= h["time_ns"][:][have])
            assert not images[~have].any() and np.all(stamps[~have] == 0)
    assert rec.counters.dropped == 0


def test_headless_run_records_a_demo_and_a_clip(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "stats.json"
    assert (
        main(["run", "--sim", "--headless", "--duration", "4", "--record", str(tmp_path / "rec"), "--stats-json", str(out)]) == 0
    )
    stats = json.loads(out.read_text())
    r = stats["recording"]
    # One clip per takeover (on a machine loaded enough for the watchdog to hold, there is none;
    # one starved for the whole takeover took no step of it and discards the clip).
    takeovers = sum((s["from"], s["to"]) == ("policy", "teleop") for s in stats["switches"])
    why = f"recording {r}, switches {stats['switches']}, holds {stats['holds']}, faults {stats['faults']}"
    assert (r["demos"], r["clips"] + r["discarded"], r["dropped"], r["error"]) == (1, takeovers, 0, ""), why
    assert {c["name"] for c in r["cameras"]} == {"agentview", "wrist"}
    # Missing frames per camera, in the stats and in the summary (issue 32: "0 dropped" hid them).
    assert sum(c["missing_frames"] for c in r["cameras"]) == r["missing_frames"]
    said = capsys.readouterr().err
    for c in r["cameras"]:
        assert f"{c['name']} {c['missing_frames']} of {r['steps']} (" in said, said
    files, problems, incomplete = verify(tmp_path / "rec")
    assert problems == [] and incomplete == [] and len(files) == 1 + r["clips"]
    if not r["clips"]:
        return
    clip = next(f for f in files if f.parent.name == "clips")
    with h5py.File(clip) as h:
        pre = h["pre_intervention"][:]
        assert 0 < pre.sum() <= h.attrs["pre_steps"] and not h["intervention"][:][pre].any()
        assert h["intervention"][:][~pre].all()
        assert h.attrs["sim"] and h["images/agentview"].shape[1:] == (240, 320, 3)
        assert not np.isnan(h["policy/q"][:][~pre]).all()  # the policy's proposals during the takeover


def test_the_writer_thread_yields_the_cpu_to_the_control_loop(tmp_path: Path) -> None:
    rec = make_recorder(Bus(), tmp_path)

    async def go() -> int:
        rec.start()
        for _ in range(100):  # the thread lowers its own priority as it starts
            await asyncio.sleep(0.005)
            nice = os.getpriority(os.PRIO_PROCESS, rec.writer._thread.native_id or 0)
            if nice != os.getpriority(os.PRIO_PROCESS, 0):
                break
        await rec.aclose()
        return nice

    assert asyncio.run(go()) == min(19, os.getpriority(os.PRIO_PROCESS, 0) + rec.writer.nice)


def test_the_recording_config_section_is_validated_with_clear_messages(tmp_path: Path) -> None:
    from copilot.config import CameraConfig, load_config
    from copilot.errors import ConfigError

    good = tmp_path / "good.toml"
    good.write_text(
        '[recording]\ndir = "d"\ntask = "pick"\nrate_hz = 15\npre_steps = 5\nqueue_size = 64\n'
        '[[recording.cameras]]\nname = "agentview"\nsource = "mujoco:agentview"\n'
        '[[recording.cameras]]\nname = "wrist"\nsource = "opencv:0"\nwidth = 640\nheight = 480\nfps = 15\n'
    )
    rc = load_config(good).recording
    assert (rc.dir, rc.task, rc.rate_hz, rc.pre_steps, rc.queue_size) == ("d", "pick", 15.0, 5, 64)
    assert rc.cameras[1] == CameraConfig(name="wrist", source="opencv:0", width=640, height=480, fps=15.0)
    bad = {
        'task = "a/b"': "[recording] task: must be a plain name",
        "pre_steps = -1": "[recording] pre_steps: must be an integer in [0, 100000], got -1",
        "rate_hz = 0": "[recording] rate_hz: must be a finite number > 0",
        "queue_size = 0": "[recording] queue_size: must be an integer in [1, 1000000]",
        "cameras = [1]": "[recording] cameras[0]: must be a table",
        "speed = 1": "[recording] speed: unknown key; valid keys: dir, task, rate_hz, pre_steps, queue_size, cameras",
    }
    for line, message in bad.items():
        f = tmp_path / "bad.toml"
        f.write_text(f"[recording]\n{line}\n")
        with pytest.raises(ConfigError, match=re.escape(f"{f}: {message}")):
            load_config(f)
    f.write_text('[[recording.cameras]]\nname = "a"\nwidth = 4\n[[recording.cameras]]\nname = "a"\n')
    with pytest.raises(ConfigError, match=re.escape("cameras[0].width: must be an integer in [8, 8192], got 4")):
        load_config(f)
    f.write_text('[[recording.cameras]]\nname = "a"\n[[recording.cameras]]\nname = "a"\n')
    with pytest.raises(ConfigError, match="names must be unique, 'a' appears 2 times"):
        load_config(f)


def test_frames_that_do_not_compress_are_stored_raw_and_read_back_exactly(tmp_path: Path) -> None:
    bus = Bus()
    feeder = Feeder(bus)
    feeder.noise = np.random.default_rng(3)
    sent = bus.camera.subscribe()
    rec = make_recorder(bus, tmp_path)
    script = [(0, Source.HUMAN, lambda k: feeder.op(k, OperatorAction.RECORD_START))]
    run_script(rec, feeder, script + [(k, Source.HUMAN, None) for k in range(1, 40)])
    images = np.stack([f.image for f in sent.drain()])
    f = tmp_path / "pick/demos/demo_000001.hdf5"
    assert verify_file(f) == []
    with h5py.File(f) as h:
        np.testing.assert_array_equal(h["images/cam"][:], images)
        masks = [h["images/cam"].id.read_direct_chunk((i, 0, 0, 0))[0] for i in range(40)]
    assert masks.count(1) >= 30  # noise does not deflate: raw chunks, the filter skipped


# ------------------------------------------------------------------------------- a real full disk
@pytest.fixture
def small_disk(tmp_path: Path):
    """A 2 MiB tmpfs (a real filesystem that fills up; root may mount one), unmounted afterwards."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here (needs root): {done.stderr.strip() or done.returncode}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_a_full_disk_closes_the_demo_as_a_valid_truncated_file_and_refuses_record_until_space_is_back(
    small_disk: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 35: on ENOSPC the demo was lost, and nothing warned that the disk was nearly full."""
    bus = Bus()
    big = (CameraSpec(name="cam", width=320, height=240),)
    feeder = Feeder(bus, cameras=big)
    feeder.noise = np.random.default_rng(7)  # incompressible frames: about 230 kB a step
    rec = Recorder(
        bus,
        RecordingConfig(task="pick", pre_steps=0, min_free_mb=0.5),
        follower_model=robot("panda"),
        leader_model=robot("leader"),
        cameras=big,
        root=small_disk,
    )
    faults = bus.faults.subscribe()

    async def until(cond, k: int) -> int:
        deadline = time.monotonic() + 30.0
        while not cond() and time.monotonic() < deadline:
            rec.step(feeder.publish(k, Source.HUMAN))
            k += 1
            await asyncio.sleep(0.005)
        assert cond(), "timed out"
        return k

    said: dict[str, list[str]] = {}

    async def go() -> None:
        rec.start()
        feeder.op(0, OperatorAction.RECORD_START)
        k = await until(lambda: rec.recording, 0)
        said["start"] = [f.reason for f in faults.drain()]
        k = await until(lambda: bool(rec.error), k)
        said["full"] = [f.reason for f in faults.drain()]
        assert not rec.recording
        k = await until(lambda: rec.counters.demos == 1, k)
        # r while the disk is full: refused, with the reason
        feeder.op(k, OperatorAction.RECORD_START)
        k = await until(lambda: rec.counters.refused == 1, k)
        assert not rec.recording and "record refused: disk nearly full" in rec.error
        assert bus.recorder.latest().error == rec.error
        said["refused"] = [f.reason for f in faults.drain()]
        # space is back: r records again
        cut = next(small_disk.rglob("demo_*.hdf5"))
        said["kept"] = [shutil.move(cut, small_disk.parent / cut.name)]  # moved off the small disk
        feeder.op(k, OperatorAction.RECORD_START)
        k = await until(lambda: rec.recording, k)
        assert rec.error == ""
        feeder.op(k, OperatorAction.RECORD_STOP)
        await until(lambda: not rec.recording, k + 1)
        await rec.aclose()

    asyncio.run(go())
    assert any(r.startswith("low disk space:") and "min of recording" in r for r in said["start"]), said
    assert len(said["full"]) == 1 and said["full"][0].startswith("recording stopped: ") and "disk full at step" in said["full"][0]
    assert said["refused"] and said["refused"][0].startswith("record refused: disk nearly full")
    kept = Path(said["kept"][0])
    with h5py.File(kept) as h:
        assert h.attrs["complete"] and h.attrs["truncated"] and h.attrs["end_reason"] == "disk full"
        n = int(h.attrs["steps"])
        assert n >= 2 and h["images/cam"].shape[0] == n and h["time_ns"].shape[0] == n
        assert h["images/cam"][n - 1].any()  # the last whole step, image and all
    assert verify_file(kept) == []
    assert main(["dataset", "verify", str(kept)]) == 0
    out = capsys.readouterr()
    assert f"ok    {kept} (incomplete: disk full at step {n}; valid up to there)" in out.out
    assert "1 cut short by a full disk" in out.err
    assert rec.counters.truncated == 1 and rec.counters.demos == 2
    assert not list(small_disk.rglob("*.tmp")) and not list(small_disk.rglob(".copilot-reserve"))
