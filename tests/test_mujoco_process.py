"""The realtime MuJoCo follower in its physics process, its cameras, and the seqlock blocks between.

Every test here starts real processes ("spawn"): a physics server, a render process, a writer.
"""

from __future__ import annotations

import asyncio
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

# In-process rendering (non-realtime cameras) uses the GL backend MuJoCo is first imported with.
os.environ.setdefault("MUJOCO_GL", "egl")
mujoco = pytest.importorskip("mujoco")

from copilot.app.session import build_session  # noqa: E402
from copilot.clock import SimClock  # noqa: E402
from copilot.config import CopilotConfig  # noqa: E402
from copilot.errors import ConfigError, ConnectionLost, DeviceError, DeviceTimeout  # noqa: E402
from copilot.messages import FollowerCommand, Mode, OperatorAction, Source  # noqa: E402
from copilot.seqlock import BlockLayout, SharedBlock  # noqa: E402
from copilot.timing import PeriodicTimer  # noqa: E402
from sim.mujoco_camera import MujocoCamera  # noqa: E402
from sim.mujoco_follower import MujocoFollower  # noqa: E402
from sim.mujoco_scene import SceneConfig, build_follower_scene  # noqa: E402
from sim.physics_server import state_layout  # noqa: E402
from sim.render_process import RenderProcess  # noqa: E402
from tests.conftest import robot  # noqa: E402

SCENE = SceneConfig(table_top_z=-0.5)  # servos, not contacts


def _cmd(q: np.ndarray, t_ns: int | None = None, gripper: float = 0.0) -> FollowerCommand:
    t = time.monotonic_ns() if t_ns is None else t_ns
    return FollowerCommand(t_ns=t, q=np.asarray(q, dtype=np.float64), gripper=gripper, source=Source.HUMAN)


def _shm_exists(name: str) -> bool:
    return Path("/dev/shm", name.lstrip("/")).exists()


def _reaped(pid: int) -> bool:
    """The child is gone and was waited for: no zombie left behind."""
    try:
        os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        return True
    return False


# ---------------------------------------------------------------------------- the follower
def test_realtime_follower_runs_in_its_own_process_and_closes_cleanly() -> None:
    bot = robot("panda")
    follower = MujocoFollower(bot, scene=SCENE)

    async def scenario() -> None:
        await follower.connect()
        process = follower.process
        assert process is not None and process.is_alive() and process.pid != os.getpid()
        blocks = [follower._client.state_source()[0]]  # type: ignore[union-attr]
        assert all(_shm_exists(b) for b in blocks)
        first = await follower.read()
        # The physics process stamps with time.monotonic_ns(): the same clock as ours. (Fresh; the
        # bound is loose because CI machines can be loaded.)
        assert abs(time.monotonic_ns() - first.t_ns) < 1e9
        stamps = [first.t_ns]
        for _ in range(10):
            # The next state, with a deadline: on a loaded machine the physics process may not
            # have run within any fixed wait.
            deadline = time.monotonic() + 5.0
            await asyncio.sleep(0.01)
            while (await follower.read()).t_ns == stamps[-1] and time.monotonic() < deadline:
                await asyncio.sleep(0.005)
            stamps.append((await follower.read()).t_ns)
        assert all(b > a for a, b in zip(stamps, stamps[1:]))

        # A ramp on joint 0, streamed at 500 Hz: tracked with the velocity fed forward across the
        # process boundary (without it the servo damping lags by kv/kp * v, about 0.03 rad here).
        q0, v, errs = np.array(first.q), 0.5, []
        t0 = time.monotonic_ns()
        with PeriodicTimer(0.002) as timer:
            while (s := (time.monotonic_ns() - t0) * 1e-9) < 0.6:
                await timer.tick()
                q = q0.copy()
                q[0] += v * s
                await follower.command(_cmd(q))
                st = await follower.read()
                if s > 0.25:
                    errs.append(abs(st.q[0] - (q0[0] + v * (st.t_ns - t0) * 1e-9)))
        assert len(errs) > 50 and float(np.median(errs)) < 0.005, (np.median(errs), follower.counters)
        stats = await asyncio.to_thread(follower.physics_stats)
        assert stats["step_hz"] == pytest.approx(1000.0, rel=0.1), stats  # caught up, on a busy machine too

        await follower.close()
        assert process.exitcode == 0 and not process.is_alive()
        assert _reaped(process.pid)
        assert not any(_shm_exists(b) for b in blocks)
        assert follower.counters["steps"] > 500  # the last known counters survive close
        with pytest.raises(DeviceError):
            await follower.read()

    asyncio.run(scenario())


def test_killed_physics_process_is_a_fault_and_leaves_no_zombie() -> None:
    bot = robot("panda")
    follower = MujocoFollower(bot, scene=SCENE)

    async def scenario() -> None:
        await follower.connect()
        process = follower.process
        assert process is not None
        os.kill(process.pid, signal.SIGKILL)
        state = await follower.read()
        deadline = time.monotonic() + 2.0
        while state.fault is None and time.monotonic() < deadline:
            await asyncio.sleep(0.005)
            state = await follower.read()
        assert state.fault is not None and "physics process exited (code -9)" in state.fault
        assert follower.counters["faults"] == 1
        with pytest.raises(ConnectionLost, match="exited"):
            await follower.ee_pose_async()
        await follower.command(_cmd(bot.posture))  # still returns: the controller's HOLD command
        await follower.close()
        assert not process.is_alive() and _reaped(process.pid)

    asyncio.run(scenario())


def test_controller_holds_when_the_physics_process_dies() -> None:
    session = build_session(CopilotConfig())
    controller = session.controller
    assert isinstance(controller.follower, MujocoFollower) and controller.follower.realtime

    async def kill_after(ticks: int) -> None:
        while controller.meters["control"].ticks < ticks:  # connected and running
            await asyncio.sleep(0.01)
        os.kill(controller.follower.process.pid, signal.SIGKILL)  # type: ignore[attr-defined]
        await asyncio.sleep(0.2)
        # Whatever held it before (a loaded machine can trip the watchdog), it cannot resume now.
        controller.send(OperatorAction.RESUME)

    async def scenario() -> None:
        controller.send(OperatorAction.RESUME)
        killer = asyncio.create_task(kill_after(300))
        await controller.run(1.5)
        await killer

    asyncio.run(scenario())
    assert controller.mode is Mode.HOLD
    reasons = [r for r, _ in controller.metrics.holds] + [r for _, r, _ in controller.metrics.faults]
    assert any("physics process exited (code -9)" in r for r in reasons), reasons
    assert not controller.follower.process.is_alive()  # type: ignore[attr-defined]


def test_read_and_command_never_block_the_event_loop() -> None:
    bot = robot("panda")
    follower = MujocoFollower(bot, scene=SCENE)

    async def timed(n: int) -> tuple[np.ndarray, np.ndarray]:
        reads, cmds = np.zeros(n), np.zeros(n)
        q = np.asarray(bot.posture)
        for i in range(n):
            t = time.perf_counter_ns()
            await follower.read()
            reads[i] = time.perf_counter_ns() - t
            t = time.perf_counter_ns()
            await follower.command(_cmd(q))
            cmds[i] = time.perf_counter_ns() - t
            if i % 50 == 0:
                await asyncio.sleep(0.001)  # let the physics publish in between
        return reads * 1e-6, cmds * 1e-6  # [ms]

    async def scenario() -> None:
        async with follower:
            reads, cmds = await timed(1000)
            print(
                f"read p50 {np.median(reads) * 1e3:.1f} us p99 {np.percentile(reads, 99) * 1e3:.1f} us; "
                f"command p50 {np.median(cmds) * 1e3:.1f} us p99 {np.percentile(cmds, 99) * 1e3:.1f} us"
            )
            assert np.percentile(reads, 99) < 1.0 and np.percentile(cmds, 99) < 1.0
            # A physics process that stops (here: SIGSTOP, possibly mid-write) stalls nobody.
            process = follower.process
            assert process is not None
            os.kill(process.pid, signal.SIGSTOP)
            try:
                await asyncio.sleep(0.01)
                before = await follower.read()
                reads, cmds = await timed(50)
                # (p90, not max: a loaded machine may preempt us in any one call.)
                assert np.percentile(reads, 90) < 1.0 and np.percentile(cmds, 90) < 1.0, (reads, cmds)
                assert (await follower.read()).t_ns == before.t_ns  # stale, and the watchdog's to judge
            finally:
                os.kill(process.pid, signal.SIGCONT)
            # It publishes again once resumed (a deadline, not a fixed wait: a loaded machine may
            # take a while to schedule the resumed process).
            deadline = time.monotonic() + 5.0
            while (await follower.read()).t_ns == before.t_ns and time.monotonic() < deadline:
                await asyncio.sleep(0.005)
            assert (await follower.read()).t_ns > before.t_ns

    asyncio.run(scenario())


_ORPHAN = """
import asyncio
from tests.conftest import robot
from sim.mujoco_camera import MujocoCamera
from sim.mujoco_follower import MujocoFollower
from copilot.errors import DeviceError

async def main():
    follower = MujocoFollower(robot("panda"))
    await follower.connect()
    try:
        await MujocoCamera(follower, "wrist", width=64, height=48).connect()
        render = follower.render_process().process.pid
    except DeviceError:
        render = 0
    print(follower.process.pid, render, flush=True)
    await asyncio.sleep(60)

asyncio.run(main())
"""


def _running(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] not in ("Z", "X")  # a zombie has exited


def test_children_exit_when_their_parent_is_killed() -> None:
    """A controller that crashes leaves no physics or render process running, on a busy machine too.

    Beside two CPU hogs: an orphaned render process at ``SCHED_IDLE`` once took more than the 30 s
    below to notice its parent's death and exit.
    """
    from copilot.app.bench_loop import CpuHogs

    with CpuHogs(2):
        _kill_the_parent_and_wait_for_its_children()


def _kill_the_parent_and_wait_for_its_children() -> None:
    parent = subprocess.Popen(
        [sys.executable, "-c", _ORPHAN],
        cwd=Path(__file__).parents[1],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert parent.stdout is not None
        pids = [int(p) for p in parent.stdout.readline().split() if int(p) > 0]
        assert pids and all(_running(p) for p in pids)
    finally:
        parent.kill()
        parent.wait()
    deadline = time.monotonic() + 30.0  # generous: a loaded machine schedules the orphans late
    while any(_running(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_running(p) for p in pids)


def test_simulated_clock_needs_realtime_false() -> None:
    with pytest.raises(ConfigError, match="realtime=False"):
        MujocoFollower(robot("panda"), clock=SimClock())


def test_unpicklable_scene_is_a_config_error() -> None:
    follower = MujocoFollower(robot("panda"), scene=SceneConfig(extend=lambda spec: None))
    with pytest.raises(ConfigError, match="picklable"):
        asyncio.run(follower.connect())
    assert not follower.connected


# ------------------------------------------------------------------------------- seqlock
def _writer(name: str, layout: BlockLayout, count: int) -> None:
    block = SharedBlock(layout, name)
    f = block.fields
    for k in range(1, count + 1):
        block.begin()
        f["n"][:] = k
        f["x"][:] = float(k)
        f["b"][:] = k % 251
        block.end()
    block.close()


def test_seqlock_readers_never_see_a_torn_block() -> None:
    layout = BlockLayout.of([("n", "i", 3), ("x", "f", 64), ("b", "b", 1000)])
    block = SharedBlock(layout)
    try:
        snap = block.snapshot()
        assert not block.read(snap)  # never written: the CRC does not match
        proc = mp.get_context("spawn").Process(target=_writer, args=(block.name, layout, 100_000))
        proc.start()
        good = torn = 0
        last = 0
        while proc.is_alive() or good == 0:
            if block.read(snap):
                n = snap["n"]
                k = int(n[0])
                assert np.all(n == k) and np.all(snap["x"] == k) and np.all(snap["b"] == k % 251)
                assert k >= last  # never older than a snapshot already seen
                last, good = k, good + 1
            else:
                torn += 1
        proc.join()
        assert proc.exitcode == 0 and good > 100, (good, torn)
        # A writer that died mid-write leaves the block odd: readers give up at once, no waiting.
        block.begin()
        t = time.perf_counter()
        assert not block.read(snap)
        assert time.perf_counter() - t < 0.01
        block.end()
        assert block.read(snap) and int(snap["n"][0]) == 100_000
    finally:
        block.close()
        block.unlink()
    assert not _shm_exists(block.name)


# -------------------------------------------------------------------------------- cameras
@pytest.fixture(scope="module")
def rendering_follower() -> Iterator[MujocoFollower]:
    follower = MujocoFollower(robot("panda"), scene=SCENE)
    asyncio.run(follower.connect())
    try:
        asyncio.run(asyncio.to_thread(follower.render_process))
    except DeviceTimeout:
        asyncio.run(follower.close())
        raise  # a backend that did not answer in time is a failure, not a machine without GL
    except DeviceError as err:
        asyncio.run(follower.close())
        pytest.skip(f"no OpenGL backend renders here: {err}")
    yield follower
    asyncio.run(follower.close())


def test_realtime_cameras_render_the_moving_arm_without_slowing_the_physics(
    rendering_follower: MujocoFollower,
) -> None:
    follower = rendering_follower
    bot = follower.robot
    cams = [
        MujocoCamera(follower, "agentview", width=320, height=240, fps=30),
        MujocoCamera(follower, "wrist", width=320, height=240, fps=30),
    ]

    async def scenario() -> None:
        for cam in cams:
            await cam.connect()
        first = [await cam.read() for cam in cams]
        for cam, frame in zip(cams, first):
            assert frame.camera == cam.name and frame.seq >= 1
            assert frame.image.shape == (240, 320, 3) and frame.image.dtype == np.uint8
            assert not frame.image.flags.writeable
            assert frame.image.std() > 5.0  # a picture, not a blank buffer
        stats0 = await asyncio.to_thread(follower.physics_stats)
        target = np.asarray(bot.posture) + np.array([0.8, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
        await follower.command(_cmd(target))
        await asyncio.sleep(2.0)  # the arm gets there; the cameras render on
        state = await follower.read()
        assert np.abs(state.q - target).max() < 0.01
        reached_ns = time.monotonic_ns()
        stats1 = await asyncio.to_thread(follower.physics_stats)
        later = [await cam.read() for cam in cams]
        # A frame of the arm where it went: rendered from a state sampled after it got there (a
        # frame that is merely newer than the first may show the arm before it moved, when the
        # render process, at the lowest priority, is starved on a loaded machine).
        deadline = time.monotonic() + 30.0
        while any(b.t_ns <= reached_ns for b in later) and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
            later = [await cam.read() for cam in cams]
        render = await asyncio.to_thread(follower.render_process().stats)
        print(f"physics while rendering: {stats1}; render: {render}")
        for a, b in zip(first, later):
            assert b.seq > a.seq and b.t_ns > a.t_ns
            change = float(np.abs(a.image.astype(np.int16) - b.image.astype(np.int16)).mean())
            assert change > 1.0, (b.camera, change)
        # The physics keeps its rate while two cameras render: steps are caught up, few dropped.
        # (Rendering in the stepping loop would drop most of them: a frame costs 10-60 ms here.
        # The bounds leave room for a machine shared with other CPU-bound work.)
        steps = stats1["steps"] - stats0["steps"]
        dropped = stats1["dropped_steps"] - stats0["dropped_steps"]
        assert steps == pytest.approx(2000, rel=0.1), (stats0, stats1)
        assert dropped < 0.05 * steps, (stats0, stats1)
        # A read hands over the newest frame; it never waits for a render (10-60 ms a frame
        # here). Reads 2 ms apart therefore see the same frame again and again: a read that
        # waited for a render would see a new one every time. (Counting frames, not timing
        # reads, holds on a loaded machine too.)
        seqs = []
        for _ in range(100):
            seqs.append((await cams[0].read()).seq)
            await asyncio.sleep(0.002)
        assert len(set(seqs)) < 0.5 * len(seqs), seqs
        assert seqs == sorted(seqs)  # never an older frame after a newer one
        for cam in cams:
            await cam.close()

    asyncio.run(scenario())


def test_the_render_process_starts_and_adds_a_camera_beside_two_cpu_hogs() -> None:
    # What a camera's connect() waits for (the start-up, the renderer, the first frame) runs at the
    # ordinary priority; only the frames after it run at nice 19. At SCHED_IDLE throughout (as
    # once), this start took more than the 60 s start-up timeout beside two hogs.
    from copilot.app.bench_loop import CpuHogs

    follower = MujocoFollower(robot("panda"), scene=SCENE)
    asyncio.run(follower.connect())
    try:
        with CpuHogs(2):
            try:
                render = follower.render_process()
            except DeviceTimeout:
                raise
            except DeviceError as err:
                pytest.skip(f"no OpenGL backend renders here: {err}")
            cam = MujocoCamera(follower, "wrist", width=64, height=48, fps=10)
            asyncio.run(cam.connect())
            try:
                assert asyncio.run(cam.read()).image.shape == (48, 64, 3)
            finally:
                asyncio.run(cam.close())
            policy = render.stats()["policy"]
            assert policy in ("nice 19", "normal")
            if policy == "nice 19":  # and back at the lowest priority after the add
                pid = render.process.pid
                nices = []
                for t in os.listdir(f"/proc/{pid}/task"):
                    try:
                        nices.append(os.getpriority(os.PRIO_PROCESS, int(t)))
                    except ProcessLookupError:  # a renderer thread that ended meanwhile
                        pass
                assert nices and all(n == 19 for n in nices), nices
    finally:
        asyncio.run(follower.close())


def test_frames_stay_fresh_beside_two_cpu_hogs_when_the_physics_is_real_time() -> None:
    """Issue 32: at nice 19 beside two hogs the renderer drew a few frames in 10 s and the recorder
    stored 96 % of them as missing (older than its 500 ms limit). Beside a SCHED_FIFO physics the
    renderer runs at nice 0 and keeps every frame fresh."""
    from copilot.app.bench_loop import CpuHogs
    from copilot.recording.recorder import FRAME_FRESH_NS

    follower = MujocoFollower(robot("panda"), scene=SCENE)
    asyncio.run(follower.connect())
    try:
        rt = follower.realtime_status
        if not (rt and rt.realtime):
            pytest.skip(f"the physics is not real-time here ({rt and rt.reason}): frames are best effort at nice 19")
        try:
            follower.render_process()
        except DeviceTimeout:
            raise
        except DeviceError as err:
            pytest.skip(f"no OpenGL backend renders here: {err}")
        cams = [MujocoCamera(follower, name) for name in ("agentview", "wrist")]  # the recorded size, 320x240 at 30 Hz

        async def ages() -> list[int]:
            for cam in cams:
                await cam.connect()
            out = []
            try:
                with CpuHogs(2):
                    deadline = time.monotonic() + 4.0
                    while time.monotonic() < deadline:
                        await asyncio.sleep(1 / 30)
                        for cam in cams:
                            out.append(time.monotonic_ns() - (await cam.read()).t_ns)
            finally:
                for cam in cams:
                    await cam.close()
            return out

        got = np.asarray(asyncio.run(ages()))
        stale = float(np.mean(got > FRAME_FRESH_NS))
        assert stale <= 0.01, f"{stale:.1%} of the frames read were older than 500 ms (p50 age {np.median(got) / 1e6:.0f} ms)"
    finally:
        asyncio.run(follower.close())


def test_camera_errors_name_the_choices(rendering_follower: MujocoFollower) -> None:
    with pytest.raises(DeviceError, match="agentview, wrist"):
        asyncio.run(MujocoCamera(rendering_follower, "overhead").connect())
    with pytest.raises(DeviceError, match="connect the follower"):
        asyncio.run(MujocoCamera(MujocoFollower(robot("panda")), "wrist").connect())
    with pytest.raises(ConfigError, match="width"):
        MujocoCamera(rendering_follower, "wrist", width=0)
    with pytest.raises(ConfigError, match="fps"):
        MujocoCamera(rendering_follower, "wrist", fps=float("nan"))


def test_missing_gl_backend_is_a_device_error_naming_what_was_tried() -> None:
    bot = robot("ur5")
    model = build_follower_scene(bot)
    state = SharedBlock(state_layout(bot.dof, model.nq))
    try:
        render = RenderProcess("ur5", model, state.name, state.layout, backends=("nosuchgl", "nonegl"))
        with pytest.raises(DeviceError, match="MUJOCO_GL=nosuchgl.*MUJOCO_GL=nonegl"):
            render.start()
        assert render.process is None
    finally:
        state.close()
        state.unlink()


def test_lockstep_camera_renders_the_state_it_is_read_at() -> None:
    clock = SimClock(start_ns=0)
    follower = MujocoFollower(robot("panda"), scene=SCENE, realtime=False, clock=clock)
    camera = MujocoCamera(follower, "wrist", width=128, height=96)

    async def scenario() -> None:
        await follower.connect()
        try:
            await camera.connect()
        except DeviceError as err:
            pytest.skip(f"no in-process OpenGL backend: {err}")
        a = await camera.read()
        a2 = await camera.read()
        np.testing.assert_array_equal(a.image, a2.image)  # same state, same picture
        follower.set_state(np.asarray(follower.robot.posture) + 0.4)
        clock.advance(0.5)
        b = await camera.read()
        assert (a.seq, a2.seq, b.seq) == (1, 2, 3)
        assert b.t_ns == clock.now_ns() and b.image.shape == (96, 128, 3) and not b.image.flags.writeable
        assert float(np.abs(a.image.astype(np.int16) - b.image.astype(np.int16)).mean()) > 1.0
        await camera.close()
        await follower.close()

    asyncio.run(scenario())
