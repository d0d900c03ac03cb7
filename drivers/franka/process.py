"""The Franka follower with its RT loop in a process of its own: :class:`FrankaProcessFollower`.

Why a process: pylibfranka 0.21's bindings hold the GIL inside ``readOnce`` / ``writeOnce``, and
``readOnce`` waits most of every millisecond for the robot's packet. An RT *thread* then owns the
interpreter almost all the time and the event loop (controller, leader, console) only runs when
CPython forces a switch, every ``sys.getswitchinterval()`` (5 ms). In a process of its own the RT
loop holds its own GIL (docs/hardware.md, "The GIL").

The child (started with "spawn", like :mod:`sim.physics_server`) rebuilds the arm's model from
its URDF, imports the backend by name (:class:`BackendSpec`: ``"pylibfranka"`` or a factory such
as ``"sim.emulators.franka:FakeFranka"`` with JSON keyword arguments) and runs
:class:`drivers.franka.robot.FrankaFollower`'s own connect, RT loop, reflex recovery and clean stop.
Only the loop's two ends change (:class:`_RTFollower` overrides ``_take_command`` and
``_store``): each RT cycle takes the newest command from shared memory and publishes its state
there, on the loop's own thread, without locks or system calls (:mod:`copilot.seqlock`):

- the command block (the parent writes it in ``command``): the fields of the driver's
  ``_Command``, built and checked in the parent by :func:`drivers.franka.robot.make_command`, whose
  arrival stamp (``time.monotonic_ns``, one clock for every process on Linux) is what the
  child's watchdog compares with;
- the state block (the child writes it after every robot packet, at a reflex, after a recovery
  and when the loop ends): t_ns, q, dq, ee_force, gripper, the fault text, the Hand's last error,
  the loop's phase and counters.

The Hand: its ``move`` / ``grasp`` / ``homing`` hold the GIL in pylibfranka 0.21 too, so a worker
thread in the RT process would stop the loop for a whole finger move. With ``gripper_process =
true`` (the default) the parent starts the Hand's own process
(:class:`drivers.franka.gripper.GripperProcess`, same :class:`BackendSpec`) beside the RT process
and the RT process runs without a Hand: ``command`` writes the newest gripper goal to the Hand's
goal block, ``read`` takes the opening from its status block, and the counters and
``gripper_error`` come from there. A Hand process that dies is a Hand error, not a fault: the arm
goes on. With ``gripper_process = false`` the worker thread runs in the RT process as in thread
mode (for bindings that release the GIL).

Threads in the child: the main thread runs the RT loop (libfranka's real-time scheduling applies
to the thread that starts the motion: this one); the gripper worker, with ``gripper_process =
false`` only; a listener that blocks on the pipe until ``shutdown`` (or its end-of-file: the parent
died) and then sets the stop flag, so the loop makes its clean stop. The listener is not in the
cycle's path.

The pipe carries the start-up and the end: the child sends ``("opened", None)`` once connected or
``("error", exc)`` with the very ``DeviceError`` / ``ConnectionLost`` / ``DriverUnavailable`` the
thread mode raises, and ``("closed", summary)`` after the clean stop.

Liveness, judged by the parent on every ``read`` that finds nothing new: a child that exited, or
one whose loop says it is cycling but that has published nothing for ``SILENT_S``, is a permanent
fault on the state (the controller holds, as for any permanent fault); ``LOST_AFTER_S`` later,
``read`` raises :class:`~copilot.errors.ConnectionLost`. A fault the child reports itself (a lost
connection, a failed recovery) is on the state exactly as in thread mode.

Like every "spawn" child, the RT process imports the parent's ``__main__`` module: a script that
starts one must guard its entry point with ``if __name__ == "__main__":``.
"""

from __future__ import annotations

import asyncio
import gc
import multiprocessing as mp
import threading
import time
from dataclasses import dataclass, replace
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
from numpy.typing import NDArray

from copilot.child import Opened, await_reply, await_start, end_process, serve_child, start_off_loop
from copilot.clock import MONOTONIC, Clock
from copilot.devices import Follower
from copilot.errors import ConfigError, ConnectionLost, DeviceError, DeviceTimeout
from copilot.geometry import readonly
from copilot.kinematics import RobotModel
from copilot.messages import FollowerCommand, FollowerState, Source, vec
from copilot.seqlock import BlockLayout, SharedBlock, read_text, write_text
from drivers.franka.config import FrankaConfig
from drivers.franka.gripper import BackendSpec, GripperProcess, GripperStatus
from drivers.franka.robot import (
    _JOIN_TIMEOUT_S,
    _STOP_TIMEOUT_S,
    DOF,
    FrankaFollower,
    _Command,
    check_arm,
    make_command,
)

__all__ = [
    "FrankaProcessFollower",
    "BackendSpec",
    "serve",
    "command_layout",
    "state_layout",
    "SILENT_S",
    "LOST_AFTER_S",
    "START_TIMEOUT_S",
]

FloatArray = NDArray[np.float64]

START_TIMEOUT_S = 60.0  # spawn, imports, the URDF and the robot's connect, on a loaded machine [s]
FIRST_CYCLE_TIMEOUT_S = 10.0  # from "opened" to the first RT cycle in the state block [s]
SILENT_S = 2.0  # a cycling loop that publishes nothing this long is a dead one [s]
LOST_AFTER_S = 1.0  # a dead child's fault stands this long before read raises ConnectionLost [s]
CLOSE_TIMEOUT_S = _JOIN_TIMEOUT_S + _STOP_TIMEOUT_S + 2.0  # the clean stop, then the reply [s]
EXIT_TIMEOUT_S = 15.0  # for a child that replied to shutdown to exit (interpreter teardown) [s]
KILL_TIMEOUT_S = 2.0
FAULT_BYTES = 1024  # longest fault text kept in the state block [bytes, UTF-8]
ERROR_BYTES = 256  # longest Hand error kept (a worker thread in the RT process) [bytes, UTF-8]

# The RT loop's phase, in the state block: the parent's silence check applies to RUNNING only
# (a recovery blocks the loop for a while; an ended loop publishes no more by design).
STARTING, RUNNING, RECOVERING, ENDED = range(4)

# The state block's int64 head, one store per publish.
HEAD = (
    "t_ns",
    "phase",
    "cycles",
    "missed_cycles",
    "stale_holds",
    "reflexes",
    "recoveries",
    "recovery_failures",
    "gripper_commands",
    "gripper_errors",
    "permanent_fault",
    "finished_cleanly",
    "fault_seq",
    "fault_len",
    "error_seq",
    "error_len",
)
_H = {name: i for i, name in enumerate(HEAD)}
# The counters the child counts, in the order FrankaFollower.counters lists them ("commands" and
# "permanent_fault" are the parent's).
_RT_COUNTERS = ("cycles", "missed_cycles", "stale_holds", "reflexes", "recoveries", "recovery_failures")
_GRIPPER_COUNTERS = ("gripper_commands", "gripper_errors")

# The command block's int64 head.
C_COUNT, C_T_NS, C_ARRIVAL_NS, C_SOURCE = range(4)
_SOURCES = tuple(Source)
_SOURCE_CODE = {s: i for i, s in enumerate(_SOURCES)}


def command_layout() -> BlockLayout:
    """The command block: the latest command, as the RT loop acts on it."""
    return BlockLayout.of(
        [
            ("head", "i", 4),  # [count, t_ns (the command's stamp) [ns], arrival_ns (monotonic) [ns], source]
            ("gripper", "f"),  # 0 open .. 1 closed [-]
            ("q", "f", DOF),  # joint targets, clamped [rad]
            ("dq", "f", DOF),  # the stream's velocity [rad/s]
        ]
    )


def state_layout() -> BlockLayout:
    """The state block: the RT loop's latest published state and its counters."""
    return BlockLayout.of(
        [
            ("head", "i", len(HEAD)),  # t_ns (time.monotonic_ns of the state) [ns], phase, counters, text lengths
            ("gripper", "f"),  # 0 open .. 1 closed [-]
            ("q", "f", DOF),  # [rad]
            ("dq", "f", DOF),  # [rad/s]
            ("ee_force", "f", 3),  # force on the hand, base frame [N]
            ("fault", "b", FAULT_BYTES),
            ("error", "b", ERROR_BYTES),  # the Hand's last error
        ]
    )


@dataclass(frozen=True, slots=True)
class _ChildSpec:
    """What the RT process needs (pickled into it).

    Attributes:
        name: device name, prefix of fault messages.
        urdf, ee_frame: the arm's URDF path and end-effector frame (the model is rebuilt there).
        joint_names: the arm joints in command order (checked against the rebuilt model).
        lower, upper: (7,) the parent's joint limits [rad] (the child clamps with the same).
        config: the ``[follower.franka]`` settings.
        watchdog_s: a command older than this makes the loop hold [s].
        backend: what to import.
        command_block, state_block: the shared-memory segments' names.
    """

    name: str
    urdf: str
    ee_frame: str
    joint_names: tuple[str, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    config: FrankaConfig
    watchdog_s: float
    backend: BackendSpec
    command_block: str
    state_block: str


# --------------------------------------------------------------------------------- the child
class _RTFollower(FrankaFollower):
    """FrankaFollower's loop with shared memory at both ends (lives in the RT process)."""

    def __init__(self, model: RobotModel, spec: _ChildSpec, backend: Any, command: SharedBlock, state: SharedBlock) -> None:
        super().__init__(model, spec.config, backend=backend, watchdog_s=spec.watchdog_s, clock=MONOTONIC)
        self.name = spec.name
        self._lo = np.asarray(spec.lower, dtype=np.float64) + spec.config.joint_margin
        self._hi = np.asarray(spec.upper, dtype=np.float64) - spec.config.joint_margin
        self.phase = STARTING
        self._cblock, self._csnap = command, command.snapshot()
        self._cseq = 0
        self._ccount = 0
        self._sblock = state
        f = state.fields
        self._s = (f["head"], f["gripper"], f["q"], f["dq"], f["ee_force"])
        self._fault_text, self._error_text = f["fault"], f["error"]
        self._fault_written: str | None = None
        self._error_written = ""
        self._fault_seq = self._fault_len = self._error_seq = self._error_len = 0

    # ----------------------------------------------------------------- the phase markers
    def _run_motion(self) -> None:
        self.phase = RUNNING
        super()._run_motion()

    def _recover(self, err: Exception) -> bool:
        self.phase = RECOVERING
        return super()._recover(err)

    # --------------------------------------------------------------------- the two ends
    def _take_command(self) -> _Command | None:
        block = self._cblock
        seq = block.seq
        if seq != self._cseq and not seq & 1 and block.read(self._csnap):
            self._cseq = self._csnap.seq
            self._adopt()
        return self._cmd

    def _adopt(self) -> None:
        """Turn the command block's copy into the loop's command (a new one only)."""
        snap = self._csnap
        head = snap["head"]
        n = int(head[C_COUNT])
        if n == self._ccount:
            return
        self._ccount = n
        g = float(snap["gripper"][0])
        self._cmd = _Command(
            readonly(snap["q"]),
            readonly(snap["dq"]),
            g,
            _SOURCES[int(head[C_SOURCE])],
            int(head[C_T_NS]),
            int(head[C_ARRIVAL_NS]),
        )
        worker = self._gripper
        if worker is not None and g != self._gripper_sent:
            self._gripper_sent = g
            worker.submit(g)  # an attribute and an Event: it does not wait for the Hand

    def _store(self, state: FollowerState) -> None:
        self._state = state
        head, grip, q, dq, force = self._s
        c, worker = self._counts, self._gripper
        block = self._sblock
        block.begin()
        if state.fault is not self._fault_written and state.fault != self._fault_written:
            self._fault_written = state.fault
            self._fault_seq += 1
            self._fault_len = write_text(self._fault_text, state.fault or "")
        error = worker.last_error if worker is not None else ""
        if error is not self._error_written and error != self._error_written:
            self._error_written = error
            self._error_seq += 1
            self._error_len = write_text(self._error_text, error)
        head[:] = (
            state.t_ns,
            self.phase,
            c["cycles"],
            c["missed_cycles"],
            c["stale_holds"],
            c["reflexes"],
            c["recoveries"],
            c["recovery_failures"],
            worker.commands if worker else 0,
            worker.errors if worker else 0,
            int(self._permanent is not None),
            int(self._finished_cleanly),
            self._fault_seq,
            self._fault_len,
            self._error_seq,
            self._error_len,
        )
        grip[0] = state.gripper
        q[:] = state.q
        dq[:] = state.dq
        if state.ee_force is not None:
            force[:] = state.ee_force
        block.end()

    # ------------------------------------------------------------------------ lifetime
    def run(self) -> None:
        """The RT loop until stopped; the state then says the loop has ended."""
        self._rt_main()
        self.phase = ENDED
        self._republish()

    def release(self) -> dict[str, Any]:
        """After the loop: stop the gripper worker, let the robot go; what the parent is told."""
        worker = self._gripper
        stopped = worker.stop(_JOIN_TIMEOUT_S) if worker is not None else True
        self._robot = self._dyn = None  # pylibfranka disconnects when the object goes
        self._republish()  # the final counters
        return {"finished_cleanly": self._finished_cleanly, "gripper_stopped": stopped}


def _build(spec: _ChildSpec, command: SharedBlock, state: SharedBlock) -> _RTFollower:
    model = RobotModel(spec.urdf, spec.ee_frame)
    if model.joint_names != spec.joint_names:
        raise DeviceError(
            f"{spec.name}: the RT process rebuilt joints {model.joint_names} from {spec.urdf}, expected {spec.joint_names}"
        )
    return _RTFollower(model, spec, spec.backend.load(), command, state)


def serve(conn: Connection, spec: _ChildSpec) -> None:
    """The RT process's main function: connect, run the RT loop, stop cleanly when told."""

    def open_(made: list) -> Opened:
        made.append(command := SharedBlock(command_layout(), spec.command_block))
        made.append(state := SharedBlock(state_layout(), spec.state_block))
        follower = _build(spec, command, state)
        follower._open()  # noqa: SLF001 - the same connect as thread mode, on this thread
        stop = follower._stop  # noqa: SLF001

        def run() -> Any:
            # What set-up allocated stays: the collector then has little to scan at 1 kHz.
            gc.collect()
            gc.freeze()
            follower.run()
            stop.wait()
            return follower.release()

        return Opened(None, stop.set, run)

    serve_child(conn, f"{spec.name}-rt", open_)


# -------------------------------------------------------------------------------- the parent
class FrankaProcessFollower(Follower):
    """A Franka arm (Panda, FR3) as a follower, its RT loop in a process of its own.

    Args:
        model: the arm's kinematic model (7 joints in command order, limits from the URDF); the
            RT process rebuilds it from its URDF.
        config: the ``[follower.franka]`` settings.
        backend: ``"pylibfranka"``, a factory ``"package.module:factory"`` (with ``backend_kwargs``)
            or a :class:`BackendSpec`: what the RT process imports.
        backend_kwargs: the factory's keyword arguments (JSON values).
        watchdog_s: a command older than this makes the RT loop hold [s].
        clock: must be the monotonic clock: states are stamped in the RT process with
            ``time.monotonic_ns``.

    Raises:
        ConfigError: the model does not have 7 joints, a bad backend spec, or a simulated clock.

    Constructing touches nothing; :meth:`connect` starts the RT process, which connects to the
    robot, and the Hand's process (``gripper`` and ``gripper_process``). ``read`` and ``command``
    touch only shared memory and never wait; ``close`` stops both.
    """

    name = "franka"

    def __init__(
        self,
        model: RobotModel,
        config: FrankaConfig,
        *,
        backend: str | BackendSpec = "pylibfranka",
        backend_kwargs: dict[str, Any] | None = None,
        watchdog_s: float = 0.05,
        clock: Clock = MONOTONIC,
    ) -> None:
        super().__init__()
        check_arm(model, watchdog_s)
        if getattr(clock, "simulated", False):
            raise ConfigError("franka: the RT process stamps states with the monotonic clock; a simulated clock cannot drive it")
        if isinstance(backend, BackendSpec):
            if backend_kwargs:
                raise ConfigError("franka: backend_kwargs go with a backend target string, not a BackendSpec")
            self.backend = backend
        elif isinstance(backend, str):
            self.backend = BackendSpec.of(backend, backend_kwargs)
        else:
            raise ConfigError(
                f"franka: the RT process imports its backend by name ('pylibfranka' or 'module:factory'), got "
                f"{type(backend).__name__}; an injected backend object needs FrankaFollower (rt_process = false)"
            )
        self.model = model
        self.config = config
        self.dof = DOF
        self.joint_names = model.joint_names
        self.clock = clock
        self.watchdog_s = float(watchdog_s)
        self.watchdog_ns = int(watchdog_s * 1e9)
        lim = model.limits
        self._lo = lim.lower + config.joint_margin
        self._hi = lim.upper - config.joint_margin
        self._v_max = np.asarray(config.max_velocity, dtype=np.float64)
        self._process: mp.process.BaseProcess | None = None
        self._conn: Connection | None = None
        self._cblock: SharedBlock | None = None
        self._sblock: SharedBlock | None = None
        self._lock = threading.Lock()  # read() and the properties may come from different threads
        self._hand: GripperProcess | None = None  # the Hand's own process, while connected
        self._hand_last: GripperStatus | None = None  # its last status, once stopped
        self._commands = 0
        self._reset()

    def _reset(self) -> None:
        self._head = np.zeros(len(HEAD), dtype=np.int64)
        self._last: FollowerState | None = None
        self._dead: FollowerState | None = None
        self._lost: tuple[int, str] | None = None  # (when, why): the child is dead or silent
        self._seen = -1
        self._last_new_ns = time.monotonic_ns()
        self._fault: str | None = None
        self._error = ""
        self._prev: _Command | None = None
        self._hand_sent: float | None = None
        self._hand_last = None

    # ------------------------------------------------------------------ public properties
    @property
    def counters(self) -> dict[str, int]:
        """As :attr:`FrankaFollower.counters`, from the RT process's latest state (the last known
        ones once closed); permanent_fault also counts a dead or silent RT process."""
        self._refresh()
        h = self._head
        c = {k: int(h[_H[k]]) for k in _RT_COUNTERS[:2]}
        c["commands"] = self._commands
        c.update({k: int(h[_H[k]]) for k in _RT_COUNTERS[2:] + _GRIPPER_COUNTERS})
        hand = self._hand_status()
        if hand is not None:
            c["gripper_commands"], c["gripper_errors"] = hand.commands, hand.errors
        c["permanent_fault"] = int(bool(h[_H["permanent_fault"]]) or self._lost is not None)
        return c

    @property
    def fault(self) -> str | None:
        """The fault the state carries now (permanent, latched after a recovery, a dead RT process)."""
        state = self._refresh()
        return None if state is None else state.fault

    @property
    def finished_cleanly(self) -> bool:
        """Whether the last motion ended by finishing at rest (the clean stop of ``close``)."""
        self._refresh()
        return bool(self._head[_H["finished_cleanly"]])

    @property
    def gripper_error(self) -> str:
        """The Hand's last error ("" when none), a gripper process that exited on its own included."""
        self._refresh()
        hand = self._hand_status()
        return self._error if hand is None else hand.last_error

    @property
    def gripper_status(self) -> GripperStatus | None:
        """The Hand as its own process last published it (the last known once closed); None
        without one (``gripper = false``, or ``gripper_process = false``: a worker thread in the
        RT process)."""
        return self._hand_status()

    @property
    def gripper_process(self) -> mp.process.BaseProcess | None:
        """The Hand's own process (while connected)."""
        hand = self._hand
        return None if hand is None else hand.process

    @property
    def last_state(self) -> FollowerState | None:
        """The latest state the RT process published (after close: its last one, the stopped arm)."""
        return self._refresh()

    @property
    def process(self) -> mp.process.BaseProcess | None:
        """The RT process (once connected; kept after close for its exit code)."""
        return self._process

    # ------------------------------------------------------------------------ Follower API
    async def _connect(self) -> None:
        self._reset()
        await start_off_loop(self._start, self._stop_quietly)
        try:
            await self._await_first_cycle()
        except BaseException:
            await asyncio.to_thread(self._stop_quietly)
            raise

    async def _close(self) -> None:
        await asyncio.to_thread(self._stop_child)

    async def _read(self) -> FollowerState:
        state = self._poll()
        lost = self._lost
        if lost is not None and time.monotonic_ns() - lost[0] > int(LOST_AFTER_S * 1e9):
            raise ConnectionLost(lost[1])
        return state

    async def _command(self, cmd: FollowerCommand) -> None:
        c = make_command(cmd, self._prev, self._lo, self._hi, self._v_max, self.name, self.joint_names)
        self._prev = c
        block = self._cblock
        assert block is not None  # attached while connected
        f = block.fields
        self._commands += 1
        block.begin()
        f["head"][:] = (self._commands, c.t_ns, c.arrival_ns, _SOURCE_CODE[c.source])
        f["gripper"][0] = c.gripper
        f["q"][:] = c.q
        f["dq"][:] = c.dq
        block.end()
        hand = self._hand
        if hand is not None and c.gripper != self._hand_sent:
            self._hand_sent = c.gripper
            hand.submit(c.gripper)  # shared memory: it does not wait for the Hand

    # ------------------------------------------------------------------- start and stop
    def _start(self) -> None:
        """Create the blocks, spawn the RT process (and the Hand's) and wait until they have
        connected (blocking)."""
        self._process = None
        cfg = self.config
        own_hand = cfg.gripper and cfg.gripper_process
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        self._conn = parent
        try:
            if own_hand:
                # Started first: the Hand connects while the RT process starts.
                self._hand = GripperProcess(self.backend, cfg, self.name)
                self._hand.launch()
            self._cblock = SharedBlock(command_layout())
            self._sblock = SharedBlock(state_layout())
            self._snap = self._sblock.snapshot()
            spec = _ChildSpec(
                name=self.name,
                urdf=str(self.model.urdf_path),
                ee_frame=self.model.ee_frame,
                joint_names=tuple(self.joint_names),
                lower=tuple(float(v) for v in self.model.limits.lower),
                upper=tuple(float(v) for v in self.model.limits.upper),
                config=replace(cfg, gripper=False) if own_hand else cfg,
                watchdog_s=self.watchdog_s,
                backend=self.backend,
                command_block=self._cblock.name,
                state_block=self._sblock.name,
            )
            proc = ctx.Process(target=serve, args=(child, spec), name=f"{self.name}-rt", daemon=True)
            proc.start()
            self._process = proc
            child.close()
            self._handshake(parent, proc)
            if self._hand is not None:
                self._hand.await_open()
        except BaseException:
            child.close()
            self._stop_quietly()
            raise

    def _handshake(self, conn: Connection, proc: mp.process.BaseProcess) -> None:
        await_start(conn, proc, f"{self.name}: the RT process", timeout=START_TIMEOUT_S, join_s=KILL_TIMEOUT_S, doing="connect")

    async def _await_first_cycle(self) -> None:
        """Wait (on the loop, polling shared memory) for the RT loop's first cycle, as thread mode does."""
        deadline = time.monotonic() + FIRST_CYCLE_TIMEOUT_S
        while True:
            state = self._refresh()
            head = self._head
            started = state is not None and (head[_H["cycles"]] >= 1 or head[_H["phase"]] == ENDED or self._lost is not None)
            if started or time.monotonic() > deadline:
                break
            await asyncio.sleep(0.002)
        if started and not head[_H["permanent_fault"]] and self._lost is None:
            return
        why = (state.fault if state is not None else None) or (f"no state from the control loop within {FIRST_CYCLE_TIMEOUT_S} s")
        raise (DeviceError if started else DeviceTimeout)(f"{self.name}: the control loop did not start: {why}")

    def _stop_child(self) -> None:
        """The clean stop in the child, then join it; kill it if it will not go; then the Hand's
        process (blocking).

        Raises:
            DeviceError: the loop did not stop in time (the process was killed), or the gripper
                worker or process did not.
        """
        proc, conn = self._process, self._conn
        summary: dict[str, Any] | None = None
        forced = False
        hand = self._hand
        if hand is not None:
            hand.request_stop()  # the Hand stops while the arm makes its clean stop
        if proc is not None and conn is not None:
            if proc.is_alive():
                summary = self._ask_shutdown(conn)
            forced = end_process(proc, EXIT_TIMEOUT_S if summary is not None else KILL_TIMEOUT_S, KILL_TIMEOUT_S)
        self._refresh()  # the last state and counters stay readable
        hand_ok = self._stop_hand()
        with self._lock:
            if conn is not None:
                conn.close()
            for block in (self._cblock, self._sblock):
                if block is not None:
                    block.close()
                    block.unlink()  # this side created the segments
            self._conn = self._cblock = self._sblock = None
        if forced:
            raise DeviceError(f"{self.name}: the control loop did not stop within {CLOSE_TIMEOUT_S} s; RT process killed")
        if summary is not None and not summary["gripper_stopped"]:
            raise DeviceError(f"{self.name}: the gripper worker did not stop within {_JOIN_TIMEOUT_S} s")
        if not hand_ok:
            raise DeviceError(f"{self.name}: the gripper process did not stop within {_JOIN_TIMEOUT_S} s; killed")

    def _stop_hand(self) -> bool:
        """Stop the Hand's process, if there is one; False when it had to be killed (blocking)."""
        with self._lock:
            # Dropped first (its last status kept): nothing reads its blocks while they go away.
            hand, self._hand = self._hand, None
            if hand is not None:
                self._hand_last = hand.status
        if hand is None:
            return True
        ok = hand.stop(_JOIN_TIMEOUT_S)
        with self._lock:
            self._hand_last = hand.status
        return ok

    def _hand_status(self) -> GripperStatus | None:
        with self._lock:
            hand = self._hand
            return self._hand_last if hand is None else hand.status

    def _stop_quietly(self) -> None:
        """:meth:`_stop_child` after a failed connect: the connect's error is the one that counts."""
        try:
            self._stop_child()
        except DeviceError:
            pass

    def _ask_shutdown(self, conn: Connection) -> dict[str, Any] | None:
        """Send ``shutdown`` and wait for the child's summary (None: no answer in time)."""
        try:
            conn.send("shutdown")
        except OSError:
            return None  # it died: the join decides
        got, summary = await_reply(conn, "closed", CLOSE_TIMEOUT_S)
        return summary if got else None

    # ------------------------------------------------------------------- the state block
    def _poll(self) -> FollowerState:
        """The latest state (``read``'s): there is one from the handshake on."""
        state = self._refresh()
        if state is None:
            raise DeviceError(f"{self.name}: no state from the RT process")
        return state

    def _refresh(self) -> FollowerState | None:
        """The latest state from shared memory, or the previous one; a dead child's fault; the
        last known one once closed; None before the first."""
        with self._lock:
            block = self._sblock
            if block is None:
                return self._dead or self._last
            now = time.monotonic_ns()
            if block.seq != self._seen and block.read(self._snap):
                self._seen = self._snap.seq
                self._last_new_ns = now
                self._decode()
            elif self._lost is None:
                self._check_alive(now)
            last = self._last
            if last is None or self._lost is None:
                return last
            if self._dead is None or self._dead.t_ns != last.t_ns:
                self._dead = FollowerState(last.t_ns, last.q, last.dq, last.gripper, last.ee_force, self._lost[1])
            return self._dead

    def _decode(self) -> None:
        snap = self._snap
        head = snap["head"]
        if head[_H["fault_seq"]] != self._head[_H["fault_seq"]] or self._last is None:
            n = int(head[_H["fault_len"]])
            self._fault = read_text(snap["fault"], n) if n else None
        if head[_H["error_seq"]] != self._head[_H["error_seq"]]:
            self._error = read_text(snap["error"], int(head[_H["error_len"]]))
        self._head = head.copy()
        hand = self._hand  # under the lock, as _stop_hand's swap
        gripper = float(snap["gripper"][0]) if hand is None else hand.opening
        self._last = FollowerState(
            int(head[_H["t_ns"]]),
            vec(snap["q"]),
            vec(snap["dq"]),
            gripper,
            vec(snap["ee_force"]),
            self._fault,
        )

    def _check_alive(self, now: int) -> None:
        """Nothing new in the block: is the child still there, and still cycling?"""
        proc = self._process
        code = None if proc is None else proc.exitcode  # waitpid(WNOHANG): it does not wait
        if code is not None:
            last = self._fault
            self._lost = (now, f"{self.name}: the RT process exited (code {code})" + (f"; {last}" if last else ""))
        elif self._head[_H["phase"]] == RUNNING and now - self._last_new_ns > int(SILENT_S * 1e9):
            silent = (now - self._last_new_ns) * 1e-9
            self._lost = (now, f"{self.name}: the RT process stopped publishing ({silent:.1f} s without a state)")
