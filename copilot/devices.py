"""The device interfaces every leader and follower implements (simulated, emulated or real).

The required surface is small: ``connect``, ``read``, ``command`` and ``close``, all async. The base
class owns the shared behaviour (the async context manager, the connected flag, the check that a
command has the right length). Transports (a serial port, a CAN bus) are injected into a driver's
constructor and only opened in ``connect``: constructing a device never touches hardware.

``read`` returns the device's most recent sample without waiting for a new one (a device samples on
its own thread or clock); the controller judges staleness from the sample's ``t_ns``. ``command``
stores the latest command for the device to act on and returns at once.
"""

from __future__ import annotations

import abc
from types import TracebackType
from typing import Generic, TypeVar

from copilot.errors import DeviceError
from copilot.messages import CameraFrame, FollowerCommand, FollowerState, LeaderCommand, LeaderState

__all__ = ["Device", "Leader", "Follower", "Camera", "DeviceInfo"]

StateT = TypeVar("StateT")
CommandT = TypeVar("CommandT")


class DeviceInfo(abc.ABC):
    """Counters a device exposes for the console and the run statistics."""

    @property
    def counters(self) -> dict[str, int]:
        """Error and traffic counters by name (frames_ok, frames_bad_crc, reconnects, ...)."""
        return {}


class Device(DeviceInfo, Generic[StateT, CommandT]):
    """Common base of leaders and followers.

    Attributes:
        name: a short label for logs and the console.
        dof: number of actuated joints the state and commands carry.
    """

    name: str = "device"
    dof: int = 0

    def __init__(self) -> None:
        self._connected = False

    @property
    def connected(self) -> bool:
        """Whether ``connect`` succeeded and ``close`` has not been called."""
        return self._connected

    async def connect(self) -> None:
        """Open the transport and start sampling. Idempotent."""
        if not self._connected:
            await self._connect()
            self._connected = True

    async def close(self) -> None:
        """Stop the device safely (torques off, brakes on) and release the transport. Idempotent."""
        if self._connected:
            self._connected = False
            await self._close()

    async def read(self) -> StateT:
        """The most recent state sample."""
        if not self._connected:
            raise DeviceError(f"{self.name}: read() before connect()")
        return await self._read()

    async def command(self, cmd: CommandT) -> None:
        """Hand the device its latest command; returns without waiting for it to act."""
        if not self._connected:
            raise DeviceError(f"{self.name}: command() before connect()")
        await self._command(cmd)

    async def __aenter__(self) -> Device[StateT, CommandT]:
        await self.connect()
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        await self.close()

    @abc.abstractmethod
    async def _connect(self) -> None: ...

    @abc.abstractmethod
    async def _close(self) -> None: ...

    @abc.abstractmethod
    async def _read(self) -> StateT: ...

    @abc.abstractmethod
    async def _command(self, cmd: CommandT) -> None: ...


class Leader(Device[LeaderState, LeaderCommand]):
    """A leader device: joint encoders (and an IMU) in, joint torques / PD targets out."""

    name = "leader"


class Follower(Device[FollowerState, FollowerCommand]):
    """A follower arm: joint position targets in, joint positions and velocities out.

    Attributes:
        joint_names: names of the arm joints in command order (must match the follower's URDF).
    """

    name = "follower"
    joint_names: tuple[str, ...] = ()


class Camera(Device[CameraFrame, None]):
    """A camera: ``read`` returns the latest frame (captured or rendered in its own thread or process).

    Attributes:
        width, height: image size [px].
        fps: capture rate [Hz].
    """

    name = "camera"
    width: int = 0
    height: int = 0
    fps: float = 30.0

    async def _command(self, cmd: None) -> None:
        raise NotImplementedError(f"{self.name}: a camera takes no commands")
