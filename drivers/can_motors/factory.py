"""Factories of the CAN devices, referenced by name ("can") from ``copilot.registry``.

Each builds an unconnected device from the configuration: nothing is opened until ``connect``.
Options: ``clock`` (the time source), ``can_bus`` (an open python-can bus to use instead of the one
the config names) and, for the leader, ``orientation`` (the handle's orientation source; by default
the handle board of ``[leader.can.handle]`` when there is one, else the leader FK's orientation).
"""

from __future__ import annotations

from typing import Any

import can

from copilot.clock import MONOTONIC, Clock
from copilot.config import CopilotConfig
from copilot.errors import ConfigError
from copilot.kinematics import RobotModel
from drivers.can_motors.arm import CanArm, CanArmConfig
from drivers.can_motors.bus import MotorBus, check_bus_load, joint_motors
from drivers.can_motors.config import CanLeaderConfig
from drivers.can_motors.leader import CanLeader, DeviceOrientation, FrictionModel, OrientationSource
from drivers.can_motors.mit import motor_limits

__all__ = ["can_leader", "can_arm", "handle_board", "leader_joint_motors"]


def _section(cfg: CopilotConfig) -> CanLeaderConfig:
    lc = cfg.leader.can
    if not isinstance(lc, CanLeaderConfig):
        raise ConfigError("[leader] can: the 'can' driver needs a [leader.can] table (motor ids, bus)")
    return lc


def leader_joint_motors(cfg: CopilotConfig, model: RobotModel) -> tuple:
    """The leader's joint-to-motor map from ``[leader.can]`` (ids, models, signs, gears, offsets)."""
    lc = _section(cfg)
    n = model.dof
    if lc.joints != n:
        raise ConfigError(
            f"[leader.can] the leader {model.name!r} has {n} joints ({', '.join(model.joint_names)}); "
            f"motor_ids and the per-joint settings describe {lc.joints}"
        )
    names = lc.motors if len(lc.motors) == n else lc.motors * n
    limits = [motor_limits(m, "[leader.can] motors") for m in names]
    try:
        return joint_motors(
            lc.motor_ids,
            limits,
            signs=lc.joint_signs,
            offsets=lc.offsets or lc.reference,
            gears=lc.gear_ratio,
            names=model.joint_names,
        )
    except ConfigError as err:
        raise ConfigError(f"[leader.can] {err}") from err


def can_leader(
    cfg: CopilotConfig,
    model: RobotModel,
    *,
    clock: Clock = MONOTONIC,
    can_bus: can.BusABC | None = None,
    orientation: OrientationSource | None = None,
    **_: Any,
) -> CanLeader:
    """The leader with its motors on the CAN bus ``[leader.can]`` names."""
    lc = _section(cfg)
    joints = leader_joint_motors(cfg, model)
    check_bus_load(len(joints), cfg.loops.control_hz, lc.bus.bitrate, "[leader.can] motor_ids / [loops] control_hz")
    motors = MotorBus({j.motor_id: j.limits for j in joints}, lc.bus, bus=can_bus, clock=clock)
    friction = FrictionModel(coulomb=lc.friction_coulomb, viscous=lc.friction_viscous, velocity_eps=lc.friction_smoothing)
    if orientation is None and lc.handle is not None:
        orientation = handle_board(cfg, model)
    return CanLeader(
        motors,
        joints,
        model,
        orientation=orientation,
        friction=friction,
        torque_limits=lc.torque_limits,
        clock=clock,
    )


def handle_board(cfg: CopilotConfig, model: RobotModel) -> OrientationSource:
    """The handle's board on ``[leader.can.handle]``, read by the serial leader's driver (its IMU
    EKF, calibration and reconnects): its orientation, trigger and buttons, its joints ignored.

    The board speaks docs/leader-protocol.md and reports the leader's joint count.
    """
    from drivers.leader.calibration import load_calibration
    from drivers.leader.factory import serial_driver

    board = _section(cfg).handle
    if board is None:
        raise ConfigError("[leader.can] handle: no handle board configured (a [leader.can.handle] table with its port)")
    # Its reader where [leader.can.handle] reader says: a process of its own by default.
    return DeviceOrientation(serial_driver(model, board, load_calibration(board.calibration, joints=model.dof)))


def can_arm(
    cfg: CopilotConfig, model: RobotModel, *, clock: Clock = MONOTONIC, can_bus: can.BusABC | None = None, **_: Any
) -> CanArm:
    """The follower arm of CAN motors that ``[follower.can]`` describes."""
    arm = cfg.follower.can  # validated at load (copilot.config.FOLLOWER_SECTIONS)
    if not isinstance(arm, CanArmConfig):
        raise ConfigError("[follower] can: the 'can' driver needs a [follower.can] table (bus and joint map)")
    rate = min(cfg.loops.control_hz, arm.max_rate_hz) if arm.max_rate_hz > 0 else cfg.loops.control_hz
    check_bus_load(len(arm.joints), rate, arm.bitrate, "[follower.can] max_rate_hz")
    motors = MotorBus(arm.motor_limits(), arm.settings, bus=can_bus, clock=clock)
    return CanArm(motors, arm, model, clock=clock)
