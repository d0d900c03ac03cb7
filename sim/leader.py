"""A simulated leader: the reference leader's kinematics, moved by a replaceable operator model.

While the operator's hand is *engaged* (teleop), the hand drives the handle: the joints follow the
leader IK of the hand position (a person's grip is far stiffer than the low teleop gains). While it is
*relaxed* (policy, hold), the motors drive: each joint follows the commanded PD target through a
second-order model whose natural frequency comes from the commanded stiffness, so the mirroring is
visible in the joints. The IMU orientation is the hand's orientation.

The model integrates on each ``read`` from the previous sample's time (sub-stepped at 1 ms): it is
cheap (one small IK), needs no thread, and keeps simulated and wall time equal.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from copilot.clock import MONOTONIC, Clock
from copilot.devices import Leader
from copilot.errors import DeviceError
from copilot.geometry import readonly
from copilot.kinematics import IKOptions, RobotModel
from copilot.messages import LeaderCommand, LeaderState, vec

__all__ = ["HandSample", "OperatorModel", "ScriptedHand", "SimLeader", "SimLeaderConfig"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class HandSample:
    """What the operator's hand does at one instant.

    Attributes:
        position: (3,) desired handle position in the leader base frame [m] (used when engaged).
        rotation: (3, 3) hand orientation in the leader base frame (what the IMU measures).
        engaged: whether the hand is driving the handle (True) or letting it move (False).
        gripper: trigger, 0 open .. 1 closed [-].
        buttons: button bitmask.
    """

    position: FloatArray
    rotation: FloatArray
    engaged: bool = True
    gripper: float = 0.0
    buttons: int = 0


class OperatorModel(abc.ABC):
    """Where the operator's hand is over time; replaceable (scripted now, a task solver later)."""

    @abc.abstractmethod
    def sample(self, t_s: float, handle: FloatArray) -> HandSample:
        """The hand at time ``t_s`` [s]; ``handle`` is the handle's current position [m]."""

    def buttons_at(self, t_s: float) -> int:
        """The buttons pressed at ``t_s`` while the device sits docked (the hand is not sampled
        then); none by default."""
        return 0


class ScriptedHand(OperatorModel):
    """A hand that traces a closed figure-eight around where it grabbed the handle.

    Args:
        speed: hand speed along the path [m/s].
        amplitude: half-size of the figure [m].
        engaged: initial engagement.

    ``engage(True)`` re-grabs the handle where it is: the path continues from there, so taking over
    never yanks the handle.
    """

    def __init__(self, speed: float = 0.2, amplitude: float = 0.03, engaged: bool = True) -> None:
        self.speed = speed
        self.amplitude = amplitude
        self.engaged = engaged
        self.gripper = 0.0
        self._anchor: FloatArray | None = None
        self._t_anchor = 0.0
        self._phase0 = 0.0

    def _omega(self) -> float:
        # The figure (a sin w, a sin 2w / 2, a/3 sin w) has a mean speed of about 1.9 a w.
        return self.speed / (1.9 * self.amplitude)

    def _offset(self, phase: float) -> FloatArray:
        a = self.amplitude
        return np.array([a * math.sin(phase), 0.5 * a * math.sin(2 * phase), (a / 3) * math.sin(phase)])

    def engage(self, engaged: bool) -> None:
        """Grab (True) or let go of (False) the handle."""
        if engaged and not self.engaged:
            self._anchor = None  # re-grab where the handle is at the next sample
        self.engaged = engaged

    def sample(self, t_s: float, handle: FloatArray) -> HandSample:
        if self._anchor is None:
            self._t_anchor = t_s
            self._phase0 = 0.0
            self._anchor = np.array(handle, dtype=np.float64)
        phase = self._phase0 + self._omega() * (t_s - self._t_anchor)
        pos = self._anchor + self._offset(phase) - self._offset(self._phase0)
        # A gentle wrist roll so that the IMU orientation is not constant.
        r = 0.2 * math.sin(0.5 * phase)
        c, s = math.cos(r), math.sin(r)
        rot = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
        return HandSample(pos, rot, self.engaged, self.gripper)


@dataclass(frozen=True, kw_only=True)
class SimLeaderConfig:
    """Simulated leader dynamics.

    Attributes:
        inertia: effective joint inertia used with the commanded stiffness [kg m^2].
        damping_ratio: damping ratio of the relaxed joint response when kd is not given [-].
        substep_s: integration step [s].
    """

    inertia: float = 0.004
    damping_ratio: float = 0.9
    substep_s: float = 0.001


class SimLeader(Leader):
    """The reference leader in simulation.

    Args:
        model: the leader's kinematic model (its ee frame is the handle).
        operator: the hand model.
        q0: initial joint angles [rad].
        config: dynamics parameters.
        clock: the time source (a SimClock in lockstep runs).
    """

    name = "sim-leader"

    def __init__(
        self,
        model: RobotModel,
        operator: OperatorModel,
        q0: ArrayLike,
        config: SimLeaderConfig | None = None,
        clock: Clock = MONOTONIC,
    ) -> None:
        super().__init__()
        self.clock = clock
        self.model = model.copy()
        self.operator = operator
        self.dof = model.dof
        self.cfg = config or SimLeaderConfig()
        self._q = np.array(q0, dtype=np.float64)
        self._dq = np.zeros(self.dof)
        self._cmd: LeaderCommand | None = None
        self._t_ns = 0
        self._t0_ns = 0
        self._seq = 0
        self._state: LeaderState | None = None
        self._frozen = False
        self._nan = False
        self._ik = IKOptions(max_iters=10)
        self.commands = 0

    # Fault injection for tests and scenarios ---------------------------------
    def freeze(self, frozen: bool = True) -> None:
        """Stop (or restart) producing new samples, as a device that stopped talking."""
        self._frozen = frozen

    def inject_nan(self, on: bool = True) -> None:
        """Report NaN joint angles (a corrupted driver)."""
        self._nan = on

    # Device interface --------------------------------------------------------
    async def _connect(self) -> None:
        self._t0_ns = self._t_ns = self.clock.now_ns()
        self._publish(self._t_ns, self.operator.sample(0.0, self.model.fk(self._q).position))

    async def _close(self) -> None:
        self._cmd = None

    async def _read(self) -> LeaderState:
        if self._frozen and self._state is not None:
            return self._state
        t = self.clock.now_ns()
        hand = self._advance(t)
        return self._publish(t, hand)

    async def _command(self, cmd: LeaderCommand) -> None:
        if cmd.q_target.shape != (self.dof,):
            raise DeviceError(f"{self.name}: command has {cmd.q_target.shape[0]} joints, expected {self.dof}")
        self._cmd = cmd
        self.commands += 1

    # Simulation -------------------------------------------------------------
    def _advance(self, t: int) -> HandSample:
        dt_total = max(0.0, (t - self._t_ns) * 1e-9)
        t_s = (t - self._t0_ns) * 1e-9
        handle = self.model.fk(self._q).position
        hand = self.operator.sample(t_s, handle)
        if hand.engaged:
            q_new = self.model.ik_position(hand.position, self._q, self._ik).q
            self._dq = (q_new - self._q) / dt_total if dt_total > 0 else np.zeros(self.dof)
            self._q = np.array(q_new)
        elif self._cmd is not None:
            self._relax(dt_total)
        else:
            self._dq[:] = 0.0
        self._t_ns = t
        return hand

    def _relax(self, dt_total: float) -> None:
        """Semi-implicit Euler of I ddq = kp (q_t - q) - kd dq, within the joint limits."""
        cmd = self._cmd
        assert cmd is not None
        inertia = self.cfg.inertia
        kp = np.maximum(cmd.kp, 0.0)
        kd = np.where(cmd.kd > 0, cmd.kd, 2 * self.cfg.damping_ratio * np.sqrt(kp * inertia))
        steps = max(1, int(math.ceil(dt_total / self.cfg.substep_s)))
        h = dt_total / steps
        lim = self.model.limits
        for _ in range(steps):
            acc = (kp * (cmd.q_target - self._q) - kd * self._dq) / inertia
            self._dq = self._dq + h * acc
            self._q = lim.clip(self._q + h * self._dq)

    def _publish(self, t: int, hand: HandSample) -> LeaderState:
        self._seq += 1
        q = np.full(self.dof, np.nan) if self._nan else self._q
        self._state = LeaderState(t, vec(q), vec(self._dq), readonly(hand.rotation), hand.gripper, hand.buttons, self._seq)
        return self._state
