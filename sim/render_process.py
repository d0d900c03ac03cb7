"""The render process of a realtime MuJoCo follower's cameras, seen from the parent.

:class:`RenderProcess` starts :mod:`sim.render_server` in a process of its own (trying the GL
backends in turn), adds a shared-memory frame slot per camera, and stops it with the follower that
owns it (:meth:`sim.mujoco_follower.MujocoFollower.render_process`). The cameras that read those
slots are :class:`sim.mujoco_camera.MujocoCamera`.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
from typing import Any

import mujoco

from copilot.errors import DeviceError, DeviceTimeout
from copilot.seqlock import BlockLayout, SharedBlock
from sim.physics_server import JOIN_TIMEOUT_S, RequestPipe, stop_process
from sim.render_server import frame_layout, render_main, render_nice

__all__ = ["RenderProcess", "GL_BACKENDS", "gl_backends", "camera_names", "FIRST_FRAME_TIMEOUT_S"]

GL_BACKENDS = ("egl", "osmesa")  # tried in this order after the environment's MUJOCO_GL
START_TIMEOUT_S = 60.0  # spawn, imports and the GL probe of one backend
ADD_TIMEOUT_S = 30.0  # a camera's renderer (GL context, meshes uploaded) and its first frame
FIRST_FRAME_TIMEOUT_S = 5.0  # the slot's first consistent read after add_camera returned (torn reads retried)


def gl_backends() -> tuple[str, ...]:
    """The ``MUJOCO_GL`` values a render process tries, in order."""
    env = os.environ.get("MUJOCO_GL", "").strip().lower()
    return tuple(dict.fromkeys(([env] if env else []) + list(GL_BACKENDS)))


def camera_names(model: mujoco.MjModel) -> list[str]:
    return [model.camera(i).name for i in range(model.ncam)]


# --------------------------------------------------------------------------- render process
class RenderProcess:
    """The parent's side of the process that renders a realtime follower's cameras.

    Args:
        name: the follower's name (prefix of error messages).
        model: the follower's compiled scene.
        state_name, state_layout: the physics process's state block (the renderer reads qpos).
        backends: ``MUJOCO_GL`` values to try; default :func:`gl_backends`.
        physics_realtime: the physics (and so the control loop) runs ``SCHED_FIFO``: the
            renderer may then render at the ordinary priority (see :func:`sim.render_server.render_nice`).

    All methods block (process start, pipe round trips): call them off the event loop.
    """

    def __init__(
        self,
        name: str,
        model: mujoco.MjModel,
        state_name: str,
        state_layout: BlockLayout,
        backends: tuple[str, ...] | None = None,
        *,
        physics_realtime: bool = False,
    ) -> None:
        self.name = name
        self.nice = render_nice(physics_realtime)
        self._model = pickle.dumps(model)
        self._state = (state_name, state_layout)
        self.backends = backends if backends is not None else gl_backends()
        self.process: mp.process.BaseProcess | None = None
        self.backend = ""
        self.info: dict[str, Any] = {}
        self._pipe: RequestPipe | None = None
        self._slots: dict[str, SharedBlock] = {}
        self.closed = False

    def start(self, timeout: float = START_TIMEOUT_S) -> None:
        """Spawn the render process with the first backend that works.

        Raises:
            DeviceError: no backend works (the message names each ``MUJOCO_GL`` value tried and
                why it failed); a :class:`DeviceTimeout` when one of them did not answer in time.
        """
        ctx = mp.get_context("spawn")
        tried: list[str] = []
        timed_out = False
        for backend in self.backends:
            parent, child = ctx.Pipe()
            proc = ctx.Process(
                target=render_main,
                args=(child, backend, self._model, *self._state, self.nice),
                name=f"{self.name}-render",
                daemon=True,
            )
            status: str = "gl_error"
            value: Any = "no answer"
            try:
                proc.start()
                child.close()
                if parent.poll(timeout):
                    status, value = parent.recv()
                else:
                    value, timed_out = f"no answer within {timeout} s", True
            except EOFError:
                proc.join(JOIN_TIMEOUT_S)
                value = f"the render process exited (code {proc.exitcode})"
            except BaseException:
                # An interrupt or a reply that does not unpickle: the child must not outlive this call.
                child.close()
                if proc.pid is not None:
                    stop_process(proc, None, JOIN_TIMEOUT_S)
                parent.close()
                raise
            if status == "ready":
                self.process, self.backend, self.info = proc, backend, value
                self._pipe = RequestPipe(parent, proc, f"{self.name}: render process")
                return
            stop_process(proc, None, JOIN_TIMEOUT_S)
            parent.close()
            if status == "error":
                raise value
            tried.append(f"MUJOCO_GL={backend}: {value}")
        # A backend that did not answer may work on a quieter machine: that is a timeout, not a
        # missing backend (the caller may tell the two apart; both are DeviceErrors).
        raise (DeviceTimeout if timed_out else DeviceError)(
            f"{self.name}: no OpenGL backend can render the cameras; tried "
            + "; ".join(tried)
            + ". Install EGL (libegl1, libgl1-mesa-dri) or OSMesa (libosmesa6), or set MUJOCO_GL."
        )

    @property
    def alive(self) -> bool:
        """Whether the process is running (and not closed)."""
        return not self.closed and self.process is not None and self.process.exitcode is None

    @property
    def exitcode(self) -> int | None:
        """The process's exit code once it has exited, else None."""
        return None if self.process is None else self.process.exitcode

    def add_camera(self, camera: str, width: int, height: int, fps: float) -> SharedBlock:
        """Start rendering ``camera``; returns its frame slot, which holds a first frame."""
        pipe = self._require()
        slot = SharedBlock(frame_layout(width, height))
        try:
            pipe.request("add", camera, width, height, fps, slot.name, timeout=ADD_TIMEOUT_S)
        except BaseException:
            slot.close()
            slot.unlink()
            raise
        self._slots[camera] = slot
        return slot

    def remove_camera(self, camera: str) -> None:
        """Stop rendering ``camera`` and free its slot."""
        slot = self._slots.pop(camera, None)
        if self.alive and self._pipe is not None:
            try:
                self._pipe.request("remove", camera)
            except DeviceError:
                pass  # it died meanwhile: nothing left to stop
        if slot is not None:
            slot.close()
            slot.unlink()

    def stats(self) -> dict[str, Any]:
        """Per camera: frames rendered, deadlines skipped, render time p50/p99 [ms]; the
        scheduling policy and backend."""
        return self._require().request("stats")

    def close(self, timeout: float = JOIN_TIMEOUT_S) -> None:
        """Stop the process and free every slot. Idempotent."""
        if self.closed:
            return
        self.closed = True
        if self.process is not None:
            stop_process(self.process, self._pipe, timeout)
        for slot in self._slots.values():
            slot.close()
            slot.unlink()
        self._slots.clear()

    def _require(self) -> RequestPipe:
        if self.closed or self._pipe is None:
            raise DeviceError(f"{self.name}: the render process is closed")
        return self._pipe


# ----------------------------------------------------------------------------- in process
