"""The serial leader with its port reader in a process of its own: :class:`SerialLeaderProcess`.

Why a process: at 1 kHz the reader's work per state frame (a select and a read, the COBS decode,
the orientation filter, the velocity window, a fresh :class:`~copilot.messages.LeaderState`)
costs some 15 % of a core in Python, all of it under the GIL the control loop needs: every frame
the loop may have to wait for the reader thread to let go. In a process of its own that work
holds its own GIL, as the firmware emulator (:mod:`sim.emulators.leader_process`), the physics and
the Franka RT loop (:mod:`drivers.franka.process`) already do.

The child (started with "spawn") rebuilds the leader's model from its URDF and runs
:class:`~drivers.leader.serial_leader.SerialLeader` unchanged: its connect and handshake, its
reader thread, reconnects, stall restarts and fault handling. Only the two ends differ:

- states: each state the reader publishes is also written to the *state block* (one seqlock
  block, :mod:`copilot.seqlock`): t_ns, seq, buttons, the device's t_us, q, dq, the handle's
  rotation and the trigger. :meth:`SerialLeaderProcess.read` copies it when its sequence number
  moved (a memcpy and a CRC, no lock, no system call) and otherwise returns the same state object;
- commands: the parent encodes each command exactly as thread mode does
  (:class:`~drivers.leader.command.CommandEncoder`: friction, clamps, device coordinates, one
  sequence counter for every frame the device gets) and writes the frame to a pipe without
  blocking (a full pipe drops it, counted); the child's main thread forwards whatever arrives to
  the port. One system call per command on the control loop's side.

The child's main thread also writes the *status block* every ``STATUS_PERIOD_S``: the driver's
counters, whether the link is up, the device fault and last error texts and the CPU time of the
reader thread and of the whole child. ``counters``, ``link_up``, ``device_fault`` and
``last_error`` read it when asked (the console and the run statistics, not the control loop).

Faults: as in thread mode, a port that goes away makes the state stale (the controller's watchdog
holds the follower) while the child reconnects. A child that dies makes the state stale for good:
``link_up`` turns false and ``last_error`` says how it ended. At close, or when the owner dies (the
pipe's end-of-file), the child forwards the commands still in the pipe, sends a torques-off frame
numbered after the last one, and closes the port.
"""

from __future__ import annotations

import asyncio
import multiprocessing as mp
import os
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from copilot.child import Opened, await_reply, await_start, end_process, serve_child, start_off_loop
from copilot.devices import Leader
from copilot.errors import DeviceError
from copilot.kinematics import RobotModel
from copilot.messages import LeaderCommand, LeaderState
from copilot.seqlock import BlockLayout, SharedBlock, Snapshot, read_text, write_text
from drivers.leader.calibration import Calibration, EncoderMap
from drivers.leader.command import CommandEncoder
from drivers.leader.config import SerialLeaderConfig
from drivers.leader.protocol import CommandFrame, DecoderStats, Feature, Info, StateFrame, StreamDecoder
from drivers.leader.serial_leader import LINK_COUNTERS, SerialLeader, check_setup

__all__ = ["SerialLeaderProcess", "COUNTERS", "state_layout", "status_layout", "serve"]

COUNTERS = (*DecoderStats.__slots__, *LINK_COUNTERS)  # the status block's counters, in order
START_TIMEOUT_S = 30.0  # spawn, imports, the URDF and the device's handshake, on a loaded machine [s]
STATUS_PERIOD_S = 0.02  # how often the child refreshes the status block [s]
SILENT_S = 0.25  # no new state for this long: look whether the child is still alive [s]
ALIVE_CHECK_S = 0.1  # at most this often [s]
STOP_TIMEOUT_S = 5.0  # for the child's clean stop (drain, torques off, port closed) and exit [s]
KILL_TIMEOUT_S = 2.0
TEXT_BYTES = 512  # longest fault or error text kept [bytes, UTF-8]
_HEAD = ("t_ns", "seq", "buttons", "t_us")
_FLAGS = ("link_up", "fault_len", "error_len", "reader_cpu_ns", "process_cpu_ns", "ended")
_F = {name: i for i, name in enumerate(_FLAGS)}


def state_layout(joints: int) -> BlockLayout:
    """The state block: the newest published state."""
    return BlockLayout.of(
        [("head", "i", len(_HEAD)), ("q", "f", joints), ("dq", "f", joints), ("rot", "f", 9), ("gripper", "f", 1)]
    )


def status_layout() -> BlockLayout:
    """The status block: counters, the link, fault and error texts, CPU time."""
    return BlockLayout.of(
        [("counters", "i", len(COUNTERS)), ("flags", "i", len(_FLAGS)), ("fault", "b", TEXT_BYTES), ("error", "b", TEXT_BYTES)]
    )


# ---------------------------------------------------------------------------- the child
@dataclass(frozen=True)
class _ChildSpec:
    """What the child needs to rebuild the driver (picklable)."""

    name: str
    urdf: str
    ee_frame: str
    config: SerialLeaderConfig
    calibration: Calibration
    port: str
    state_block: str
    status_block: str
    realtime: str
    priority: int


class _PublishingLeader(SerialLeader):
    """The thread-mode driver whose reader also writes every state to the state block."""

    def __init__(self, model: RobotModel, spec: _ChildSpec, block: SharedBlock) -> None:
        super().__init__(model, spec.config, spec.calibration, port=spec.port)
        self._block = block
        f = block.fields
        self._b_head, self._b_q, self._b_dq, self._b_rot, self._b_grip = f["head"], f["q"], f["dq"], f["rot"], f["gripper"]
        self._last_chunk = b""

    def _on_state(self, state: LeaderState, frame: StateFrame) -> None:
        assert state.orientation is not None  # the serial leader's states always carry the IMU's
        self._block.begin()
        self._b_head[:] = (state.t_ns, state.seq, state.buttons, frame.t_us)
        self._b_q[:] = state.q
        self._b_dq[:] = state.dq
        self._b_rot[:] = state.orientation.ravel()
        self._b_grip[0] = state.gripper
        self._block.end()

    def forward(self, chunk: bytes) -> None:
        """Write the owner's command frames to the port (each frame is delimited by two zero bytes)."""
        self._send(chunk, chunk.count(0) // 2)
        self._last_chunk = chunk

    def continue_numbering(self) -> None:
        """Number this driver's own frames (the final torques-off) after the owner's last one."""
        cmds = [f for f in StreamDecoder().feed(self._last_chunk) if isinstance(f, CommandFrame)]
        if cmds:
            self.encoder.seq = cmds[-1].seq


class _Forwarder:
    """The child's main thread: commands from the pipe to the port, and the status block."""

    def __init__(self, leader: _PublishingLeader, commands: Connection, status: SharedBlock) -> None:
        self._leader = leader
        self._commands = commands  # kept: its file descriptor lives as long as the connection
        self._fd = commands.fileno()
        self._status = status
        self._wake_r, self._wake_w = os.pipe()
        self._stopping = threading.Event()

    def stop(self) -> None:
        """Ask :meth:`run` to end (from the listener thread: it only signals)."""
        self._stopping.set()
        try:
            os.write(self._wake_w, b"\0")
        except OSError:
            pass

    def run(self) -> dict[str, int]:
        """Forward until stopped or the owner is gone; then drain, torques off, close. Returns the counters."""
        fd, wake, next_status = self._fd, self._wake_r, 0.0
        while not self._stopping.is_set():
            now = time.monotonic()
            if now >= next_status:
                self.write_status(ended=False)
                next_status = now + STATUS_PERIOD_S
            ready, _, _ = select.select([fd, wake], [], [], max(0.0, next_status - time.monotonic()))
            if fd in ready:
                chunk = os.read(fd, 65536)
                if not chunk:
                    break  # the owner closed its end (or died): nobody commands any more
                self._leader.forward(chunk)
        self._drain()
        self._leader.continue_numbering()
        asyncio.run(self._leader.close())  # SerialLeader's close: torques off, reader stopped, port closed
        self.write_status(ended=True)
        return self._leader.counters

    def _drain(self) -> None:
        os.set_blocking(self._fd, False)
        while True:
            try:
                chunk = os.read(self._fd, 65536)
            except (BlockingIOError, OSError):
                return
            if not chunk:
                return
            self._leader.forward(chunk)

    def write_status(self, *, ended: bool) -> None:
        leader, st = self._leader, self._status
        f = st.fields
        c = leader.counters
        st.begin()
        f["counters"][:] = [c[k] for k in COUNTERS]
        fault = write_text(f["fault"], leader.device_fault)
        error = write_text(f["error"], leader.last_error)
        reader_ns = int(leader.cpu_seconds()["reader"] * 1e9)
        f["flags"][:] = (int(leader.link_up), fault, error, reader_ns, time.process_time_ns(), int(ended))
        st.end()

    def close(self) -> None:
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass


def serve(conn: Connection, commands: Connection, spec: _ChildSpec) -> None:
    """The child's entry point: connect the device, then forward commands until told to stop."""
    serve_child(conn, f"{spec.name}-reader", lambda made: _open(made, commands, spec))


def _open(made: list[Any], commands: Connection, spec: _ChildSpec) -> Opened:
    model = RobotModel(spec.urdf, spec.ee_frame)
    state = SharedBlock(state_layout(model.dof), spec.state_block)
    made.append(state)
    status = SharedBlock(status_layout(), spec.status_block)
    made.append(status)
    leader = _PublishingLeader(model, spec, state)
    asyncio.run(leader.connect())  # raises what thread mode raises; serve_child sends it to the owner
    _reader_priority(leader, spec)
    forwarder = _Forwarder(leader, commands, status)
    made.append(forwarder)
    forwarder.write_status(ended=False)  # the owner reads the link's status as soon as it is told
    return Opened(value=leader.info, stop=forwarder.stop, run=forwarder.run)


def _reader_priority(leader: SerialLeader, spec: _ChildSpec) -> None:
    """The reader thread at SCHED_FIFO one priority below the control loop where permitted, as
    the reader thread in the controller's process and the emulated firmware run (the loop's own
    warning covers a refusal): a loaded machine must not starve the leader's states."""
    thread = leader._thread
    if spec.realtime == "off" or thread is None or thread.native_id is None:
        return
    try:
        os.sched_setscheduler(thread.native_id, os.SCHED_FIFO, os.sched_param(max(1, spec.priority - 1)))
    except (AttributeError, OSError):
        pass


# ---------------------------------------------------------------------------- the owner
@dataclass(frozen=True)
class _Status:
    """The last status block the owner read."""

    counters: dict[str, int]
    link_up: bool
    device_fault: str
    last_error: str
    reader_cpu_s: float
    process_cpu_s: float


_NO_STATUS = _Status(dict.fromkeys(COUNTERS, 0), False, "", "", 0.0, 0.0)


class SerialLeaderProcess(Leader):
    """The leader device behind a serial port, its reader in a process of its own.

    Same arguments, errors, states and counters as :class:`~drivers.leader.serial_leader.SerialLeader`
    (``opener`` aside: the child opens the port by its path or pyserial URL).

    Args:
        model: the leader's kinematic model (rebuilt in the child from its URDF).
        config: the ``[leader.serial]`` section.
        calibration: the device's calibration.
        port: overrides ``config.port``.
        probe: called on the caller's thread for each new state it reads, with ``(seq, device
            t_us, the state's t_ns, read ns)`` (benchmarks measure latency with it).
        realtime, priority: the control loop's ``[loops] realtime`` and ``priority``: unless
            "off", the child's reader thread asks for SCHED_FIFO at ``priority - 1``.

    Raises:
        ConfigError: no port, or per-joint settings that do not match the model.
        CalibrationError: the calibration is for another joint count.
    """

    name = "serial-leader"

    def __init__(
        self,
        model: RobotModel,
        config: SerialLeaderConfig,
        calibration: Calibration,
        *,
        port: str | None = None,
        probe: Callable[[int, int, int, int], None] | None = None,
        realtime: str = "off",
        priority: int = 50,
    ) -> None:
        super().__init__()
        self.realtime, self.priority = realtime, priority
        self.url = check_setup(model, config, calibration, port or config.port)
        self.model, self.dof, self.cfg, self.calibration = model, model.dof, config, calibration
        self.encoder = CommandEncoder(config, EncoderMap.of(config, calibration))
        self._probe = probe
        self.info: Info | None = None
        self._process: mp.process.BaseProcess | None = None
        self._conn: Connection | None = None
        self._commands: Connection | None = None
        self._cmd_fd = -1
        self._sblock: SharedBlock | None = None
        self._tblock: SharedBlock | None = None
        self._snap: Snapshot | None = None
        self._tsnap: Snapshot | None = None
        self._status = _NO_STATUS
        self._state: LeaderState | None = None
        self._block_seq = -1
        self._last_new_ns = 0
        self._next_check_ns = 0
        self._exit_note = ""
        self._pipe_drops = 0
        self._command_cpu_ns = 0
        self._read_cpu_ns = 0

    # ------------------------------------------------------------------ Leader
    async def _connect(self) -> None:
        self._exit_note = ""
        await start_off_loop(self._start, self._stop_child)
        assert self._sblock is not None and self._tblock is not None
        self._snap, self._tsnap = self._sblock.snapshot(), self._tblock.snapshot()
        deadline = time.monotonic() + self.cfg.connect_timeout_s
        while not self._refresh():  # the child wrote its first state before it answered: a read or two
            if time.monotonic() > deadline:
                await asyncio.shield(asyncio.to_thread(self._stop_child))
                raise DeviceError(f"{self.url}: the reader process connected but its state block stayed unreadable")
            await asyncio.sleep(0.001)
        self._read_status()

    async def _close(self) -> None:
        await asyncio.shield(asyncio.to_thread(self._stop_child))

    async def _read(self) -> LeaderState:
        t0 = time.thread_time_ns()
        block = self._sblock
        if block is not None and block.seq != self._block_seq:
            self._refresh()
        elif self._process is not None:
            self._check_alive()
        state = self._state
        self._read_cpu_ns += time.thread_time_ns() - t0
        assert state is not None  # connect() returns only once a state exists
        return state

    async def _command(self, cmd: LeaderCommand) -> None:
        t0 = time.thread_time_ns()
        if cmd.q_target.shape != (self.dof,):
            raise DeviceError(f"{self.name}: command has {cmd.q_target.shape[0]} joints, expected {self.dof}")
        state = self._state
        frame = self.encoder.frame(cmd, state.dq if state is not None else None)
        try:
            # A frame is far shorter than PIPE_BUF: the write is whole or refused, never partial.
            os.write(self._cmd_fd, frame)
        except OSError:  # full (the child is behind) or gone: drop it, as a full port does
            self._pipe_drops += 1
        self._command_cpu_ns += time.thread_time_ns() - t0

    # ------------------------------------------------------------------ what thread mode offers
    @property
    def counters(self) -> dict[str, int]:
        """As :attr:`SerialLeader.counters`; ``commands_dropped`` also counts commands the pipe refused."""
        c = dict(self._read_status().counters)
        c["commands_dropped"] += self._pipe_drops
        c["commands_invalid"] = self.encoder.invalid
        return c

    @property
    def link_up(self) -> bool:
        """Whether the port is open, the device answered the handshake and the reader process lives."""
        return self._read_status().link_up and not self._exit_note

    @property
    def device_fault(self) -> str:
        """The device's fault bits, while it reports some."""
        return self._read_status().device_fault

    @property
    def last_error(self) -> str:
        """The last link problem, or how the reader process ended."""
        return self._exit_note or self._read_status().last_error

    @property
    def has_magnetometer(self) -> bool:
        """Whether the connected device reported a magnetometer."""
        return bool(self.info is not None and self.info.features & Feature.MAGNETOMETER)

    def cpu_seconds(self) -> dict[str, float]:
        """CPU time [s]: in this process the command and read paths (the caller's thread); in the
        reader process its reader thread and the whole process."""
        s = self._read_status()
        return {
            "command": self._command_cpu_ns * 1e-9,
            "read": self._read_cpu_ns * 1e-9,
            "reader": s.reader_cpu_s,
            "reader_process": s.process_cpu_s,
        }

    # ------------------------------------------------------------------ shared memory
    def _refresh(self) -> bool:
        """Take the state block's newest state; False when there is none yet (or the copy tore)."""
        block, snap = self._sblock, self._snap
        if block is None or snap is None or not block.read(snap) or snap.seq < 2:
            return False
        self._block_seq = snap.seq
        head = snap["head"]
        q, dq, rot = snap["q"].copy(), snap["dq"].copy(), snap["rot"].reshape(3, 3).copy()
        for a in (q, dq, rot):
            a.setflags(write=False)
        t_ns, seq = int(head[0]), int(head[1])
        self._state = LeaderState(t_ns, q, dq, rot, float(snap["gripper"][0]), int(head[2]), seq)
        self._last_new_ns = now = time.monotonic_ns()
        if self._probe is not None:
            self._probe(seq, int(head[3]), t_ns, now)
        return True

    def _check_alive(self) -> None:
        """A silent child is looked at (at most every ``ALIVE_CHECK_S``): has it exited?"""
        now = time.monotonic_ns()
        if now - self._last_new_ns < SILENT_S * 1e9 or now < self._next_check_ns or self._exit_note:
            return
        self._next_check_ns = now + int(ALIVE_CHECK_S * 1e9)
        proc = self._process
        if proc is not None and not proc.is_alive():
            self._exit_note = f"{self.url}: the leader's reader process exited (code {proc.exitcode}); the state is stale"

    def _read_status(self) -> _Status:
        block, snap = self._tblock, self._tsnap
        if block is not None and snap is not None and block.read(snap) and snap.seq >= 2:
            flags = snap["flags"]
            self._status = _Status(
                counters=dict(zip(COUNTERS, (int(v) for v in snap["counters"]), strict=True)),
                link_up=bool(flags[_F["link_up"]]),
                device_fault=read_text(snap["fault"], int(flags[_F["fault_len"]])),
                last_error=read_text(snap["error"], int(flags[_F["error_len"]])),
                reader_cpu_s=int(flags[_F["reader_cpu_ns"]]) * 1e-9,
                process_cpu_s=int(flags[_F["process_cpu_ns"]]) * 1e-9,
            )
        return self._status

    # ------------------------------------------------------------------ start and stop
    def _start(self) -> None:
        """Create the blocks, spawn the child and wait until it has connected (blocking)."""
        ctx = mp.get_context("spawn")
        conn, child_conn = ctx.Pipe()
        cmd_r, cmd_w = ctx.Pipe(duplex=False)
        self._conn, self._commands = conn, cmd_w
        try:
            self._sblock = SharedBlock(state_layout(self.dof))
            self._tblock = SharedBlock(status_layout())
            spec = _ChildSpec(
                name=self.name,
                urdf=str(self.model.urdf_path),
                ee_frame=self.model.ee_frame,
                config=self.cfg,
                calibration=self.calibration,
                port=self.url,
                state_block=self._sblock.name,
                status_block=self._tblock.name,
                realtime=self.realtime,
                priority=self.priority,
            )
            proc = ctx.Process(target=serve, args=(child_conn, cmd_r, spec), name=f"{self.name}-reader", daemon=True)
            proc.start()
            self._process = proc
            child_conn.close()  # the child's ends: closed here, so that its death is an end-of-file
            cmd_r.close()
            self._cmd_fd = cmd_w.fileno()
            os.set_blocking(self._cmd_fd, False)
            what = f"{self.url}: the leader's reader process"
            self.info = await_start(conn, proc, what, timeout=START_TIMEOUT_S, join_s=KILL_TIMEOUT_S, doing="connect")
        finally:
            child_conn.close()
            cmd_r.close()

    def _stop_child(self) -> None:
        """Ask the child for its clean stop (drain, torques off, port closed), join it (killed if it
        will not go), keep the last status readable, release the blocks (blocking, idempotent)."""
        proc, conn = self._process, self._conn
        if conn is not None:
            if proc is not None and proc.is_alive():
                try:
                    conn.send("shutdown")
                    await_reply(conn, "closed", STOP_TIMEOUT_S)
                except (OSError, ValueError):
                    pass  # it is gone: the join decides
            conn.close()
        if proc is not None:
            end_process(proc, STOP_TIMEOUT_S, KILL_TIMEOUT_S)
        self._read_status()  # the final counters stay readable after close
        if self._commands is not None:
            self._commands.close()
        for block in (self._sblock, self._tblock):
            if block is not None:
                block.close()
                block.unlink()  # this side created the segments
        self._process = self._conn = self._commands = None
        self._sblock = self._tblock = None
        self._snap = self._tsnap = None
        self._cmd_fd = -1
