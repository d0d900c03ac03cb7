"""The Franka Hand: its worker, and the process of its own it runs in (:class:`GripperProcess`).

Why a process: pylibfranka 0.21's bindings hold the GIL inside the Hand's blocking ``move``,
``grasp``, ``homing`` and ``readOnce`` as they do in the arm's ``readOnce`` (docs/hardware.md,
"The GIL"). A worker *thread* beside the RT loop then freezes that loop for a whole finger move
(0.5-2 s), and the robot aborts the motion (``communication_constraints_violation``). In a process
of its own a move holds only that process's GIL.

:class:`_GripperWorker` is the Hand's logic, the same in both places: it always acts on the newest
goal (older ones are dropped), skips changes inside ``gripper_deadband``, grasps at or above
``grasp_threshold`` and moves the fingers below it, and polls the Hand's width while idle. The
thread worker (``gripper_process = false``, or a backend object that cannot cross a process
boundary) runs it beside the RT loop; the gripper process runs it on its main thread.

The gripper process (started with "spawn") imports the backend by the same :class:`BackendSpec`
as the RT process, owns ``backend.Gripper(ip)`` (homing on connect per the config) and exchanges
two seqlock blocks (:mod:`copilot.seqlock`) with its owner, neither side ever waiting:

- the goal block (the owner writes it in :meth:`GripperProcess.submit`): a count and the newest
  goal; the process looks at it every ``GOAL_POLL_S`` while idle, and once a move ends;
- the status block (the process writes it whenever something changes and at every poll of the
  width): the opening, the measured and the maximal width, is_grasped, busy, the counters and the
  last error.

:attr:`GripperProcess.status` is a check of the status block's sequence number (a new copy only
when it changed) and, at most every ``EXIT_CHECK_S``, a ``waitpid(WNOHANG)``: the RT cycle may read
it. A gripper process that exits on its own is a Hand error (counted, its text in ``last_error``)
and nothing more: the arm is not lost because the Hand is. The pipe carries the start-up
(``("opened", max_width)`` or ``("error", exc)`` with the very ``DeviceError`` the thread worker
raises) and the end (``shutdown``, answered by ``("closed", None)``; its end-of-file, when the
owner died, stops the process as well). A listener thread in the process waits on the pipe and
interrupts a running move with ``Gripper.stop()`` (with stock pylibfranka that listener only runs
once the move has let go of the GIL; :meth:`GripperProcess.stop` kills the process if it will not
end in time).

This module also holds what both child processes share: :class:`BackendSpec` and
:func:`load_pylibfranka`.
"""

from __future__ import annotations

import importlib
import json
import multiprocessing as mp
import re
import threading
import time
from dataclasses import dataclass, replace
from multiprocessing.connection import Connection
from typing import Any

from copilot.child import Opened, await_reply, await_start, end_process, serve_child
from copilot.errors import ConfigError, DeviceError, DriverUnavailable
from copilot.seqlock import BlockLayout, SharedBlock, read_text, write_text
from drivers.franka.config import FrankaConfig

__all__ = [
    "BackendSpec",
    "GripperProcess",
    "GripperStatus",
    "load_pylibfranka",
    "open_hand",
    "serve",
    "goal_layout",
    "status_layout",
    "GOAL_POLL_S",
    "EXIT_CHECK_S",
]

GRIPPER_POLL_S = 0.05  # how often the idle worker reads the Hand's width [s]
GOAL_POLL_S = 0.005  # how often the idle gripper process looks for a new goal [s]
EXIT_CHECK_S = 0.05  # how often a status read asks whether the gripper process still runs [s]
START_TIMEOUT_S = 60.0  # spawn, imports, the Hand's connect and homing, on a loaded machine [s]
EXIT_TIMEOUT_S = 15.0  # for a process that answered shutdown to exit (interpreter teardown) [s]
KILL_TIMEOUT_S = 2.0
ERROR_BYTES = 256  # longest Hand error kept in the status block [bytes, UTF-8]
_GRASP_EPSILON_INNER = 0.005  # [m]

_TARGET = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*$")


def load_pylibfranka() -> Any:
    """Import pylibfranka, or say how to install it."""
    try:
        return importlib.import_module("pylibfranka")
    except ImportError as err:
        raise DriverUnavailable(
            f"the franka driver needs pylibfranka ({err}); install it with: pip install 'copilot[franka]'"
        ) from err


@dataclass(frozen=True, slots=True)
class BackendSpec:
    """Which pylibfranka a child process imports: a process cannot be handed a module object.

    Attributes:
        target: ``"pylibfranka"``, or ``"package.module:factory"``: a callable returning an object
            with pylibfranka's names (``"sim.emulators.franka:FakeFranka"``).
        kwargs_json: the factory's keyword arguments as JSON text (what reaches the other process
            unchanged); ``"{}"`` for pylibfranka.

    Raises:
        ConfigError: a malformed target, arguments for pylibfranka, or arguments that are not a
            JSON object.
    """

    target: str = "pylibfranka"
    kwargs_json: str = "{}"

    def __post_init__(self) -> None:
        if self.target != "pylibfranka" and not _TARGET.match(self.target):
            raise ConfigError(f"franka: backend must be 'pylibfranka' or 'package.module:factory', got {self.target!r}")
        try:
            kwargs = json.loads(self.kwargs_json)
        except ValueError as err:
            raise ConfigError(f"franka: backend arguments must be JSON text: {err}") from err
        if not isinstance(kwargs, dict):
            raise ConfigError(f"franka: backend arguments must be a JSON object, got {self.kwargs_json}")
        if self.target == "pylibfranka" and self.kwargs_json != "{}":
            raise ConfigError("franka: the pylibfranka backend takes no arguments")

    @classmethod
    def of(cls, target: str, kwargs: dict[str, Any] | None = None) -> BackendSpec:
        """A spec from a target and keyword arguments that JSON can carry."""
        try:
            text = json.dumps(kwargs or {}, sort_keys=True, allow_nan=False)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"franka: backend arguments must be JSON values (lists for arrays): {err}") from err
        return cls(target, text)

    @property
    def kwargs(self) -> dict[str, Any]:
        """The factory's keyword arguments."""
        return json.loads(self.kwargs_json)

    def load(self) -> Any:
        """Import the backend (in the child process).

        Raises:
            DriverUnavailable: the module does not import.
            ConfigError: the factory does not exist or rejects its arguments.
        """
        if self.target == "pylibfranka":
            return load_pylibfranka()
        module, _, attr = self.target.partition(":")
        try:
            factory = getattr(importlib.import_module(module), attr)
        except ImportError as err:
            raise DriverUnavailable(f"franka: cannot import the backend {self.target!r}: {err}") from err
        except AttributeError as err:
            raise ConfigError(f"franka: the backend module {module!r} has no {attr!r}") from err
        try:
            return factory(**self.kwargs)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"franka: the backend {self.target} rejects its arguments {self.kwargs_json}: {err}") from err


def _opening(width: float, max_width: float) -> float:
    """0 open .. 1 closed from the finger width [m]."""
    return min(1.0, max(0.0, 1.0 - width / max_width)) if max_width > 0 else 0.0


def open_hand(bk: Any, cfg: FrankaConfig, name: str) -> tuple[Any, float, Any]:
    """Connect the Hand (and home it when the config says so): (gripper, max_width [m], its state).

    Raises:
        DeviceError: the Hand does not answer, or reports no opening (it was never homed).
    """
    try:
        hand = bk.Gripper(cfg.ip)
        if cfg.gripper_homing:
            hand.homing()
        state = hand.read_once()
        max_width = float(state.max_width)
    except Exception as err:
        raise DeviceError(
            f"{name}: the Franka Hand does not answer ({type(err).__name__}: {err}); "
            "set [follower.franka] gripper = false without a Hand"
        ) from err
    if not max_width > 0:
        raise DeviceError(
            f"{name}: the Hand reports no opening (max_width {max_width} m): home it once "
            "([follower.franka] gripper_homing = true)"
        )
    return hand, max_width, state


class _GripperWorker:
    """Runs the Hand's blocking commands on a thread of its own, always for the newest goal.

    The thread starts on construction (it polls the Hand's width from then on).
    """

    def __init__(
        self, gripper: Any, cfg: FrankaConfig, max_width: float, name: str, state: Any = None, *, thread: bool = True
    ) -> None:
        self._gripper = gripper
        self._cfg = cfg
        self.max_width = max_width
        self.name = name
        self._goal: float | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self.width = float(state.width) if state is not None else max_width  # [m]
        self.opening = _opening(self.width, max_width)  # 0 open .. 1 closed, from the measured width
        self.grasped = bool(state.is_grasped) if state is not None else False
        self.busy = False
        self.commands = 0
        self.errors = 0
        self.last_error = ""
        self._thread = threading.Thread(target=self.run, name=f"{name}-gripper", daemon=True)
        if thread:
            self._thread.start()

    def submit(self, goal: float) -> None:
        """Ask for ``goal`` (0 open .. 1 closed); returns at once."""
        self._goal = goal
        self._wake.set()

    def interrupt(self) -> None:
        """Make the loop end, interrupting a running move (best effort: the Hand may refuse)."""
        self._stop.set()
        self._wake.set()
        if self.busy:
            try:
                self._gripper.stop()
            except Exception:  # noqa: BLE001 - stopping is best effort; the join is what counts
                pass

    def stop(self, timeout: float) -> bool:
        """End the worker thread, interrupting a running move; True when it ended in time."""
        self.interrupt()
        if self._thread.is_alive():
            self._thread.join(timeout)
        return not self._thread.is_alive()

    def _differs(self, goal: float, done: float | None) -> bool:
        if done is None:
            return True
        t = self._cfg.grasp_threshold
        if (goal >= t) != (done >= t):
            return True
        return goal < t and abs(goal - done) > self._cfg.gripper_deadband

    def _execute(self, goal: float) -> None:
        cfg = self._cfg
        if goal >= cfg.grasp_threshold:
            # Close until something stops the fingers: any final width counts as a grasp.
            self._gripper.grasp(0.0, cfg.gripper_speed, cfg.grasp_force, _GRASP_EPSILON_INNER, self.max_width)
        else:
            self._gripper.move((1.0 - goal) * self.max_width, cfg.gripper_speed)

    def _poll(self) -> None:
        s = self._gripper.read_once()
        self.width = float(s.width)
        self.grasped = bool(s.is_grasped)
        self.opening = _opening(self.width, self.max_width)

    def _wait(self, timeout: float) -> None:
        """Until a new goal or ``timeout`` [s] (``submit`` wakes the thread)."""
        self._wake.wait(timeout)
        self._wake.clear()

    def _changed(self) -> None:
        """Something the owner reads changed (the thread's owner reads the attributes directly)."""

    def run(self) -> None:
        """The worker's loop until :meth:`interrupt` (the thread's target)."""
        done: float | None = None
        while not self._stop.is_set():
            self._wait(GRIPPER_POLL_S)
            if self._stop.is_set():
                break
            goal = self._goal
            try:
                if goal is not None and self._differs(goal, done):
                    done = goal
                    self.busy = True
                    self.commands += 1
                    self._changed()
                    try:
                        self._execute(goal)
                    finally:
                        self.busy = False
                self._poll()
            except Exception as err:  # noqa: BLE001 - a Hand error must not end the worker
                self.errors += 1
                self.last_error = f"{type(err).__name__}: {err}"
            self._changed()


# ------------------------------------------------------------------------ the shared blocks
# The status block's int64 head, one store per publish.
HEAD = ("commands", "errors", "busy", "grasped", "error_seq", "error_len")
_H = {name: i for i, name in enumerate(HEAD)}


def goal_layout() -> BlockLayout:
    """The goal block: the newest gripper goal."""
    return BlockLayout.of(
        [
            ("head", "i", 1),  # [count]: a new goal when it changes
            ("goal", "f"),  # 0 open .. 1 closed [-]
        ]
    )


def status_layout() -> BlockLayout:
    """The status block: the Hand as the gripper process last saw it."""
    return BlockLayout.of(
        [
            ("head", "i", len(HEAD)),
            ("width", "f", 2),  # [measured, max] finger width [m]
            ("opening", "f"),  # 0 open .. 1 closed, from the measured width [-]
            ("error", "b", ERROR_BYTES),  # the Hand's last error
        ]
    )


@dataclass(frozen=True, slots=True)
class GripperStatus:
    """The Hand as its process last published it.

    Attributes:
        opening: 0 open .. 1 closed, from the measured width [-].
        width: the measured finger width [m].
        max_width: the Hand's opening [m].
        grasped: the Hand holds an object (its last grasp ended on one).
        busy: a move or grasp runs.
        commands: moves and grasps started.
        errors: Hand errors, a gripper process that exited on its own included.
        last_error: the last one's text ("" when none).
        alive: the gripper process runs.
    """

    opening: float = 0.0
    width: float = 0.0
    max_width: float = 0.0
    grasped: bool = False
    busy: bool = False
    commands: int = 0
    errors: int = 0
    last_error: str = ""
    alive: bool = False


@dataclass(frozen=True, slots=True)
class _HandSpec:
    """What the gripper process needs (pickled into it).

    Attributes:
        name: device name, prefix of error messages.
        config: the ``[follower.franka]`` settings (ip, homing, speeds, thresholds).
        backend: what to import.
        goal_block, status_block: the shared-memory segments' names.
    """

    name: str
    config: FrankaConfig
    backend: BackendSpec
    goal_block: str
    status_block: str


# ------------------------------------------------------------------------------ the child
class _PublishingWorker(_GripperWorker):
    """The worker's loop on the gripper process's main thread, on the two blocks."""

    def __init__(
        self, gripper: Any, spec: _HandSpec, max_width: float, state: Any, goal: SharedBlock, status: SharedBlock
    ) -> None:
        super().__init__(gripper, spec.config, max_width, spec.name, state, thread=False)
        self._gblock, self._gsnap = goal, goal.snapshot()
        self._gseq = 0
        self._gcount = 0
        self._sblock = status
        self._error_written = ""
        self._error_seq = self._error_len = 0

    def _wait(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not self._take_goal():
            left = deadline - time.monotonic()
            if left <= 0 or self._stop.wait(min(GOAL_POLL_S, left)):
                return

    def _take_goal(self) -> bool:
        """Adopt the goal block's goal if it is a new one."""
        block = self._gblock
        seq = block.seq
        if seq == self._gseq or seq & 1 or not block.read(self._gsnap):
            return False
        self._gseq = self._gsnap.seq
        n = int(self._gsnap["head"][0])
        if n == self._gcount:
            return False
        self._gcount = n
        self._goal = float(self._gsnap["goal"][0])
        return True

    def _changed(self) -> None:
        block, f = self._sblock, self._sblock.fields
        block.begin()
        if self.last_error != self._error_written:
            self._error_written = self.last_error
            self._error_seq += 1
            self._error_len = write_text(f["error"], self.last_error)
        f["head"][:] = (
            self.commands,
            self.errors,
            int(self.busy),
            int(self.grasped),
            self._error_seq,
            self._error_len,
        )
        f["width"][:] = (self.width, self.max_width)
        f["opening"][0] = self.opening
        block.end()


def serve(conn: Connection, spec: _HandSpec) -> None:
    """The gripper process's main function: connect the Hand, follow the goals until told to stop."""

    def open_(made: list) -> Opened:
        made.append(goal := SharedBlock(goal_layout(), spec.goal_block))
        made.append(status := SharedBlock(status_layout(), spec.status_block))
        hand, max_width, state = open_hand(spec.backend.load(), spec.config, spec.name)
        worker = _PublishingWorker(hand, spec, max_width, state, goal, status)
        worker._changed()  # noqa: SLF001 - the first status, before the owner is told
        return Opened(max_width, worker.interrupt, worker.run)

    serve_child(conn, f"{spec.name}-gripper", open_)


# ------------------------------------------------------------------------------ the owner
class GripperProcess:
    """The Franka Hand in a process of its own, with the thread worker's surface.

    Args:
        backend: what the gripper process imports (the same spec as the RT process's).
        config: the ``[follower.franka]`` settings.
        name: device name, prefix of error messages.

    :meth:`start` (or :meth:`launch` and then :meth:`await_open`) spawns it and waits until it has
    connected the Hand; :meth:`submit` and :attr:`status` touch only shared memory and never wait.
    :meth:`stop` ends it; its last status stays readable. One thread submits; while :meth:`stop`
    runs no other thread may read the status (its blocks go away at its end).
    """

    def __init__(self, backend: BackendSpec, config: FrankaConfig, name: str = "franka") -> None:
        self.backend = backend
        self.config = config
        self.name = name
        self._process: mp.process.BaseProcess | None = None
        self._conn: Connection | None = None
        self._gblock: SharedBlock | None = None
        self._sblock: SharedBlock | None = None
        self._goals = 0
        self._live = GripperStatus()
        self._dead: GripperStatus | None = None  # once it exited on its own
        self._seen = -1
        self._error = ""
        self._error_seq = 0
        self._stopping = False
        self._next_check_ns = 0

    # -------------------------------------------------------------------- start and stop
    def start(self) -> None:
        """Spawn the process and wait until it has connected the Hand (blocking)."""
        self.launch()
        self.await_open()

    def launch(self) -> None:
        """Create the blocks and spawn the process; returns at once (the RT process can start meanwhile)."""
        self._gblock = SharedBlock(goal_layout())
        self._sblock = SharedBlock(status_layout())
        spec = _HandSpec(self.name, self.config, self.backend, self._gblock.name, self._sblock.name)
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        self._conn = parent
        proc = ctx.Process(target=serve, args=(child, spec), name=f"{self.name}-gripper", daemon=True)
        try:
            proc.start()
            self._process = proc
        except BaseException:
            self._release()
            raise
        finally:
            child.close()

    def await_open(self) -> None:
        """Wait until the Hand is connected (blocking).

        Raises:
            DeviceError: the Hand does not answer (the thread worker's message), or the process
                exited during start-up.
            DeviceTimeout: no answer within ``START_TIMEOUT_S``.
            DriverUnavailable, ConfigError: the backend does not import.
        """
        conn, proc = self._conn, self._process
        assert conn is not None and proc is not None  # launched
        try:
            await_start(
                conn,
                proc,
                f"{self.name}: the gripper process",
                timeout=START_TIMEOUT_S,
                join_s=KILL_TIMEOUT_S,
                doing="connect the Hand",
            )
        except BaseException:
            self.stop(KILL_TIMEOUT_S)
            raise
        self._refresh()

    def request_stop(self) -> None:
        """Tell the process to stop (interrupting a move); returns at once, so that the Hand and
        the arm can stop at the same time. :meth:`stop` then waits for it."""
        if self._stopping:
            return
        self._stopping = True
        conn = self._conn
        if conn is not None:
            try:
                conn.send("shutdown")
            except OSError:
                pass  # it died: stop's join decides

    def stop(self, timeout: float) -> bool:
        """End the process (interrupting a move), join it, kill it if it will not go (blocking).

        Returns:
            True when it ended in time (or had ended already); False when it had to be killed.
        """
        self.request_stop()
        proc, conn = self._process, self._conn
        ended = True
        if proc is not None:
            replied = proc.is_alive() and conn is not None and await_reply(conn, "closed", timeout)[0]
            ended = not end_process(proc, EXIT_TIMEOUT_S if replied else KILL_TIMEOUT_S, KILL_TIMEOUT_S)
            self._refresh()  # its last status (after an interrupted move) stays readable
        self._live = replace(self._live, busy=False, alive=False)
        self._release()
        return ended

    def _release(self) -> None:
        if self._conn is not None:
            self._conn.close()
        for block in (self._gblock, self._sblock):
            if block is not None:
                block.close()
                block.unlink()  # this side created the segments
        self._conn = self._gblock = self._sblock = None

    # ---------------------------------------------------------------------- the surface
    @property
    def process(self) -> mp.process.BaseProcess | None:
        """The gripper process (once launched; kept after stop for its exit code)."""
        return self._process

    def submit(self, goal: float) -> None:
        """Ask for ``goal`` (0 open .. 1 closed); returns at once (a write to shared memory)."""
        block = self._gblock
        if block is None:
            return  # stopped: nobody follows goals any more
        self._goals += 1
        f = block.fields
        block.begin()
        f["head"][0] = self._goals
        f["goal"][0] = goal
        block.end()

    @property
    def status(self) -> GripperStatus:
        """The latest status (a copy of the block only when it changed; never waits)."""
        self._refresh()
        return self._dead or self._live

    @property
    def opening(self) -> float:
        """0 open .. 1 closed, from the Hand's measured width [-]."""
        return self.status.opening

    @property
    def busy(self) -> bool:
        """A move or grasp runs."""
        return self.status.busy

    @property
    def commands(self) -> int:
        """Moves and grasps started."""
        return self.status.commands

    @property
    def errors(self) -> int:
        """Hand errors, a gripper process that exited on its own included."""
        return self.status.errors

    @property
    def last_error(self) -> str:
        """The last Hand error ("" when none)."""
        return self.status.last_error

    def _refresh(self) -> None:
        block = self._sblock
        if block is not None and block.seq != self._seen:
            snap = block.snapshot()  # its own copy: the RT thread and the event loop may both read
            if block.read(snap):
                self._seen = snap.seq
                self._live = self._decode(snap)
        self._check_exit()

    def _decode(self, snap: Any) -> GripperStatus:
        head = snap["head"]
        if int(head[_H["error_seq"]]) != self._error_seq:  # the text is decoded once per new error
            self._error_seq = int(head[_H["error_seq"]])
            self._error = read_text(snap["error"], int(head[_H["error_len"]]))
        width = snap["width"]
        return GripperStatus(
            opening=float(snap["opening"][0]),
            width=float(width[0]),
            max_width=float(width[1]),
            grasped=bool(head[_H["grasped"]]),
            busy=bool(head[_H["busy"]]),
            commands=int(head[_H["commands"]]),
            errors=int(head[_H["errors"]]),
            last_error=self._error,
            alive=True,
        )

    def _check_exit(self) -> None:
        """At most every EXIT_CHECK_S: a process that exited on its own is a Hand error."""
        proc = self._process
        if proc is None or self._dead is not None or self._stopping:
            return
        now = time.monotonic_ns()
        if now < self._next_check_ns:
            return
        self._next_check_ns = now + int(EXIT_CHECK_S * 1e9)
        code = proc.exitcode  # waitpid(WNOHANG): it does not wait
        if code is not None:
            live = self._live
            self._dead = replace(
                live,
                busy=False,
                alive=False,
                errors=live.errors + 1,
                last_error=f"{self.name}: the gripper process exited (code {code}); the Hand no longer follows the gripper command",
            )
