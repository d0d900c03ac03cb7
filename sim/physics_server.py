"""The realtime follower's physics in a process of its own, and the client that talks to it.

Why a process: the physics loop's Python bookkeeping (applying targets, checking warnings,
publishing states) and the controller's 1 kHz loop contend for one GIL when they share an
interpreter, and the control loop pays in missed ticks. In a process of its own the physics keeps
its own GIL and its own core.

The server (:func:`serve`, started with the "spawn" start method) builds the scene from the URDF
path and end-effector frame (plus :class:`SceneConfig` and ``q0``) with exactly the code of the
in-process follower (:class:`sim.mujoco_physics.FollowerPhysics`), then steps on a
:class:`copilot.timing.PeriodicTimer` (half a period off the control loop's grid) with bounded
catch-up. The hot path crosses the process boundary through two seqlock blocks of shared memory
(:mod:`copilot.seqlock`), without locks or system calls:

- the command block (client writes, server reads once per wake): joint targets, gripper, t_ns and
  a counter; the server computes the velocity feed-forward from successive commands, as in
  process;
- the state block (server writes after every wake, client reads): t_ns (``time.monotonic_ns``,
  the same clock in every process on Linux), simulated time, q, dq, gripper, the full ``qpos``
  (for the renderer), fault code and text, and the step, overrun and drop counters.

Control requests (``set_state``, ``ee_pose``, ``stats``, ``shutdown``) travel over a
:func:`multiprocessing.Pipe`, each with an id and a timeout; a request thread in the server runs
them under the physics lock, so the stepping thread never polls the pipe.

The server stops stepping after a fault (the state keeps the fault) but keeps answering requests;
it exits on ``shutdown`` or when the client's end of the pipe closes (its parent died).

Like every "spawn" child, the server imports the parent's ``__main__`` module: a script that
starts a realtime follower must guard its entry point with ``if __name__ == "__main__":``.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import pickle
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from copilot.child import answer_request, await_start, end_process, portable
from copilot.errors import ConfigError, ConnectionLost, DeviceError, DeviceTimeout
from copilot.geometry import Pose, readonly
from copilot.kinematics import RobotModel
from copilot.messages import FollowerState
from copilot.realtime import RealtimeStatus, SlackCollector, request_realtime
from copilot.seqlock import BlockLayout, SharedBlock
from copilot.timing import LoopMeter, PeriodicTimer
from sim.mujoco_physics import MAX_CATCHUP, FollowerPhysics
from sim.mujoco_scene import SceneConfig, SceneLayout

__all__ = [
    "ServerSpec",
    "PhysicsClient",
    "RequestPipe",
    "serve",
    "stop_process",
    "state_layout",
    "command_layout",
    "FAULT_BYTES",
]

FAULT_BYTES = 512  # longest fault text kept in the state block [bytes, UTF-8]
FAULT_NONE, FAULT_DIVERGED, FAULT_SERVER = 0, 1, 2  # fault codes in the state block
START_TIMEOUT_S = 60.0  # spawn + imports + scene build; minutes on a loaded 2-core machine are rare
REQUEST_TIMEOUT_S = 5.0
JOIN_TIMEOUT_S = 2.0
EXIT_TIMEOUT_S = 15.0  # for a child that acknowledged a shutdown to exit


HEAD = ("t_ns", "steps", "overruns", "dropped", "wakes")  # the state block's int64 head
SCALARS = ("sim_time", "gripper")  # and its float64 scalars
T_NS, STEPS, OVERRUNS, DROPPED, WAKES = range(len(HEAD))
SIM_TIME, GRIPPER = range(len(SCALARS))


def state_layout(dof: int, nq: int) -> BlockLayout:
    """The state block: one snapshot of the simulation after a wake of the stepping loop."""
    return BlockLayout.of(
        [
            # One array each, written with one store per publish: [t_ns, steps, overruns, dropped,
            # wakes], t_ns being time.monotonic_ns() of the snapshot [ns]; [sim_time [s], gripper
            # (0 open .. 1 closed) [-]].
            ("head", "i", len(HEAD)),
            ("scalars", "f", len(SCALARS)),
            ("fault_code", "i"),
            ("fault_len", "i"),
            ("q", "f", dof),  # [rad]
            ("dq", "f", dof),  # [rad/s]
            ("qpos", "f", nq),  # the whole model's qpos, for rendering
            ("fault", "b", FAULT_BYTES),
        ]
    )


def command_layout(dof: int) -> BlockLayout:
    """The command block: the latest follower command."""
    return BlockLayout.of(
        [
            ("count", "i"),  # commands written so far
            ("t_ns", "i"),  # the command's time stamp [ns]
            ("gripper", "f"),  # 0 open .. 1 closed [-]
            ("q", "f", dof),  # joint targets [rad]
        ]
    )


@dataclass(frozen=True, slots=True)
class ServerSpec:
    """What the server needs to build the same follower (pickled into the child).

    Attributes:
        name: device name, prefix of fault messages.
        urdf: URDF path of the follower.
        ee_frame: end-effector frame.
        joint_names: the arm joints in command order (checked against the rebuilt model).
        posture: (n,) the model's posture [rad] (the default start pose is found near it).
        scene: the scene configuration.
        q0: (n,) initial joint positions [rad], or None for the default.
        realtime: the stepping thread's SCHED_FIFO request, as ``[loops] realtime`` ("auto",
            "off", "required"; :func:`copilot.realtime.request_realtime`).
        priority: its SCHED_FIFO priority [1-99].
        cpus: CPUs to pin the stepping thread to (CPU ids; empty: not pinned).
    """

    name: str
    urdf: str
    ee_frame: str
    joint_names: tuple[str, ...]
    posture: tuple[float, ...]
    scene: SceneConfig
    q0: tuple[float, ...] | None
    realtime: str = "off"
    priority: int = 50
    cpus: tuple[int, ...] = ()


@dataclass(frozen=True, slots=True)
class _Ready:
    """The server's handshake: where its blocks are and what it built."""

    state: str
    command: str
    state_layout: BlockLayout
    command_layout: BlockLayout
    model: bytes  # the compiled MjModel, pickled
    layout: SceneLayout
    realtime: RealtimeStatus  # what the stepping thread got


# ------------------------------------------------------------------------------------- server
class _Server:
    """The physics process: the stepping loop on the main thread, requests on another."""

    def __init__(self, conn: Connection, spec: ServerSpec) -> None:
        self.conn, self.spec = conn, spec
        robot = RobotModel(spec.urdf, spec.ee_frame)
        if robot.joint_names != spec.joint_names:
            raise DeviceError(
                f"{spec.name}: the physics process rebuilt joints {robot.joint_names} from {spec.urdf}, "
                f"expected {spec.joint_names}"
            )
        robot.posture = readonly(np.asarray(spec.posture, dtype=np.float64))
        q0 = None if spec.q0 is None else np.asarray(spec.q0, dtype=np.float64)
        self.physics = p = FollowerPhysics(robot, spec.scene, q0, time.monotonic_ns(), spec.name)
        self.stop = threading.Event()
        self.state = SharedBlock(state_layout(p.dof, p.model.nq))
        self.command = SharedBlock(command_layout(p.dof))
        sf = self.state.fields
        self._s = (sf["head"], sf["scalars"], sf["q"], sf["dq"], sf["qpos"])
        self._s_fault = (sf["fault_code"], sf["fault_len"], sf["fault"])
        self._csnap = self.command.snapshot()
        self._c = (self._csnap["count"], self._csnap["t_ns"], self._csnap["gripper"], self._csnap["q"])
        self._cmd_seq = 0
        self._cmd_count = 0
        self._fault_written: str | None = None
        self.wakes = 0
        self.meter = LoopMeter("physics", 1.0 / spec.scene.timestep, window=60_000)
        with p.lock:
            self.publish()

    # ---------------------------------------------------------------------- shared memory
    def publish(self) -> None:
        """Write a snapshot of the simulation into the state block (lock held)."""
        p, data, layout = self.physics, self.physics.data, self.physics.layout
        head, scalars, q, dq, qpos = self._s
        self.state.begin()
        head[:] = (time.monotonic_ns(), p.steps, p.overruns, p.dropped, self.wakes)
        scalars[:] = (data.time, p.gripper_state())
        q[:] = data.qpos[layout.qpos_adr]
        dq[:] = data.qvel[layout.dof_adr]
        qpos[:] = data.qpos
        if p.fault != self._fault_written:
            self._write_fault(p.fault)
        self.state.end()

    def _write_fault(self, fault: str | None) -> None:
        code, length, text = self._s_fault
        raw = (fault or "").encode("utf-8", errors="replace")[:FAULT_BYTES]
        text[: len(raw)] = np.frombuffer(raw, dtype=np.uint8)
        length[0] = len(raw)
        if fault is None:
            code[0] = FAULT_NONE
        else:
            code[0] = FAULT_DIVERGED if "diverged" in fault else FAULT_SERVER
        self._fault_written = fault

    def poll_command(self) -> None:
        """Take the client's latest command, if it wrote a new one (lock held)."""
        seq = self.command.seq
        if seq == self._cmd_seq or seq & 1:
            return
        if not self.command.read(self._csnap):
            return  # torn repeatedly: take it on the next wake
        self._cmd_seq = self._csnap.seq
        count, t_ns, grip, q = self._c
        n = int(count[0])
        if n != self._cmd_count:
            self._cmd_count = n
            self.physics.command(q.copy(), float(grip[0]), int(t_ns[0]))

    # -------------------------------------------------------------------------- the loops
    def run(self, started: Callable[[], None] | None) -> None:
        """The stepping loop; calls ``started`` after the first wake, returns once told to stop."""
        p, meter = self.physics, self.meter
        timer = PeriodicTimer(self.spec.scene.timestep, phase=0.5)
        start, period = timer.start_ns, timer.period_ns
        # What set-up allocated stays frozen; the collector runs only in the slack after a wake.
        collector = SlackCollector(margin_ns=min(300_000, period // 3))
        collector.start()
        try:
            while not self.stop.is_set():
                elapsed = timer.wait()
                if self.stop.is_set():
                    break
                t0 = time.monotonic_ns()
                meter.tick(t0, elapsed)
                n = min(elapsed, MAX_CATCHUP)
                with p.lock:
                    self.wakes += 1
                    p.overruns += elapsed - 1
                    p.dropped += elapsed - n
                    self.poll_command()
                    p.step(n)
                    self.publish()
                t1 = time.monotonic_ns()
                meter.work(t1 - t0)
                collector.after(t1, start + ((t1 - start) // period + 1) * period)
                if started is not None:
                    # The handshake goes out only now: the client's first read is then a live
                    # state, not the set-up snapshot that start-up has made stale.
                    started()
                    started = None
                if p.fault is not None:
                    break  # the state carries the fault; the controller will HOLD
        except Exception as err:  # noqa: BLE001 - a dying loop must leave a fault, not silence
            with p.lock:
                p.fault = f"{self.spec.name}: physics process failed: {err!r}"
                self.publish()
            if started is not None:
                started()  # the client then reads the fault
        finally:
            timer.close()
            collector.stop()
        self.stop.wait()

    def serve_requests(self) -> None:
        """Answer the client's requests until ``shutdown`` or until its end of the pipe closes."""
        while answer_request(self.conn, self._handle) not in (None, "shutdown"):
            pass
        self.stop.set()  # told to, or the parent is gone

    def _handle(self, op: str, args: tuple[Any, ...]) -> Any:
        p = self.physics
        if op == "set_state":
            q, gripper = args
            with p.lock:
                p.set_state(np.asarray(q, dtype=np.float64), gripper, time.monotonic_ns())
                self.publish()
            return None
        if op == "set_objects":
            with p.lock:
                p.set_objects(np.asarray(args[0], dtype=np.float64))
                self.publish()
            return None
        if op == "ee_pose":
            with p.lock:
                pose = p.ee_pose()
            return pose.position, pose.rotation
        if op == "stats":
            meter = self.meter
            st = meter.stats(last=10_000)  # the last 10 s: percentiles of more cost the loop a tick
            wall = (time.monotonic_ns() - (meter.first_ns or time.monotonic_ns())) * 1e-9
            return {
                "hz": round(meter.rate_since_start(), 2),  # wakes of the stepping loop
                "step_hz": round(p.steps / wall, 2) if wall > 0 else 0.0,  # steps, catch-up included
                "period_ms_p50": st.period_ms_p50,
                "period_ms_p99": st.period_ms_p99,
                "period_ms_max": st.period_ms_max,
                "overruns": st.overruns,
                "ticks": st.ticks,
                "work_ms_p99": st.work_ms_p99,
                **p.counters(),
            }
        if op == "shutdown":
            return None
        raise DeviceError(f"{self.spec.name}: unknown request {op!r}; known: set_state, set_objects, ee_pose, stats, shutdown")

    def close(self) -> None:
        self.state.close()
        self.command.close()


def serve(conn: Connection, spec: ServerSpec) -> None:
    """The physics process's main function: build, hand shake, step until shut down."""
    # Ctrl-C reaches the whole process group; the parent decides when the physics stops (a
    # shutdown request, or its end of the pipe closing when it dies).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        server = _Server(conn, spec)
        # After the build (which may take seconds) and before the first tick. The refusal's
        # warning is the parent's to print: the status travels in the handshake.
        status = request_realtime(spec.realtime, spec.priority, cpus=spec.cpus, what="physics process", warn=None)
    except BaseException as err:  # noqa: BLE001 - the parent must learn why, whatever it was
        conn.send(("error", portable(err)))
        conn.close()
        return
    try:
        p = server.physics
        ready = _Ready(
            state=server.state.name,
            command=server.command.name,
            state_layout=server.state.layout,
            command_layout=server.command.layout,
            model=pickle.dumps(p.model),
            layout=p.layout,
            realtime=status,
        )
        requests = threading.Thread(target=server.serve_requests, name="physics-requests", daemon=True)

        def started() -> None:
            conn.send(("ready", ready))
            requests.start()  # the only user of the pipe from now on

        server.run(started)
        if requests.is_alive():
            requests.join(JOIN_TIMEOUT_S)
    finally:
        server.close()
        conn.close()


# ------------------------------------------------------------------------------------- client
class RequestPipe:
    """The parent's end of a child process's request pipe: numbered requests with timeouts.

    A request that timed out may still be answered later; its answer carries its own id and is
    dropped by the next request, so answers never get out of step. Thread-safe.

    Args:
        conn: the parent's end of the pipe.
        process: the child (checked before each request).
        what: how errors name the child ("mujoco_follower: physics process").
    """

    def __init__(self, conn: Connection, process: mp.process.BaseProcess, what: str) -> None:
        self.conn: Connection | None = conn
        self.process = process
        self.what = what
        self._ids = itertools.count(1)
        self._lock = threading.Lock()

    def request(self, op: str, *args: Any, timeout: float = REQUEST_TIMEOUT_S) -> Any:
        """Run ``op`` in the child and return its result (blocking, at most ``timeout`` [s]).

        Raises:
            ConnectionLost: the child has exited.
            DeviceTimeout: no answer in time.
            DeviceError: the pipe is closed, or the child raised (its own error when it can be
                pickled).
        """
        with self._lock:
            conn = self.conn
            if conn is None:
                raise DeviceError(f"{self.what}: {op}() after close")
            code = self.process.exitcode
            if code is not None:
                raise ConnectionLost(f"{self.what} exited (code {code})")
            rid = next(self._ids)
            try:
                conn.send((rid, op, args))
                deadline = time.monotonic() + timeout
                while True:
                    left = deadline - time.monotonic()
                    if left <= 0 or not conn.poll(left):
                        raise DeviceTimeout(f"{self.what} did not answer {op!r} within {timeout} s")
                    got, status, value = conn.recv()
                    if got == rid:
                        break  # older ids are answers to requests that timed out
            except (EOFError, OSError) as err:
                raise ConnectionLost(f"{self.what} exited (code {self.process.exitcode})") from err
        if status == "error":
            raise value
        return value

    def close(self) -> None:
        """Close the pipe. Idempotent."""
        with self._lock:
            if self.conn is not None:
                self.conn.close()
                self.conn = None


def stop_process(process: mp.process.BaseProcess, pipe: RequestPipe | None, timeout: float) -> bool:
    """Ask a child to shut down, join it, terminate or kill it if it will not go (blocking).

    Returns:
        True when the child had to be terminated.
    """
    acknowledged = False
    if pipe is not None and process.is_alive():
        try:
            pipe.request("shutdown", timeout=timeout)
            acknowledged = True
        except DeviceError:
            pass  # gone or hung: the join below decides
    # A child that acknowledged is on its way out; the interpreter's teardown can take seconds
    # on a loaded machine, and is not a reason to kill it.
    forced = end_process(process, max(timeout, EXIT_TIMEOUT_S) if acknowledged else timeout, JOIN_TIMEOUT_S)
    if pipe is not None:
        pipe.close()
    return forced


class PhysicsClient:
    """The controller's side of the physics process.

    ``read`` and ``command`` touch only shared memory (a few microseconds, never blocking);
    everything else is a blocking request with a timeout, to be called off the event loop.

    Args:
        spec: what the server builds.
    """

    def __init__(self, spec: ServerSpec) -> None:
        self.spec = spec
        self.name = spec.name
        self.process: mp.process.BaseProcess | None = None
        self.model: Any = None  # the compiled MjModel (a copy of the server's)
        self.layout: SceneLayout | None = None
        self.realtime: RealtimeStatus | None = None  # what the stepping thread got (once started)
        self._pipe: RequestPipe | None = None
        self._state: SharedBlock | None = None
        self._command: SharedBlock | None = None
        self._last: FollowerState | None = None
        self._dead: FollowerState | None = None
        self._fault_len = 0
        self._fault: str | None = None
        self._counters = {"steps": 0, "overruns": 0, "dropped_steps": 0, "faults": 0}
        self._sim_time = 0.0
        self._info_t_ns = 0
        self._info_lock = threading.Lock()
        self._read_lock = threading.Lock()  # uncontended on the event loop: ~0.1 us

    # ---------------------------------------------------------------------------- lifetime
    def start(self, timeout: float = START_TIMEOUT_S) -> None:
        """Spawn the server and wait for its handshake (blocking).

        Raises:
            ConfigError: the spec cannot be pickled (``SceneConfig.extend`` is a lambda, say).
            DeviceTimeout: no handshake, or no consistent first state snapshot, within ``timeout``.
            DeviceError: the server exited during start-up, or failed to build the scene (the server's own error when it can
                be pickled: a URDFError stays a URDFError).
        """
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=serve, args=(child, self.spec), name=f"{self.name}-physics", daemon=True)
        try:
            proc.start()
        except (pickle.PicklingError, AttributeError, TypeError) as err:
            parent.close()
            child.close()
            raise ConfigError(
                f"{self.name}: the scene must be picklable to build it in the physics process "
                f"(SceneConfig.extend must be a module-level function or object): {err}"
            ) from err
        child.close()
        self.process = proc
        self._pipe = RequestPipe(parent, proc, f"{self.name}: physics process")
        deadline = time.monotonic() + timeout
        try:
            ready: _Ready = await_start(parent, proc, f"{self.name}: the physics process", timeout=timeout, join_s=JOIN_TIMEOUT_S)
            self._state = SharedBlock(ready.state_layout, ready.state)
            self._command = SharedBlock(ready.command_layout, ready.command)
            self.model = pickle.loads(ready.model)
            self.layout = ready.layout
            self.realtime = ready.realtime
            self._snap = self._state.snapshot()
            self._info = self._state.snapshot()  # for counters and sim_time, apart from read()'s
            f = self._snap.fields
            self._r = (f["head"], f["q"], f["dq"], f["scalars"], f["fault_len"], f["fault"])
            cf = self._command.fields
            self._c = (cf["count"], cf["t_ns"], cf["gripper"], cf["q"])
            self._seen = -1
            self._last = None
            self._dead = None
            self._await_first_snapshot(deadline)
        except BaseException:
            # Whatever failed (a timeout, a torn block, a bad model, an interrupt), the child
            # this call started must not outlive it.
            self._shutdown(JOIN_TIMEOUT_S)
            raise

    def _await_first_snapshot(self, deadline: float) -> None:
        """Retry the seqlock read until a consistent snapshot exists: the server may be writing
        the block at the moment of the first read (blocking, polls every 0.5 ms).

        Raises:
            DeviceError: the server exited before a consistent snapshot could be read.
            DeviceTimeout: the block stayed torn until ``deadline`` (a stuck writer).
        """
        while True:
            with self._read_lock:
                if self._try_read() is not None:
                    return
            if self.exitcode is not None:
                raise DeviceError(f"{self.name}: the physics process exited (code {self.exitcode}) before its first state")
            if time.monotonic() >= deadline:
                raise DeviceTimeout(
                    f"{self.name}: no consistent state snapshot from the physics process by the start-up "
                    f"deadline (the block stayed torn: a stuck writer)"
                )
            time.sleep(0.0005)

    def close(self, timeout: float = JOIN_TIMEOUT_S) -> None:
        """Shut the server down: ask, join, then terminate (blocking). Idempotent.

        Raises:
            DeviceError: the server had to be terminated because it did not stop in time.
        """
        self._refresh_info()
        forced = self._shutdown(timeout)
        if forced:
            raise DeviceError(f"{self.name}: the physics process did not stop within {timeout} s; terminated")

    def shutdown_quietly(self) -> None:
        """End the server whatever state the client is in (after a failed or abandoned start);
        never raises. Idempotent."""
        self._shutdown(JOIN_TIMEOUT_S)

    def _shutdown(self, timeout: float) -> bool:
        proc, pipe = self.process, self._pipe
        forced = stop_process(proc, pipe, timeout) if proc is not None else False
        self._pipe = None
        with self._read_lock, self._info_lock:
            for block in (self._state, self._command):
                if block is not None:
                    block.close()
                    block.unlink()  # this side owns the segments once attached
            self._state = self._command = None
        return forced

    @property
    def exitcode(self) -> int | None:
        """The server's exit code once it has exited (this reaps it), else None."""
        return None if self.process is None else self.process.exitcode

    # ---------------------------------------------------------------------------- hot path
    def read(self) -> FollowerState:
        """The latest state snapshot (the same object while nothing new was published).

        Thread-safe (``set_state`` reads from a worker thread while the event loop reads too).
        """
        with self._read_lock:
            return self._read()

    def _read(self) -> FollowerState:
        state = self._try_read()
        return self._stale() if state is None else state

    def _try_read(self) -> FollowerState | None:
        """A new consistent snapshot as a state, or None (nothing new, or the block was torn)."""
        block = self._state
        if block is None:
            raise DeviceError(f"{self.name}: read() on a closed physics client")
        if block.seq == self._seen or not block.read(self._snap):
            return None
        self._seen = self._snap.seq
        head, q, dq, scalars, fault_len, fault = self._r
        n = int(fault_len[0])
        if n != self._fault_len:
            self._fault_len = n
            self._fault = bytes(fault[:n]).decode("utf-8", errors="replace") if n else None
        qc, dqc = q.copy(), dq.copy()
        qc.flags.writeable = False
        dqc.flags.writeable = False
        self._last = FollowerState(int(head[T_NS]), qc, dqc, float(scalars[GRIPPER]), None, self._fault)
        return self._last

    def _stale(self) -> FollowerState:
        """Nothing new in the block: the previous state, or a fault if the server has exited."""
        if self._dead is not None:
            return self._dead
        last = self._last
        if last is None:  # start() waits for the first snapshot; this is a client never started
            raise DeviceError(f"{self.name}: read() before the physics client started")
        code = self.exitcode
        if code is None:
            return last
        fault = f"{self.name}: physics process exited (code {code})"
        self._dead = FollowerState(last.t_ns, last.q, last.dq, last.gripper, None, fault)
        return self._dead

    def command(self, q: np.ndarray, gripper: float, t_ns: int) -> None:
        """Write the latest command for the server's next wake (checked by the caller)."""
        block = self._command
        if block is None:
            raise DeviceError(f"{self.name}: command() on a closed physics client")
        count, ct, cg, cq = self._c
        block.begin()
        ct[0] = t_ns
        cg[0] = gripper
        cq[:] = q
        count[0] += 1
        block.end()

    # ------------------------------------------------------------------------- inspection
    def _refresh_info(self) -> np.ndarray | None:
        """Re-read the state block for the inspection properties; the whole qpos, or None when
        the block is gone or torn."""
        with self._info_lock:
            block = self._state
            if block is None or not block.read(self._info):
                return None
            f = self._info.fields
            head = f["head"]
            self._counters = {
                "steps": int(head[STEPS]),
                "overruns": int(head[OVERRUNS]),
                "dropped_steps": int(head[DROPPED]),
                "faults": int(int(f["fault_code"][0]) != FAULT_NONE),
            }
            self._sim_time = float(f["scalars"][SIM_TIME])
            self._info_t_ns = int(head[T_NS])
            return f["qpos"].copy()

    def qpos(self) -> tuple[int, float, np.ndarray]:
        """(t_ns [ns], sim time [s], (nq,) whole-model qpos) of the latest snapshot.

        Raises:
            DeviceError: the client is closed, or the block stayed torn (the writer is stuck).
        """
        qpos = self._refresh_info()
        if qpos is None:
            raise DeviceError(f"{self.name}: no consistent state snapshot to read")
        return self._info_t_ns, self._sim_time, qpos

    @property
    def counters(self) -> dict[str, int]:
        """The server's counters as of its latest snapshot (the last known ones once closed)."""
        self._refresh_info()
        out = dict(self._counters)
        if self.exitcode not in (None, 0):
            out["faults"] = 1
        return out

    @property
    def sim_time(self) -> float:
        """Simulated time as of the latest snapshot [s]."""
        self._refresh_info()
        return self._sim_time

    # --------------------------------------------------------------------------- requests
    def request(self, op: str, *args: Any, timeout: float = REQUEST_TIMEOUT_S) -> Any:
        """Run ``op`` in the server and return its result (see :meth:`RequestPipe.request`)."""
        pipe = self._pipe
        if pipe is None:
            raise DeviceError(f"{self.name}: {op}() on a closed physics client")
        return pipe.request(op, *args, timeout=timeout)

    def set_state(self, q: np.ndarray, gripper: float | None) -> FollowerState:
        """Teleport the arm (see :meth:`sim.mujoco_physics.FollowerPhysics.set_state`)."""
        self.request("set_state", np.asarray(q, dtype=np.float64), gripper)
        return self.read()

    def set_objects(self, qpos: np.ndarray) -> None:
        """Move the scene's objects (see :meth:`sim.mujoco_physics.FollowerPhysics.set_objects`)."""
        self.request("set_objects", np.asarray(qpos, dtype=np.float64))

    def ee_pose(self) -> Pose:
        """The end-effector pose computed by the server at its current state."""
        position, rotation = self.request("ee_pose")
        return Pose.of(position, rotation)

    def stats(self) -> dict[str, float]:
        """The stepping loop's own figures: rate [Hz], period p50/p99/max [ms], overruns, ticks,
        work p99 [ms] and the counters."""
        return self.request("stats")

    def state_source(self) -> tuple[str, BlockLayout]:
        """The state block's name and layout, for another process that reads it (the renderer)."""
        if self._state is None:
            raise DeviceError(f"{self.name}: not connected")
        return self._state.name, self._state.layout
