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
import signal
from multiprocessing import shared_memory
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
_STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP, signal.SIGINT)  # a stop, not a backend's failure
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
                why it failed); a :class:`DeviceTimeout` when one of them did not answer in time;
                a DeviceError when the process was stopped by SIGTERM, SIGHUP or SIGINT (its
                group's stop) while it started.
        """
        # The model goes through shared memory, not the spawn arguments: "spawn" writes its whole
        # payload into a pipe whose read end the parent holds open until the write is done, so a
        # payload beyond the pipe's buffer (a scene's meshes: MBs) blocks this thread for ever when
        # the child dies before reading it (a SIGTERM to the process group at that moment). A small
        # payload fits the buffer and the write returns whatever becomes of the child.
        model = shared_memory.SharedMemory(create=True, size=max(1, len(self._model)))
        try:
            assert model.buf is not None
            model.buf[: len(self._model)] = self._model
            return self._start_any((model.name, len(self._model)), timeout)
        finally:
            model.close()
            model.unlink()

    def _start_any(self, model: tuple[str, int], timeout: float) -> None:
        ctx = mp.get_context("spawn")
        tried: list[str] = []
        timed_out = False
        for backend in self.backends:
            parent, child = ctx.Pipe()
            proc = ctx.Process(
                target=render_main,
                args=(child, backend, model, *self._state, self.nice),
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
                code = proc.exitcode
                if code is not None and -code in _STOP_SIGNALS:
                    # Stopped with its process group: whoever sent the signal wants the run to
                    # end, not another backend's process (a crash, SIGSEGV, tries the next one).
                    parent.close()
                    raise DeviceError(
                        f"{self.name}: the render process was killed by {_signal_name(-code)} while it started"
                    ) from None
                value = f"the render process exited (code {code})"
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


def _signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


# ----------------------------------------------------------------------------- in process
