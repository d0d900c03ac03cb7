"""The leader's firmware emulator in a process of its own, as the real firmware runs on a
microcontroller of its own.

In the controller's process the emulator's firmware thread (dynamics, IMU, encoding, a write per
frame at 1 kHz) holds the GIL that the control loop needs: about 60 % of a core beside the event
loop. :class:`EmulatorProcess` runs the very same :class:`~sim.emulators.leader.LeaderEmulator` in a
"spawn" child; the serial driver talks to it through its pseudo-terminal exactly as it would to
the device. The operator model is pickled into the child; what the scenario changes on the
parent's copy (``engaged``, ``gripper``) is sent over a control pipe by :meth:`sync_operator`.

Requests (``truth``, ``stats``, ``silence``, ``undock``) are blocking, with a timeout: call them
off the event loop, or where a few hundred microseconds do not matter.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
from multiprocessing.connection import Connection
from typing import Any

from copilot.child import await_start, end_process, portable
from copilot.errors import DeviceError, DeviceTimeout
from copilot.kinematics import RobotModel
from sim.emulators.leader import EmulatorConfig, EmulatorStats, LeaderEmulator, Truth

__all__ = ["EmulatorProcess"]

START_TIMEOUT_S = 60.0  # spawn + imports + model build on a loaded machine [s]
REQUEST_TIMEOUT_S = 5.0  # [s]
JOIN_S, KILL_S = 3.0, 2.0  # [s]


def _serve(
    conn: Connection,
    urdf: str,
    ee_frame: str,
    operator: Any,
    config: EmulatorConfig,
    link: str | None,
    realtime: str,
    priority: int,
) -> None:
    """The emulator process: build, start, answer the parent's requests until told to stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when the device goes away
    try:
        emu = LeaderEmulator(RobotModel(urdf, ee_frame), operator, config, link=link)
        port = emu.start()
        thread = emu._thread
        if realtime != "off" and thread is not None and thread.native_id is not None:
            # The firmware has a microcontroller to itself; here its thread runs SCHED_FIFO one
            # priority below the control loop where permitted (the loop's own warning covers a
            # refusal), so that a loaded machine does not starve the device.
            try:
                os.sched_setscheduler(thread.native_id, os.SCHED_FIFO, os.sched_param(max(1, priority - 1)))
            except (AttributeError, OSError):
                pass
    except BaseException as err:  # noqa: BLE001 - the parent must learn why
        conn.send(("error", portable(err)))
        conn.close()
        return
    conn.send(("ready", port))
    try:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                return  # the parent is gone
            kind = msg[0]
            if kind == "stop":
                break
            if kind == "operator":
                _, engaged, gripper = msg
                if operator is not None:
                    if engaged is not None and hasattr(operator, "engage"):
                        operator.engage(engaged)
                    if gripper is not None and hasattr(operator, "gripper"):
                        operator.gripper = gripper
                continue  # no answer: the parent never waits for this one
            if kind == "truth":
                conn.send(("ok", emu.truth()))
            elif kind == "operator?":
                conn.send(("ok", (getattr(operator, "engaged", None), getattr(operator, "gripper", None))))
            elif kind == "stats":
                conn.send(("ok", (emu.stats, emu.last_error, list(emu.port_lost_ns), list(emu.port_back_ns))))
            elif kind == "silence":
                emu.silence()
                conn.send(("ok", None))
            elif kind == "undock":
                emu.undock()
                conn.send(("ok", None))
            else:
                conn.send(("error", DeviceError(f"emulator process: unknown request {kind!r}")))
    finally:
        emu.stop()
        try:
            conn.send(("stopped", (emu.stats, emu.last_error)))
        except (OSError, ValueError):
            pass
        conn.close()


class EmulatorProcess:
    """A :class:`LeaderEmulator` in a spawned child, with the emulator's own interface.

    Args:
        model: the leader's model (rebuilt in the child from its URDF and end-effector frame).
        operator: the hand (pickled into the child); None leaves the handle alone.
        config: the device.
        link: the port symlink's path; default a fresh temporary path (made by the child).
        realtime: "off" leaves the firmware thread at the normal policy; otherwise it asks for
            SCHED_FIFO at ``priority - 1`` (as ``[loops] realtime`` and ``priority``).
        priority: the control loop's SCHED_FIFO priority [1-99].
    """

    def __init__(
        self,
        model: RobotModel,
        operator: Any = None,
        config: EmulatorConfig | None = None,
        *,
        link: str | None = None,
        realtime: str = "auto",
        priority: int = 50,
    ) -> None:
        self.cfg = config or EmulatorConfig()
        self.operator = operator
        self._args = (
            str(model.urdf_path),
            model.ee_frame,
            operator,
            self.cfg,
            None if link is None else str(link),
            realtime,
            priority,
        )
        self._proc: mp.process.BaseProcess | None = None
        self._conn: Connection | None = None
        self._lock = threading.Lock()
        self._port: str | None = None
        self._sent: tuple[Any, Any] | None = None
        self.stats = EmulatorStats()
        self.last_error = ""
        self.port_lost_ns: list[int] = []
        self.port_back_ns: list[int] = []

    @property
    def port(self) -> str:
        if self._port is None:
            raise DeviceError("emulator process: no port before start()")
        return self._port

    @property
    def process(self) -> mp.process.BaseProcess | None:
        return self._proc

    def start(self, timeout: float = START_TIMEOUT_S) -> str:
        """Spawn the emulator and wait until its port exists (blocking); returns the port's path.

        Raises:
            DeviceTimeout: no answer within ``timeout``.
            DeviceError: the child failed to build or start the emulator (its error).
        """
        if self._proc is not None:
            return self.port
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_serve, args=(child, *self._args), name="leader-emulator", daemon=True)
        proc.start()
        child.close()
        self._proc, self._conn = proc, parent
        try:
            self._port = await_start(parent, proc, "the leader emulator process", timeout=timeout, join_s=JOIN_S)
        except BaseException:
            self.stop()
            raise
        self._sent = self._operator_state()
        return self._port

    def _operator_state(self) -> tuple[Any, Any]:
        op = self.operator
        return (getattr(op, "engaged", None), getattr(op, "gripper", None)) if op is not None else (None, None)

    def sync_operator(self) -> None:
        """Send what changed on the parent's operator (engagement, gripper) to the child's copy.
        Cheap when nothing changed (two attribute reads); never waits for an answer."""
        state = self._operator_state()
        if state == self._sent or self._conn is None:
            return
        self._sent = state
        with self._lock:
            try:
                self._conn.send(("operator", *state))
            except (OSError, ValueError):
                pass  # the child is gone: stop() reports it

    def _request(self, kind: str) -> Any:
        with self._lock:
            conn, proc = self._conn, self._proc
            if conn is None or proc is None or not proc.is_alive():
                raise DeviceError(f"emulator process: not running ({kind})")
            conn.send((kind,))
            if not conn.poll(REQUEST_TIMEOUT_S):
                raise DeviceTimeout(f"emulator process: no answer to {kind} within {REQUEST_TIMEOUT_S} s")
            status, value = conn.recv()
        if status != "ok":
            raise value if isinstance(value, BaseException) else DeviceError(str(value))
        return value

    def truth(self) -> Truth:
        """The device's latest true state."""
        return self._request("truth")

    def refresh(self) -> EmulatorStats:
        """Fetch the child's counters into :attr:`stats` (and ``last_error``, the port events)."""
        self.stats, self.last_error, self.port_lost_ns, self.port_back_ns = self._request("stats")
        return self.stats

    def operator_state(self) -> tuple[Any, Any]:
        """(engaged, gripper) of the child's copy of the operator."""
        return self._request("operator?")

    def silence(self) -> None:
        self._request("silence")

    def undock(self) -> None:
        self._request("undock")

    def stop(self) -> None:
        """Stop the emulator (its port goes away) and join the child. Idempotent."""
        with self._lock:
            conn, proc = self._conn, self._proc
            self._conn = self._proc = None
        if conn is not None:
            try:
                conn.send(("stop",))
                if conn.poll(JOIN_S):
                    msg = conn.recv()
                    if msg[0] == "stopped":
                        self.stats, self.last_error = msg[1]
            except (OSError, EOFError, ValueError):
                pass
            conn.close()
        if proc is not None:
            end_process(proc, JOIN_S, KILL_S)

    def __enter__(self) -> EmulatorProcess:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
