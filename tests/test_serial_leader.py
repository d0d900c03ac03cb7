"""The serial leader: calibration, the torque output, the handshake, faults, and the full path on
the firmware emulator (a pseudo-terminal): gravity compensation, heartbeat, noise, disconnects.

Tiers (STYLE.md 7): an in-memory port with a scripted device for the driver's logic; the emulator on
a pty for the real serial stack.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from copilot.config import CopilotConfig, FollowerConfig, LeaderConfig, config_from_dict
from copilot.controller import Controller
from copilot.errors import CalibrationError, ConfigError, DeviceError, DeviceTimeout, ProtocolError
from copilot.geometry import rotation_angle
from copilot.messages import LeaderCommand, Mode, OperatorAction, vec
from copilot.policy import make_policy
from copilot.registry import make_leader
from drivers.leader.calibration import (
    Calibration,
    EncoderMap,
    calibrate_from_frames,
    load_calibration,
    record_calibration,
    save_calibration,
)
from drivers.leader.config import SerialLeaderConfig
from drivers.leader.protocol import (
    CommandFrame,
    CommandMode,
    Hello,
    Info,
    StateFrame,
    Status,
    StreamDecoder,
    encode_frame,
)
from drivers.leader.reader_process import SerialLeaderProcess
from drivers.leader.serial_leader import SerialLeader
from sim.emulators.leader import EmulatorConfig, FaultProfile, ImuSimConfig, LeaderEmulator, StillHand
from sim.kinematic_follower import KinematicFollower
from tests.conftest import robot, serial_config

DEVICE_ID = 0x1EAD0001


def calibration(n: int = 3, device_id: int = DEVICE_ID, zero: tuple[int, ...] = (0, 0, 0)) -> Calibration:
    return Calibration(
        device_id=device_id,
        joints=n,
        zero_counts=zero[:n],
        reference_pose=(0.0, 0.3, -0.5)[:n],
        imu_alignment=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
        gravity=(0.0, 0.0, 9.81),
    )


# ---------------------------------------------------------------------------- calibration
def test_encoder_map_converts_with_sign_gear_and_zero() -> None:
    cfg = serial_config(counts_per_rev=(4096, 4096, 1000), gear_ratio=(1.0, 2.0, 1.0), joint_signs=(1, -1, 1))
    m = EncoderMap.of(cfg, calibration(zero=(100, -50, 7)))
    q = m.angles((100 + 1024, -50 - 4096, 7 + 250))
    assert np.allclose(q, [math.pi / 2, 0.3 + math.pi, -0.5 + math.pi / 2])
    # The device's own joint angle and torque direction.
    assert np.allclose(m.device_angles(q), m.scale * np.array([100 + 1024, -50 - 4096, 7 + 250]))
    assert np.allclose(m.device_torques([1.0, 1.0, 1.0]), [1.0, -1.0, 1.0])


def test_calibration_file_round_trip_and_clear_errors(tmp_path: Path) -> None:
    cal = dataclasses.replace(calibration(), mag_reference=(20.0, 1.0, -40.0), gyro_bias=(0.001, 0.0, -0.002))
    path = save_calibration(cal, tmp_path / "sub" / "leader.json")
    assert load_calibration(path, joints=3, device_id=DEVICE_ID) == cal
    with pytest.raises(CalibrationError, match="copilot calibrate leader"):
        load_calibration("")
    with pytest.raises(CalibrationError, match="no such calibration file"):
        load_calibration(tmp_path / "missing.json")
    with pytest.raises(CalibrationError, match="4 joints, this one has 3"):
        load_calibration(
            save_calibration(
                dataclasses.replace(cal, joints=4, zero_counts=(0,) * 4, reference_pose=(0.0,) * 4), tmp_path / "four.json"
            ),
            joints=3,
        )
    with pytest.raises(CalibrationError, match="0x1ead0001, the connected device is 0x00000099"):
        load_calibration(path, device_id=0x99)
    (tmp_path / "other.json").write_text(json.dumps({"format": "something else"}))
    with pytest.raises(CalibrationError, match="not a leader calibration"):
        load_calibration(tmp_path / "other.json")
    doc = json.loads(path.read_text())
    doc["imu_alignment"] = [[2, 0, 0], [0, 1, 0], [0, 0, 1]]
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(CalibrationError, match="imu_alignment"):
        load_calibration(tmp_path / "bad.json")


def test_calibration_files_are_strict_json_both_ways(tmp_path: Path) -> None:
    """Issue 35: what copilot writes parses with any JSON parser, and a file with NaN is refused."""

    def strict(name: str) -> None:
        raise AssertionError(f"{name} in the calibration file")

    cal = dataclasses.replace(calibration(), mag_reference=(20.0, 1.0, -40.0))
    path = save_calibration(cal, tmp_path / "leader.json")
    doc = json.loads(path.read_text(), parse_constant=strict)
    doc["gravity"] = [float("nan"), 0.0, 9.81]
    (tmp_path / "nan.json").write_text(json.dumps(doc))  # Python's json writes NaN unless told not to
    with pytest.raises(CalibrationError, match="not a readable calibration file: NaN is not JSON"):
        load_calibration(tmp_path / "nan.json")


def test_calibration_waits_for_the_button_and_times_out_without_it() -> None:
    hand = StillHand()
    with emulator(hand) as emu:
        said: list[str] = []
        hand.press(after_s=0.3, hold_s=0.15)
        t0 = time.monotonic()
        cal = record_calibration(
            serial_config(), port=emu.port, duration_s=0.2, wait_button=True, settle_s=0.1, prompt=said.append
        )
        # It waited for the press (0.3 s) and its release (0.15 s), settled and recorded.
        assert time.monotonic() - t0 >= 0.3 + 0.15 + 0.1 + 0.2 - 0.05
        assert cal.samples >= 10 and len(said) == 2 and "button" in said[0] and "recording" in said[1]
        with pytest.raises(CalibrationError, match="button was not pressed"):
            record_calibration(serial_config(), port=emu.port, duration_s=0.2, wait_button=True, button_timeout_s=0.3)


def test_calibration_refuses_a_moving_device() -> None:
    info = Info(nonce=0, device_id=1, joints=3)
    still = [StateFrame(seq=i, t_us=i, counts=(10, 20, 30), accel=(0.0, 0.0, 9.81), status=Status.IMU_OK) for i in range(50)]
    assert calibrate_from_frames(still, info, (0.0, 0.3, -0.5)).zero_counts == (10, 20, 30)
    moving = [dataclasses.replace(f, counts=(10 + f.seq, 20, 30)) for f in still]
    with pytest.raises(CalibrationError, match="moved during calibration"):
        calibrate_from_frames(moving, info, (0.0, 0.3, -0.5))
    turning = [dataclasses.replace(f, gyro=(0.3, 0.0, 0.0)) for f in still]
    with pytest.raises(CalibrationError, match="rotated"):
        calibrate_from_frames(turning, info, (0.0, 0.3, -0.5))


def test_config_validates_the_driver_fields() -> None:
    with pytest.raises(ConfigError, match="baudrate"):
        SerialLeaderConfig(baudrate=115200)
    with pytest.raises(ConfigError, match="one value per joint"):
        SerialLeaderConfig(torque_limits=(1.0, 1.0))
    with pytest.raises(ConfigError, match="joint_signs"):
        SerialLeaderConfig(joint_signs=(1, 2, 1))
    with pytest.raises(ConfigError, match=r"\[leader.serial\] imu.gyro_nois: unknown key; valid keys: gyro_noise"):
        config_from_dict({"leader": {"driver": "serial", "serial": {"imu": {"gyro_nois": 1.0}}}})
    with pytest.raises(ConfigError, match=r"\[leader.serial\] imu.gyro_noise: must be a finite number > 0"):
        config_from_dict({"leader": {"driver": "serial", "serial": {"imu": {"gyro_noise": -1.0}}}})
    loaded = config_from_dict({"leader": {"driver": "serial", "home": [0.1, 0.2, 0.3], "serial": {"imu": {"rest_s": 1.0}}}})
    assert loaded.leader.serial.imu.rest_s == 1.0 and loaded.leader.serial.reference == (0.1, 0.2, 0.3)
    with pytest.raises(ConfigError, match="port"):
        SerialLeader(robot("leader"), serial_config(), calibration())
    with pytest.raises(ConfigError, match="4 joints"):
        SerialLeader(
            robot("leader"),
            SerialLeaderConfig(
                counts_per_rev=(1,) * 4,
                gear_ratio=(1.0,) * 4,
                joint_signs=(1,) * 4,
                friction_coulomb=(0.0,) * 4,
                friction_viscous=(0.0,) * 4,
                torque_limits=(1.0,) * 4,
            ),
            calibration(),
            port="x",
        )


# ---------------------------------------------------------------------------- in-memory port
class FakeDevice:
    """A pyserial-like port whose far end is a scripted device: answers HELLO, records commands."""

    def __init__(self, info: Info | None = None, answer: bool = True) -> None:
        self.info = info or Info(nonce=0, device_id=DEVICE_ID, joints=3)
        self.answer = answer
        self.timeout = 0.01
        self._rx = bytearray()
        self._cond = threading.Condition()
        self._decoder = StreamDecoder()
        self.commands: list[CommandFrame] = []
        self.hellos = 0
        self.closed = False
        self.seq = 0

    # host side (pyserial's surface)
    def write(self, data: bytes) -> int:
        for f in self._decoder.feed(bytes(data)):
            if isinstance(f, Hello):
                self.hellos += 1
                if self.answer:
                    self.push(encode_frame(dataclasses.replace(self.info, nonce=f.nonce)))
                    self.send_state()
            elif isinstance(f, CommandFrame):
                self.commands.append(f)
        return len(data)

    @property
    def in_waiting(self) -> int:
        return len(self._rx)

    def read(self, size: int = 1) -> bytes:
        with self._cond:
            if not self._rx:
                self._cond.wait(self.timeout)
            out = bytes(self._rx[:size])
            del self._rx[:size]
            return out

    def reset_input_buffer(self) -> None:
        with self._cond:
            self._rx.clear()

    def close(self) -> None:
        self.closed = True

    # device side
    def push(self, data: bytes) -> None:
        with self._cond:
            self._rx += data
            self._cond.notify_all()

    def send_state(self, counts: tuple[int, ...] = (0, 0, 0), **kw: object) -> None:
        self.seq += 1
        fields = {"accel": (0.0, 0.0, 9.81), "status": int(Status.IMU_OK), **kw}
        self.push(encode_frame(StateFrame(seq=self.seq, t_us=1000 * self.seq, counts=counts, **fields)))  # type: ignore[arg-type]


def fake_leader(dev: FakeDevice, cfg: SerialLeaderConfig | None = None, cal: Calibration | None = None) -> SerialLeader:
    cfg = cfg or serial_config(connect_timeout_s=0.5)
    return SerialLeader(robot("leader"), cfg, cal or calibration(), port="fake://", opener=lambda: dev)


async def settle(cond: Callable[[], bool], timeout: float = 1.0) -> None:
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout, "condition not met in time"
        await asyncio.sleep(0.002)


def test_handshake_refuses_other_versions_joints_and_devices() -> None:
    async def main() -> None:
        with pytest.raises(ProtocolError, match="speaks leader protocol v2.0, this host speaks v1.0"):
            await fake_leader(FakeDevice(Info(nonce=0, device_id=DEVICE_ID, joints=3, version=2))).connect()
        with pytest.raises(ProtocolError, match="2 joints"):
            await fake_leader(FakeDevice(Info(nonce=0, device_id=DEVICE_ID, joints=2))).connect()
        with pytest.raises(CalibrationError, match="recalibrate"):
            await fake_leader(FakeDevice(Info(nonce=0, device_id=7, joints=3))).connect()
        silent = FakeDevice(answer=False)
        with pytest.raises(DeviceTimeout, match="no answer to HELLO"):
            await fake_leader(silent, serial_config(connect_timeout_s=0.35)).connect()
        assert silent.hellos >= 3 and silent.closed  # HELLO repeated every 100 ms; the port let go

    asyncio.run(main())


def test_torque_output_friction_clamp_and_device_coordinates() -> None:
    async def main() -> None:
        cfg = serial_config(
            joint_signs=(1, -1, 1),
            gear_ratio=(1.0, 2.0, 1.0),
            torque_limits=(1.0, 1.0, 0.5),
            friction_coulomb=(0.1, 0.1, 0.1),
            friction_viscous=(0.5, 0.5, 0.5),
            connect_timeout_s=0.5,
        )
        dev = FakeDevice()
        leader = fake_leader(dev, cfg, calibration(zero=(1000, 2000, 3000)))
        await leader.connect()
        # The joints move: counts rise by 16 per 1 ms frame on joint 0 (about 6 rad/s).
        for k in range(1, 12):
            dev.send_state(counts=(1000 + 16 * k, 2000, 3000))
        await settle(lambda: leader._state is not None and leader._state.dq[0] > 5.0)
        state = await leader.read()
        tau_ff, q_t = vec([0.2, 0.5, 3.0]), vec([0.1, 0.4, -0.4])
        teleop = LeaderCommand(0, q_t, vec([0.0] * 3), vec([0.02] * 3), tau_ff, True)
        await leader.command(teleop)
        await leader.command(dataclasses.replace(teleop, friction_comp=False, kp=vec([8.0] * 3)))
        await leader.command(dataclasses.replace(teleop, tau_ff=vec([np.nan, 0.0, 0.0])))
        with pytest.raises(DeviceError, match="2 joints"):
            await leader.command(dataclasses.replace(teleop, q_target=vec([0.0, 0.0])))
        await leader.close()
        t, m, nan, off = dev.commands
        fric = 0.1 * np.tanh(state.dq / cfg.friction_smoothing) + 0.5 * state.dq
        expect = np.clip(tau_ff + fric, -1.0, [1.0, 1.0, 0.5]) * [1, -1, 1]
        assert t.mode == CommandMode.TELEOP and np.allclose(t.tau_ff, expect, atol=1e-6)
        assert m.mode == CommandMode.MIRROR and np.allclose(m.tau_ff, np.clip(tau_ff, -1.0, [1, 1, 0.5]) * [1, -1, 1], atol=1e-6)
        scale = 2 * math.pi / (16384 * np.array([1.0, 2.0, 1.0]))
        theta = scale * np.array([1000, 2000, 3000]) + np.array([1, -1, 1]) * (q_t - np.array([0.0, 0.3, -0.5]))
        assert np.allclose(t.q_target, theta, atol=1e-5) and np.allclose(m.kp, 8.0)
        assert np.allclose(t.tau_max, [1.0, 1.0, 0.5])
        assert nan.mode == CommandMode.OFF and leader.counters["commands_invalid"] == 1
        assert off.mode == CommandMode.OFF and all(v == 0.0 for v in off.tau_ff)  # torques off at close

    asyncio.run(main())


def test_state_from_counts_and_faults_go_stale() -> None:
    async def main() -> None:
        dev = FakeDevice()
        leader = fake_leader(dev, cal=calibration(zero=(500, 500, 500)))
        await leader.connect()
        dev.send_state(counts=(500 + 4096, 500, 500 - 8192))
        await settle(lambda: leader._state.seq == dev.seq)
        s = await leader.read()
        assert np.allclose(s.q, [math.pi / 2, 0.3, -0.5 - math.pi], atol=1e-9)
        assert s.orientation is not None and rotation_angle(s.orientation, np.eye(3)) < 1e-3
        assert not s.q.flags.writeable and not s.orientation.flags.writeable
        dev.push(b"\x13\x37garbage\x00\x00")  # the reader shrugs it off
        dev.send_state(counts=(500, 500, 500), faults=0x0004)  # overcurrent
        await settle(lambda: leader.counters["device_fault_frames"] == 1)
        assert (await leader.read()).seq == s.seq  # a faulted device's state is not published: it goes stale
        assert "OVERCURRENT" in leader.device_fault
        assert leader.counters["frames_malformed"] >= 1 and leader.counters["reader_errors"] == 0
        await leader.close()

    asyncio.run(main())


# ---------------------------------------------------------------------------- on the emulator
def emulator(hand: object = None, **kw: object) -> LeaderEmulator:
    cfg = EmulatorConfig.for_leader(serial_config(), **kw)
    return LeaderEmulator(robot("leader"), hand, cfg)  # type: ignore[arg-type]


def test_full_path_on_the_emulator_matches_ground_truth() -> None:
    async def main() -> None:
        with emulator(StillHand(), imu=ImuSimConfig(magnetometer=True)) as emu:
            cal = await asyncio.to_thread(record_calibration, serial_config(), port=emu.port, duration_s=0.3)
            # The gravity alignment recovers the emulated IMU's mounting tilt.
            assert math.degrees(rotation_angle(np.asarray(cal.imu_alignment), np.asarray(emu.cfg.imu.mount))) < 0.2
            assert cal.mag_reference is not None and cal.device_id == emu.cfg.device_id
            leader = SerialLeader(robot("leader"), serial_config(), cal, port=emu.port)
            await leader.connect()
            emu.undock()
            await asyncio.sleep(0.3)
            s, truth = await leader.read(), emu.truth()
            step = 2 * math.pi / 16384
            assert np.allclose(s.q, truth.q, atol=2 * step + 0.01)  # a few ms apart, one count each
            assert math.degrees(rotation_angle(s.orientation, truth.rotation)) < 1.0
            assert time.monotonic_ns() - s.t_ns < 20_000_000
            assert leader.has_magnetometer and leader.counters["frames_bad_crc"] == 0
            # A device that restarts behind the open port falls silent; the driver asks again.
            emu.silence()
            await settle(lambda: leader.counters["stream_restarts"] >= 1, timeout=1.0)
            await settle(lambda: time.monotonic_ns() - leader._state.t_ns < 5_000_000, timeout=1.0)
            await leader.close()

    asyncio.run(main())


def test_gravity_compensation_holds_the_arm_and_heartbeat_drops_it() -> None:
    """Physics: gravity feed-forward from RNEA keeps the free arm still; without commands it falls."""

    async def main() -> None:
        model = robot("leader")
        with emulator(None) as emu:  # nobody holds the handle
            cal = await asyncio.to_thread(record_calibration, serial_config(), port=emu.port, duration_s=0.2)
            leader = SerialLeader(model, serial_config(), cal, port=emu.port)
            await leader.connect()
            zero, kd = vec([0.0] * 3), vec([0.02] * 3)
            s0 = await leader.read()
            t0 = time.monotonic()
            while time.monotonic() - t0 < 0.6:  # low teleop gains: only gravity holds it up
                s = await leader.read()
                await leader.command(LeaderCommand(0, s.q, zero, kd, vec(model.gravity(s.q)), False))
                await asyncio.sleep(0.001)
            held = emu.truth()
            assert not held.docked and held.torque_on
            assert np.max(np.abs(held.q - s0.q)) < 0.02
            t_stop = time.monotonic()
            await asyncio.sleep(0.4)  # commands stop: after 100 ms the device lets go
            fell = emu.truth()
            assert not fell.torque_on and emu.stats.heartbeat_trips == 1
            assert np.max(np.abs(fell.q - held.q)) > 0.1
            assert time.monotonic() - t_stop >= 0.1
            await leader.close()

    asyncio.run(main())


def test_noisy_link_every_corrupted_frame_rejected_every_intact_one_decoded() -> None:
    async def main() -> None:
        noisy = FaultProfile(name="noisy", bitflip_fraction=0.05, garbage_rate_hz=40.0)
        with emulator(StillHand(), faults=noisy) as emu:
            cal = await asyncio.to_thread(record_calibration, serial_config(), port=emu.port, duration_s=0.2)
            leader = SerialLeader(robot("leader"), serial_config(), cal, port=emu.port)
            emu.silence()  # nothing in flight: both sides count the same frames from here
            await asyncio.sleep(0.01)
            c0 = dict(emu.stats.__dict__)
            await leader.connect()
            await asyncio.sleep(1.0)
            emu.silence()
            await asyncio.sleep(0.1)
            c = leader.counters
            sent = emu.stats.state_frames - c0["state_frames"] + emu.stats.info_frames - c0["info_frames"]
            bad = emu.stats.frames_corrupted - c0["frames_corrupted"]
            assert bad > 10 and emu.stats.garbage_bursts > 5
            assert c["frames_ok"] == sent - bad  # nothing corrupted got through, nothing intact was lost
            assert c["frames_bad_crc"] + c["frames_truncated"] + c["frames_malformed"] >= bad
            assert c["bytes_skipped"] >= emu.stats.garbage_bytes - c0["garbage_bytes"]
            assert c["seq_gaps"] >= 1 and c["reader_errors"] == 0
            await leader.close()

    asyncio.run(main())


def test_disconnect_holds_the_follower_reconnects_and_waits_for_the_operator() -> None:
    """Port gone at 0.6 s for 0.5 s: HOLD within 60 ms of the last frame, back within 1 s of the
    port's return, and TELEOP again only after an operator RESUME."""

    async def main() -> None:
        cfg = CopilotConfig(follower=FollowerConfig(driver="kinematic"))
        lm, fm = robot("leader"), robot("panda")
        emu_cfg = EmulatorConfig.for_leader(serial_config(), faults=FaultProfile(disconnect_at_s=0.6, disconnect_for_s=0.5))
        emu = LeaderEmulator(lm, StillHand(), emu_cfg)
        modes: dict[str, Mode] = {}
        with emu:
            cal = await asyncio.to_thread(record_calibration, serial_config(), port=emu.port, duration_s=0.2)
            emu._t0_ns = time.monotonic_ns() + 3600 * 10**9  # hold the fault clock: the operator starts it in TELEOP
            leader = SerialLeader(lm, serial_config(), cal, port=emu.port)
            follower = KinematicFollower(fm, cfg.follower.home)
            c = Controller(
                cfg, leader=leader, follower=follower, leader_model=lm, follower_model=fm, policy=make_policy("replay")
            )
            holds = c.bus.holds.subscribe()
            states = c.bus.leader_state.subscribe(maxsize=10_000)
            ticks = c.bus.follower_command.subscribe(maxsize=10_000)  # one per control tick

            async def operator() -> None:
                # Resume until TELEOP (a resume is refused while the start-up data is stale), then
                # start the fault clock: the port goes away 0.1 s later, whatever the start took on
                # a loaded machine.
                t0 = time.monotonic()
                while c.mode is not Mode.TELEOP:
                    assert time.monotonic() - t0 < 20.0, "never got into TELEOP"
                    c.send(OperatorAction.RESUME)
                    await asyncio.sleep(0.05)
                emu._t0_ns = time.monotonic_ns() - 500_000_000
                await asyncio.sleep(0.05)
                modes["before"] = c.mode
                await settle(lambda: leader.counters["reconnects"] == 1, timeout=10.0)
                await asyncio.sleep(0.2)
                modes["reconnected"] = c.mode  # fresh data alone does not leave HOLD
                c.send(OperatorAction.RESUME)
                await asyncio.sleep(0.1)
                modes["resumed"] = c.mode
                c.stop()

            task = asyncio.create_task(operator())
            await c.run(30.0)  # until the operator stops it
            await task
        # The disconnect's HOLD is the first stale-data HOLD once the port is gone. A machine
        # starved by other work (two suites side by side) can also stall the reader for 50 ms
        # while the port is there: that HOLD is right too, and not the one under test.
        lost = emu.port_lost_ns[0]
        stale = [h for h in holds.drain() if "leader data stale" in h.reason]
        assert [h for h in stale if h.t_ns >= lost], "no HOLD after the port went away"
        t_hold = next(h.t_ns for h in stale if h.t_ns >= lost)
        starved_before = any(h.t_ns < lost for h in stale)
        assert len([h for h in stale if lost <= h.t_ns < leader.link_back_ns[0]]) == 1  # one HOLD for one outage
        last_frame = max(ls.t_ns for ls in states.drain() if ls.t_ns < t_hold)
        before = sorted(cmd.t_ns for cmd in ticks.drain() if cmd.t_ns < t_hold)
        tick_before = before[-1]
        # The control loop's own gaps between the last frame and the HOLD: a machine starved by
        # other work (another suite's SCHED_FIFO processes) can stop the loop itself for longer
        # than the watchdog, and then the HOLD comes at its first tick after that.
        gaps = np.diff([last_frame] + [t for t in before if t > last_frame] + [t_hold])
        loop_ran = gaps.max() <= 10_000_000
        # HOLD at the first control tick after the 50 ms watchdog expired, never before it ...
        assert 50_000_000 < t_hold - last_frame
        assert tick_before - last_frame <= 50_000_000 or not loop_ran, (tick_before - last_frame) * 1e-6
        # ... so within 60 ms of the last frame whenever the control loop itself kept its period
        # (a machine starved by other work can delay a 1 kHz tick by more than the 10 ms margin).
        late_loop = t_hold - tick_before > 9_000_000
        assert t_hold - last_frame <= 60_000_000 or late_loop, (t_hold - last_frame) * 1e-6
        assert emu.port_back_ns and leader.link_back_ns[0] - emu.port_back_ns[0] <= 1_000_000_000
        assert modes["reconnected"] == Mode.HOLD  # fresh data alone never leaves HOLD
        assert modes["before"] == Mode.TELEOP or starved_before
        assert modes["resumed"] == Mode.TELEOP
        assert leader.counters["reconnects"] == 1 and leader.counters["reader_errors"] == 0

    asyncio.run(main())


def test_headless_run_on_the_emulated_leader_reports_the_link() -> None:
    async def main() -> None:
        from copilot.app.run import run_headless

        cfg = CopilotConfig(leader=LeaderConfig(driver="emulated"), follower=FollowerConfig(driver="kinematic"))
        session, stats = await run_headless(cfg, 3.0, log=lambda s: None, leader_options={"faults": "noisy"})
        link = stats["leader"]
        assert set(link) == {"frames_ok", "frames_bad_crc", "bytes_skipped", "seq_gaps", "reconnects"}
        # Counts, not rates: a starved machine streams fewer frames, but every one is accounted for.
        assert link["frames_ok"] > 50 and link["bytes_skipped"] > 0
        emu = session.controller.leader.emulator
        # The emulator also counts the frames of the calibration session, which this driver never saw.
        assert link["frames_ok"] <= emu.stats.state_frames + emu.stats.info_frames - emu.stats.frames_corrupted
        assert stats["devices"]["leader"]["reader_errors"] == 0

    asyncio.run(main())


def test_registry_builds_the_serial_leader_only_with_a_calibration(tmp_path: Path) -> None:
    port = str(tmp_path / "port-that-is-never-opened")  # building a driver must not touch its port
    cfg = CopilotConfig(leader=LeaderConfig(driver="serial", serial=SerialLeaderConfig(port=port)))
    with pytest.raises(CalibrationError, match="copilot calibrate leader"):
        make_leader(cfg, robot("leader"))
    path = save_calibration(calibration(), tmp_path / "cal.json")
    cfg = CopilotConfig(leader=LeaderConfig(driver="serial", serial=SerialLeaderConfig(port=port, calibration=str(path))))
    leader = make_leader(cfg, robot("leader"))
    # The default puts the port's reader in a process of its own; nothing is started or opened yet.
    assert isinstance(leader, SerialLeaderProcess) and not leader.connected and leader._process is None
    threaded = dataclasses.replace(cfg.leader.serial, reader="thread")
    cfg = CopilotConfig(leader=LeaderConfig(driver="serial", serial=threaded))
    assert isinstance(make_leader(cfg, robot("leader")), SerialLeader)


def test_calibrate_and_emulate_commands(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from copilot.cli import main

    with emulator(StillHand()) as emu:
        out = tmp_path / "leader.json"
        assert main(["calibrate", "leader", "--port", emu.port, "--out", str(out), "--seconds", "0.2"]) == 0
    cal = load_calibration(out, joints=3, device_id=DEVICE_ID)
    assert np.array_equal(cal.zero_counts, emu.counts(emu.reference))
    capsys.readouterr()
    assert main(["emulate", "leader", "--duration", "0.2", "--link", str(tmp_path / "port")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == str(tmp_path / "port") and json.loads(lines[-1])["emulator"]["ticks"] > 50
    assert not (tmp_path / "port").exists()  # the port is gone with the emulator


def test_run_flags_and_fault_profiles(capsys: pytest.CaptureFixture[str]) -> None:
    from copilot.cli import build_parser, main
    from sim.emulators.leader import fault_profile

    args = build_parser().parse_args(["run", "--sim", "--headless", "--leader", "emulated", "--leader-faults", "noisy"])
    assert (args.leader, args.leader_faults) == ("emulated", "noisy")
    assert main(["run", "--sim", "--headless", "--leader-faults", "noisy"]) == 2
    assert "--leader emulated" in capsys.readouterr().err
    assert fault_profile("disconnect").disconnect_at_s == 5.0 and fault_profile("disconnect").disconnect_for_s == 2.0
    assert fault_profile("noisy").bitflip_fraction == 0.01
    with pytest.raises(ConfigError, match="known: none, noisy, disconnect"):
        fault_profile("lightning")
