"""The MIT-mode motor codec: bit layout, round trips within one quantisation step, clamping, special
frames, and the joint-to-motor map (property-based with hypothesis)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from copilot.errors import ConfigError, CopilotError, ProtocolError
from drivers.can_motors.bus import JointMotor
from drivers.can_motors.mit import (
    DISABLE,
    ENABLE,
    MOTOR_MODELS,
    SET_ZERO,
    MitCodecError,
    MitCommand,
    MotorLimits,
    MotorReply,
    Special,
    motor_limits,
    pack_command,
    pack_reply,
    reply_motor_id,
    special_kind,
    unpack_command,
    unpack_reply,
)

MODELS = list(MOTOR_MODELS.values())
models = st.sampled_from(MODELS)
unit = st.floats(-1.0, 1.0, allow_nan=False)
frac = st.floats(0.0, 1.0, allow_nan=False)


def fields_of(data: bytes) -> tuple[int, int, int, int, int]:
    """The five fields of a command frame, read as one big-endian 64-bit stream (independent of the codec)."""
    x = int.from_bytes(data, "big")
    return (x >> 48, (x >> 36) & 0xFFF, (x >> 24) & 0xFFF, (x >> 12) & 0xFFF, x & 0xFFF)


def test_bit_layout_matches_the_mini_cheetah_stream() -> None:
    lim = MOTOR_MODELS["AK60-6"]
    # The middle of every symmetric range and zero gains.
    assert pack_command(MitCommand(), lim) == bytes.fromhex("8000800000000800")
    # Each field at its top, one at a time: the set bits land where the stream layout says.
    assert fields_of(pack_command(MitCommand(p_des=99.0), lim))[0] == 0xFFFF
    assert fields_of(pack_command(MitCommand(v_des=-99.0), lim))[1] == 0
    assert fields_of(pack_command(MitCommand(kp=lim.kp_max), lim))[2] == 0xFFF
    assert fields_of(pack_command(MitCommand(kd=lim.kd_max), lim))[3] == 0xFFF
    assert fields_of(pack_command(MitCommand(t_ff=lim.t_max), lim))[4] == 0xFFF
    frame = pack_command(MitCommand(p_des=lim.p_max, v_des=-lim.v_max, kp=0.0, kd=lim.kd_max, t_ff=-lim.t_max), lim)
    assert fields_of(frame) == (0xFFFF, 0, 0, 0xFFF, 0)


@settings(max_examples=300, deadline=None)
@given(models, unit, unit, frac, frac, unit)
def test_command_round_trip_within_half_a_step(lim: MotorLimits, p: float, v: float, kp: float, kd: float, t: float) -> None:
    cmd = MitCommand(p_des=p * lim.p_max, v_des=v * lim.v_max, kp=kp * lim.kp_max, kd=kd * lim.kd_max, t_ff=t * lim.t_max)
    data = pack_command(cmd, lim)
    assert len(data) == 8
    back = unpack_command(data, lim)
    res = lim.resolution()
    tol = 1e-9
    assert abs(back.p_des - cmd.p_des) <= res["p"] / 2 + tol
    assert abs(back.v_des - cmd.v_des) <= res["v"] / 2 + tol
    assert abs(back.kp - cmd.kp) <= res["kp"] / 2 + tol
    assert abs(back.kd - cmd.kd) <= res["kd"] / 2 + tol
    assert abs(back.t_ff - cmd.t_ff) <= res["t"] / 2 + tol
    # Decoding what was decoded is exact: the codec is idempotent on representable values.
    assert pack_command(back, lim) == data


@settings(max_examples=200, deadline=None)
@given(
    models, st.floats(-1e6, 1e6, allow_nan=False), st.floats(-1e6, 1e6, allow_nan=False), st.floats(-1e6, 1e6, allow_nan=False)
)
def test_out_of_range_values_clamp_to_the_range(lim: MotorLimits, p: float, kp: float, t: float) -> None:
    back = unpack_command(pack_command(MitCommand(p_des=p, kp=kp, t_ff=t), lim), lim)
    res = lim.resolution()
    assert abs(back.p_des - min(max(p, -lim.p_max), lim.p_max)) <= res["p"] / 2 + 1e-9
    assert abs(back.kp - min(max(kp, 0.0), lim.kp_max)) <= res["kp"] / 2 + 1e-9
    # The torque may be lowered a few steps at the very top of every range (see the next test).
    assert abs(back.t_ff - min(max(t, -lim.t_max), lim.t_max)) <= 5 * res["t"] + 1e-9


@settings(max_examples=300, deadline=None)
@given(models, st.floats(0.9, 2.0), st.floats(0.9, 2.0), st.floats(0.9, 2.0), st.floats(0.9, 2.0), st.floats(0.95, 1.0))
def test_a_setpoint_never_packs_to_a_mode_change(lim: MotorLimits, p: float, v: float, kp: float, kd: float, t: float) -> None:
    cmd = MitCommand(p_des=p * lim.p_max, v_des=v * lim.v_max, kp=kp * lim.kp_max, kd=kd * lim.kd_max, t_ff=t * lim.t_max)
    data = pack_command(cmd, lim)
    assert special_kind(data) is None
    # Nor Damiao's clear-error frame (0xFB); all 0xFF is no command of any firmware.
    assert data[:7] != b"\xff" * 7 or data[7] not in (0xFB, 0xFC, 0xFD, 0xFE)


def test_the_worst_case_setpoint_is_nudged_not_sent_as_enable() -> None:
    lim = MOTOR_MODELS["AK80-9"]
    res = lim.resolution()
    # t = 0xFFC would make the frame identical to ENABLE.
    t = -lim.t_max + 0xFFC * res["t"]
    data = pack_command(MitCommand(p_des=lim.p_max, v_des=lim.v_max, kp=lim.kp_max, kd=lim.kd_max, t_ff=t), lim)
    assert data != ENABLE and special_kind(data) is None
    assert fields_of(data)[4] == 0xFFA


def test_special_frames() -> None:
    assert ENABLE == bytes.fromhex("fffffffffffffffc")
    assert DISABLE == bytes.fromhex("fffffffffffffffd")
    assert SET_ZERO == bytes.fromhex("fffffffffffffffe")
    assert special_kind(ENABLE) is Special.ENABLE
    assert special_kind(DISABLE) is Special.DISABLE
    assert special_kind(bytearray(SET_ZERO)) is Special.SET_ZERO
    assert special_kind(b"\xff" * 8) is None
    assert special_kind(ENABLE[:7]) is None
    with pytest.raises(MitCodecError, match="mode-change"):
        unpack_command(ENABLE, MOTOR_MODELS["AK60-6"])


@settings(max_examples=300, deadline=None)
@given(models, st.integers(1, 255), unit, unit, unit, st.binary(max_size=2))
def test_reply_round_trip(lim: MotorLimits, mid: int, p: float, v: float, t: float, extra: bytes) -> None:
    reply = MotorReply(motor_id=mid, position=p * lim.p_max, velocity=v * lim.v_max, torque=t * lim.t_max, extra=extra)
    data = pack_reply(reply, lim)
    assert 6 <= len(data) <= 8 and data[0] == mid
    assert reply_motor_id(data) == mid
    back = unpack_reply(data, lim)
    res = lim.resolution()
    assert back.motor_id == mid and back.status == 0 and back.extra == extra
    assert abs(back.position - reply.position) <= res["p"] / 2 + 1e-9
    assert abs(back.velocity - reply.velocity) <= res["v"] / 2 + 1e-9
    assert abs(back.torque - reply.torque) <= res["t"] / 2 + 1e-9


@given(st.integers(1, 15), st.integers(0, 15))
def test_reply_with_a_status_nibble(mid: int, status: int) -> None:
    lim = MOTOR_MODELS["DM4310"]
    data = pack_reply(MotorReply(motor_id=mid, position=0.0, velocity=0.0, torque=0.0, status=status), lim, id_bits=4)
    assert data[0] == (status << 4) | mid
    back = unpack_reply(data, lim, id_bits=4)
    assert (back.motor_id, back.status) == (mid, status)
    assert reply_motor_id(data, id_bits=4) == mid


def test_reply_effort_range_can_differ() -> None:
    lim = MotorLimits(name="current", t_max=18.0, reply_t_max=40.0)
    data = pack_reply(MotorReply(motor_id=1, position=0.0, velocity=0.0, torque=30.0), lim)
    assert unpack_reply(data, lim).torque == pytest.approx(30.0, abs=40.0 / 4095)
    assert lim.effort_max == 40.0


@pytest.mark.parametrize("n", [0, 5, 9])
def test_wrong_lengths_are_rejected(n: int) -> None:
    lim = MOTOR_MODELS["AK60-6"]
    with pytest.raises(MitCodecError, match="6 to 8 bytes"):
        unpack_reply(bytes(n), lim)
    with pytest.raises(MitCodecError, match="8 bytes"):
        unpack_command(bytes(n), lim)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_values_are_refused(bad: float) -> None:
    lim = MOTOR_MODELS["AK60-6"]
    with pytest.raises(MitCodecError, match="non-finite") as info:
        pack_command(MitCommand(p_des=bad), lim)
    assert isinstance(info.value, ProtocolError) and isinstance(info.value, ValueError)
    with pytest.raises(MitCodecError):
        pack_reply(MotorReply(motor_id=1, position=0.0, velocity=bad, torque=0.0), lim)


def test_reply_fields_that_do_not_fit() -> None:
    lim = MOTOR_MODELS["AK60-6"]
    with pytest.raises(MitCodecError, match="does not fit"):
        pack_reply(MotorReply(motor_id=16, position=0, velocity=0, torque=0), lim, id_bits=4)
    with pytest.raises(MitCodecError, match="status"):
        pack_reply(MotorReply(motor_id=1, position=0, velocity=0, torque=0, status=1), lim)
    with pytest.raises(MitCodecError, match="at most 2 extra"):
        pack_reply(MotorReply(motor_id=1, position=0, velocity=0, torque=0, extra=b"123"), lim)


def test_motor_models_and_limits() -> None:
    assert motor_limits("AK80-9").t_max == 18.0
    with pytest.raises(ConfigError, match=r"can_motors: unknown motor model 'AK99'; known: AK10-9, AK60-6") as info:
        motor_limits("AK99", "can_motors")
    assert isinstance(info.value, CopilotError)
    with pytest.raises(ConfigError, match="t_max: must be a finite number > 0"):
        MotorLimits(t_max=0.0)
    with pytest.raises(ConfigError, match="reply_t_max"):
        MotorLimits(reply_t_max=-1.0)
    res = MOTOR_MODELS["AK60-6"].resolution()
    assert res["p"] == pytest.approx(25.0 / 65535) and res["t"] == pytest.approx(30.0 / 4095)


@settings(max_examples=200, deadline=None)
@given(
    st.sampled_from([1.0, -1.0]),
    st.floats(0.2, 9.0),
    st.floats(-1.0, 1.0),
    st.floats(-1.0, 1.0),
    st.floats(-1.0, 1.0),
    st.floats(0.0, 40.0),
    st.floats(0.0, 2.0),
    st.floats(-3.0, 3.0),
    st.floats(-1.0, 1.0),
)
def test_joint_map_gives_the_joint_law(
    sign: float, gear: float, offset: float, q: float, q_t: float, kp: float, kd: float, dq: float, tau: float
) -> None:
    """The MIT law the motor runs on the mapped set-point is the joint-space PD law with the joint's gains."""
    jm = JointMotor(motor_id=1, limits=MOTOR_MODELS["AK80-9"], sign=sign, offset=offset, gear=gear)
    cmd = jm.command(q_t, 0.0, kp, kd, tau)
    p, v = jm.motor_position(q), sign * gear * dq
    motor_tau = cmd.kp * (cmd.p_des - p) + cmd.kd * (cmd.v_des - v) + cmd.t_ff
    assert jm.joint_torque(motor_tau) == pytest.approx(kp * (q_t - q) - kd * dq + tau, abs=1e-9)
    assert jm.joint_position(p) == pytest.approx(q, abs=1e-12)
    assert jm.joint_velocity(v) == pytest.approx(dq, abs=1e-12)


def test_joint_motor_validation_names_the_joint() -> None:
    lim = MOTOR_MODELS["AK60-6"]
    with pytest.raises(ConfigError, match="elbow: sign must be"):
        JointMotor(motor_id=1, limits=lim, sign=0.5, name="elbow")
    with pytest.raises(ConfigError, match="motor id must be an integer in 1..2047"):
        JointMotor(motor_id=0, limits=lim)
    with pytest.raises(ConfigError, match="gear must be"):
        JointMotor(motor_id=1, limits=lim, gear=0.0)
    jm = JointMotor(motor_id=3, limits=lim, sign=-1, offset=0.5, gear=2.0, name="elbow")
    assert jm.joint_range == pytest.approx((0.5 - 6.25, 0.5 + 6.25))
    assert jm.torque_limit == 30.0
    assert jm.label == "elbow (motor 3)"
