"""A kinematic follower: joints track the command through a first-order lag, no physics.

A full implementation of the follower interface for fast controller tests and for machines without
MuJoCo; it can be told to stop answering, to report NaN or to report a driver fault.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from copilot.clock import MONOTONIC, Clock
from copilot.devices import Follower
from copilot.errors import DeviceError
from copilot.kinematics import RobotModel
from copilot.messages import FollowerCommand, FollowerState, vec

__all__ = ["KinematicFollower"]


class KinematicFollower(Follower):
    """Joint positions follow the commanded targets with time constant ``tau_s``.

    Args:
        model: the follower's kinematic model (joint order and limits).
        q0: initial joint positions [rad].
        tau_s: first-order time constant [s].
        clock: the time source.
    """

    name = "kinematic-follower"

    def __init__(self, model: RobotModel, q0: ArrayLike, tau_s: float = 0.01, clock: Clock = MONOTONIC) -> None:
        super().__init__()
        self.clock = clock
        self.model = model
        self.dof = model.dof
        self.joint_names = model.joint_names
        self.tau_s = tau_s
        self._q = model.limits.clip(np.asarray(q0, dtype=np.float64))
        self._dq = np.zeros(self.dof)
        self._target = self._q.copy()
        self._gripper = 0.0
        self._t_ns = 0
        self._state: FollowerState | None = None
        self.frozen = False
        self.nan = False
        self.fault: str | None = None
        self.ee_force: np.ndarray | None = None
        self.commands = 0

    @property
    def counters(self) -> dict[str, int]:
        return {"commands": self.commands}

    async def _connect(self) -> None:
        self._t_ns = self.clock.now_ns()

    async def _close(self) -> None:
        pass

    async def _read(self) -> FollowerState:
        if self.frozen and self._state is not None:
            return self._state
        t = self.clock.now_ns()
        dt = max(0.0, (t - self._t_ns) * 1e-9)
        a = 1.0 - math.exp(-dt / self.tau_s) if dt > 0 else 0.0
        q_new = self._q + a * (self._target - self._q)
        self._dq = (q_new - self._q) / dt if dt > 0 else np.zeros(self.dof)
        self._q = q_new
        self._t_ns = t
        q = np.full(self.dof, np.nan) if self.nan else self._q
        force = vec(self.ee_force) if self.ee_force is not None else None
        self._state = FollowerState(t, vec(q), vec(self._dq), self._gripper, force, self.fault)
        return self._state

    async def _command(self, cmd: FollowerCommand) -> None:
        if cmd.q.shape != (self.dof,):
            raise DeviceError(f"{self.name}: command has {cmd.q.shape[0]} joints, expected {self.dof}")
        self._target = np.array(cmd.q)
        self._gripper = float(cmd.gripper)
        self.commands += 1
