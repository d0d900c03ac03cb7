"""Factories of the CAN devices, referenced by name ("can") from ``copilot.registry``.

Each builds an unconnected device from the configuration: nothing is opened until ``connect``.
Options: ``clock`` (the time source), ``can_bus`` (an open python-can bus to use instead of the one
the config names) and, for the leader, ``orientation`` (the handle's orientation source; by default
the handle board on ``[leader] port`` when one is set, else the leader FK's orientation).
"""

from __future__ import annotations

from typing import Any

import can

from copilot.clock import MONOTONIC, Clock
from copilot.config import CopilotConfig
from copilot.errors import ConfigError
from copilot.kinematics import RobotModel
from drivers.can_motors.arm import CanArm, CanArmConfig
from drivers.can_motors.bus import CanSettings, MotorBus, check_bus_load, joint_motors
from drivers.can_motors.leader import CanLeader, DeviceOrientation, FrictionModel, OrientationSource
from drivers.can_motors.mit import motor_limits

__all__ = ["can_leader", "can_arm", "handle_board", "leader_settings", "leader_joint_motors"]


def leader_settings(cfg: CopilotConfig) -> CanSettings:
    """The leader's bus settings from ``[leader] can_*``."""
    lc = cfg.leader
    try:
        return CanSettings(
            interface=lc.can_interface,
            channel=lc.can_channel,
            bitrate=lc.can_bitrate,
            host_id=lc.can_host_id,
            id_bits=lc.can_id_bits,
        )
    except ConfigError as err:
        raise ConfigError(f"[leader] can_{err}") from err


def leader_joint_motors(cfg: CopilotConfig, model: RobotModel) -> tuple:
    """The leader's joint-to-motor map from ``[leader]`` (ids, models, signs, gears, offsets)."""
    lc = cfg.leader
    n = model.dof
    if lc.joints != n or len(lc.can_motor_ids) != n:
        raise ConfigError(
            f"[leader] the leader {model.name!r} has {n} joints ({', '.join(model.joint_names)}); the per-joint "
            f"settings describe {lc.joints} and can_motor_ids lists {len(lc.can_motor_ids)}"
        )
    names = lc.can_motors if len(lc.can_motors) == n else lc.can_motors * n
    limits = [motor_limits(m, "[leader] can_motors") for m in names]
    offsets = lc.can_offsets or lc.reference_pose or lc.home
    try:
        return joint_motors(
            lc.can_motor_ids,
            limits,
            signs=lc.joint_signs,
            offsets=offsets,
            gears=lc.gear_ratio,
            names=model.joint_names,
        )
    except ConfigError as err:
        raise ConfigError(f"[leader] {err}") from err


def can_leader(
    cfg: CopilotConfig,
    model: RobotModel,
    *,
    clock: Clock = MONOTONIC,
    can_bus: can.BusABC | None = None,
    orientation: OrientationSource | None = None,
    **_: Any,
) -> CanLeader:
    """The leader with its motors on the CAN bus ``[leader] can_*`` names."""
    lc = cfg.leader
    joints = leader_joint_motors(cfg, model)
    check_bus_load(len(joints), cfg.loops.control_hz, lc.can_bitrate, "[leader] can_motor_ids / [loops] control_hz")
    motors = MotorBus({j.motor_id: j.limits for j in joints}, leader_settings(cfg), bus=can_bus, clock=clock)
    friction = FrictionModel(coulomb=lc.friction_coulomb, viscous=lc.friction_viscous, velocity_eps=lc.friction_smoothing)
    if orientation is None and lc.port:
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
    """The handle's board on ``[leader] port``, read by the serial leader's driver (its IMU EKF,
    calibration and reconnects): its orientation, trigger and buttons, its joints ignored.

    The board speaks docs/leader-protocol.md and reports the leader's joint count.
    """
    from drivers.leader.calibration import load_calibration
    from drivers.leader.serial_leader import SerialLeader

    lc = cfg.leader
    return DeviceOrientation(SerialLeader(model, lc, load_calibration(lc.calibration, joints=model.dof)))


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
