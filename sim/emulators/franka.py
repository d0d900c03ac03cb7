"""A fake of the pylibfranka surface that :mod:`drivers.franka.robot` uses: a simulated Panda and Hand.

:class:`FakeFranka` stands where the ``pylibfranka`` module stands: it carries the same names
(``Robot``, ``Gripper``, ``JointPositions``, ``Torques``, ``ControllerMode``, ``RealtimeConfig``,
``RobotMode``, ``Duration``, ``Errors`` and the exception types) and behaves as the real library
does where the driver depends on it:

* ``Robot(address, realtime_config)`` connects (or raises ``NetworkException``; with
  ``kEnforce`` on a machine marked as having no real-time kernel it raises ``RealtimeException``).
* ``start_joint_position_control`` / ``start_torque_control`` return an active control whose
  ``readOnce()`` blocks until the robot's next 1 kHz cycle (a :class:`copilot.timing.PeriodicTimer`
  on the calling thread, as libfranka blocks on the robot's UDP packet) and returns the state and
  the time since the previous read; ``writeOnce()`` takes the command for that cycle.
* Joint dynamics: every joint is a unit of inertia ``inertia`` with viscous friction and a
  velocity-squared term that :meth:`FakeModel.coriolis` reports (so a torque controller that
  compensates it tracks better). In position mode the robot's internal joint impedance
  controller (stiffness from ``set_joint_impedance``, critically damped) pulls each joint to the
  commanded position; in torque mode the commanded torque drives it.
* The checks libfranka's robot makes on a command stream abort the motion with a
  ``ControlException`` at the next ``readOnce`` and leave the robot in ``RobotMode.Reflex``
  until ``automatic_error_recovery()``: a first position command away from the measured pose,
  commanded positions out of the joint limits, commanded velocity, acceleration or jerk above
  the Panda's limits (as finite differences over the cycles elapsed), a torque rate above
  1000 N m/s, non-finite values, an external force above the upper force threshold
  (``cartesian_reflex``), a reflex asked for with :meth:`FakeRobot.trigger_reflex` and one
  scheduled with ``reflexes``.
* ``connection_lost_at`` cuts the connection at a given robot cycle: ``readOnce`` raises
  ``NetworkException`` (libfranka's UDP timeout) and the robot stays unreachable.
* ``hold_gil``: ``readOnce`` waits for the cycle without releasing the GIL, as pylibfranka 0.21's
  bindings do (docs/hardware.md, "The GIL"), so tests can show what that does to other threads.
* The estimated external wrench is reported as libfranka reports it: the wrench the robot exerts
  on its environment, i.e. minus the force applied to the hand (``external_force``), in the base
  frame (``O_F_ext_hat_K``) and in the stiffness frame (``K_F_ext_hat_K``).
* ``Gripper`` moves its fingers at the commanded speed; ``move``, ``grasp`` and ``homing`` block
  for the travel time (``stop()`` from another thread interrupts them) and a grasp stops on an
  object of ``object_width`` between the fingers. ``gripper_hold_gil``: they block holding the GIL
  for the whole travel, as pylibfranka 0.21's bindings do (no other thread of that process runs,
  so nothing can interrupt them either).

The constructor takes only JSON values (lists for arrays) apart from ``fk``, so the RT process of
:mod:`drivers.franka.process` can build it from ``"sim.emulators.franka:FakeFranka"`` and keyword
arguments; ``reflexes``, ``connection_lost_at`` and ``recovery_failures`` script its faults there,
where a test cannot reach the object.

What the fake does not model: gravity (the robot compensates it), contact dynamics (an external
force is reported, it does not push the arm), the Cartesian interfaces and the dynamics model
beyond ``coriolis`` and ``gravity``.
"""

from __future__ import annotations

import ctypes
import enum
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TypeAlias

import numpy as np
from numpy.typing import ArrayLike, NDArray

from copilot.messages import now_ns
from copilot.timing import PeriodicTimer

__all__ = [
    "FakeFranka",
    "FakeRobot",
    "FakeActiveControl",
    "FakeModel",
    "FakeGripper",
    "FakeRobotState",
    "FakeGripperState",
    "PANDA_Q_MIN",
    "PANDA_Q_MAX",
    "PANDA_DQ_MAX",
    "PANDA_DDQ_MAX",
    "PANDA_DDDQ_MAX",
    "PANDA_DTAU_MAX",
]

FloatArray = NDArray[np.float64]

# The Panda's joint limits (Franka's datasheet) [rad], [rad/s], [rad/s^2], [rad/s^3], [N m/s].
PANDA_Q_MIN = (-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973)
PANDA_Q_MAX = (2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973)
PANDA_DQ_MAX = (2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61)
PANDA_DDQ_MAX = (15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0)
PANDA_DDDQ_MAX = (7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0)
PANDA_DTAU_MAX = 1000.0
_TAU_MAX = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)  # [N m]
_CYCLE_S = 0.001
# Calls through a PyDLL keep the GIL, as a pybind11 binding without gil_scoped_release does.
_GIL_HOLDING_LIBC = ctypes.PyDLL(None)
_START_POSE_TOL = 1e-3  # how far the first position command may be from the measured pose [rad]
_ERROR_NAMES = (
    "joint_position_limits_violation",
    "joint_velocity_violation",
    "joint_reflex",
    "cartesian_reflex",
    "joint_motion_generator_position_limits_violation",
    "joint_motion_generator_velocity_limits_violation",
    "joint_motion_generator_velocity_discontinuity",
    "joint_motion_generator_acceleration_discontinuity",
    "joint_position_motion_generator_start_pose_invalid",
    "controller_torque_discontinuity",
    "communication_constraints_violation",
    "power_limit_violation",
    "tau_j_range_violation",
    "instability_detected",
)


# ------------------------------------------------------------------ pylibfranka's exceptions
class FrankaException(Exception):
    """pylibfranka's ``FrankaException`` (not a RuntimeError, as in the real bindings)."""


class ControlException(RuntimeError):
    """A motion was aborted (a reflex, a rejected command stream)."""


class CommandException(RuntimeError):
    """A command was rejected (a setter, a gripper command, a failed recovery)."""


class NetworkException(RuntimeError):
    """The robot cannot be reached."""


class RealtimeException(RuntimeError):
    """Real-time scheduling was enforced on a machine without it."""


class InvalidOperationException(RuntimeError):
    """An operation that is not allowed now (reading while a motion owns the connection, ...)."""


# ------------------------------------------------------------------------- enums and values
class ControllerMode(enum.Enum):
    JointImpedance = 0
    CartesianImpedance = 1


class RealtimeConfig(enum.Enum):
    kEnforce = 0
    kIgnore = 1


class RobotMode(enum.Enum):
    Other = 0
    Idle = 1
    Move = 2
    Guiding = 3
    Reflex = 4
    UserStopped = 5
    AutomaticErrorRecovery = 6


class Duration:
    """A time span, read with ``to_sec()`` [s]."""

    def __init__(self, seconds: float = 0.0) -> None:
        self._s = float(seconds)

    def to_sec(self) -> float:
        return self._s

    def __repr__(self) -> str:
        return f"Duration({self._s})"


class Errors:
    """The robot's error flags: true when set; ``bool()`` says whether any is; ``str()`` lists them."""

    _active: tuple[str, ...]  # set in __init__

    def __init__(self, active: Sequence[str] = ()) -> None:
        unknown = set(active) - set(_ERROR_NAMES)
        if unknown:
            raise ValueError(f"unknown error flags {sorted(unknown)}; known: {', '.join(_ERROR_NAMES)}")
        object.__setattr__(self, "_active", tuple(active))

    def __getattr__(self, name: str) -> bool:
        if name in _ERROR_NAMES:
            return name in self._active
        raise AttributeError(name)

    def __bool__(self) -> bool:
        return bool(self._active)

    def __str__(self) -> str:
        return "[" + ", ".join(f'"{n}"' for n in self._active) + "]"


class JointPositions:
    """A joint position command: ``q`` (7,) [rad]; ``motion_finished`` ends the motion."""

    def __init__(self, q: Sequence[float]) -> None:
        self.q = _seven(q, "JointPositions")
        self.motion_finished = False


class Torques:
    """A joint torque command: ``tau_J`` (7,) [N m]; ``motion_finished`` ends the motion."""

    def __init__(self, tau_J: Sequence[float]) -> None:  # noqa: N803 - pylibfranka's name
        self.tau_J = _seven(tau_J, "Torques")
        self.motion_finished = False


def _seven(values: Sequence[float], what: str) -> list[float]:
    out = [float(v) for v in values]
    if len(out) != 7:
        raise TypeError(f"{what}: expected 7 values, got {len(out)}")
    return out


@dataclass
class FakeRobotState:
    """The fields of pylibfranka's ``RobotState`` that a driver reads (lists, column-major 4x4).

    Attributes:
        q, dq: (7,) measured joint positions [rad] and velocities [rad/s].
        q_d, dq_d: (7,) the last commanded joint positions and velocities.
        tau_J: (7,) joint torques [N m] (the commanded ones in torque mode).
        O_T_EE: (16,) end-effector pose in the base frame, column-major.
        EE_T_K: (16,) stiffness frame in the end-effector frame, column-major.
        O_F_ext_hat_K: (6,) estimated external wrench, base frame [N, N m].
        K_F_ext_hat_K: (6,) the same in the stiffness frame [N, N m].
        robot_mode: the robot's mode.
        current_errors, last_motion_errors: error flags now and of the last aborted motion.
        time: the robot's clock.
        control_command_success_rate: share of the last cycles that got a command [-].
    """

    q: list[float]
    dq: list[float]
    q_d: list[float]
    dq_d: list[float]
    tau_J: list[float]
    O_T_EE: list[float]
    EE_T_K: list[float]
    O_F_ext_hat_K: list[float]
    K_F_ext_hat_K: list[float]
    robot_mode: RobotMode
    current_errors: Errors
    last_motion_errors: Errors
    time: Duration
    control_command_success_rate: float = 1.0


@dataclass
class FakeGripperState:
    """pylibfranka's ``GripperState``: ``width``, ``max_width`` [m], ``is_grasped``, ``temperature`` [deg C]."""

    width: float
    max_width: float
    is_grasped: bool
    temperature: int
    time: Duration


def _sleep_holding_the_gil(seconds: float) -> None:
    """Sleep without letting go of the GIL: one call through a PyDLL, so no other thread of this
    process runs meanwhile (a loop only to finish a sleep that a signal cut short)."""
    end = time.monotonic_ns() + int(seconds * 1e9)
    while (left := end - time.monotonic_ns()) > 0:
        _GIL_HOLDING_LIBC.usleep(ctypes.c_uint(left // 1000 + 1))


def _column_major(T: FloatArray) -> list[float]:
    # tolist() rather than a copy of the transposed view: numpy releases the GIL in such copies,
    # and hold_gil must hold it through a whole readOnce.
    return [float(v) for column in np.asarray(T, dtype=np.float64).reshape(4, 4).T.tolist() for v in column]


# A hand pointing down (the Panda's usual pose): the stiffness frame is then not the base frame.
_DEFAULT_EE = np.array([[1.0, 0.0, 0.0, 0.5], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.4], [0.0, 0.0, 0.0, 1.0]])


@dataclass
class _Arm:
    """The simulated arm's physical state, shared by the robot and its active control."""

    q: FloatArray
    dq: FloatArray
    q_d: FloatArray
    dq_d: FloatArray
    ddq_d: FloatArray
    tau: FloatArray
    mode: RobotMode = RobotMode.Idle
    current: tuple[str, ...] = ()
    last_motion: tuple[str, ...] = ()
    t_s: float = 0.0
    missed: int = 0
    cycles: int = 0
    history: list[str] = field(default_factory=list)


class FakeFranka:
    """The fake ``pylibfranka`` module: pass it as the Franka driver's ``backend``.

    Args:
        q0: (7,) initial joint positions [rad].
        fk: end-effector pose (4, 4) in the base frame from joint positions, for ``O_T_EE`` and the
            stiffness-frame wrench; default: a fixed pose with the hand pointing down.
        reachable: False: the robot does not answer (``Robot()`` and ``Gripper()`` raise).
        realtime_kernel: False: ``RealtimeConfig.kEnforce`` raises ``RealtimeException``.
        inertia: each joint's inertia [kg m^2].
        friction: viscous friction [N m s/rad].
        coriolis_gain: the velocity-squared term ``c = gain * dq * |dq|`` [N m s^2/rad^2].
        gripper_max_width: the Hand's opening [m]; object_width: an object between the fingers [m].
        recovery_time_s: how long ``automatic_error_recovery`` blocks [s].
        reflexes: ``(cycle, error)`` pairs: the running motion aborts with ``error`` (a name of
            :class:`Errors`) at the first read at or after robot cycle ``cycle`` (cycles count
            1 ms periods of motion since the arm was created, across motions).
        connection_lost_at: from this robot cycle on the robot does not answer (``readOnce``
            raises ``NetworkException``, so do later ``Robot()`` and ``read_once``); None: never.
        recovery_failures: the first this many ``automatic_error_recovery`` calls fail.
        hold_gil: ``readOnce`` waits for the next cycle holding the GIL (pylibfranka 0.21's
            behaviour) instead of releasing it.
        gripper_hold_gil: the Hand's ``move``, ``grasp`` and ``homing`` hold the GIL while the
            fingers travel (pylibfranka 0.21's behaviour) instead of releasing it.

    Attributes (set by a test while the driver runs):
        external_force: (3,) force the environment applies to the hand, base frame [N].
        recovery_failures: the next this many ``automatic_error_recovery`` calls fail.
        robot, gripper: the last robot and gripper the driver connected.
    """

    FrankaException = FrankaException
    ControlException = ControlException
    CommandException = CommandException
    NetworkException = NetworkException
    RealtimeException = RealtimeException
    InvalidOperationException = InvalidOperationException
    ControllerMode = ControllerMode
    RealtimeConfig: TypeAlias = RealtimeConfig  # also the type of Robot()'s realtime_config
    RobotMode = RobotMode
    Duration = Duration
    Errors = Errors
    JointPositions = JointPositions
    Torques = Torques
    __version__ = "fake"

    def __init__(
        self,
        q0: ArrayLike = (0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785),
        *,
        fk: Callable[[FloatArray], FloatArray] | None = None,
        reachable: bool = True,
        realtime_kernel: bool = True,
        inertia: float = 0.5,
        friction: float = 2.0,
        coriolis_gain: float = 0.5,
        gripper_max_width: float = 0.08,
        object_width: float | None = None,
        recovery_time_s: float = 0.05,
        reflexes: Sequence[Sequence[int | str]] = (),
        connection_lost_at: int | None = None,
        recovery_failures: int = 0,
        hold_gil: bool = False,
        gripper_hold_gil: bool = False,
    ) -> None:
        q = np.asarray(q0, dtype=np.float64)
        if q.shape != (7,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q0 must be 7 finite joint positions [rad], got {q0!r}")
        schedule = sorted((int(at), str(error)) for at, error in reflexes)
        for _, error in schedule:
            Errors((error,))  # validates the name
        self.q0 = q
        self.fk = fk
        self.reachable = reachable
        self.realtime_kernel = realtime_kernel
        self.inertia = float(inertia)
        self.friction = float(friction)
        self.coriolis_gain = float(coriolis_gain)
        self.gripper_max_width = float(gripper_max_width)
        self.object_width = object_width
        self.recovery_time_s = float(recovery_time_s)
        self.reflexes = schedule
        self.connection_lost_at = None if connection_lost_at is None else int(connection_lost_at)
        self.hold_gil = bool(hold_gil)
        self.gripper_hold_gil = bool(gripper_hold_gil)
        self.external_force = np.zeros(3)
        self.recovery_failures = int(recovery_failures)
        self.robot: FakeRobot | None = None
        self.gripper: FakeGripper | None = None
        self._arm: _Arm | None = None

    def Robot(self, robot_ip_address: str, realtime_config: RealtimeConfig = RealtimeConfig.kEnforce) -> FakeRobot:  # noqa: N802
        """Connect to the (fake) robot; the arm's state persists across connections."""
        if not self.reachable:
            raise NetworkException(f"libfranka: Connection to FCI refused ({robot_ip_address})")
        if realtime_config == RealtimeConfig.kEnforce and not self.realtime_kernel:
            raise RealtimeException("libfranka: Running kernel does not have realtime capabilities.")
        if self._arm is None:
            z = np.zeros(7)
            self._arm = _Arm(self.q0.copy(), z.copy(), self.q0.copy(), z.copy(), z.copy(), z.copy())
        self.robot = FakeRobot(self, self._arm, robot_ip_address)
        return self.robot

    def Gripper(self, franka_address: str) -> FakeGripper:  # noqa: N802
        """Connect to the (fake) Hand."""
        if not self.reachable:
            raise NetworkException(f"libfranka gripper: Connection refused ({franka_address})")
        if self.gripper is None:
            self.gripper = FakeGripper(self)
        return self.gripper


class FakeModel:
    """The dynamics model: the fake arm's velocity-squared term and zero gravity."""

    def __init__(self, sim: FakeFranka) -> None:
        self._sim = sim

    def coriolis(self, robot_state: FakeRobotState) -> list[float]:
        dq = np.asarray(robot_state.dq, dtype=np.float64)
        return [float(v) for v in self._sim.coriolis_gain * dq * np.abs(dq)]

    def gravity(self, robot_state: FakeRobotState) -> list[float]:
        return [0.0] * 7


class FakeRobot:
    """The fake ``pylibfranka.Robot`` (made by :meth:`FakeFranka.Robot`)."""

    def __init__(self, sim: FakeFranka, arm: _Arm, address: str) -> None:
        self._sim = sim
        self._arm = arm
        self.address = address
        self._lock = threading.Lock()
        self.collision_behavior: tuple[list[float], list[float], list[float], list[float]] | None = None
        self.joint_impedance = np.array([3000.0, 3000.0, 3000.0, 2500.0, 2500.0, 2000.0, 2000.0])
        self.active: FakeActiveControl | None = None
        self.recoveries = 0
        self._reflex_request: str | None = None

    # ---------------------------------------------------------------- pylibfranka's Robot API
    def set_collision_behavior(
        self,
        lower_torque_thresholds: Sequence[float],
        upper_torque_thresholds: Sequence[float],
        lower_force_thresholds: Sequence[float],
        upper_force_thresholds: Sequence[float],
    ) -> None:
        sizes = [
            len(lower_torque_thresholds),
            len(upper_torque_thresholds),
            len(lower_force_thresholds),
            len(upper_force_thresholds),
        ]
        if sizes != [7, 7, 6, 6]:
            raise TypeError(f"set_collision_behavior: expected 7, 7, 6 and 6 values, got {sizes}")
        self._require_idle("set_collision_behavior")
        self.collision_behavior = tuple(  # type: ignore[assignment]
            [float(v) for v in x]
            for x in (lower_torque_thresholds, upper_torque_thresholds, lower_force_thresholds, upper_force_thresholds)
        )

    def set_joint_impedance(self, K_theta: Sequence[float]) -> None:  # noqa: N803 - pylibfranka's name
        k = np.asarray(_seven(K_theta, "set_joint_impedance"))
        if np.any(k <= 0) or not np.all(np.isfinite(k)):
            raise CommandException(f"libfranka: Set Joint Impedance command rejected: {k}")
        self._require_idle("set_joint_impedance")
        self.joint_impedance = k

    def read_once(self) -> FakeRobotState:
        if not self._sim.reachable:
            raise NetworkException("libfranka: UDP receive: Timeout")
        if self.active is not None:
            raise InvalidOperationException("libfranka: readOnce not allowed while a motion is running")
        with self._lock:
            return self._state()

    def load_model(self) -> FakeModel:
        return FakeModel(self._sim)

    def start_joint_position_control(self, control_type: ControllerMode) -> FakeActiveControl:
        if control_type != ControllerMode.JointImpedance:
            raise CommandException("fake: only ControllerMode.JointImpedance is simulated")
        return self._start("position")

    def start_torque_control(self) -> FakeActiveControl:
        return self._start("torque")

    def automatic_error_recovery(self) -> None:
        self._require_idle("automatic_error_recovery")
        arm = self._arm
        with self._lock:
            arm.mode = RobotMode.AutomaticErrorRecovery
        threading.Event().wait(self._sim.recovery_time_s)  # the robot takes its time
        with self._lock:
            if self._sim.recovery_failures > 0:
                self._sim.recovery_failures -= 1
                arm.mode = RobotMode.Reflex
                raise CommandException(
                    "libfranka: Automatic Error Recovery command rejected: command not possible in the current mode"
                )
            arm.current = ()
            arm.mode = RobotMode.Idle
            self.recoveries += 1

    def stop(self) -> None:
        active = self.active
        if active is not None:
            active._abort("user stop")  # noqa: SLF001 - the robot owns its active control

    # ------------------------------------------------------------- controls for the tests
    def trigger_reflex(self, error: str = "joint_reflex") -> None:
        """Make the robot abort the running motion with a reflex at its next cycle."""
        Errors((error,))  # validates the name
        self._reflex_request = error

    @property
    def mode(self) -> RobotMode:
        return self._arm.mode

    @property
    def q(self) -> FloatArray:
        return self._arm.q.copy()

    @property
    def history(self) -> list[str]:
        """The robot's log: motions started and finished, reflexes and recoveries."""
        return list(self._arm.history)

    # ------------------------------------------------------------------------ internals
    def _require_idle(self, what: str) -> None:
        if self.active is not None:
            raise InvalidOperationException(f"libfranka: {what} not allowed while a motion is running")

    def _start(self, kind: str) -> FakeActiveControl:
        arm = self._arm
        if self.active is not None:
            raise InvalidOperationException("libfranka: a motion is already running")
        if arm.mode is RobotMode.Reflex or arm.current:
            raise ControlException(
                f"libfranka: Move command rejected: command not possible in the current mode ({arm.mode.name})! {Errors(arm.current)}"
            )
        with self._lock:
            arm.q_d = arm.q.copy()
            arm.dq_d = np.zeros(7)
            arm.ddq_d = np.zeros(7)
            arm.tau = np.zeros(7)
            arm.mode = RobotMode.Move
            arm.history.append(f"start {kind}")
        self.active = FakeActiveControl(self, kind)
        return self.active

    def _finish(self, control: FakeActiveControl, errors: tuple[str, ...]) -> None:
        arm = self._arm
        with self._lock:
            arm.dq = np.zeros(7)  # the brakes (a reflex) or the idle controller hold the arm
            if errors:
                arm.mode = RobotMode.Reflex
                arm.current = errors
                arm.last_motion = errors
                arm.history.append("reflex " + ",".join(errors))
            else:
                arm.mode = RobotMode.Idle
                arm.history.append(f"finish {control.kind}")
        if self.active is control:
            self.active = None

    def _state(self) -> FakeRobotState:
        arm, sim = self._arm, self._sim
        T = sim.fk(arm.q) if sim.fk is not None else _DEFAULT_EE
        T = np.asarray(T, dtype=np.float64).reshape(4, 4)
        f_on_hand = np.asarray(sim.external_force, dtype=np.float64)
        wrench_o = np.concatenate([-f_on_hand, np.zeros(3)])  # libfranka: what the robot exerts
        R = T[:3, :3]  # EE_T_K is the identity
        wrench_k = np.concatenate([R.T @ wrench_o[:3], R.T @ wrench_o[3:]])
        success = 1.0 - min(1.0, arm.missed / max(1, arm.cycles))
        return FakeRobotState(
            q=[float(v) for v in arm.q],
            dq=[float(v) for v in arm.dq],
            q_d=[float(v) for v in arm.q_d],
            dq_d=[float(v) for v in arm.dq_d],
            tau_J=[float(v) for v in arm.tau],
            O_T_EE=_column_major(T),
            EE_T_K=_column_major(np.eye(4)),
            O_F_ext_hat_K=[float(v) for v in wrench_o],
            K_F_ext_hat_K=[float(v) for v in wrench_k],
            robot_mode=arm.mode,
            current_errors=Errors(arm.current),
            last_motion_errors=Errors(arm.last_motion),
            time=Duration(arm.t_s),
            control_command_success_rate=success,
        )


class FakeActiveControl:
    """The fake ``ActiveControlBase``: the external control loop of one motion."""

    def __init__(self, robot: FakeRobot, kind: str) -> None:
        self._robot = robot
        self.kind = kind
        self._timer: PeriodicTimer | None = PeriodicTimer(_CYCLE_S)
        self._next_ns: int | None = None  # the next tick when waiting with the GIL held [ns]
        self._first_read = True
        self._written = True  # nothing owed before the first read
        self._first_command = True
        self._command: list[float] | None = None
        self._since_command = 1  # cycles elapsed since the command being checked
        self._pending_error: str | None = None
        self._aborted: str | None = None
        self._finished = False
        self.reads = 0
        self.writes = 0

    def readOnce(self) -> tuple[FakeRobotState, Duration]:  # noqa: N802 - pylibfranka's name
        if self._finished:
            raise InvalidOperationException("libfranka: the motion has finished; start a new one")
        robot, arm, sim = self._robot, self._robot._arm, self._robot._sim  # noqa: SLF001
        assert self._timer is not None
        elapsed = self._wait_holding_the_gil(self._timer) if sim.hold_gil else self._timer.wait()
        if self._first_read:
            self._first_read, elapsed = False, 0
        elif not self._written:
            arm.missed += elapsed
        self._written = False
        self.reads += 1
        lost = sim.connection_lost_at
        if lost is not None and arm.cycles + elapsed >= lost:
            self._lose_connection()
            raise NetworkException("libfranka: UDP receive: Timeout")
        errors = self._errors_now(sim, arm.cycles + elapsed)
        if errors:
            self._end(errors)
            raise ControlException(f"libfranka: Move command aborted: motion aborted by reflex! {Errors(errors)}")
        with robot._lock:  # noqa: SLF001
            for _ in range(elapsed):
                self._step(arm, sim)
            arm.t_s += elapsed * _CYCLE_S
            arm.cycles += elapsed
            self._since_command += elapsed
            state = robot._state()  # noqa: SLF001
        return state, Duration(elapsed * _CYCLE_S)

    def writeOnce(self, command: JointPositions | Torques) -> None:  # noqa: N802 - pylibfranka's name
        if self._finished:
            raise InvalidOperationException("libfranka: the motion has finished; start a new one")
        want = JointPositions if self.kind == "position" else Torques
        if not isinstance(command, want):
            raise ControlException(f"libfranka: wrong writeOnce method called: this motion takes {want.__name__}")
        arm = self._robot._arm  # noqa: SLF001
        self.writes += 1
        self._written = True
        values = command.q if isinstance(command, JointPositions) else command.tau_J
        if not all(math.isfinite(v) for v in values):
            self._pending_error = self._pending_error or "instability_detected"
        elif isinstance(command, JointPositions):
            self._check_positions(arm, np.asarray(values))
        else:
            self._check_torques(arm, np.asarray(values))
        if self._pending_error is None:
            self._command = list(values)
            self._since_command = 0
        if command.motion_finished and self._pending_error is None:
            # The robot stops the motion where the last command is: it must be at rest there.
            if self.kind == "position" and np.any(np.abs(arm.dq_d) / _CYCLE_S > np.asarray(PANDA_DDQ_MAX)):
                self._end(("joint_motion_generator_velocity_discontinuity",))
                raise ControlException(
                    'libfranka: Move command aborted: motion finished while moving! ["joint_motion_generator_velocity_discontinuity"]'
                )
            self._end(())

    # ------------------------------------------------------------------------ internals
    def _errors_now(self, sim: FakeFranka, cycle: int) -> tuple[str, ...]:
        if self._aborted is not None:
            return ("joint_reflex",)
        robot = self._robot
        request, robot._reflex_request = robot._reflex_request, None  # noqa: SLF001
        errors = [e for e in (self._pending_error, request) if e]
        while sim.reflexes and sim.reflexes[0][0] <= cycle:
            errors.append(sim.reflexes.pop(0)[1])
        upper = robot.collision_behavior[3] if robot.collision_behavior else [20.0, 20.0, 20.0, 25.0, 25.0, 25.0]
        if np.any(np.abs(np.asarray(sim.external_force, dtype=np.float64)) > np.asarray(upper[:3])):
            errors.append("cartesian_reflex")
        return tuple(dict.fromkeys(errors))

    def _wait_holding_the_gil(self, timer: PeriodicTimer) -> int:
        """``timer.wait()`` on the same grid, but without releasing the GIL anywhere (no system
        call through Python), as pylibfranka's readOnce; returns the periods elapsed."""
        p = timer.period_ns
        if self._next_ns is None:
            self._next_ns = timer.start_ns
        now = time.monotonic_ns()
        if now < self._next_ns:
            _GIL_HOLDING_LIBC.usleep(ctypes.c_uint((self._next_ns - now) // 1000 + 1))
            now = time.monotonic_ns()
        elapsed = 1 + max(0, (now - self._next_ns) // p)
        self._next_ns += elapsed * p
        return int(elapsed)

    def _abort(self, why: str) -> None:
        self._aborted = why

    def _lose_connection(self) -> None:
        """The robot stops answering: the motion is gone, and so is the robot until it is reachable."""
        robot = self._robot
        robot._sim.reachable = False  # noqa: SLF001
        self._finished = True
        if self._timer is not None:
            self._timer.close()
            self._timer = None
        with robot._lock:  # noqa: SLF001
            robot._arm.mode = RobotMode.Other  # noqa: SLF001
            robot._arm.history.append("connection lost")  # noqa: SLF001
        if robot.active is self:
            robot.active = None

    def _end(self, errors: tuple[str, ...]) -> None:
        self._finished = True
        if self._timer is not None:
            self._timer.close()
            self._timer = None
        self._robot._finish(self, errors)  # noqa: SLF001

    def _check_positions(self, arm: _Arm, q_c: FloatArray) -> None:
        if self._first_command:
            self._first_command = False
            if np.max(np.abs(q_c - arm.q)) > _START_POSE_TOL:
                self._pending_error = "joint_position_motion_generator_start_pose_invalid"
                return
        if np.any(q_c < np.asarray(PANDA_Q_MIN)) or np.any(q_c > np.asarray(PANDA_Q_MAX)):
            self._pending_error = "joint_motion_generator_position_limits_violation"
            return
        dt = max(1, self._since_command) * _CYCLE_S
        dq = (q_c - arm.q_d) / dt
        ddq = (dq - arm.dq_d) / dt
        jerk = (ddq - arm.ddq_d) / dt
        if np.any(np.abs(dq) > np.asarray(PANDA_DQ_MAX)):
            self._pending_error = "joint_motion_generator_velocity_limits_violation"
        elif np.any(np.abs(ddq) > np.asarray(PANDA_DDQ_MAX)):
            self._pending_error = "joint_motion_generator_velocity_discontinuity"
        elif np.any(np.abs(jerk) > np.asarray(PANDA_DDDQ_MAX)):
            self._pending_error = "joint_motion_generator_acceleration_discontinuity"
        else:
            arm.q_d, arm.dq_d, arm.ddq_d = q_c.copy(), dq, ddq

    def _check_torques(self, arm: _Arm, tau: FloatArray) -> None:
        dt = max(1, self._since_command) * _CYCLE_S
        if np.any(np.abs(tau - arm.tau) / dt > PANDA_DTAU_MAX):
            self._pending_error = "controller_torque_discontinuity"
        elif np.any(np.abs(tau) > np.asarray(_TAU_MAX)):
            self._pending_error = "tau_j_range_violation"
        else:
            arm.tau = tau.copy()

    def _step(self, arm: _Arm, sim: FakeFranka) -> None:
        """One 1 ms step of the joint dynamics (semi-implicit Euler)."""
        c = sim.coriolis_gain * arm.dq * np.abs(arm.dq)
        if self.kind == "position":
            k = self._robot.joint_impedance
            d = 2.0 * np.sqrt(k * sim.inertia)  # critically damped internal controller
            tau = k * (arm.q_d - arm.q) + d * (arm.dq_d - arm.dq) + c  # it compensates c itself
            arm.tau = tau
        else:
            tau = arm.tau
        ddq = (tau - c - sim.friction * arm.dq) / sim.inertia
        arm.dq = arm.dq + ddq * _CYCLE_S
        arm.q = arm.q + arm.dq * _CYCLE_S
        if np.any(arm.q < np.asarray(PANDA_Q_MIN)) or np.any(arm.q > np.asarray(PANDA_Q_MAX)):
            arm.q = np.clip(arm.q, PANDA_Q_MIN, PANDA_Q_MAX)
            self._pending_error = self._pending_error or "joint_position_limits_violation"


class FakeGripper:
    """The fake ``pylibfranka.Gripper``: fingers that move at the commanded speed."""

    def __init__(self, sim: FakeFranka) -> None:
        self._sim = sim
        self.max_width = sim.gripper_max_width
        self._lock = threading.Lock()
        self._from = self.max_width
        self._to = self.max_width
        self._t0 = 0.0
        self._t1 = 0.0
        self._grasped = False
        self._interrupt = threading.Event()
        self.calls: list[tuple[str, float]] = []

    # ---------------------------------------------------------------- pylibfranka's Gripper API
    def homing(self) -> bool:
        self.calls.append(("homing", self.max_width))
        return self._travel(self.max_width, 0.1, grasp=None)

    def move(self, width: float, speed: float) -> bool:
        self._check(width, speed)
        self.calls.append(("move", float(width)))
        return self._travel(float(width), float(speed), grasp=None)

    def grasp(self, width: float, speed: float, force: float, epsilon_inner: float = 0.005, epsilon_outer: float = 0.005) -> bool:
        self._check(width, speed)
        if not force > 0:
            raise CommandException(f"libfranka gripper: grasp force must be > 0, got {force}")
        self.calls.append(("grasp", float(width)))
        return self._travel(float(width), float(speed), grasp=(float(width) - epsilon_inner, float(width) + epsilon_outer))

    def read_once(self) -> FakeGripperState:
        with self._lock:
            w = self._width_now()
            return FakeGripperState(w, self.max_width, self._grasped, 30, Duration(now_ns() * 1e-9))

    def stop(self) -> bool:
        self._interrupt.set()
        return True

    def server_version(self) -> int:
        return 3

    # ------------------------------------------------------------------------ internals
    def _check(self, width: float, speed: float) -> None:
        if not (0.0 <= width <= self.max_width + 1e-9) or not speed > 0:
            raise CommandException(
                f"libfranka gripper: command rejected: width {width} must be in [0, {self.max_width}] m, speed {speed} > 0"
            )

    def _width_now(self) -> float:
        t = now_ns() * 1e-9
        if t >= self._t1 or self._t1 <= self._t0:
            return self._to
        s = (t - self._t0) / (self._t1 - self._t0)
        return self._from + s * (self._to - self._from)

    def _travel(self, target: float, speed: float, grasp: tuple[float, float] | None) -> bool:
        with self._lock:
            start = self._width_now()
            stop_at = target
            obj = self._sim.object_width
            if grasp is not None and obj is not None and target < obj <= start:
                stop_at = obj  # the fingers close on the object
            t0 = now_ns() * 1e-9
            self._from, self._to, self._t0 = start, stop_at, t0
            self._t1 = t0 + abs(stop_at - start) / speed
            self._grasped = False
            self._interrupt.clear()
        travel = max(0.0, self._t1 - t0)
        if self._sim.gripper_hold_gil:
            _sleep_holding_the_gil(travel)
            interrupted = self._interrupt.is_set()
        else:
            interrupted = self._interrupt.wait(travel)
        with self._lock:
            if interrupted:
                w = self._width_now()
                self._from = self._to = w
                self._t1 = self._t0
                return False
            if grasp is not None:
                self._grasped = grasp[0] <= stop_at <= grasp[1]
                return self._grasped
            return True
