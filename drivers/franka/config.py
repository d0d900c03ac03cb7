"""The Franka driver's settings: the ``[follower.franka]`` table (named in the core's
``copilot.config.FOLLOWER_SECTIONS``, validated when the configuration is loaded)."""

from __future__ import annotations

from dataclasses import dataclass

from copilot.checks import nonneg, positive, vector
from copilot.config import DeviceSection
from copilot.errors import ConfigError

__all__ = ["FrankaConfig"]


@dataclass(frozen=True, kw_only=True)
class FrankaConfig(DeviceSection):
    """A Franka arm (Panda, FR3) through libfranka's FCI: the ``[follower.franka]`` table.

    Attributes:
        ip: the robot's FCI address on the Control's network (e.g. "172.16.0.2"); required when
            ``follower.driver = "franka"``.
        control_mode: "position": joint positions streamed to the robot's internal joint impedance
            controller (stiffness ``joint_impedance``); "impedance": joint torques from the driver's
            joint impedance law (``kp``, ``kd``, Coriolis compensated; the robot compensates gravity).
        realtime: libfranka refuses to run without a real-time kernel; False only for a first test.
        rt_process: run libfranka's 1 kHz loop in a process of its own, exchanging command and state
            through shared memory (pylibfranka 0.21 holds the GIL in readOnce, so an RT thread
            starves the event loop); False: an RT thread in the controller's process.
        lower_torque_thresholds: (7,) joint torques above which contact is flagged [N m].
        upper_torque_thresholds: (7,) joint torques above which the collision reflex stops the arm [N m].
        lower_force_thresholds: (6,) end-effector wrench contact thresholds [N, N, N, N m, N m, N m].
        upper_force_thresholds: (6,) end-effector wrench reflex thresholds [N, N, N, N m, N m, N m].
        joint_impedance: (7,) stiffness of the robot's internal controller in position mode [N m/rad].
        kp: (7,) stiffness of the driver's impedance law [N m/rad].
        kd: (7,) damping of the driver's impedance law [N m s/rad].
        max_velocity: (7,) speed limit of the driver's 1 kHz reference [rad/s].
        max_acceleration: (7,) acceleration limit of that reference [rad/s^2].
        max_jerk: (7,) jerk limit of that reference [rad/s^3]; the robot aborts a motion whose
            commands jump (velocity or acceleration discontinuities).
        max_torque_rate: torque change limit of the impedance law [N m/s] (the robot allows 1000).
        joint_margin: distance every command keeps from the URDF joint limits [rad].
        force_deadband: external force magnitude reported as zero (the estimate's offset) [N].
        wrench_sign: -1 or 1; libfranka reports the wrench the robot exerts on its environment, and
            -1 turns it into the force acting on the hand (check it at the first power-on).
        gripper: a Franka Hand is attached and driven by the gripper command.
        gripper_process: run the Hand's blocking calls (move, grasp, homing) in a process of their
            own, exchanging goal and width through shared memory (pylibfranka 0.21 holds the GIL in
            them, so beside the RT loop they would stall it for a whole finger move); needs a
            backend by name (a backend object can only live in this process and gets a worker
            thread). False: a worker thread beside the RT loop, for bindings that release the GIL.
        gripper_homing: home the hand on connect (its fingers move to calibrate).
        gripper_speed: finger speed of moves and grasps [m/s].
        grasp_force: force of a grasp [N].
        grasp_threshold: a gripper command at or above this grasps instead of moving [-].
        gripper_deadband: change of the gripper command that starts a new move [-].
        auto_recovery: recover automatically after a reflex (the fault is still reported, so the
            controller holds until the operator resumes).
        max_recoveries: recoveries allowed within ``recovery_window_s``; one more is a permanent
            fault that only a reconnect clears.
        recovery_window_s: the window of ``max_recoveries`` [s].
        fault_latch_s: how long a recovered fault stays on the state, so the controller sees it [s].
    """

    ip: str = ""
    control_mode: str = "position"
    realtime: bool = True
    rt_process: bool = True
    lower_torque_thresholds: tuple[float, ...] = (20.0, 20.0, 18.0, 18.0, 16.0, 14.0, 12.0)
    upper_torque_thresholds: tuple[float, ...] = (40.0, 40.0, 36.0, 36.0, 32.0, 28.0, 24.0)
    lower_force_thresholds: tuple[float, ...] = (20.0, 20.0, 20.0, 25.0, 25.0, 25.0)
    upper_force_thresholds: tuple[float, ...] = (40.0, 40.0, 40.0, 50.0, 50.0, 50.0)
    joint_impedance: tuple[float, ...] = (3000.0, 3000.0, 3000.0, 2500.0, 2500.0, 2000.0, 2000.0)
    kp: tuple[float, ...] = (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0)
    kd: tuple[float, ...] = (50.0, 50.0, 50.0, 20.0, 20.0, 20.0, 10.0)
    max_velocity: tuple[float, ...] = (2.0, 2.0, 2.0, 2.0, 2.5, 2.5, 2.5)
    max_acceleration: tuple[float, ...] = (10.0, 5.0, 6.5, 8.0, 10.0, 13.0, 13.0)
    max_jerk: tuple[float, ...] = (5000.0, 2500.0, 3300.0, 4100.0, 5000.0, 6600.0, 6600.0)
    max_torque_rate: float = 800.0
    joint_margin: float = 0.01
    force_deadband: float = 1.0
    wrench_sign: int = -1
    gripper: bool = True
    gripper_process: bool = True
    gripper_homing: bool = False
    gripper_speed: float = 0.1
    grasp_force: float = 40.0
    grasp_threshold: float = 0.9
    gripper_deadband: float = 0.05
    auto_recovery: bool = True
    max_recoveries: int = 3
    recovery_window_s: float = 60.0
    fault_latch_s: float = 0.5

    def __post_init__(self) -> None:
        if not isinstance(self.ip, str):
            raise ConfigError(f"ip: must be a string (the robot's FCI address), got {self.ip!r}")
        if self.control_mode not in ("position", "impedance"):
            raise ConfigError(f"control_mode: must be one of position, impedance; got {self.control_mode!r}")
        for name in ("realtime", "rt_process", "gripper", "gripper_process", "gripper_homing", "auto_recovery"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name}: must be true or false, got {getattr(self, name)!r}")
        for name, n in (
            ("lower_torque_thresholds", 7),
            ("upper_torque_thresholds", 7),
            ("lower_force_thresholds", 6),
            ("upper_force_thresholds", 6),
            ("joint_impedance", 7),
            ("kp", 7),
            ("kd", 7),
            ("max_velocity", 7),
            ("max_acceleration", 7),
            ("max_jerk", 7),
        ):
            value = getattr(self, name)
            vector(name, value, n)
            if name != "kd" and min(value) <= 0:
                raise ConfigError(f"{name}: every value must be > 0, got {value!r}")
            if name == "kd" and min(value) < 0:
                raise ConfigError(f"{name}: every value must be >= 0, got {value!r}")
        for kind in ("torque", "force"):
            lo, hi = getattr(self, f"lower_{kind}_thresholds"), getattr(self, f"upper_{kind}_thresholds")
            if any(h < low for low, h in zip(lo, hi)):
                raise ConfigError(f"upper_{kind}_thresholds: must not be below lower_{kind}_thresholds {lo}, got {hi}")
        positive("max_torque_rate", self.max_torque_rate)
        if self.max_torque_rate > 1000.0:
            raise ConfigError(f"max_torque_rate: the robot allows at most 1000 N m/s, got {self.max_torque_rate!r}")
        nonneg("joint_margin", self.joint_margin)
        nonneg("force_deadband", self.force_deadband)
        if self.wrench_sign not in (-1, 1) or isinstance(self.wrench_sign, bool):
            raise ConfigError(f"wrench_sign: must be -1 or 1, got {self.wrench_sign!r}")
        positive("gripper_speed", self.gripper_speed)
        positive("grasp_force", self.grasp_force)
        if not 0.0 < self.grasp_threshold <= 1.0:
            raise ConfigError(f"grasp_threshold: must be in (0, 1], got {self.grasp_threshold!r}")
        if not 0.0 <= self.gripper_deadband < 1.0:
            raise ConfigError(f"gripper_deadband: must be in [0, 1), got {self.gripper_deadband!r}")
        if not (isinstance(self.max_recoveries, int) and self.max_recoveries >= 0):
            raise ConfigError(f"max_recoveries: must be an integer >= 0, got {self.max_recoveries!r}")
        positive("recovery_window_s", self.recovery_window_s)
        nonneg("fault_latch_s", self.fault_latch_s)

    def check_chosen(self) -> None:
        """What the "franka" driver needs set: the robot's address."""
        if not self.ip:
            raise ConfigError("ip: required when driver = 'franka' (the robot's FCI address, e.g. 172.16.0.2)")
