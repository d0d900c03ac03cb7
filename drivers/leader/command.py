"""A :class:`~copilot.messages.LeaderCommand` as the leader's wire bytes: friction, clamps and device coordinates.

Shared by the serial driver's two forms (:mod:`drivers.leader.serial_leader`, reader thread in the
controller's process; :mod:`drivers.leader.reader_process`, reader in a process of its own): both
encode the command on the caller's thread, so one sequence counter numbers every command frame
that reaches the device.
"""

from __future__ import annotations

import numpy as np

from copilot.errors import ProtocolError
from copilot.messages import LeaderCommand
from drivers.leader.calibration import EncoderMap
from drivers.leader.config import SerialLeaderConfig
from drivers.leader.protocol import CommandFrame, CommandMode, encode_command, encode_frame

__all__ = ["CommandEncoder"]


class CommandEncoder:
    """Builds command frames for one device, numbering them.

    Args:
        config: the ``[leader.serial]`` section (torque limits, friction model).
        enc: the encoder map of the device's calibration (sign, gear scale, zero).

    Attributes:
        seq: the last command frame's sequence number.
        invalid: commands with a NaN or inf, sent as torques-off instead.
    """

    def __init__(self, config: SerialLeaderConfig, enc: EncoderMap) -> None:
        self.cfg = config
        self.dof = config.joints
        self._enc = enc
        self._limits = np.asarray(config.torque_limits, dtype=np.float64)
        self._fc = np.asarray(config.friction_coulomb, dtype=np.float64)
        self._fv = np.asarray(config.friction_viscous, dtype=np.float64)
        self._theta_zero = enc.scale * enc.zero  # device angle at the reference pose [rad]
        self._buf = np.zeros((5, self.dof))  # wire order: tau_ff, q_target, kp, kd, tau_max
        self._buf[4] = self._limits
        self.seq = 0
        self.invalid = 0

    def friction(self, dq: np.ndarray) -> np.ndarray:
        """(n,) Coulomb + viscous friction torque at joint velocity ``dq`` [N m]."""
        return self._fc * np.tanh(dq / self.cfg.friction_smoothing) + self._fv * dq

    def frame(self, cmd: LeaderCommand, dq: np.ndarray | None) -> bytes:
        """The wire frame of ``cmd``: tau_ff (+ friction at the measured ``dq`` in TELEOP), clamped;
        PD target and torques in device coordinates. A non-finite value gives a torques-off frame."""
        tau = cmd.tau_ff
        if cmd.friction_comp and dq is not None:
            tau = tau + self.friction(dq)
        buf, enc, lim = self._buf, self._enc, self._limits
        np.clip(tau, -lim, lim, out=buf[0])
        buf[0] *= enc.sign  # the device applies torque towards increasing counts
        np.subtract(cmd.q_target, enc.reference, out=buf[1])
        buf[1] *= enc.sign
        buf[1] += self._theta_zero
        np.maximum(cmd.kp, 0.0, out=buf[2])
        np.maximum(cmd.kd, 0.0, out=buf[3])
        self.seq += 1
        try:
            return encode_command(self.seq, CommandMode.TELEOP if cmd.friction_comp else CommandMode.MIRROR, buf.ravel().tolist())
        except ProtocolError:  # NaN or inf somewhere in the command: torques off, and count it
            self.invalid += 1
            return self.off()

    def off(self) -> bytes:
        """A torques-off frame (what the driver sends before it lets go of the port)."""
        self.seq += 1
        z = (0.0,) * self.dof
        return encode_frame(CommandFrame(seq=self.seq, mode=CommandMode.OFF, tau_ff=z, q_target=z, kp=z, kd=z, tau_max=z))
