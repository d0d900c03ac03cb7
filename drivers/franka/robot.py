"""The Franka follower: a Panda or FR3 through pylibfranka (libfranka's FCI) behind :class:`Follower`.

Threads and what they exchange:

* The **RT thread** runs libfranka's external control loop: ``readOnce()`` blocks until the
  robot's next 1 kHz state packet; the cycle publishes an immutable :class:`FollowerState`, takes
  the latest command, advances a jerk-limited joint reference towards it and ``writeOnce``-s the
  command (joint positions for the robot's internal joint impedance controller, or joint torques
  from the driver's impedance law). The motion is started on this thread, so the real-time
  scheduling libfranka asks for (``realtime = true``) applies to it.
* The **gripper worker** runs the Franka Hand's blocking ``move`` / ``grasp`` calls and polls the
  Hand's width; it always acts on the newest gripper command (older ones are dropped). With
  ``gripper_process = true`` (the default) and a backend by name it is a process of its own
  (:class:`drivers.franka.gripper.GripperProcess`: pylibfranka holds the GIL in those calls too,
  which would stall the RT loop for a whole finger move); the RT cycle reads the Hand's width from
  shared memory. With an injected backend object it is a thread beside the RT loop.
* The **event loop** only swaps references: ``command`` stores an immutable :class:`_Command`,
  ``read`` returns the latest state. Single reference assignments are atomic in CPython, so
  neither side takes a lock and the event loop never waits on the robot.

pylibfranka 0.21 does not release the GIL in ``readOnce`` / ``writeOnce``, so on a robot this RT
thread starves the event loop (docs/hardware.md, "The GIL"). :mod:`drivers.franka.process` runs
this same class in a process of its own and exchanges command and state through shared memory;
the RT loop reaches both only through :meth:`FrankaFollower._take_command` and
:meth:`FrankaFollower._store`, the two methods it overrides.

Safety in the RT loop:

* A command older than ``watchdog_s`` (its arrival time on this driver's monotonic clock) makes
  the loop hold: the reference decelerates within its limits and stays where it stopped.
* Every target is clamped to the URDF joint limits less ``joint_margin``; the reference keeps the
  velocity, acceleration and jerk limits, so the command stream is continuous (the robot aborts a
  stream with discontinuities).
* A reflex (a collision, a limit, a rejected stream) aborts libfranka's motion with a
  ``ControlException``. The driver counts it, puts the fault on the state (the controller then
  holds, and only an operator's resume leaves HOLD), runs ``automatic_error_recovery()``,
  restarts the control at the measured pose and holds there until a command arrives that the
  operator resumed (not a HOLD command, after the fault latch). A failed recovery, more than
  ``max_recoveries`` within ``recovery_window_s``, a lost connection or a dead RT thread are
  permanent faults: they stay on the state until a reconnect.
* ``close`` is a clean stop: the reference decelerates to rest at the current pose, the motion
  is finished there (the robot keeps the pose) and the threads end.

Force feedback: libfranka estimates the external wrench at the stiffness frame in the base frame
(``O_F_ext_hat_K``) as the wrench the robot exerts on its environment (frankarobotics/libfranka
#26); ``wrench_sign = -1`` turns its force part into the force acting on the hand, which is what
:attr:`FollowerState.ee_force` carries. ``docs/hardware.md`` has the check of the sign.

``pylibfranka`` is imported in ``connect`` (``pip install 'copilot[franka]'``); a ``backend``
object with the same names (such as :class:`sim.emulators.franka.FakeFranka`) can be injected.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from copilot.clock import MONOTONIC, Clock
from copilot.devices import Follower
from copilot.errors import ConfigError, ConnectionLost, DeviceError, DeviceTimeout
from copilot.geometry import readonly
from copilot.kinematics import RobotModel
from copilot.messages import FollowerCommand, FollowerState, Source, vec
from copilot.timing import LoopMeter
from drivers.franka.config import FrankaConfig
from drivers.franka.gripper import BackendSpec, GripperProcess, _GripperWorker, load_pylibfranka, open_hand

__all__ = ["FrankaFollower", "JointReference", "external_force", "load_pylibfranka", "make_command", "check_arm", "DOF"]

FloatArray = NDArray[np.float64]

DOF = 7
# The Panda's joint torque limits [N m] (the impedance law clamps to them).
_TAU_MAX = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
_CYCLE_S = 0.001  # the robot's control period [s]
_EXTRAPOLATE_S = 0.01  # how far a command's velocity is carried forward between commands [s]
_FIRST_STATE_TIMEOUT_S = 3.0
_JOIN_TIMEOUT_S = 3.0
_STOP_TIMEOUT_S = 2.0  # longest deceleration before the motion is finished anyway [s]
_AT_REST = 1e-4  # reference speed counted as at rest [rad/s]
_VELOCITY_FROM_STREAM_S = 0.05  # successive commands further apart give no velocity [s]


def external_force(o_f_ext_hat_k: ArrayLike, *, sign: float = -1.0, deadband: float = 0.0) -> FloatArray:
    """The force acting on the hand in the base frame [N], from libfranka's ``O_F_ext_hat_K``.

    Args:
        o_f_ext_hat_k: (6,) the estimated external wrench at the stiffness frame, base frame
            [N, N m], as libfranka reports it.
        sign: -1 turns libfranka's wrench (what the robot exerts) into the force on the hand.
        deadband: magnitudes up to this are reported as zero, larger ones shrunk by it, so the
            result is continuous [N].

    Returns:
        (3,) force [N].
    """
    w = np.asarray(o_f_ext_hat_k, dtype=np.float64)
    if w.shape != (6,):
        raise DeviceError(f"franka: O_F_ext_hat_K must have 6 values, got {w.shape}")
    f = sign * w[:3]
    n = float(np.linalg.norm(f))
    if not math.isfinite(n) or n <= deadband:
        return np.zeros(3) if math.isfinite(n) else f
    return f * ((n - deadband) / n)


class JointReference:
    """A jerk-limited joint reference that tracks a (moving) target: the 1 kHz command stream.

    The velocity asked for is the target's own velocity plus a feedback on the position error,
    never faster than a joint can still stop at the target with half its acceleration budget
    (``sqrt(a |e|)``); the acceleration follows that velocity through a gain, clamped, and its
    change per step is clamped by the jerk limit. The result is continuous in position, velocity
    and acceleration, within the limits, and comes to rest on a fixed target without overshoot.

    Args:
        q: (n,) start position [rad] (the reference starts at rest).
        max_velocity, max_acceleration, max_jerk: (n,) limits [rad/s], [rad/s^2], [rad/s^3].
        kp: position feedback gain [1/s]; kv: velocity feedback gain [1/s] (kv = 4 kp is
            critically damped).
    """

    def __init__(
        self,
        q: ArrayLike,
        max_velocity: ArrayLike,
        max_acceleration: ArrayLike,
        max_jerk: ArrayLike,
        kp: float = 30.0,
        kv: float = 120.0,
    ) -> None:
        self.v_max = np.asarray(max_velocity, dtype=np.float64)
        self.a_max = np.asarray(max_acceleration, dtype=np.float64)
        self.j_max = np.asarray(max_jerk, dtype=np.float64)
        self.kp, self.kv = float(kp), float(kv)
        self.reset(q)

    def reset(self, q: ArrayLike) -> None:
        """Restart at ``q`` [rad], at rest."""
        self.q = np.array(q, dtype=np.float64)
        self.dq = np.zeros_like(self.q)
        self.ddq = np.zeros_like(self.q)

    def step(self, target: FloatArray, target_velocity: FloatArray | None, dt: float) -> FloatArray:
        """Advance by ``dt`` [s] towards ``target`` [rad] moving at ``target_velocity`` [rad/s]."""
        e = target - self.q
        ae = np.abs(e)
        feedback = np.sign(e) * np.minimum(np.sqrt(ae * self.a_max), self.kp * ae)
        v_ff = target_velocity if target_velocity is not None else 0.0
        v_des = np.clip(v_ff + feedback, -self.v_max, self.v_max)
        a_des = np.clip(self.kv * (v_des - self.dq), -self.a_max, self.a_max)
        self.ddq = self.ddq + np.clip(a_des - self.ddq, -self.j_max * dt, self.j_max * dt)
        self.dq = self.dq + self.ddq * dt
        self.q = self.q + self.dq * dt
        return self.q

    def at_rest(self, tol: float = _AT_REST) -> bool:
        """Whether the reference has stopped (speed and acceleration near zero)."""
        return bool(np.max(np.abs(self.dq)) < tol and np.max(np.abs(self.ddq)) < 100.0 * tol)


@dataclass(frozen=True, slots=True)
class _Command:
    """The latest command as the RT loop sees it (swapped in whole by ``command``).

    Attributes:
        q: (7,) joint targets, clamped into the limits [rad].
        dq: (7,) the stream's velocity from the previous command [rad/s] (zero after a gap).
        gripper: 0 open .. 1 closed [-].
        source: the channel that produced it.
        t_ns: the command's own time stamp [ns] (the controller's clock).
        arrival_ns: when it reached this driver [ns, monotonic].
    """

    q: FloatArray
    dq: FloatArray
    gripper: float
    source: Source
    t_ns: int
    arrival_ns: int


def make_command(
    cmd: FollowerCommand,
    prev: _Command | None,
    lo: FloatArray,
    hi: FloatArray,
    v_max: FloatArray,
    name: str,
    joint_names: tuple[str, ...],
) -> _Command:
    """Check a follower command and turn it into what the RT loop acts on, stamped on arrival.

    Args:
        cmd: the controller's command.
        prev: the previous command (its targets and time give the stream's velocity), or None.
        lo, hi: (7,) the joint limits less the margin [rad]; targets are clamped into them.
        v_max: (7,) the stream's velocity is clamped to this [rad/s].
        name, joint_names: for the error messages.

    Raises:
        DeviceError: the command does not have 7 finite joint values and a finite gripper value.
    """
    q = np.asarray(cmd.q, dtype=np.float64)
    if q.shape != (DOF,):
        raise DeviceError(f"{name}: command has {q.size} joint values, expected {DOF} ({', '.join(joint_names)})")
    if not (math.isfinite(float(q.sum())) and math.isfinite(cmd.gripper)):
        raise DeviceError(f"{name}: command is not finite: q={q}, gripper={cmd.gripper}")
    q = np.minimum(np.maximum(q, lo), hi)
    dq = np.zeros(DOF)
    if prev is not None:
        dt = (cmd.t_ns - prev.t_ns) * 1e-9
        if 0.0 < dt <= _VELOCITY_FROM_STREAM_S:
            dq = np.clip((q - prev.q) / dt, -v_max, v_max)
    g = min(1.0, max(0.0, float(cmd.gripper)))
    # time.monotonic_ns is one clock for every process on Linux: the watchdog can judge a command
    # stamped here in another process (the RT process of drivers.franka.process).
    return _Command(readonly(q), readonly(dq), g, cmd.source, int(cmd.t_ns), time.monotonic_ns())


def check_arm(model: RobotModel, watchdog_s: float) -> None:
    """The checks a Franka follower makes on construction.

    Raises:
        ConfigError: the model does not have 7 joints, or ``watchdog_s`` is not a finite number > 0.
    """
    if model.dof != DOF:
        raise ConfigError(f"franka: the arm has {DOF} joints, but the model has {model.dof} ({', '.join(model.joint_names)})")
    if not (watchdog_s > 0 and math.isfinite(watchdog_s)):
        raise ConfigError(f"franka: watchdog_s must be a finite number > 0, got {watchdog_s!r}")


class FrankaFollower(Follower):
    """A Franka arm (Panda, FR3) as a follower.

    Args:
        model: the arm's kinematic model (7 joints in command order, limits from the URDF).
        config: the ``[follower.franka]`` settings (the robot's IP, control mode, thresholds, gains).
        backend: the pylibfranka module or an object with its names (a fake); None imports
            pylibfranka in :meth:`connect`.
        watchdog_s: a command older than this makes the driver hold [s].
        clock: the clock that stamps the published states.
        gripper_backend: what the Hand's process imports (``gripper_process = true``); default:
            pylibfranka when ``backend`` is None or the pylibfranka module. With another
            ``backend`` object and no spec the Hand gets a worker thread (an object cannot cross
            a process boundary).

    Raises:
        ConfigError: the model does not have 7 joints.

    Constructing touches nothing; :meth:`connect` connects to the robot and starts the threads.
    """

    name = "franka"

    def __init__(
        self,
        model: RobotModel,
        config: FrankaConfig,
        *,
        backend: Any = None,
        watchdog_s: float = 0.05,
        clock: Clock = MONOTONIC,
        gripper_backend: BackendSpec | None = None,
    ) -> None:
        super().__init__()
        check_arm(model, watchdog_s)
        if gripper_backend is None and (backend is None or getattr(backend, "__name__", None) == "pylibfranka"):
            gripper_backend = BackendSpec()
        self.gripper_backend = gripper_backend
        self.model = model
        self.config = config
        self.dof = DOF
        self.joint_names = model.joint_names
        self.clock = clock
        self.watchdog_ns = int(watchdog_s * 1e9)
        self._backend_given = backend
        lim = model.limits
        self._lo = lim.lower + config.joint_margin
        self._hi = lim.upper - config.joint_margin
        self._v_max = np.asarray(config.max_velocity, dtype=np.float64)
        self._bk: Any = None
        self._robot: Any = None
        self._dyn: Any = None
        self._gripper: _GripperWorker | GripperProcess | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._first = threading.Event()
        self._cmd: _Command | None = None
        self._state: FollowerState | None = None
        self._gripper_sent: float | None = None
        self._permanent: str | None = None
        self._latched: str | None = None
        self._latched_until_ns = 0
        self._recovery_times: list[int] = []
        self._hold_after_reflex = False
        self._finished_cleanly = False
        self.meter = LoopMeter("franka-rt", 1.0 / _CYCLE_S, window=5000)
        self._counts = dict.fromkeys(
            ("cycles", "missed_cycles", "commands", "stale_holds", "reflexes", "recoveries", "recovery_failures"), 0
        )

    # ------------------------------------------------------------------ public properties
    @property
    def counters(self) -> dict[str, int]:
        """cycles: RT cycles run; missed_cycles: robot packets the loop did not answer in time;
        commands: commands taken; stale_holds: holds for a stale command; reflexes, recoveries,
        recovery_failures; gripper_commands, gripper_errors; permanent_fault: 1 while one stands."""
        c = dict(self._counts)
        g = self._gripper
        c["gripper_commands"] = g.commands if g else 0
        c["gripper_errors"] = g.errors if g else 0
        c["permanent_fault"] = int(self._permanent is not None)
        return c

    @property
    def fault(self) -> str | None:
        """The fault the state carries now (permanent, or latched after a recovery), or None."""
        return self._fault_now(time.monotonic_ns())

    @property
    def rt_thread(self) -> threading.Thread | None:
        """The control loop's thread (while connected)."""
        return self._thread

    @property
    def gripper_error(self) -> str:
        """The Hand's last error ("" when none)."""
        return self._gripper.last_error if self._gripper else ""

    @property
    def finished_cleanly(self) -> bool:
        """Whether the last motion ended by finishing at rest (the clean stop of ``close``)."""
        return self._finished_cleanly

    # ------------------------------------------------------------------------ Follower API
    async def _connect(self) -> None:
        self._stop.clear()
        self._first.clear()
        self._cmd = None
        self._permanent = self._latched = None
        self._hold_after_reflex = False
        self._finished_cleanly = False
        self._recovery_times.clear()
        try:
            await asyncio.to_thread(self._open)
        except BaseException:
            worker, self._gripper = self._gripper, None
            if worker is not None:  # the Hand was up when a later step failed
                await asyncio.to_thread(worker.stop, _JOIN_TIMEOUT_S)
            self._robot = self._dyn = None
            raise
        self._thread = threading.Thread(target=self._rt_main, name=f"{self.name}-rt", daemon=True)
        self._thread.start()
        started = await asyncio.to_thread(self._first.wait, _FIRST_STATE_TIMEOUT_S)
        if not started or self._permanent is not None:
            why = self._permanent or f"no state from the control loop within {_FIRST_STATE_TIMEOUT_S} s"
            await self._shutdown()
            raise (DeviceError if started else DeviceTimeout)(f"{self.name}: the control loop did not start: {why}")

    async def _close(self) -> None:
        await self._shutdown()

    async def _read(self) -> FollowerState:
        state = self._state
        assert state is not None  # published by _open before connect returns
        return state

    async def _command(self, cmd: FollowerCommand) -> None:
        c = make_command(cmd, self._cmd, self._lo, self._hi, self._v_max, self.name, self.joint_names)
        self._cmd = c
        self._counts["commands"] += 1
        worker = self._gripper
        if worker is not None and c.gripper != self._gripper_sent:
            self._gripper_sent = c.gripper
            worker.submit(c.gripper)

    # ------------------------------------------------------------------ connect and close
    def _open(self) -> None:
        """Connect, configure and read the first state (a worker thread: these calls block)."""
        cfg = self.config
        bk = self._backend_given if self._backend_given is not None else load_pylibfranka()
        self._bk = bk
        rt = bk.RealtimeConfig.kEnforce if cfg.realtime else bk.RealtimeConfig.kIgnore
        try:
            robot = bk.Robot(cfg.ip, rt)
        except bk.RealtimeException as err:
            raise DeviceError(
                f"{self.name}: libfranka needs a real-time kernel ({err}); see docs/hardware.md, or set "
                "[follower.franka] realtime = false for a first test"
            ) from err
        except bk.NetworkException as err:
            raise ConnectionLost(
                f"{self.name}: cannot reach the robot at {cfg.ip!r} ({err}); check the network, that FCI is "
                "activated in Desk and the brakes are open (docs/hardware.md)"
            ) from err
        except Exception as err:
            raise DeviceError(f"{self.name}: cannot connect to {cfg.ip!r}: {err}") from err
        try:
            robot.set_collision_behavior(
                list(cfg.lower_torque_thresholds),
                list(cfg.upper_torque_thresholds),
                list(cfg.lower_force_thresholds),
                list(cfg.upper_force_thresholds),
            )
            robot.set_joint_impedance(list(cfg.joint_impedance))
            state = robot.read_once()
            if state.current_errors:
                if not cfg.auto_recovery:
                    raise DeviceError(f"{self.name}: the robot reports errors {state.current_errors} and auto_recovery is off")
                robot.automatic_error_recovery()
                state = robot.read_once()
            self._dyn = robot.load_model() if cfg.control_mode == "impedance" else None
        except DeviceError:
            raise
        except Exception as err:
            raise DeviceError(f"{self.name}: setting up the robot failed: {type(err).__name__}: {err}") from err
        self._robot = robot
        self._gripper = self._open_gripper(bk) if cfg.gripper else None
        self._publish(state)

    def _open_gripper(self, bk: Any) -> _GripperWorker | GripperProcess:
        """Connect the Hand: in a process of its own when it can have one, else a worker thread.
        Either runs from here on."""
        cfg = self.config
        if cfg.gripper_process and self.gripper_backend is not None:
            hand = GripperProcess(self.gripper_backend, cfg, self.name)
            hand.start()
            return hand
        gripper, max_width, state = open_hand(bk, cfg, self.name)
        return _GripperWorker(gripper, cfg, max_width, self.name, state)

    async def _shutdown(self) -> None:
        """Stop the RT loop cleanly (decelerate, finish the motion), then the gripper; release."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            await asyncio.to_thread(thread.join, _JOIN_TIMEOUT_S + _STOP_TIMEOUT_S)
        # Dropped before it stops: nothing reads a gripper process's blocks while they go away.
        worker, self._gripper = self._gripper, None
        worker_ok = True
        if worker is not None:
            worker_ok = await asyncio.to_thread(worker.stop, _JOIN_TIMEOUT_S)
        self._robot = None  # pylibfranka disconnects when the object goes
        self._dyn = None
        self._gripper_sent = None
        if thread is not None and thread.is_alive():
            raise DeviceError(f"{self.name}: the control loop did not stop within {_JOIN_TIMEOUT_S + _STOP_TIMEOUT_S} s")
        if not worker_ok:
            raise DeviceError(f"{self.name}: the gripper worker did not stop within {_JOIN_TIMEOUT_S} s")

    # ------------------------------------------------------------------------- the RT loop
    def _rt_main(self) -> None:
        """Run motions until stopped; recover after reflexes; leave a fault when it must end."""
        bk = self._bk
        try:
            while not self._stop.is_set():
                try:
                    self._run_motion()
                    return
                except bk.ControlException as err:
                    if not self._recover(err):
                        return
        except Exception as err:  # noqa: BLE001 - a dying loop must leave a fault, not silence
            kind = "connection lost" if isinstance(err, bk.NetworkException) else "control loop failed"
            self._set_permanent(f"{self.name}: {kind}: {type(err).__name__}: {err}")
        finally:
            self._first.set()

    def _run_motion(self) -> None:
        """One libfranka motion: read, publish, decide, write, every cycle, until stopped."""
        bk, cfg, robot = self._bk, self.config, self._robot
        impedance = cfg.control_mode == "impedance"
        if impedance:
            ctrl = robot.start_torque_control()
        else:
            ctrl = robot.start_joint_position_control(bk.ControllerMode.JointImpedance)
        state, duration = ctrl.readOnce()
        q = np.asarray(state.q, dtype=np.float64)
        ref = JointReference(q, cfg.max_velocity, cfg.max_acceleration, cfg.max_jerk)
        hold_q: FloatArray | None = q.copy()  # hold where the arm is until a fresh command
        tau_prev = np.asarray(state.tau_J, dtype=np.float64) if impedance else None
        kp, kd = np.asarray(cfg.kp, dtype=np.float64), np.asarray(cfg.kd, dtype=np.float64)
        dtau_max = cfg.max_torque_rate
        stopping_since: int | None = None
        stale = False
        while True:
            t0 = time.monotonic_ns()
            dt = float(duration.to_sec())
            periods = max(1, int(round(dt / _CYCLE_S))) if dt > 0 else 1
            self.meter.tick(t0, periods)
            self._counts["cycles"] += 1
            self._counts["missed_cycles"] += periods - 1
            self._publish(state)
            if not self._first.is_set():
                self._first.set()
            dt = dt if dt > 0 else _CYCLE_S
            # ---- the target: the latest command, or hold
            cmd = self._take_command()
            target_v: FloatArray | None = None
            if self._stop.is_set():
                if stopping_since is None:
                    stopping_since, hold_q = t0, ref.q.copy()
                target = hold_q
            else:
                usable = cmd is not None and cmd.arrival_ns >= self._motion_floor_ns
                if usable and self._hold_after_reflex:
                    # After a reflex only a command the operator resumed counts (not HOLD, after the latch).
                    assert cmd is not None
                    if cmd.source is not Source.HOLD and cmd.arrival_ns > self._latched_until_ns:
                        self._hold_after_reflex = False
                    else:
                        usable = False
                if usable and cmd is not None and t0 - cmd.arrival_ns <= self.watchdog_ns:
                    stale, hold_q = False, None
                    ahead = min(_EXTRAPOLATE_S, max(0.0, (t0 - cmd.arrival_ns) * 1e-9))
                    target = np.minimum(np.maximum(cmd.q + cmd.dq * ahead, self._lo), self._hi)
                    target_v = np.asarray(cmd.dq)
                else:
                    if usable and not stale:
                        self._counts["stale_holds"] += 1
                        stale = True
                    if hold_q is None:
                        hold_q = ref.q.copy()
                    target = hold_q
            # hold_q is set on the first stopping tick, and _stop stays set for the rest of the loop
            q_d = ref.step(cast(FloatArray, target), target_v, dt)
            finish = stopping_since is not None and (ref.at_rest() or t0 - stopping_since > int(_STOP_TIMEOUT_S * 1e9))
            # ---- the command
            if impedance:
                assert tau_prev is not None
                qm = np.asarray(state.q, dtype=np.float64)
                dqm = np.asarray(state.dq, dtype=np.float64)
                coriolis = np.asarray(self._dyn.coriolis(state), dtype=np.float64)
                tau = kp * (q_d - qm) + kd * (ref.dq - dqm) + coriolis
                tau = np.clip(tau, tau_prev - dtau_max * dt, tau_prev + dtau_max * dt)
                tau = np.clip(tau, -_TAU_MAX, _TAU_MAX)
                tau_prev = tau
                out = bk.Torques([float(v) for v in tau])
            else:
                out = bk.JointPositions([float(v) for v in q_d])
            if finish:
                out.motion_finished = True
                ctrl.writeOnce(out)
                self._finished_cleanly = True
                self._publish(robot.read_once())
                return
            ctrl.writeOnce(out)
            self.meter.work(time.monotonic_ns() - t0)
            state, duration = ctrl.readOnce()

    @property
    def _motion_floor_ns(self) -> int:
        """Commands that arrived before the last recovery are not acted on."""
        return self._recovery_times[-1] if self._recovery_times else 0

    def _recover(self, err: Exception) -> bool:
        """After an aborted motion: count it, report it, recover; False when the loop must end."""
        cfg = self.config
        self._counts["reflexes"] += 1
        errors, state = "", None
        try:
            state = self._robot.read_once()
            errors = str(state.last_motion_errors)
        except Exception:  # noqa: BLE001 - the report matters more than the details
            pass
        text = f"{self.name}: reflex: {err}" + (f" (last motion errors: {errors})" if errors and errors != "[]" else "")
        self._latched, self._latched_until_ns = text, 2**62  # until the recovery is over
        if state is not None:
            self._publish(state)
        else:
            self._republish()
        if self._stop.is_set():
            return False
        now = time.monotonic_ns()
        window = int(cfg.recovery_window_s * 1e9)
        recent = [t for t in self._recovery_times if now - t < window]
        if not cfg.auto_recovery:
            self._set_permanent(f"{text}; automatic recovery is off: reconnect")
            return False
        if len(recent) >= cfg.max_recoveries:
            self._set_permanent(f"{text}; {len(recent)} recoveries within {cfg.recovery_window_s:g} s already: reconnect")
            return False
        try:
            self._robot.automatic_error_recovery()
        except Exception as rec_err:  # noqa: BLE001 - whatever it is, the robot is not usable
            self._counts["recovery_failures"] += 1
            self._set_permanent(f"{text}; automatic error recovery failed: {rec_err}")
            return False
        done = time.monotonic_ns()
        self._counts["recoveries"] += 1
        self._recovery_times.append(done)
        self._latched_until_ns = done + int(cfg.fault_latch_s * 1e9)
        self._hold_after_reflex = True
        try:
            self._publish(self._robot.read_once())
        except Exception:  # noqa: BLE001 - the next motion publishes anyway
            pass
        return True

    def _set_permanent(self, text: str) -> None:
        self._permanent = text
        self._republish()

    def _republish(self) -> None:
        """The last state again (same measurement time) with the fault as it stands now."""
        state = self._state
        if state is not None:
            self._store(
                FollowerState(state.t_ns, state.q, state.dq, state.gripper, state.ee_force, self._fault_now(time.monotonic_ns()))
            )

    def _fault_now(self, now: int) -> str | None:
        if self._permanent is not None:
            return self._permanent
        if self._latched is not None and now < self._latched_until_ns:
            return self._latched
        return None

    def _publish(self, state: Any) -> None:
        """Swap in an immutable snapshot of a robot state."""
        cfg = self.config
        f = external_force(state.O_F_ext_hat_K, sign=cfg.wrench_sign, deadband=cfg.force_deadband)
        worker = self._gripper
        g = worker.opening if worker is not None else (self._cmd.gripper if self._cmd is not None else 0.0)
        self._store(
            FollowerState(
                t_ns=self.clock.now_ns(),
                q=vec(state.q),
                dq=vec(state.dq),
                gripper=g,
                ee_force=vec(f),
                fault=self._fault_now(time.monotonic_ns()),
            )
        )

    # --------------------------------------------------- where commands come from, states go
    # The RT loop takes its command and hands over its state only through these two methods, so
    # that the RT process (drivers.franka.process) runs this same loop on shared memory instead.
    def _take_command(self) -> _Command | None:
        """The command the RT cycle acts on: the one ``command`` swapped in last."""
        return self._cmd

    def _store(self, state: FollowerState) -> None:
        """Make ``state`` the one ``read`` returns (an atomic reference swap)."""
        self._state = state
