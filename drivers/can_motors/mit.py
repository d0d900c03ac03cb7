"""The MIT-mode motor protocol: 8-byte command frames, 6-byte (or 8-byte) replies, special frames.

The protocol of Ben Katz's Mini Cheetah motor controller, spoken in the same shape by CubeMars AK
motors in MIT mode and Damiao motors in MIT mode. The host sends one frame per motor and control
tick on the motor's CAN id; the motor runs, at its own rate,

    tau = kp (p_des - p) + kd (v_des - v) + t_ff          (clamped by the firmware to +-t_max)

and answers each frame with its position, velocity and torque. Every quantity is a fixed-point
unsigned integer over a symmetric range that depends on the motor model (``p_max``, ``v_max``,
``t_max``; the gains over ``[0, kp_max]`` and ``[0, kd_max]``)::

    command, 8 bytes:  p[16] v[12] kp[12] kd[12] t[12]            (big-endian bit stream)
    reply, 6 bytes:    id[8] p[16] v[12] t[12]   (+ 2 vendor bytes: temperature, error or rotor temp)

Three command frames are not set-points but mode changes: seven 0xFF bytes followed by 0xFC
(enable, "motor mode"), 0xFD (disable, "rest mode") or 0xFE (set the current position as zero).
:func:`pack_command` never produces one of them by accident (see there).

Everything here is a pure function on bytes: no CAN library, no I/O.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from copilot.errors import ConfigError, ProtocolError

__all__ = [
    "MotorLimits",
    "MOTOR_MODELS",
    "motor_limits",
    "MitCommand",
    "MotorReply",
    "Special",
    "MitCodecError",
    "ENABLE",
    "DISABLE",
    "SET_ZERO",
    "special_frame",
    "special_kind",
    "float_to_uint",
    "uint_to_float",
    "pack_command",
    "unpack_command",
    "pack_reply",
    "unpack_reply",
    "reply_motor_id",
    "P_BITS",
    "V_BITS",
    "KP_BITS",
    "KD_BITS",
    "T_BITS",
]

P_BITS, V_BITS, KP_BITS, KD_BITS, T_BITS = 16, 12, 12, 12, 12


class MitCodecError(ProtocolError):
    """A frame cannot be encoded (non-finite value) or decoded (wrong length)."""


@dataclass(frozen=True, kw_only=True, slots=True)
class MotorLimits:
    """The fixed-point ranges of one motor model (they must match the motor's firmware settings).

    Attributes:
        name: the model's name, for messages.
        p_max: position range +-p_max at the motor's output [rad].
        v_max: velocity range +-v_max [rad/s].
        t_max: torque range +-t_max of the command's feed-forward and of the reply [N m].
        kp_max: stiffness range [0, kp_max] [N m/rad].
        kd_max: damping range [0, kd_max] [N m s/rad].
        reply_t_max: range of the reply's effort field when the firmware reports something else
            than the command's torque range (some report phase current [A]); None: ``t_max``.
    """

    name: str = "custom"
    p_max: float = 12.5
    v_max: float = 45.0
    t_max: float = 15.0
    kp_max: float = 500.0
    kd_max: float = 5.0
    reply_t_max: float | None = None

    def __post_init__(self) -> None:
        for key in ("p_max", "v_max", "t_max", "kp_max", "kd_max"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"{key}: must be a finite number > 0, got {v!r} (motor {self.name})")
        r = self.reply_t_max
        if r is not None and not (isinstance(r, (int, float)) and math.isfinite(r) and r > 0):
            raise ConfigError(f"reply_t_max: must be a finite number > 0 or None, got {r!r} (motor {self.name})")

    @property
    def effort_max(self) -> float:
        """The range of the reply's effort field [N m, or A where the firmware reports current]."""
        return self.reply_t_max if self.reply_t_max is not None else self.t_max

    def resolution(self) -> dict[str, float]:
        """One least significant bit of each field [rad, rad/s, N m/rad, N m s/rad, N m]."""
        return {
            "p": 2 * self.p_max / ((1 << P_BITS) - 1),
            "v": 2 * self.v_max / ((1 << V_BITS) - 1),
            "kp": self.kp_max / ((1 << KP_BITS) - 1),
            "kd": self.kd_max / ((1 << KD_BITS) - 1),
            "t": 2 * self.t_max / ((1 << T_BITS) - 1),
        }


# The firmware defaults of common MIT-mode motors (datasheets and vendor firmware; the Damiao
# values are settable on the motor, so check what yours is set to).
MOTOR_MODELS: dict[str, MotorLimits] = {
    m.name: m
    for m in (
        MotorLimits(name="AK10-9", p_max=12.5, v_max=50.0, t_max=65.0),
        MotorLimits(name="AK60-6", p_max=12.5, v_max=45.0, t_max=15.0),
        MotorLimits(name="AK70-10", p_max=12.5, v_max=50.0, t_max=25.0),
        MotorLimits(name="AK80-6", p_max=12.5, v_max=76.0, t_max=12.0),
        MotorLimits(name="AK80-9", p_max=12.5, v_max=50.0, t_max=18.0),
        MotorLimits(name="mini-cheetah", p_max=12.5, v_max=65.0, t_max=18.0),
        MotorLimits(name="DM4310", p_max=12.5, v_max=30.0, t_max=10.0),
        MotorLimits(name="DM4340", p_max=12.5, v_max=10.0, t_max=28.0),
        MotorLimits(name="DM8009", p_max=12.5, v_max=45.0, t_max=54.0),
    )
}


def motor_limits(name: str, key: str = "motor") -> MotorLimits:
    """A motor model by name; an unknown name is a :class:`ConfigError` listing the known ones."""
    try:
        return MOTOR_MODELS[name]
    except KeyError:
        raise ConfigError(f"{key}: unknown motor model {name!r}; known: {', '.join(MOTOR_MODELS)}") from None


@dataclass(frozen=True, kw_only=True, slots=True)
class MitCommand:
    """One MIT-mode set-point, in the motor's output frame.

    Attributes:
        p_des: position target [rad].
        v_des: velocity target [rad/s].
        kp: stiffness [N m/rad].
        kd: damping [N m s/rad].
        t_ff: feed-forward torque [N m].
    """

    p_des: float = 0.0
    v_des: float = 0.0
    kp: float = 0.0
    kd: float = 0.0
    t_ff: float = 0.0


@dataclass(frozen=True, kw_only=True, slots=True)
class MotorReply:
    """One decoded reply frame.

    Attributes:
        motor_id: the motor's CAN id (the low ``id_bits`` of byte 0).
        position: output position [rad].
        velocity: output velocity [rad/s].
        torque: output torque [N m] (or current [A], see :attr:`MotorLimits.reply_t_max`).
        status: the high bits of byte 0 where the firmware puts an error code there (Damiao), else 0.
        extra: the vendor bytes after the sixth (temperatures, an error code), raw.
    """

    motor_id: int
    position: float
    velocity: float
    torque: float
    status: int = 0
    extra: bytes = b""


class Special(enum.Enum):
    """The mode-change frames: seven 0xFF bytes and this last byte."""

    ENABLE = 0xFC
    DISABLE = 0xFD
    SET_ZERO = 0xFE


def special_frame(kind: Special) -> bytes:
    """The 8 bytes of a mode-change frame."""
    return b"\xff" * 7 + bytes((kind.value,))


ENABLE = special_frame(Special.ENABLE)
DISABLE = special_frame(Special.DISABLE)
SET_ZERO = special_frame(Special.SET_ZERO)
_SPECIAL = {special_frame(k): k for k in Special}


def special_kind(data: bytes | bytearray) -> Special | None:
    """Which mode-change frame ``data`` is, or None for anything else."""
    return _SPECIAL.get(bytes(data))


def float_to_uint(x: float, x_min: float, x_max: float, bits: int) -> int:
    """``x`` clamped into [x_min, x_max] and quantised to ``bits`` bits (rounded to nearest).

    The firmwares truncate; rounding halves the host's quantisation error and decodes the same way.
    """
    if not math.isfinite(x):
        raise MitCodecError(f"cannot encode a non-finite value ({x})")
    top = (1 << bits) - 1
    x = x_min if x < x_min else x_max if x > x_max else x  # clamped: the result is within 0..top
    return round((x - x_min) * top / (x_max - x_min))


def uint_to_float(u: int, x_min: float, x_max: float, bits: int) -> float:
    """The value of a ``bits``-bit fixed-point field over [x_min, x_max]."""
    return u * (x_max - x_min) / ((1 << bits) - 1) + x_min


def pack_command(cmd: MitCommand, limits: MotorLimits) -> bytes:
    """The 8-byte frame of a set-point; each field is clamped into its range.

    Raises:
        MitCodecError: a field is NaN or infinite (a clamped NaN would be an arbitrary command).

    A set-point at the very top of every range would pack to the bytes of a mode-change frame;
    its torque is lowered by a few bits (a few hundredths of t_max) so that it never toggles the
    motor's mode.
    """
    lim = limits
    p = float_to_uint(cmd.p_des, -lim.p_max, lim.p_max, P_BITS)
    v = float_to_uint(cmd.v_des, -lim.v_max, lim.v_max, V_BITS)
    kp = float_to_uint(cmd.kp, 0.0, lim.kp_max, KP_BITS)
    kd = float_to_uint(cmd.kd, 0.0, lim.kd_max, KD_BITS)
    t = float_to_uint(cmd.t_ff, -lim.t_max, lim.t_max, T_BITS)
    if p == 0xFFFF and v == kp == kd == 0xFFF and 0xFFB <= t <= 0xFFE:
        t = 0xFFA  # 0xFFB..0xFFE end in a mode-change (or Damiao's clear-error) byte
    # One big-endian 64-bit stream: p[16] v[12] kp[12] kd[12] t[12].
    return ((p << 48) | (v << 36) | (kp << 24) | (kd << 12) | t).to_bytes(8, "big")


def unpack_command(data: bytes | bytearray, limits: MotorLimits) -> MitCommand:
    """A set-point from its 8-byte frame (what a motor does; the emulator uses it).

    Raises:
        MitCodecError: the frame is not 8 bytes, or it is a mode-change frame.
    """
    if len(data) != 8:
        raise MitCodecError(f"an MIT command frame has 8 bytes, got {len(data)}")
    if special_kind(data) is not None:
        raise MitCodecError(f"{bytes(data).hex()} is a mode-change frame, not a set-point")
    b = data
    p = (b[0] << 8) | b[1]
    v = (b[2] << 4) | (b[3] >> 4)
    kp = ((b[3] & 0xF) << 8) | b[4]
    kd = (b[5] << 4) | (b[6] >> 4)
    t = ((b[6] & 0xF) << 8) | b[7]
    lim = limits
    return MitCommand(
        p_des=uint_to_float(p, -lim.p_max, lim.p_max, P_BITS),
        v_des=uint_to_float(v, -lim.v_max, lim.v_max, V_BITS),
        kp=uint_to_float(kp, 0.0, lim.kp_max, KP_BITS),
        kd=uint_to_float(kd, 0.0, lim.kd_max, KD_BITS),
        t_ff=uint_to_float(t, -lim.t_max, lim.t_max, T_BITS),
    )


def pack_reply(reply: MotorReply, limits: MotorLimits, *, id_bits: int = 8) -> bytes:
    """The reply frame a motor sends: 6 bytes, plus ``reply.extra`` (at most 2 bytes).

    Raises:
        MitCodecError: a value is non-finite, the id or status does not fit, or extra is too long.
    """
    _check_id_bits(id_bits)
    if not 0 <= reply.motor_id < (1 << id_bits):
        raise MitCodecError(f"motor id {reply.motor_id} does not fit in {id_bits} bits")
    if not 0 <= reply.status < (1 << (8 - id_bits)):
        raise MitCodecError(f"status {reply.status} does not fit in {8 - id_bits} bits")
    if len(reply.extra) > 2:
        raise MitCodecError(f"a reply carries at most 2 extra bytes, got {len(reply.extra)}")
    lim = limits
    p = float_to_uint(reply.position, -lim.p_max, lim.p_max, P_BITS)
    v = float_to_uint(reply.velocity, -lim.v_max, lim.v_max, V_BITS)
    t = float_to_uint(reply.torque, -lim.effort_max, lim.effort_max, T_BITS)
    head = (reply.status << id_bits) | reply.motor_id
    return bytes((head, p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (t >> 8), t & 0xFF)) + bytes(reply.extra)


def reply_motor_id(data: bytes | bytearray, *, id_bits: int = 8) -> int:
    """The motor id of a reply frame (byte 0's low ``id_bits``), before decoding the rest."""
    if not data:
        raise MitCodecError("an empty frame has no motor id")
    return data[0] & ((1 << id_bits) - 1)


def unpack_reply(data: bytes | bytearray, limits: MotorLimits, *, id_bits: int = 8) -> MotorReply:
    """A reply from its frame of 6 to 8 bytes.

    Args:
        data: the frame's payload.
        limits: the ranges of the motor that sent it.
        id_bits: how many low bits of byte 0 hold the motor id (8; Damiao: 4, error code above).

    Raises:
        MitCodecError: the frame is shorter than 6 or longer than 8 bytes.
    """
    _check_id_bits(id_bits)
    if not 6 <= len(data) <= 8:
        raise MitCodecError(f"an MIT reply frame has 6 to 8 bytes, got {len(data)}")
    b = data
    p = (b[1] << 8) | b[2]
    v = (b[3] << 4) | (b[4] >> 4)
    t = ((b[4] & 0xF) << 8) | b[5]
    lim = limits
    return MotorReply(
        motor_id=b[0] & ((1 << id_bits) - 1),
        position=uint_to_float(p, -lim.p_max, lim.p_max, P_BITS),
        velocity=uint_to_float(v, -lim.v_max, lim.v_max, V_BITS),
        torque=uint_to_float(t, -lim.effort_max, lim.effort_max, T_BITS),
        status=b[0] >> id_bits,
        extra=bytes(b[6:]),
    )


def _check_id_bits(id_bits: int) -> None:
    if not 1 <= id_bits <= 8:
        raise MitCodecError(f"id_bits must be in 1..8, got {id_bits}")
