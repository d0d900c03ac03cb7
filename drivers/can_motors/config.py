"""The CAN leader's settings: the ``[leader.can]`` table, its ``bus`` and ``handle`` sub-tables.

Named in the core's ``copilot.config.LEADER_SECTIONS`` and validated when the configuration is
loaded. The joints' fields (gears, signs, friction, torque limits, reference pose) are the
serial leader's too (:class:`drivers.leader.config.LeaderJoints`); the bus is the follower arm's
kind (:class:`drivers.can_motors.bus.CanSettings`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

from copilot.checks import vector
from copilot.errors import ConfigError
from drivers.can_motors.bus import CanSettings
from drivers.leader.config import LeaderJoints, SerialLeaderConfig

__all__ = ["CanLeaderConfig"]


@dataclass(frozen=True, kw_only=True)
class CanLeaderConfig(LeaderJoints):
    """The leader's joints on MIT-mode motors on a CAN bus (``[leader.can]``).

    Attributes:
        bus: how to reach the motors (``[leader.can.bus]``: interface, channel, bitrate, host_id,
            id_bits, ...).
        motor_ids: (n,) each joint's motor CAN id; required.
        motors: the motor model of every joint (one name) or of each joint (n names).
        offsets: (n,) joint angle at each motor's zero [rad]; empty: the motors were zeroed
            (set-zero) at the reference pose, so the offsets are the ``reference``.
        handle: the handle's board on its own serial link (``[leader.can.handle]``: port,
            calibration, imu, ...; its joints are ignored): orientation, trigger and buttons;
            None: the orientation of the leader's FK, no trigger.
    """

    TABLE_REQUIRED: ClassVar[bool] = True  # the motor ids have no defaults

    bus: CanSettings = field(default_factory=CanSettings)
    motor_ids: tuple[int, ...] = ()
    motors: tuple[str, ...] = ("DM4310",)
    offsets: tuple[float, ...] = ()
    handle: SerialLeaderConfig | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.bus, CanSettings):
            raise ConfigError(f"bus: must be a table [leader.can.bus], got {self.bus!r}")
        ids, bits, host = self.motor_ids, self.bus.id_bits, self.bus.host_id
        if not all(isinstance(i, int) and not isinstance(i, bool) and 1 <= i < (1 << bits) for i in ids):
            raise ConfigError(f"motor_ids: must be integers in 1..{(1 << bits) - 1}, got {ids!r}")
        if len(set(ids)) != len(ids) or host in ids:
            raise ConfigError(f"motor_ids: must be unique and differ from bus.host_id {host}, got {ids!r}")
        if len(ids) != self.joints:
            raise ConfigError(f"motor_ids: one motor id per joint ({self.joints}) is required, got {ids!r}")
        if not (self.motors and all(isinstance(m, str) and m for m in self.motors)):
            raise ConfigError(f"motors: must be one or more motor model names, got {self.motors!r}")
        if len(self.motors) not in (1, self.joints):
            raise ConfigError(f"motors: one name for all joints or one per joint ({self.joints}), got {self.motors!r}")
        if self.offsets:
            vector("offsets", self.offsets, self.joints)
        if self.handle is not None and not isinstance(self.handle, SerialLeaderConfig):
            raise ConfigError(f"handle: must be a table [leader.can.handle], got {self.handle!r}")

    def completed(self, device: Any) -> Any:
        """With the leader's home as the reference pose (and the handle board's) where none is given."""
        done = super().completed(device)
        if done.handle is not None:
            done = dataclasses.replace(done, handle=done.handle.completed(device))
        return done
