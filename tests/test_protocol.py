"""The leader wire protocol: layout, round trips (property-based), rejection by kind, fuzzing.

The fuzz figures of the issue are 10^6 random bytes and 10^5 valid frames with 1 % bit flips. Here:
the full 10^6 random bytes, and 2 * 10^4 frames (the full 10^5 run is ``copilot bench leader-fuzz``).
"""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from copilot.errors import ProtocolError
from drivers.cli import fuzz_decoder
from drivers.leader.protocol import (
    MAX_JOINTS,
    PROTOCOL_VERSION,
    CommandFrame,
    CommandMode,
    FrameType,
    Hello,
    Info,
    StateFrame,
    StreamDecoder,
    cobs_decode,
    cobs_encode,
    crc32,
    decode_frame,
    encode_command,
    encode_frame,
    pack_payload,
    state_frame_size,
    unpack_payload,
)

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
u32 = st.integers(0, 2**32 - 1)
i32 = st.integers(-(2**31), 2**31 - 1)


@st.composite
def state_frames(draw: st.DrawFn) -> StateFrame:
    n = draw(st.integers(1, MAX_JOINTS))
    vec3 = st.tuples(f32, f32, f32)
    return StateFrame(
        seq=draw(u32),
        t_us=draw(st.integers(0, 2**64 - 1)),
        counts=tuple(draw(st.lists(i32, min_size=n, max_size=n))),
        gripper=draw(st.integers(0, 65535)) / 65535.0,
        buttons=draw(st.integers(0, 65535)),
        gyro=draw(vec3),
        accel=draw(vec3),
        mag=draw(vec3),
        status=draw(st.integers(0, 255)),
        faults=draw(st.integers(0, 65535)),
    )


@st.composite
def command_frames(draw: st.DrawFn) -> CommandFrame:
    n = draw(st.integers(1, MAX_JOINTS))
    vals = st.lists(f32, min_size=n, max_size=n).map(tuple)
    return CommandFrame(
        seq=draw(u32),
        mode=draw(st.sampled_from(list(CommandMode))),
        tau_ff=draw(vals),
        q_target=draw(vals),
        kp=draw(vals),
        kd=draw(vals),
        tau_max=draw(vals),
    )


def state(seq: int, n: int = 3) -> StateFrame:
    # Values exact in float32, so that a decoded frame compares equal.
    return StateFrame(
        seq=seq,
        t_us=1000 * seq,
        counts=tuple((seq + j) % 100_000 for j in range(n)),
        gyro=(0.5, 0.25, -1.0),
        accel=(0.0, 0.0, 9.8125),
        status=5,
    )


# ---------------------------------------------------------------------------- building blocks
def test_crc_is_crc32_iso_hdlc() -> None:
    assert crc32(b"123456789") == 0xCBF43926  # the catalogue check value of CRC-32/ISO-HDLC


@given(st.binary(max_size=600))
def test_cobs_round_trip_and_no_zeros(data: bytes) -> None:
    enc = cobs_encode(data)
    assert b"\x00" not in enc
    assert len(enc) <= len(data) + 1 + len(data) // 254
    assert cobs_decode(enc) == data


def test_cobs_rejects_a_zero() -> None:
    with pytest.raises(ProtocolError, match="COBS"):
        cobs_decode(b"\x03a\x00b")


def test_state_layout_matches_the_specification() -> None:
    """Offsets and sizes as docs/leader-protocol.md lists them (a change must change both)."""
    f = StateFrame(
        seq=0x01020304,
        t_us=0x1122334455667788,
        counts=(-1, 2, 3),
        gripper=1.0,
        buttons=0x0101,
        gyro=(1.0, 2.0, 3.0),
        accel=(4.0, 5.0, 6.0),
        mag=(7.0, 8.0, 9.0),
        status=0x05,
        faults=0x0002,
    )
    p = pack_payload(f)
    assert len(p) == state_frame_size(3) == 64 + 4 * 3
    assert p[0] == PROTOCOL_VERSION and p[1] == FrameType.STATE and p[2] == 3 and p[3] == 0x05
    assert struct.unpack_from("<HHIQH", p, 4) == (0x0002, 0x0101, 0x01020304, 0x1122334455667788, 65535)
    assert struct.unpack_from("<3i", p, 24) == (-1, 2, 3)
    assert struct.unpack_from("<9f", p, 36) == tuple(float(v) for v in range(1, 10))
    assert struct.unpack_from("<I", p, 72)[0] == crc32(p[:72])
    wire = encode_frame(f)
    assert wire[0] == 0 and wire[-1] == 0 and b"\x00" not in wire[1:-1]
    assert len(wire) == len(p) + 1 + 2  # one COBS code byte, two delimiters


def test_command_layout_matches_the_specification() -> None:
    c = CommandFrame(
        seq=7,
        mode=CommandMode.MIRROR,
        tau_ff=(0.5, -0.5),
        q_target=(1.0, 2.0),
        kp=(8.0, 8.0),
        kd=(0.25, 0.25),
        tau_max=(2.0, 1.5),
    )
    p = pack_payload(c)
    assert len(p) == 8 + 20 * 2 + 4
    assert p[:4] == bytes([PROTOCOL_VERSION, FrameType.COMMAND, 2, CommandMode.MIRROR])
    assert struct.unpack_from("<I10f", p, 4) == (7, 0.5, -0.5, 1.0, 2.0, 8.0, 8.0, 0.25, 0.25, 2.0, 1.5)


def test_fast_command_path_is_the_same_frame() -> None:
    c = CommandFrame(
        seq=9,
        mode=CommandMode.TELEOP,
        tau_ff=(0.1, 0.2, 0.3),
        q_target=(1.0, 2.0, 3.0),
        kp=(0.0,) * 3,
        kd=(0.02,) * 3,
        tau_max=(2.0, 2.0, 1.5),
    )
    values = [*c.tau_ff, *c.q_target, *c.kp, *c.kd, *c.tau_max]
    assert encode_command(9, CommandMode.TELEOP, values) == encode_frame(c)
    with pytest.raises(ProtocolError, match="finite"):
        encode_command(9, 1, values[:-1] + [float("nan")])
    with pytest.raises(ProtocolError, match="5 per joint"):
        encode_command(9, 1, values[:-1])


# ---------------------------------------------------------------------------- round trips
@given(state_frames())
def test_state_round_trip(f: StateFrame) -> None:
    assert decode_frame(encode_frame(f)) == f


@given(command_frames())
def test_command_round_trip(f: CommandFrame) -> None:
    assert decode_frame(encode_frame(f)) == f


@given(u32, st.integers(0, 255))
def test_hello_round_trip(nonce: int, minor: int) -> None:
    h = Hello(nonce=nonce, minor=minor)
    assert decode_frame(encode_frame(h)) == h


@given(u32, u32, st.integers(1, MAX_JOINTS), st.integers(0, 255), st.integers(0, 65535))
def test_info_round_trip(nonce: int, dev: int, n: int, features: int, rate: int) -> None:
    i = Info(nonce=nonce, device_id=dev, joints=n, firmware=(1, 2, 3), features=features, rate_hz=rate, heartbeat_ms=100)
    assert decode_frame(encode_frame(i)) == i


@settings(max_examples=60)
@given(st.lists(state_frames(), min_size=1, max_size=8), st.lists(st.integers(1, 200), min_size=1, max_size=40))
def test_any_split_of_a_stream_decodes_the_same(frames: list[StateFrame], cuts: list[int]) -> None:
    wire = b"".join(encode_frame(f) for f in frames)
    dec, out, i, k = StreamDecoder(), [], 0, 0
    while i < len(wire):
        step = cuts[k % len(cuts)]
        out += dec.feed(wire[i : i + step])
        i, k = i + step, k + 1
    assert out == frames
    assert dec.stats.frames_bad == 0 and dec.stats.bytes_skipped == 0


@settings(max_examples=200)
@given(st.binary(max_size=2000))
def test_arbitrary_bytes_never_raise(data: bytes) -> None:
    dec = StreamDecoder()
    for f in dec.feed(data):
        assert isinstance(f, (StateFrame, CommandFrame, Hello, Info))
    # Whatever came before, a valid frame after a delimiter is decoded.
    assert dec.feed(encode_frame(state(42))) == [state(42)]


def test_invalid_frames_cannot_be_encoded() -> None:
    with pytest.raises(ProtocolError, match="joint count"):
        pack_payload(StateFrame(seq=1, t_us=0, counts=()))
    with pytest.raises(ProtocolError, match="finite"):
        pack_payload(CommandFrame(seq=1, mode=1, tau_ff=(float("inf"),), q_target=(0.0,), kp=(0.0,), kd=(0.0,), tau_max=(1.0,)))
    with pytest.raises(ProtocolError, match="3 values"):
        pack_payload(
            CommandFrame(seq=1, mode=1, tau_ff=(0.0,) * 3, q_target=(0.0,), kp=(0.0,) * 3, kd=(0.0,) * 3, tau_max=(1.0,) * 3)
        )
    with pytest.raises(ProtocolError, match="out of range"):
        pack_payload(StateFrame(seq=1, t_us=-5, counts=(2**40,)))


# ---------------------------------------------------------------------------- rejection by kind
def _wire(payload: bytes) -> bytes:
    return b"\x00" + cobs_encode(payload) + b"\x00"


def test_each_kind_of_damage_is_counted_as_such() -> None:
    good = pack_payload(state(1))
    flipped = bytearray(good)
    flipped[30] ^= 0x10
    v2 = bytearray(good[:-4])
    v2[0] = PROTOCOL_VERSION + 1
    v2 = bytes(v2) + struct.pack("<I", crc32(bytes(v2)))
    dec = StreamDecoder()
    stream = (
        _wire(bytes(flipped))  # bad CRC
        + _wire(good[:-9])  # truncated
        + b"\x05\x01\x02"  # garbage: a COBS code past its end
        + _wire(good + b"\x01\x02")  # too long for its header: malformed
        + _wire(v2)  # another major version
        + encode_frame(state(2))
    )
    assert dec.feed(stream) == [state(2)]
    s = dec.stats
    assert (s.frames_bad_crc, s.frames_truncated, s.frames_malformed, s.frames_unsupported, s.frames_ok) == (1, 1, 2, 1, 1)
    assert s.bytes_skipped == len(stream) - len(encode_frame(state(2))) - 2 * 4  # every rejected chunk's bytes


def test_strict_decoder_says_why() -> None:
    good = pack_payload(state(1))
    with pytest.raises(ProtocolError, match="bad_crc"):
        unpack_payload(good[:-1] + bytes([good[-1] ^ 1]))
    with pytest.raises(ProtocolError, match="truncated"):
        unpack_payload(good[:10])
    with pytest.raises(ProtocolError, match="exactly one"):
        decode_frame(encode_frame(state(1)) + encode_frame(state(2)))


def test_info_of_another_version_is_still_readable() -> None:
    """So that a host can say which version the device speaks instead of timing out."""
    body = bytearray(pack_payload(Info(nonce=5, device_id=9, joints=3))[:-4])
    body[0] = 7
    payload = bytes(body) + struct.pack("<I", crc32(bytes(body)))
    info = StreamDecoder().feed(_wire(payload))[0]
    assert isinstance(info, Info) and info.version == 7 and info.nonce == 5


def test_sequence_gaps_and_restarts_are_counted() -> None:
    dec = StreamDecoder()
    dec.feed(b"".join(encode_frame(state(s)) for s in (1, 2, 3, 7, 8, 20, 2, 3)))
    s = dec.stats
    assert (s.seq_gaps, s.frames_missed, s.seq_resets) == (2, 3 + 11, 1)
    dec.restart()  # a new session: its first frame is no gap
    dec.feed(encode_frame(state(100)))
    assert s.seq_gaps == 2
    wrap = StreamDecoder()
    wrap.feed(encode_frame(state(2**32 - 1)) + encode_frame(state(0)))
    assert wrap.stats.seq_gaps == 0 and wrap.stats.seq_resets == 0


def test_partial_first_frame_and_endless_garbage_resynchronise() -> None:
    wire = encode_frame(state(1))
    dec = StreamDecoder()
    assert dec.feed(wire[20:] + encode_frame(state(2))) == [state(2)]  # joined mid-frame
    assert dec.stats.frames_bad == 1
    dec.feed(b"\x01" * 5000)  # no delimiter for far longer than any frame
    assert len(dec._tail) <= dec.max_payload + 8
    assert dec.feed(encode_frame(state(3))) == [state(3)]


# ---------------------------------------------------------------------------- fuzz
def test_fuzz_million_random_bytes() -> None:
    rng = np.random.default_rng(11)
    data = rng.bytes(1_000_000)
    dec = StreamDecoder()
    out, i = [], 0
    while i < len(data):
        k = int(rng.integers(1, 3000))
        out += dec.feed(data[i : i + k])
        i += k
    assert out == []
    assert dec.stats.bytes_skipped > 0.99 * len(data)


def test_fuzz_bit_flipped_frames() -> None:
    """Every corrupted frame rejected, every intact frame decoded (2 * 10^4 frames, 1 % flipped)."""
    rng = np.random.default_rng(12)
    n = 20_000
    wire, corrupted = bytearray(), set()
    for seq in range(1, n + 1):
        w = bytearray(encode_frame(state(seq)))
        if rng.random() < 0.01:
            j = int(rng.integers(0, len(w)))
            w[j] ^= 1 << int(rng.integers(0, 8))
            corrupted.add(seq)
        wire += w
    dec = StreamDecoder()
    got = {f.seq: f for f in dec.feed(bytes(wire))}
    assert len(corrupted) > 100
    assert not corrupted & got.keys()
    assert got.keys() == set(range(1, n + 1)) - corrupted
    assert all(got[s] == state(s) for s in list(got)[::97])
    assert dec.stats.frames_bad >= len(corrupted)


def test_fuzz_harness_of_the_benchmark() -> None:
    result = fuzz_decoder(n_bytes=50_000, n_frames=5_000, flip=0.02, seed=3)
    assert result["ok"] and result["exceptions"] == 0
    assert result["frames_corrupted"] > 50 and result["corrupted_accepted"] == 0 and result["intact_lost"] == 0
