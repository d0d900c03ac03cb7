"""The leader's wire protocol (version 1): pure functions on bytes, and a resynchronising decoder.

A frame on the wire is ``00 | COBS(payload) | 00``. The payload is ``version, type, fields..., crc``
with every field little-endian and ``crc`` the CRC-32 (IEEE 802.3, zlib's ``binascii.crc32``) of
everything before it. COBS removes every zero byte from the payload, so a zero only ever delimits.
Each frame carries a delimiter at both ends: a damaged delimiter then costs only its own frame, and
the next frame still starts clean. ``docs/leader-protocol.md`` is the specification; this module is
its reference implementation, shared by the host driver and the firmware emulator.

Nothing here touches a port or a clock. :class:`StreamDecoder` turns an arbitrary byte stream into
frames, never raises, and counts what it had to throw away, by kind.
"""

from __future__ import annotations

import binascii
import enum
import math
import struct
from dataclasses import dataclass, field

from cobs import cobs

from copilot.errors import ProtocolError

__all__ = [
    "PROTOCOL_VERSION",
    "PROTOCOL_MINOR",
    "MAX_JOINTS",
    "MAX_PAYLOAD",
    "FrameType",
    "CommandMode",
    "Status",
    "FaultBits",
    "Feature",
    "StateFrame",
    "CommandFrame",
    "Hello",
    "Info",
    "Frame",
    "DecoderStats",
    "StreamDecoder",
    "crc32",
    "cobs_encode",
    "cobs_decode",
    "pack_payload",
    "unpack_payload",
    "encode_frame",
    "encode_command",
    "decode_frame",
    "state_frame_size",
]

PROTOCOL_VERSION = 1  # major: a frame of another major version is never interpreted
PROTOCOL_MINOR = 0  # minor: additions that a v1 peer may ignore (announced in HELLO / INFO)
MAX_JOINTS = 16
# Longest payload of any v1 frame (a 16-joint command), with room to spare; longer chunks are garbage.
MAX_PAYLOAD = 512
_DELIM = b"\x00"
_CRC = struct.Struct("<I")


class FrameType(enum.IntEnum):
    """Payload byte 1. Device-to-host types are below 0x80, host-to-device types from 0x80."""

    STATE = 0x01
    INFO = 0x02
    HELLO = 0x81
    COMMAND = 0x82


class CommandMode(enum.IntEnum):
    """What the host asks of the motors. The device applies the same torque law in every mode but
    OFF; the mode tells the firmware (LEDs, logs) what the host is doing."""

    OFF = 0  # every torque zero
    TELEOP = 1  # the person drives: low gains, host-side compensation
    MIRROR = 2  # the device mirrors the follower: stiff PD to the target
    DAMP = 3  # damping only (a host that is stopping)


class Status(enum.IntFlag):
    """State frame status bits (byte 3)."""

    TORQUE_ON = 0x01  # the motors are producing the commanded torques
    HEARTBEAT_LOST = 0x02  # no valid command for the heartbeat time: torques dropped
    IMU_OK = 0x04  # gyro and accelerometer fields are valid
    MAG_OK = 0x08  # magnetometer field is valid
    DOCKED = 0x10  # the handle sits in its reference cradle
    HOST_FRAME_ERROR = 0x20  # the device rejected a host frame since the previous state frame


class FaultBits(enum.IntFlag):
    """State frame fault bits (bytes 4-5); any bit set means the device is not healthy."""

    ENCODER = 0x0001
    IMU = 0x0002
    OVERCURRENT = 0x0004
    OVERTEMPERATURE = 0x0008
    UNDERVOLTAGE = 0x0010
    WATCHDOG_RESET = 0x0020


class Feature(enum.IntFlag):
    """INFO feature bits."""

    MAGNETOMETER = 0x01
    GRIPPER = 0x02


@dataclass(frozen=True, slots=True, kw_only=True)
class StateFrame:
    """Device to host, at the device's state rate (>= 500 Hz).

    Attributes:
        seq: state sequence number; +1 per state frame, wraps at 2^32.
        t_us: device time at sampling [us].
        counts: (n,) raw encoder counts per joint (int32).
        gripper: trigger, 0 open .. 1 closed [-] (16-bit on the wire).
        buttons: button bitmask (bit 0: the takeover button on the handle).
        gyro: (3,) angular rate in the IMU frame [rad/s].
        accel: (3,) specific force in the IMU frame [m/s^2] (+g up at rest).
        mag: (3,) magnetic field in the IMU frame [uT]; meaningful only with ``Status.MAG_OK``.
        status: :class:`Status` bits.
        faults: :class:`FaultBits` bits.
    """

    seq: int
    t_us: int
    counts: tuple[int, ...]
    gripper: float = 0.0
    buttons: int = 0
    gyro: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mag: tuple[float, float, float] = (0.0, 0.0, 0.0)
    status: int = 0
    faults: int = 0


@dataclass(frozen=True, slots=True, kw_only=True)
class CommandFrame:
    """Host to device, at the host's control rate; also the heartbeat.

    The device applies ``tau = clamp(tau_ff + kp (q_target - q) - kd dq, -tau_max, tau_max)`` per
    joint at its own loop rate, in joint coordinates after its own calibration of sign and zero.

    Attributes:
        seq: command sequence number; +1 per command, wraps at 2^32.
        mode: :class:`CommandMode`.
        tau_ff: (n,) feed-forward torque [N m].
        q_target: (n,) PD position target [rad].
        kp: (n,) PD stiffness [N m/rad], >= 0.
        kd: (n,) PD damping [N m s/rad], >= 0.
        tau_max: (n,) torque limit [N m], >= 0.
    """

    seq: int
    mode: int
    tau_ff: tuple[float, ...]
    q_target: tuple[float, ...]
    kp: tuple[float, ...]
    kd: tuple[float, ...]
    tau_max: tuple[float, ...]


@dataclass(frozen=True, slots=True, kw_only=True)
class Hello:
    """Host to device: opens a session. The device answers with :class:`Info` and starts streaming.

    Attributes:
        nonce: echoed in the answer, so the host knows which HELLO was answered.
        version: protocol major version the host speaks.
        minor: protocol minor version the host speaks.
    """

    nonce: int
    version: int = PROTOCOL_VERSION
    minor: int = PROTOCOL_MINOR


@dataclass(frozen=True, slots=True, kw_only=True)
class Info:
    """Device to host: the answer to HELLO.

    Attributes:
        nonce: the HELLO's nonce.
        device_id: the device's serial number (a calibration names it).
        joints: number of motorised joints (the state frame's ``n``).
        firmware: (major, minor, patch) firmware version.
        features: :class:`Feature` bits.
        rate_hz: state frame rate [Hz].
        heartbeat_ms: torques drop when no command arrives for this long [ms].
        version: protocol major version the device speaks; a host of another major refuses it.
        minor: protocol minor version the device speaks.
    """

    nonce: int
    device_id: int
    joints: int
    firmware: tuple[int, int, int] = (0, 0, 0)
    features: int = 0
    rate_hz: int = 1000
    heartbeat_ms: int = 100
    version: int = PROTOCOL_VERSION
    minor: int = PROTOCOL_MINOR


Frame = StateFrame | CommandFrame | Hello | Info

# Fixed heads (version and type included); the tails depend on the joint count n.
_STATE_HEAD = struct.Struct("<BBBBHHIQHH")  # ver type n status faults buttons seq t_us gripper reserved
_CMD_HEAD = struct.Struct("<BBBBI")  # ver type n mode seq
_HELLO = struct.Struct("<BBBBI")  # ver type minor reserved nonce
_INFO = struct.Struct("<BBBBIIBBBBHH")  # ver type minor n nonce id fw.major fw.minor fw.patch features rate hb
_STATE_TAIL: dict[int, struct.Struct] = {n: struct.Struct(f"<{n}i9f") for n in range(1, MAX_JOINTS + 1)}
_CMD_TAIL: dict[int, struct.Struct] = {n: struct.Struct(f"<{5 * n}f") for n in range(1, MAX_JOINTS + 1)}
_U16 = 65535.0


def state_frame_size(n: int) -> int:
    """Payload length of a state frame with ``n`` joints [bytes] (CRC included)."""
    return _STATE_HEAD.size + _STATE_TAIL[n].size + _CRC.size


def _command_size(n: int) -> int:
    return _CMD_HEAD.size + _CMD_TAIL[n].size + _CRC.size


def crc32(data: bytes) -> int:
    """CRC-32/ISO-HDLC (poly 0x04C11DB7 reflected, init and xorout 0xFFFFFFFF) of ``data``."""
    return binascii.crc32(data) & 0xFFFFFFFF


def cobs_encode(data: bytes) -> bytes:
    """COBS-encode ``data``: the result has no zero byte and is at most 1 + len/254 longer."""
    return cobs.encode(data)


def cobs_decode(data: bytes) -> bytes:
    """Undo :func:`cobs_encode`.

    Raises:
        ProtocolError: ``data`` is not a valid COBS encoding (a zero byte, or a code past the end).
    """
    try:
        return cobs.decode(data)
    except cobs.DecodeError as err:
        raise ProtocolError(f"not a COBS frame: {err}") from err


def _joints(n: int) -> int:
    if not 1 <= n <= MAX_JOINTS:
        raise ProtocolError(f"joint count must be 1..{MAX_JOINTS}, got {n}")
    return n


def _u16_of_unit(x: float) -> int:
    if not math.isfinite(x):
        raise ProtocolError(f"gripper must be finite, got {x}")
    return int(round(min(1.0, max(0.0, x)) * _U16))


def _pack_state(f: StateFrame) -> bytes:
    n = _joints(len(f.counts))
    head = _STATE_HEAD.pack(
        PROTOCOL_VERSION,
        FrameType.STATE,
        n,
        f.status & 0xFF,
        f.faults & 0xFFFF,
        f.buttons & 0xFFFF,
        f.seq & 0xFFFFFFFF,
        f.t_us & 0xFFFFFFFFFFFFFFFF,
        _u16_of_unit(f.gripper),
        0,
    )
    return head + _STATE_TAIL[n].pack(*f.counts, *f.gyro, *f.accel, *f.mag)


def _pack_command(f: CommandFrame) -> bytes:
    n = _joints(len(f.tau_ff))
    fields_ = (f.tau_ff, f.q_target, f.kp, f.kd, f.tau_max)
    if any(len(v) != n for v in fields_):
        raise ProtocolError(f"command fields must all have {n} values, got {[len(v) for v in fields_]}")
    return _command_body(f.seq, f.mode, n, [x for v in fields_ for x in v])


def _command_body(seq: int, mode: int, n: int, values: list[float]) -> bytes:
    # One sum: a NaN or an infinity anywhere makes it non-finite (cheaper than a test per value).
    if not math.isfinite(math.fsum(values)):
        raise ProtocolError("command values must be finite")
    return _CMD_HEAD.pack(PROTOCOL_VERSION, FrameType.COMMAND, n, mode & 0xFF, seq & 0xFFFFFFFF) + _CMD_TAIL[n].pack(*values)


def encode_command(seq: int, mode: int, values: list[float]) -> bytes:
    """A command frame on the wire from its values in wire order, without building a CommandFrame.

    The control loop's fast path: ``values`` is ``tau_ff + q_target + kp + kd + tau_max``, ``5 n``
    floats.

    Raises:
        ProtocolError: the length is not 5 n for a valid n, or a value is not finite.
    """
    n, rem = divmod(len(values), 5)
    if rem:
        raise ProtocolError(f"command values must be 5 per joint, got {len(values)}")
    try:
        body = _command_body(seq, mode, _joints(n), values)
    except struct.error as err:
        raise ProtocolError(f"field out of range: {err}") from err
    return _DELIM + cobs.encode(body + _CRC.pack(crc32(body))) + _DELIM


def pack_payload(frame: Frame) -> bytes:
    """The payload of ``frame`` (fields then CRC-32), before COBS.

    Raises:
        ProtocolError: a field is out of range (joint count, a non-finite command value).
    """
    try:
        if isinstance(frame, StateFrame):
            body = _pack_state(frame)
        elif isinstance(frame, CommandFrame):
            body = _pack_command(frame)
        elif isinstance(frame, Hello):
            body = _HELLO.pack(frame.version, FrameType.HELLO, frame.minor, 0, frame.nonce & 0xFFFFFFFF)
        elif isinstance(frame, Info):
            fw = frame.firmware
            body = _INFO.pack(
                frame.version,
                FrameType.INFO,
                frame.minor,
                _joints(frame.joints),
                frame.nonce & 0xFFFFFFFF,
                frame.device_id & 0xFFFFFFFF,
                fw[0],
                fw[1],
                fw[2],
                frame.features & 0xFF,
                frame.rate_hz,
                frame.heartbeat_ms,
            )
        else:
            raise ProtocolError(f"not a leader protocol frame: {type(frame).__name__}")
    except struct.error as err:
        raise ProtocolError(f"field out of range: {err}") from err
    return body + _CRC.pack(crc32(body))


def encode_frame(frame: Frame) -> bytes:
    """``frame`` as it goes on the wire: ``00 | COBS(payload) | 00``."""
    return _DELIM + cobs.encode(pack_payload(frame)) + _DELIM


class _Reject(enum.Enum):
    TRUNCATED = "truncated"
    BAD_CRC = "bad_crc"
    MALFORMED = "malformed"
    UNSUPPORTED = "unsupported"


def _expected_size(payload: bytes) -> int | None:
    """The length the header announces, or None when type or joint count is not v1's."""
    ftype, n = payload[1], payload[2]
    if ftype == FrameType.HELLO:
        return _HELLO.size + _CRC.size
    if ftype == FrameType.INFO:
        return _INFO.size + _CRC.size
    if not 1 <= n <= MAX_JOINTS:
        return None
    if ftype == FrameType.STATE:
        return state_frame_size(n)
    if ftype == FrameType.COMMAND:
        return _command_size(n)
    return None


def _check(payload: bytes) -> _Reject | None:
    """Why a payload must be rejected, or None. Length first, so a cut frame counts as truncated."""
    if len(payload) < 4 + _CRC.size:
        return _Reject.TRUNCATED
    size = _expected_size(payload)
    if size is None:
        return _Reject.MALFORMED
    if len(payload) < size:
        return _Reject.TRUNCATED
    if len(payload) > size:
        return _Reject.MALFORMED
    if binascii.crc32(payload[:-4]) & 0xFFFFFFFF != _CRC.unpack_from(payload, size - 4)[0]:
        return _Reject.BAD_CRC
    # Only a frame whose CRC holds can tell its version; HELLO and INFO keep their v1 layout in
    # every version, so that a version mismatch can be reported rather than guessed at.
    if payload[0] != PROTOCOL_VERSION and payload[1] not in (FrameType.HELLO, FrameType.INFO):
        return _Reject.UNSUPPORTED
    return None


def _unpack_state(p: bytes) -> StateFrame:
    _, _, n, status, faults, buttons, seq, t_us, grip, _ = _STATE_HEAD.unpack_from(p)
    v = _STATE_TAIL[n].unpack_from(p, _STATE_HEAD.size)
    return StateFrame(
        seq=seq,
        t_us=t_us,
        counts=v[:n],
        gripper=grip / _U16,
        buttons=buttons,
        gyro=v[n : n + 3],
        accel=v[n + 3 : n + 6],
        mag=v[n + 6 : n + 9],
        status=status,
        faults=faults,
    )


def _unpack_command(p: bytes) -> CommandFrame:
    _, _, n, mode, seq = _CMD_HEAD.unpack_from(p)
    v = _CMD_TAIL[n].unpack_from(p, _CMD_HEAD.size)
    return CommandFrame(
        seq=seq,
        mode=mode,
        tau_ff=v[:n],
        q_target=v[n : 2 * n],
        kp=v[2 * n : 3 * n],
        kd=v[3 * n : 4 * n],
        tau_max=v[4 * n :],
    )


def _unpack_valid(p: bytes) -> Frame:
    ftype = p[1]
    if ftype == FrameType.STATE:
        return _unpack_state(p)
    if ftype == FrameType.COMMAND:
        return _unpack_command(p)
    if ftype == FrameType.HELLO:
        ver, _, minor, _, nonce = _HELLO.unpack_from(p)
        return Hello(nonce=nonce, version=ver, minor=minor)
    ver, _, minor, n, nonce, dev, fa, fb, fc, feat, rate, hb = _INFO.unpack_from(p)
    return Info(
        nonce=nonce,
        device_id=dev,
        joints=n,
        firmware=(fa, fb, fc),
        features=feat,
        rate_hz=rate,
        heartbeat_ms=hb,
        version=ver,
        minor=minor,
    )


def unpack_payload(payload: bytes) -> Frame:
    """Parse one COBS-decoded payload.

    Raises:
        ProtocolError: the payload is cut, too long, of an unknown type, of another protocol
            version, or its CRC does not match; the message says which.
    """
    why = _check(payload)
    if why is not None:
        raise ProtocolError(f"frame rejected ({why.value}): {len(payload)} bytes")
    return _unpack_valid(payload)


def decode_frame(wire: bytes) -> Frame:
    """Parse exactly one frame as produced by :func:`encode_frame` (delimiters optional).

    Raises:
        ProtocolError: not exactly one valid frame.
    """
    body = wire.strip(_DELIM)
    if _DELIM in body or not body:
        raise ProtocolError("expected exactly one frame")
    return unpack_payload(cobs_decode(body))


@dataclass(slots=True)
class DecoderStats:
    """What a :class:`StreamDecoder` accepted and threw away since it was made.

    Attributes:
        frames_ok: frames that passed every check.
        frames_bad_crc: frames of the right length whose CRC did not match (bit errors).
        frames_truncated: chunks shorter than their header announces (bytes lost on the way).
        frames_malformed: chunks that are not frames at all: invalid COBS, too long, unknown type.
        frames_unsupported: valid frames of another protocol major version.
        bytes_skipped: bytes of every rejected chunk, and of any overflowed partial frame.
        seq_gaps: times a state frame's ``seq`` skipped ahead of the previous one + 1.
        frames_missed: state frames those gaps skipped, in all.
        seq_resets: times ``seq`` went backwards (a device that restarted).
    """

    frames_ok: int = 0
    frames_bad_crc: int = 0
    frames_truncated: int = 0
    frames_malformed: int = 0
    frames_unsupported: int = 0
    bytes_skipped: int = 0
    seq_gaps: int = 0
    frames_missed: int = 0
    seq_resets: int = 0

    @property
    def frames_bad(self) -> int:
        """Every rejected chunk, whatever the reason."""
        return self.frames_bad_crc + self.frames_truncated + self.frames_malformed + self.frames_unsupported

    def as_dict(self) -> dict[str, int]:
        """The counters by name (for ``Leader.counters`` and the run statistics)."""
        return {name: getattr(self, name) for name in self.__slots__}  # type: ignore[attr-defined]


@dataclass(slots=True)
class StreamDecoder:
    """Frames out of a byte stream that may start mid-frame, lose bytes, or carry garbage.

    Feed it whatever a read returned; it keeps the unfinished tail for the next call. A chunk between
    two zero bytes either is a valid frame or is counted and skipped: decoding resynchronises at the
    next zero byte by construction. It never raises.

    Attributes:
        stats: the counters.
        max_payload: longest chunk kept while waiting for its delimiter [bytes].
    """

    stats: DecoderStats = field(default_factory=DecoderStats)
    max_payload: int = MAX_PAYLOAD
    _tail: bytes = field(default=b"", init=False, repr=False)
    _last_seq: int | None = field(default=None, init=False, repr=False)

    def reset_sequence(self) -> None:
        """Forget the last sequence number (a new session: its first frame is not a gap)."""
        self._last_seq = None

    def restart(self) -> None:
        """A new port session: drop the unfinished tail and forget the sequence; keep the counters."""
        self._tail = b""
        self._last_seq = None

    def feed(self, data: bytes) -> list[Frame]:
        """The frames completed by ``data``, in order."""
        buf = self._tail + data if self._tail else data
        if _DELIM not in buf:
            self._tail = self._overflow(buf)
            return []
        chunks = buf.split(_DELIM)
        self._tail = self._overflow(chunks.pop())
        out: list[Frame] = []
        for chunk in chunks:
            if chunk:  # two adjacent delimiters: the gap between frames, not an error
                frame = self._chunk(chunk)
                if frame is not None:
                    out.append(frame)
        return out

    def _overflow(self, tail: bytes) -> bytes:
        # A chunk longer than any frame is garbage; dropping it now bounds the memory.
        if len(tail) > self.max_payload + 8:
            self.stats.bytes_skipped += len(tail)
            self.stats.frames_malformed += 1
            return b""
        return tail

    def _chunk(self, chunk: bytes) -> Frame | None:
        st = self.stats
        try:
            payload = cobs.decode(chunk)
        except cobs.DecodeError:
            st.frames_malformed += 1
            st.bytes_skipped += len(chunk)
            return None
        why = _check(payload)
        if why is not None:
            st.bytes_skipped += len(chunk)
            if why is _Reject.BAD_CRC:
                st.frames_bad_crc += 1
            elif why is _Reject.TRUNCATED:
                st.frames_truncated += 1
            elif why is _Reject.UNSUPPORTED:
                st.frames_unsupported += 1
            else:
                st.frames_malformed += 1
            return None
        st.frames_ok += 1
        frame = _unpack_valid(payload)
        if type(frame) is StateFrame:
            self._sequence(frame.seq)
        return frame

    def _sequence(self, seq: int) -> None:
        last = self._last_seq
        self._last_seq = seq
        if last is None:
            return
        ahead = (seq - last) & 0xFFFFFFFF
        if ahead == 1:
            return
        if ahead == 0 or ahead > 0x7FFFFFFF:  # repeated or went backwards: the device restarted
            self.stats.seq_resets += 1
        else:
            self.stats.seq_gaps += 1
            self.stats.frames_missed += ahead - 1
