"""MuJoCo's cameras of the simulated follower's scene ("agentview", "wrist") as camera devices.

:class:`MujocoCamera` renders one camera of a :class:`~sim.mujoco_follower.MujocoFollower`'s scene.

- Realtime follower: every camera of the follower is rendered in one render process
  (:mod:`sim.render_server`, started on the first camera's ``connect``), at its ``fps`` on absolute
  deadlines, into a shared-memory frame slot per camera (a seqlock block, :mod:`copilot.seqlock`).
  ``read`` copies the latest frame out of the slot (about 0.1 ms for 320x240) and never waits for
  a render. The render process renders at nice 19: frames are best effort and never
  cost the physics or the control loop a tick (see :mod:`sim.render_server` for the figures).
- Non-realtime follower (lockstep runs): ``read`` renders the follower's current state on demand,
  in this process, on the camera's own render thread (a GL context is bound to the thread that
  made it), so a frame shows exactly the simulated state it is read at.

GL backends: ``mujoco.Renderer`` draws through the backend that ``MUJOCO_GL`` names when MuJoCo is
first imported. The render process tries the environment's ``MUJOCO_GL``, then ``egl``, then
``osmesa``, each in a fresh process. In-process rendering can only use the backend this process
imported MuJoCo with (set ``MUJOCO_GL=egl`` before importing it on a machine without a display).
Either way a missing backend is a :class:`DeviceError` that names every value tried.

Rendering cost on a CPU (Mesa llvmpipe) is dominated by the shadow map and multisampling, which
:class:`~sim.mujoco_scene.SceneConfig` sets (``shadow_size``, ``offscreen_samples``).
"""

from __future__ import annotations

import asyncio
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import mujoco

from copilot.devices import Camera
from copilot.errors import ConfigError, ConnectionLost, DeviceError, DeviceTimeout
from copilot.messages import CameraFrame
from copilot.seqlock import SharedBlock, Snapshot
from sim.mujoco_follower import MujocoFollower
from sim.render_process import FIRST_FRAME_TIMEOUT_S, GL_BACKENDS, RenderProcess, camera_names

__all__ = ["MujocoCamera"]


class _LocalRenderer:
    """On-demand rendering of a non-realtime follower's camera on one dedicated thread."""

    def __init__(self, follower: MujocoFollower, camera: str, width: int, height: int) -> None:
        self.follower, self.camera = follower, camera
        self.width, self.height = width, height
        self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"render-{camera}")
        self.renderer: Any = None
        self.seq = 0

    def open(self) -> None:
        """Create the renderer (on the render thread)."""
        model = self.follower.model.__copy__()  # private: the offscreen size may grow
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), self.width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), self.height)
        try:
            self.renderer = mujoco.Renderer(model, self.height, self.width)
        except Exception as err:  # noqa: BLE001 - ImportError, RuntimeError, GL errors...
            from mujoco.rendering.classic import gl_context

            chosen = getattr(gl_context, "_MUJOCO_GL", os.environ.get("MUJOCO_GL", ""))
            raise DeviceError(
                f"{self.camera}: no OpenGL backend for in-process rendering; tried MUJOCO_GL={chosen!r} "
                f"({type(err).__name__}: {err}). MuJoCo picks its backend when first imported: set "
                f"MUJOCO_GL to one of {', '.join(GL_BACKENDS)} in the environment."
            ) from err
        self.model, self.data = model, mujoco.MjData(model)

    def render(self) -> CameraFrame:
        """A frame of the follower's current state (on the render thread)."""
        _, _, qpos = self.follower.qpos()
        model, data = self.model, self.data
        data.qpos[:] = qpos
        mujoco.mj_kinematics(model, data)
        mujoco.mj_camlight(model, data)
        t_ns = self.follower.clock.now_ns()
        self.renderer.update_scene(data, camera=self.camera)
        image = self.renderer.render()
        image.flags.writeable = False
        self.seq += 1
        return CameraFrame(t_ns=t_ns, camera=self.camera, image=image, seq=self.seq)

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None


# --------------------------------------------------------------------------------- camera
class MujocoCamera(Camera):
    """One of the follower scene's cameras.

    Args:
        follower: the follower whose scene is rendered (connect it before the camera).
        name: the scene's camera ("agentview", "wrist", or one a task added).
        width, height: image size [px].
        fps: render rate of a realtime follower's camera [Hz] (non-realtime: on demand).

    Raises:
        ConfigError: a size or rate that is not a positive number.
    """

    def __init__(self, follower: MujocoFollower, name: str, *, width: int = 320, height: int = 240, fps: float = 30.0) -> None:
        super().__init__()
        for what, v in (("width", width), ("height", height)):
            if not (isinstance(v, int) and v > 0):
                raise ConfigError(f"{name}: {what} must be a positive number of pixels, got {v!r}")
        if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
            raise ConfigError(f"{name}: fps must be a finite rate > 0 [Hz], got {fps!r}")
        self.follower = follower
        self.name = name
        self.width, self.height, self.fps = width, height, float(fps)
        self._render: RenderProcess | None = None
        self._slot: SharedBlock | None = None
        self._snap: Snapshot | None = None
        self._frame: CameraFrame | None = None
        self._local: _LocalRenderer | None = None

    @property
    def counters(self) -> dict[str, int]:
        """frames: the latest frame's sequence number."""
        return {"frames": 0 if self._frame is None else self._frame.seq}

    async def _connect(self) -> None:
        follower = self.follower
        if not follower.connected:
            raise DeviceError(f"{self.name}: connect the follower before its cameras")
        model = follower.model
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, self.name) < 0:
            raise DeviceError(f"unknown camera {self.name!r}; cameras in the scene: {', '.join(camera_names(model))}")
        if follower.realtime:
            render = await asyncio.to_thread(follower.render_process)
            self._slot = await asyncio.to_thread(render.add_camera, self.name, self.width, self.height, self.fps)
            self._render, self._snap, self._frame = render, self._slot.snapshot(), None
            await self._await_first_frame()
        else:
            local = _LocalRenderer(follower, self.name, self.width, self.height)
            loop = asyncio.get_running_loop()
            try:
                await loop.run_in_executor(local.executor, local.open)
            except BaseException:
                local.executor.shutdown(wait=False)
                raise
            self._local = local

    async def _close(self) -> None:
        render, self._render = self._render, None
        if render is not None:
            if not render.closed:
                await asyncio.to_thread(render.remove_camera, self.name)
            self._slot = self._snap = None
        local, self._local = self._local, None
        if local is not None:
            await asyncio.get_running_loop().run_in_executor(local.executor, local.close)
            local.executor.shutdown(wait=False)

    async def _read(self) -> CameraFrame:
        local = self._local
        if local is not None:
            frame = await asyncio.get_running_loop().run_in_executor(local.executor, local.render)
            self._frame = frame
            return frame
        render = self._render
        assert render is not None
        if render.closed:
            raise DeviceError(f"{self.name}: the follower was closed; reconnect the camera")
        code = render.exitcode
        if code is not None:
            raise ConnectionLost(f"{self.name}: render process exited (code {code})")
        self._latest()
        latest = self._frame
        assert latest is not None  # connect waited for the first one
        return latest

    async def _await_first_frame(self) -> None:
        """Retry the slot's seqlock read until the first frame is consistent: the render process
        may be writing the next frame at the moment of the first read."""
        deadline = time.monotonic() + FIRST_FRAME_TIMEOUT_S
        while True:
            self._latest()
            if self._frame is not None:
                return
            if time.monotonic() >= deadline:
                raise DeviceTimeout(f"{self.name}: no consistent first frame in the frame slot within {FIRST_FRAME_TIMEOUT_S} s")
            await asyncio.sleep(0.001)

    def _latest(self) -> None:
        """Copy the slot's frame out if it is newer than the one held."""
        slot, snap = self._slot, self._snap
        assert slot is not None and snap is not None
        if snap.seq == slot.seq or not slot.read(snap):
            return
        f = snap.fields
        image = f["image"].reshape(self.height, self.width, 3).copy()
        image.flags.writeable = False
        self._frame = CameraFrame(t_ns=int(f["t_ns"][0]), camera=self.name, image=image, seq=int(f["seq"][0]))
