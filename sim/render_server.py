"""The render process of a realtime follower's cameras (the child side; see sim.mujoco_camera).

Why a process of its own, and not a thread of the physics process: rendering with Mesa's software
rasteriser costs 5 to 40 ms of CPU per 320x240 frame here, and two cameras at 30 Hz need most of a
core. A render thread in the physics process measured 400 to 1000 missed physics ticks in 5 s
(period p99 4.5 ms): it holds the GIL between MuJoCo calls and takes CPU the stepping loop needs.
A process of its own, scheduled with ``SCHED_IDLE``, measured 21 missed ticks (p99 1.21 ms, as
without rendering) while rendering 23 frames/s per camera: the kernel preempts it the moment the
physics or the control loop wakes. It now renders at nice 19 beside ordinary loops, and at nice 0
beside real-time (``SCHED_FIFO``) ones, which no ordinary task can delay (see :func:`render_nice`:
at nice 19 beside two CPU hogs nearly every frame was missing). Frames are best effort by design: when the CPUs are busy they
come late or are skipped (counted), and the physics never waits for them. What the parent waits
for (the start-up, a camera's renderer and first frame) runs at the ordinary priority first.

The process renders with :class:`mujoco.Renderer`, created here (a GL context belongs to the
process, and the thread, that made it). ``MUJOCO_GL`` is fixed when ``mujoco`` is first imported,
so this module imports it only inside :func:`render_main`, after choosing the backend; a backend
that fails is reported back and the parent tries the next one in a fresh process.

Each wake it reads the follower's whole ``qpos`` from the physics process's state block, runs the
kinematics on a private ``MjData`` and renders every camera that is due, on its own grid of
absolute deadlines, into that camera's frame slot (a seqlock block).
"""

from __future__ import annotations

import contextlib
import importlib
import os
import pickle
import signal
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from multiprocessing import shared_memory
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from copilot.child import answer_request, portable
from copilot.seqlock import BlockLayout, SharedBlock

__all__ = ["render_main", "frame_layout"]

_RING = 256  # render durations kept per camera for the statistics


def frame_layout(width: int, height: int) -> BlockLayout:
    """A camera's frame slot: one RGB image and its stamp."""
    return BlockLayout.of(
        [
            ("t_ns", "i"),  # time.monotonic_ns() when the frame's state was sampled [ns]
            ("seq", "i"),  # frames rendered by this camera
            ("sim_time", "f"),  # simulated time of the rendered state [s]
            ("image", "b", width * height * 3),  # (height, width, 3) uint8 RGB, row 0 at the top
        ]
    )


def _threads() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


_LOW_NICE = 19  # beside a control loop that is not real-time: frames get what the CPUs leave over
_RT_NICE = 0  # beside a SCHED_FIFO physics and control loop: a fair share, frames keep up


def render_nice(physics_realtime: bool) -> int:
    """The nice level frames are rendered at.

    Where the physics and the control loop run ``SCHED_FIFO`` (root, or ``RLIMIT_RTPRIO``), no
    ``SCHED_OTHER`` task can delay them whatever its nice level, and nice 19 only starves the
    frames: beside two CPU hogs (``copilot bench loop --load 2``'s) the renderer at nice 19 drew
    4 frames per camera in 10 s (every frame older than the recorder's 500 ms limit, 96-100 %
    missing), at nice 10 14 (72-91 % stale), at nice 5 28 (9-29 %), at nice 0 55 (0-0.4 %). So
    the renderer runs at nice 0 there, and at nice 19 where the loops are ordinary tasks that a
    busy renderer would delay.
    """
    return _RT_NICE if physics_realtime else _LOW_NICE


def _deprioritise(nice: int = _LOW_NICE) -> str:
    """Render frames at ``nice``; nice 19 (the lowest) when the loops are not real-time.

    Why nice 19 and not ``SCHED_IDLE``: where the physics and the control loop run
    ``SCHED_FIFO`` (root, or ``RLIMIT_RTPRIO``) no ``SCHED_OTHER`` task delays them either way,
    and where they do not, a nice-0 task that wakes preempts a nice-19 one at once. But beside
    other CPU-bound work (two CPU hogs in CI) a ``SCHED_IDLE`` process gets about 0.3 % of a
    CPU: no frame for more than 15 s, and an orphan that took more than 30 s to notice its
    parent's death and exit. Nice 19 keeps a share about five times that, so frames come late
    but come.

    Linux schedules threads: every thread that exists already (numpy's BLAS pool, started when
    "spawn" imported the parent's main module; Mesa's rasterisers, started by the first GL
    context) is set too; threads started later inherit the nice level of the thread that starts
    them.
    """
    if nice <= 0:
        return "normal"
    try:
        for tid in _threads():
            os.setpriority(os.PRIO_PROCESS, tid, nice)
        return f"nice {nice}"
    except (AttributeError, OSError):
        return "normal"


def _to_ordinary(policy: str) -> bool:
    """Back to nice 0 from ``policy``; False where that is refused (it needs ``RLIMIT_NICE`` or root)."""
    if policy == "normal":
        return False
    try:
        for tid in _threads():
            os.setpriority(os.PRIO_PROCESS, tid, 0)
    except OSError:
        return False
    return True


@contextlib.contextmanager
def _ordinary_priority(policy: str, nice: int) -> Iterator[None]:
    """Run the block at the ordinary priority, then go back to ``policy``'s.

    Set-up work that someone waits for (a camera's renderer and first frame, while its
    ``connect()`` waits) must not queue behind other work at the lowest priority. Where leaving
    it is refused the block runs at the low priority, as before.
    """
    if not _to_ordinary(policy):
        yield
        return
    try:
        yield
    finally:
        _deprioritise(nice)


def _choose_backend(backend: str) -> None:
    """Make ``mujoco`` (not imported yet) pick ``backend`` for its GL contexts."""
    os.environ["MUJOCO_GL"] = backend
    if backend in ("egl", "osmesa"):
        os.environ["PYOPENGL_PLATFORM"] = backend  # PyOpenGL must load the same library
    else:
        os.environ.pop("PYOPENGL_PLATFORM", None)


@dataclass
class _Camera:
    name: str
    renderer: Any  # mujoco.Renderer
    slot: SharedBlock
    image: np.ndarray  # (h, w, 3) uint8 private render target
    period_ns: int
    next_ns: int
    frames: int = 0
    skipped: int = 0
    durations: np.ndarray | None = None


class _RenderLoop:
    def __init__(self, conn: Connection, model: Any, state: SharedBlock, policy: str) -> None:
        import mujoco

        self.mujoco = mujoco
        self.conn, self.model, self.state, self.policy = conn, model, state, policy
        self.data = mujoco.MjData(model)
        self.snap = state.snapshot()
        # The state block's layout (sim.physics_server.state_layout): scalars[0] is the sim time.
        self.qpos, self.scalars = self.snap["qpos"], self.snap["scalars"]
        self.cams: dict[str, _Camera] = {}
        self.nice = _LOW_NICE

    def sync(self) -> None:
        """The latest simulated state, into the private MjData (kinematics and camera poses)."""
        mj = self.mujoco
        if self.state.read(self.snap):
            self.data.qpos[:] = self.qpos
            self.data.time = float(self.scalars[0])
        mj.mj_kinematics(self.model, self.data)
        mj.mj_camlight(self.model, self.data)

    def render(self, cam: _Camera) -> None:
        self.sync()
        t0 = time.monotonic_ns()
        cam.renderer.update_scene(self.data, camera=cam.name)
        cam.renderer.render(out=cam.image)
        slot, f = cam.slot, cam.slot.fields
        slot.begin()
        f["t_ns"][0] = t0
        f["seq"][0] = cam.frames + 1
        f["sim_time"][0] = self.data.time
        f["image"][:] = cam.image.reshape(-1)
        slot.end()
        cam.frames += 1
        assert cam.durations is not None
        cam.durations[cam.frames % _RING] = time.monotonic_ns() - t0

    def add(self, name: str, width: int, height: int, fps: float, slot_name: str) -> None:
        mj, model = self.mujoco, self.model
        if name in self.cams:
            raise ValueError(f"camera {name!r} is already rendering")
        # The offscreen buffer must hold the image; this process owns its copy of the model.
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
        renderer = mj.Renderer(model, height, width)
        slot = SharedBlock(frame_layout(width, height), slot_name)
        period = int(round(1e9 / fps))
        cam = _Camera(
            name, renderer, slot, np.zeros((height, width, 3), np.uint8), period, 0, durations=np.zeros(_RING, np.int64)
        )
        self.render(cam)  # the first frame is there before the camera's connect returns
        cam.next_ns = time.monotonic_ns() + period
        self.cams[name] = cam

    def remove(self, name: str) -> None:
        cam = self.cams.pop(name, None)
        if cam is not None:
            cam.renderer.close()
            cam.slot.close()

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {"policy": self.policy, "backend": os.environ.get("MUJOCO_GL", "")}
        for cam in self.cams.values():
            d = cam.durations[: min(cam.frames, _RING)] * 1e-6 if cam.durations is not None else np.zeros(0)
            out[cam.name] = {
                "frames": cam.frames,
                "skipped": cam.skipped,
                "render_ms_p50": float(np.percentile(d, 50)) if d.size else 0.0,
                "render_ms_p99": float(np.percentile(d, 99)) if d.size else 0.0,
            }
        return out

    def handle(self, op: str, args: tuple[Any, ...]) -> Any:
        if op == "add":
            with _ordinary_priority(self.policy, self.nice):  # the camera's connect() waits for it
                return self.add(*args)
        if op == "remove":
            return self.remove(*args)
        if op == "stats":
            return self.stats()
        if op == "shutdown":
            return None
        raise ValueError(f"unknown request {op!r}; known: add, remove, stats, shutdown")

    def run(self) -> None:
        conn = self.conn
        while True:
            due = min((c.next_ns for c in self.cams.values()), default=None)
            timeout = None if due is None else max(0.0, (due - time.monotonic_ns()) * 1e-9)
            # Waiting on the pipe is the loop's timer: a request wakes it early, a deadline late.
            if conn.poll(timeout):
                if answer_request(conn, self.handle) in (None, "shutdown"):
                    return  # told to, or the parent is gone (or died): render_main leaves at once
                continue
            now = time.monotonic_ns()
            for cam in list(self.cams.values()):
                if cam.next_ns > now:
                    continue
                self.render(cam)
                cam.next_ns += cam.period_ns
                late = time.monotonic_ns() - cam.next_ns
                if late >= 0:  # deadlines that passed while rendering are skipped, not queued
                    missed = late // cam.period_ns + 1
                    cam.skipped += int(missed)
                    cam.next_ns += int(missed) * cam.period_ns

    def close(self) -> None:
        for name in list(self.cams):
            self.remove(name)
        self.state.close()


def _read_model(name: str, size: int) -> bytes:
    """The pickled model out of the parent's segment (a copy: the parent frees the segment)."""
    shm = shared_memory.SharedMemory(name=name)
    try:
        assert shm.buf is not None
        return bytes(shm.buf[:size])
    finally:
        shm.close()


def render_main(
    conn: Connection, backend: str, model: tuple[str, int], state_name: str, state_layout: BlockLayout, nice: int = _LOW_NICE
) -> None:
    """The render process's main function.

    Args:
        conn: the child's end of the request pipe.
        backend: the ``MUJOCO_GL`` value to render with.
        model: the shared memory segment (name, size [bytes]) holding the follower's compiled
            MjModel, pickled (unpickled only after the backend is set; the parent frees it once
            this process answered).
        state_name, state_layout: the physics process's state block.
        nice: the nice level frames are rendered at (:func:`render_nice`).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when rendering stops
    # The start-up (imports, the GL probe, the scene) runs at the ordinary priority: the parent
    # waits for it, and at SCHED_IDLE beside two CPU hogs it took more than a minute. Rendering
    # drops to nice 19 once the process is ready.
    try:
        preloaded = "mujoco" in sys.modules
        _choose_backend(backend)
        import mujoco

        # The module whose GLContext mujoco.Renderer instantiates (it moved between versions).
        gl_context = sys.modules[mujoco.Renderer.__module__].gl_context
        if preloaded and getattr(gl_context, "_MUJOCO_GL", None) != backend:
            # "spawn" re-imported the parent's __main__ module, which imported MuJoCo before this
            # function could choose the backend: have the context module choose again.
            importlib.reload(gl_context)
        probe = gl_context.GLContext(16, 16)  # fails here when the backend's library is missing
        probe.make_current()
        probe.free()
    except BaseException as err:  # noqa: BLE001 - ImportError, RuntimeError, GL errors...
        conn.send(("gl_error", f"{type(err).__name__}: {err}"))
        conn.close()
        return
    try:
        loop = _RenderLoop(conn, pickle.loads(_read_model(*model)), SharedBlock(state_layout, state_name), "normal")
    except BaseException as err:  # noqa: BLE001
        conn.send(("error", portable(err)))
        conn.close()
        return
    loop.nice = nice
    policy = loop.policy = _deprioritise(nice)
    conn.send(("ready", {"policy": policy, "backend": backend, "pid": os.getpid()}))
    try:
        loop.run()
    finally:
        # The way out (freeing the GL contexts, the interpreter's exit) at the ordinary priority:
        # an orphan must not linger at the lowest one on a busy machine.
        _to_ordinary(policy)
        loop.close()
        conn.close()
