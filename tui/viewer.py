"""``copilot tui --viewer``: MuJoCo's own passive viewer window next to the console.

The viewer runs in a process of its own (:func:`viewer_main`): it reads the simulated state from
the physics process's shared state block (the block the render cameras read), so the window
follows the simulation without a byte of it crossing the console's event loop, and its drawing
never competes with the control loop for the interpreter.

A window needs a display: without ``DISPLAY`` or ``WAYLAND_DISPLAY`` :func:`display_missing` says
so in one line, and the console runs without the window.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import signal
import time
from multiprocessing.connection import Connection
from typing import Any

from copilot.child import listen_for_shutdown, portable, shut_down
from copilot.errors import DeviceError

__all__ = ["display_missing", "viewer_main", "ViewerProcess", "VIEWER_HZ"]

VIEWER_HZ = 30.0  # window updates per second [Hz]
_START_TIMEOUT_S = 60.0  # spawn, imports, the GL window [s]
_JOIN_S = 2.0


def display_missing(env: dict[str, str] | None = None) -> str | None:
    """None when a display exists (``DISPLAY`` or ``WAYLAND_DISPLAY`` set), else the one line
    that says there is none."""
    env = dict(os.environ) if env is None else env
    if env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"):
        return None
    return (
        "--viewer: no display (neither DISPLAY nor WAYLAND_DISPLAY is set), so MuJoCo's viewer "
        "cannot open; the console runs without it (over SSH: ssh -X, or the camera panel)"
    )


def viewer_main(conn: Connection, model: bytes, state_name: str, state_layout: Any) -> None:
    """The viewer process: open the passive viewer on the follower's scene and follow its state
    until the window closes or the console says "shutdown" (or goes away)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the console decides when the window closes
    stop = [False]
    try:
        import mujoco
        import mujoco.viewer

        from copilot.seqlock import SharedBlock

        m = pickle.loads(model)
        d = mujoco.MjData(m)
        block = SharedBlock(state_layout, state_name)
        snap = block.snapshot()
        if block.read(snap):
            d.qpos[:] = snap["qpos"]
        mujoco.mj_forward(m, d)
        handle = mujoco.viewer.launch_passive(m, d, show_left_ui=False, show_right_ui=False)
    except BaseException as err:  # noqa: BLE001 - no GL, no display, a model that does not load
        conn.send(("error", portable(DeviceError(f"the MuJoCo viewer did not open: {type(err).__name__}: {err}"))))
        conn.close()
        return
    conn.send(("ready", os.getpid()))
    listen_for_shutdown(conn, lambda: stop.__setitem__(0, True), "viewer-shutdown")
    try:
        with handle:
            while handle.is_running() and not stop[0]:
                if block.read(snap):
                    with handle.lock():
                        d.qpos[:] = snap["qpos"]
                        mujoco.mj_kinematics(m, d)
                handle.sync()
                time.sleep(1.0 / VIEWER_HZ)
    finally:
        block.close()
        conn.close()


class ViewerProcess:
    """The console's side of the viewer process.

    Args:
        follower: a connected realtime MuJoCo follower (its model and state block).

    ``start`` and ``close`` block: call them off the event loop.
    """

    def __init__(self, follower: Any) -> None:
        self.follower = follower
        self._proc: mp.process.BaseProcess | None = None
        self._conn: Connection | None = None
        self.pid = 0

    def start(self) -> None:
        """Open the window.

        Raises:
            DeviceError: the follower is not simulated in a process, or the viewer did not open.
        """
        source = getattr(self.follower, "state_source", None)
        if source is None or not getattr(self.follower, "realtime", False):
            raise DeviceError(f"--viewer shows the MuJoCo simulation; the follower {self.follower.name!r} is not one")
        name, layout = source()
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        proc = ctx.Process(
            target=viewer_main, args=(child, pickle.dumps(self.follower.model), name, layout), name="copilot-viewer", daemon=True
        )
        proc.start()
        child.close()
        self._proc, self._conn = proc, parent
        try:
            if not parent.poll(_START_TIMEOUT_S):
                raise DeviceError(f"the MuJoCo viewer did not open within {_START_TIMEOUT_S} s")
            status, value = parent.recv()
        except (EOFError, OSError) as err:
            self.close()
            raise DeviceError(f"the viewer process exited at start (code {proc.exitcode})") from err
        except DeviceError:
            self.close()
            raise
        if status != "ready":
            self.close()
            raise value
        self.pid = value

    @property
    def alive(self) -> bool:
        """Whether the window is open."""
        return self._proc is not None and self._proc.exitcode is None

    def close(self) -> None:
        """Close the window and end the process."""
        conn, proc = self._conn, self._proc
        self._conn, self._proc = None, None
        shut_down(conn, proc, _JOIN_S)
