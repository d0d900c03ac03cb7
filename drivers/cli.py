"""Leader device commands: ``copilot emulate leader``, ``copilot calibrate leader``, and the benchmarks
``copilot bench leader`` (emulator to bus latency and driver CPU) and ``copilot bench leader-fuzz``
(the decoder against random bytes and bit-flipped frames, at the issue's full counts).

Registering is cheap: every implementation is imported when its command runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from copilot.cliargs import fraction, non_negative_float, non_negative_int, positive_float, positive_int, writable_file
from copilot.jsonio import dumps

__all__ = ["register", "fuzz_decoder", "bench_leader"]


# ---------------------------------------------------------------------------- shared parsers
def _group(sub: argparse._SubParsersAction, name: str, help_: str, dest: str) -> argparse._SubParsersAction:
    """The subcommands of top-level ``name``, created here or by another driver module first."""
    parser = sub.choices.get(name)
    if parser is None:
        return sub.add_parser(name, help=help_).add_subparsers(dest=dest, required=True)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action
    return parser.add_subparsers(dest=dest, required=True)


def _leader_config(path: str | None) -> Any:
    from copilot.config import load_config

    return load_config(path).leader


def _serial_section(lc: Any) -> Any:
    from drivers.leader.config import serial_settings  # pyserial-free, but only when a command runs

    return serial_settings(lc)


def _model(leader_cfg: Any) -> Any:
    from copilot.kinematics import RobotModel, reference_leader_urdf

    return RobotModel(leader_cfg.urdf or reference_leader_urdf(), leader_cfg.ee_frame)


# ---------------------------------------------------------------------------- emulate
def _hand(kind: str) -> Any:
    from sim.emulators.leader import StillHand
    from sim.leader import ScriptedHand

    return {"scripted": ScriptedHand(), "still": StillHand(), "none": None}[kind]


def _emulate_leader(args: argparse.Namespace) -> int:
    from sim.emulators.leader import EmulatorConfig, ImuSimConfig, LeaderEmulator, fault_profile

    lc = _leader_config(args.config)
    cfg = EmulatorConfig.for_leader(
        _serial_section(lc),
        faults=fault_profile(args.faults),
        rate_hz=args.rate,
        docked=not args.undocked,
        seed=args.seed,
        imu=ImuSimConfig(magnetometer=args.magnetometer),
    )
    emu = LeaderEmulator(_model(lc), _hand(args.hand), cfg, link=args.link)
    from copilot.shutdown import SHUTDOWN

    done = threading.Event()
    # SIGINT, SIGTERM, SIGHUP end the emulation the normal way (counters printed, exit 128 + N).
    remove = SHUTDOWN.set_stop(lambda _: done.set())
    print(emu.start(), flush=True)  # the port path, first line: scripts read it
    try:
        done.wait(args.duration if args.duration > 0 else None)
    finally:
        remove()
        emu.stop()
    print(dumps({"emulator": emu.stats.__dict__, "last_error": emu.last_error}), flush=True)
    return 0


# ---------------------------------------------------------------------------- calibrate
def _calibrate_leader(args: argparse.Namespace) -> int:
    if args.out:
        writable_file(args.out, "--out", parents=True)  # before the drivers are imported
    from copilot.errors import CalibrationError
    from drivers.leader.calibration import record_calibration, save_calibration

    lc = _leader_config(args.config)
    sc = _serial_section(lc)
    out = args.out or sc.calibration
    if not out:
        raise CalibrationError("calibrate leader: no output file: pass --out PATH or set [leader.serial] calibration")
    writable_file(out, "--out" if args.out else "[leader.serial] calibration", parents=True)
    port = args.port or sc.port

    def say(text: str) -> None:
        print(f"{port}: {text}", file=sys.stderr, flush=True)

    if not args.wait_button:
        say(f"recording {args.seconds:.1f} s: keep the handle still in its reference pose")
    cal = record_calibration(
        sc, port=port, duration_s=args.seconds, wait_button=args.wait_button, button_timeout_s=args.button_timeout, prompt=say
    )
    path = save_calibration(cal, out)
    print(
        dumps(
            {
                "calibration": str(path),
                "device_id": cal.device_id,
                "joints": cal.joints,
                "zero_counts": cal.zero_counts,
                "magnetometer": cal.mag_reference is not None,
            }
        )
    )
    return 0


# ---------------------------------------------------------------------------- bench: fuzz
def fuzz_decoder(
    n_bytes: int = 1_000_000, n_frames: int = 100_000, flip: float = 0.01, seed: int = 0, joints: int = 3
) -> dict[str, Any]:
    """The decoder on ``n_bytes`` random bytes, then on ``n_frames`` valid frames of which a fraction
    ``flip`` carry one flipped bit, each fed in random-sized reads. Checks every frame by sequence.
    """
    from drivers.leader.protocol import StateFrame, StreamDecoder, encode_frame

    rng = np.random.default_rng(seed)
    out: dict[str, Any] = {"random_bytes": n_bytes, "frames": n_frames, "flip_fraction": flip}
    exceptions = 0
    dec = StreamDecoder()
    t0 = time.perf_counter()
    junk = rng.bytes(n_bytes)
    accepted_junk = 0
    i = 0
    while i < len(junk):
        k = int(rng.integers(1, 4097))
        try:
            accepted_junk += len(dec.feed(junk[i : i + k]))
        except Exception:  # noqa: BLE001 - the property under test: this must never happen
            exceptions += 1
        i += k
    out["random_frames_accepted"] = accepted_junk
    out["random_bytes_skipped"] = dec.stats.bytes_skipped
    out["random_s"] = round(time.perf_counter() - t0, 3)

    frames, corrupted, wire = [], set(), bytearray()
    for seq in range(1, n_frames + 1):
        f = StateFrame(
            seq=seq,
            t_us=seq * 1000,
            counts=tuple(int(c) for c in rng.integers(-(2**31), 2**31, joints)),
            gripper=float(rng.random()),
            buttons=int(rng.integers(0, 4)),
            gyro=tuple(rng.normal(0, 1, 3).tolist()),
            accel=tuple(rng.normal(0, 10, 3).tolist()),
            mag=tuple(rng.normal(0, 40, 3).tolist()),
            status=5,
        )
        w = bytearray(encode_frame(f))
        if rng.random() < flip:
            j = int(rng.integers(0, len(w)))
            w[j] ^= 1 << int(rng.integers(0, 8))
            corrupted.add(seq)
        frames.append(f)
        wire += w
    dec = StreamDecoder()
    t0 = time.perf_counter()
    decoded: dict[int, Any] = {}
    i, data = 0, bytes(wire)
    while i < len(data):
        k = int(rng.integers(1, 4097))
        try:
            for got in dec.feed(data[i : i + k]):
                decoded[got.seq] = got  # type: ignore[union-attr]  # only state frames are sent: another kind raises, counted below
        except Exception:  # noqa: BLE001
            exceptions += 1
        i += k
    out["frames_s"] = round(time.perf_counter() - t0, 3)
    intact = set(range(1, n_frames + 1)) - corrupted
    out["frames_corrupted"] = len(corrupted)
    out["corrupted_accepted"] = len(corrupted & decoded.keys())
    out["intact_lost"] = len(intact - decoded.keys())
    out["intact_mismatched"] = sum(1 for s in intact & decoded.keys() if not _same(decoded[s], frames[s - 1]))
    out["decoder"] = dec.stats.as_dict()
    out["exceptions"] = exceptions
    out["ok"] = (
        exceptions == 0
        and accepted_junk == 0
        and out["corrupted_accepted"] == 0
        and out["intact_lost"] == 0
        and out["intact_mismatched"] == 0
    )
    return out


def _same(a: Any, b: Any) -> bool:
    """Equal up to the wire's float32 fields and 16-bit gripper."""
    return (
        a.seq == b.seq
        and a.t_us == b.t_us
        and a.counts == b.counts
        and a.buttons == b.buttons
        and abs(a.gripper - b.gripper) <= 1.0 / 65535
        and np.allclose(a.gyro, b.gyro, rtol=1e-6, atol=1e-30)
        and np.allclose(a.accel, b.accel, rtol=1e-6, atol=1e-30)
        and np.allclose(a.mag, b.mag, rtol=1e-6, atol=1e-30)
    )


def _bench_fuzz(args: argparse.Namespace) -> int:
    result = fuzz_decoder(args.bytes, args.frames, args.flip, args.seed)
    print(dumps(result) if args.json else dumps(result, indent=2))
    return 0 if result["ok"] else 1


# ---------------------------------------------------------------------------- bench: latency
def _pcts(a: np.ndarray) -> dict[str, float]:
    if a.size == 0:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0}
    p50, p99, pmax = np.percentile(a, [50, 99, 100])
    return {"p50": round(float(p50), 4), "p99": round(float(p99), 4), "max": round(float(pmax), 4)}


class _Probe:
    """Collects (seq, device t_us, arrival ns, published ns) from the driver's reader thread."""

    def __init__(self, size: int) -> None:
        self.rows = np.zeros((size, 4), dtype=np.int64)
        self.n = 0

    def __call__(self, seq: int, t_us: int, arrived: int, published: int) -> None:
        if self.n < self.rows.shape[0]:
            self.rows[self.n] = (seq, t_us, arrived, published)
            self.n += 1


def _start_emulator_process(link: Path, rate: float, faults: str, config: str | None) -> subprocess.Popen[str]:
    cmd = [
        sys.executable,
        "-m",
        "copilot.cli",
        "emulate",
        "leader",
        "--link",
        str(link),
        "--hand",
        "still",
        "--rate",
        str(rate),
        "--faults",
        faults,
    ]
    if config:
        cmd += ["--config", config]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline().strip()
    if not line:
        err = proc.stderr.read() if proc.stderr else ""
        raise RuntimeError(f"the emulator did not start: {err.strip()[-400:]}")
    return proc


def bench_leader(
    duration_s: float = 5.0,
    rate_hz: float = 1000.0,
    faults: str = "none",
    inprocess: bool = False,
    config: str | None = None,
    reader: str | None = None,
) -> dict[str, Any]:
    """Emulator to bus at ``rate_hz``: latency of each frame from its write to the leader state being
    readable in this process, and on the bus after a control loop at ``rate_hz`` published it; the
    driver's CPU in this process (under the loop's GIL) and, with the reader in a process of its
    own, that process's CPU.

    Args:
        reader: "process" or "thread" (default: the configuration's ``[leader.serial] reader``).
    """
    import asyncio

    from copilot.bus import Bus
    from copilot.messages import LeaderCommand, vec
    from copilot.timing import PeriodicTimer
    from drivers.leader.calibration import record_calibration
    from drivers.leader.factory import serial_driver
    from sim.emulators.leader import EmulatorConfig, LeaderEmulator, StillHand, fault_profile

    lead = _leader_config(config)
    model, lc = _model(lead), _serial_section(lead)
    if reader is not None:
        lc = dataclasses.replace(lc, reader=reader)
    tmp = tempfile.mkdtemp(prefix="copilot-bench-leader-")
    link = Path(tmp) / "leader"
    emu = proc = None
    if inprocess:
        emu_cfg = EmulatorConfig.for_leader(lc, rate_hz=rate_hz, faults=fault_profile(faults))
        emu = LeaderEmulator(model, StillHand(), emu_cfg, link=link)
        emu.start()
    else:
        proc = _start_emulator_process(link, rate_hz, faults, config)
    probe = _Probe(int(rate_hz * (duration_s + 5)))
    bus_rows: list[tuple[int, int]] = []
    try:
        cal = record_calibration(lc, port=str(link), duration_s=0.5)
        leader = serial_driver(model, lc, cal, port=str(link), probe=probe)

        async def run() -> dict[str, float]:
            bus = Bus()
            await leader.connect()
            kp, kd = vec(np.full(model.dof, 2.0)), vec(np.full(model.dof, 0.1))
            last = None
            cpu0, wall0, proc0 = leader.cpu_seconds(), time.monotonic(), time.process_time()
            probe.n = 0
            with PeriodicTimer(1.0 / rate_hz) as timer:
                while time.monotonic() - wall0 < duration_s:
                    await timer.tick()
                    ls = await leader.read()
                    if ls is not last:
                        bus.leader_state.publish(ls)
                        bus_rows.append((ls.seq, time.monotonic_ns()))
                        last = ls
                    await leader.command(LeaderCommand(time.monotonic_ns(), ls.q, kp, kd, vec(model.gravity(ls.q)), False))
            cpu1, wall = leader.cpu_seconds(), time.monotonic() - wall0
            proc_cpu = time.process_time() - proc0
            await leader.close()
            pct = {k: (cpu1[k] - cpu0[k]) / wall * 100 for k in cpu1}
            return {**pct, "process": proc_cpu / wall * 100, "wall": wall}

        cpu = asyncio.run(run())
    finally:
        emu_stats: Any = None
        if emu is not None:
            emu.stop()
            emu_stats = emu.stats.__dict__
        if proc is not None:
            proc.send_signal(signal.SIGINT)
            try:
                out, _ = proc.communicate(timeout=5)
                emu_stats = json.loads(out.strip().splitlines()[-1])["emulator"]
            except (subprocess.TimeoutExpired, ValueError, IndexError, KeyError):
                proc.kill()
        try:
            os.rmdir(tmp)
        except OSError:
            pass
    rows = probe.rows[: probe.n]
    available_ms = (rows[:, 3] - rows[:, 1] * 1000) * 1e-6
    arrival_ms = (rows[:, 2] - rows[:, 1] * 1000) * 1e-6
    t_us = {int(s): int(t) for s, t, _, _ in rows}
    bus_ms = np.array([(t - t_us[s] * 1000) * 1e-6 for s, t in bus_rows if s in t_us])
    c = leader.counters
    return {
        "rate_hz": rate_hz,
        "duration_s": round(cpu["wall"], 3),
        "emulator": "thread" if inprocess else "process",
        "faults": faults,
        "frames_ok": c["frames_ok"],
        "frames_bad": c["frames_bad_crc"] + c["frames_truncated"] + c["frames_malformed"] + c["frames_unsupported"],
        "seq_gaps": c["seq_gaps"],
        "frames_missed": c["frames_missed"],
        "states_published": int(probe.n),
        "latency_ms_write_to_arrival": _pcts(arrival_ms),
        "latency_ms_write_to_state": _pcts(available_ms),
        "latency_ms_write_to_bus": _pcts(bus_ms),
        "reader": lc.reader,
        # The driver's CPU in the controller's process: what it takes from the loop's GIL.
        "driver_cpu_pct": round(cpu["command"] + (cpu["read"] if lc.reader == "process" else cpu["reader"]), 2),
        "reader_cpu_pct": round(cpu["reader"], 2),
        "command_cpu_pct": round(cpu["command"], 2),
        "read_cpu_pct": round(cpu.get("read", 0.0), 2),
        "reader_process_cpu_pct": round(cpu["reader_process"], 2) if "reader_process" in cpu else None,
        "process_cpu_pct": round(cpu["process"], 2),
        "commands_sent": c["commands_sent"],
        "emulator_stats": emu_stats,
    }


def _bench_leader(args: argparse.Namespace) -> int:
    result = bench_leader(args.duration, args.rate, args.faults, args.inprocess, args.config, args.reader)
    print(dumps(result) if args.json else dumps(result, indent=2))
    return 0


# ---------------------------------------------------------------------------- registration
def register(sub: argparse._SubParsersAction, bench: argparse._SubParsersAction) -> None:
    """Add ``emulate leader``, ``calibrate leader``, ``bench leader`` and ``bench leader-fuzz``."""
    em = _group(sub, "emulate", "device emulators that the real drivers can talk to", "emulated")
    p = em.add_parser("leader", help="the leader's firmware on a pseudo-terminal: prints the port path")
    p.add_argument(
        "--config",
        default=None,
        help="TOML configuration (the [leader] section shapes the device; default: the reference leader)",
    )
    p.add_argument("--faults", default="none", help="fault profile: none, noisy, disconnect")
    p.add_argument("--link", default=None, help="path of the port symlink (default: a temporary path)")
    p.add_argument("--hand", choices=("scripted", "still", "none"), default="scripted", help="the operator's hand")
    p.add_argument("--rate", type=positive_float, default=1000.0, help="state frame rate [Hz]")
    p.add_argument("--magnetometer", action="store_true", help="the device has a magnetometer")
    p.add_argument("--undocked", action="store_true", help="start out of the reference cradle")
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed of the faults and the IMU noise")
    p.add_argument("--duration", type=non_negative_float, default=0.0, help="stop after this long [s] (default: 0, until Ctrl-C)")
    p.set_defaults(func=_emulate_leader)

    cal = _group(sub, "calibrate", "record a device calibration", "calibrated")
    c = cal.add_parser("leader", help="encoder zeros, IMU gravity alignment and yaw reference, at the reference pose")
    c.add_argument(
        "--config",
        default=None,
        help="TOML configuration ([leader.serial] port, calibration, reference_pose; default: the built-in settings)",
    )
    c.add_argument("--port", default=None, help="the device's port (default: [leader.serial] port)")
    c.add_argument("--out", default=None, help="calibration file to write (default: [leader.serial] calibration)")
    c.add_argument("--seconds", type=positive_float, default=1.0, help="how long to record [s]")
    c.add_argument("--wait-button", action="store_true", help="start recording once the handle's button is pressed and released")
    c.add_argument("--button-timeout", type=positive_float, default=120.0, help="how long to wait for the button [s]")
    c.set_defaults(func=_calibrate_leader)

    b = bench.add_parser("leader", help="emulator to bus at 1 kHz: latency p50/p99 and the driver's CPU")
    b.add_argument("--duration", type=positive_float, default=5.0, help="measured run length [s]")
    b.add_argument("--rate", type=positive_float, default=1000.0, help="state and control rate [Hz]")
    b.add_argument("--faults", default="none", help="emulator fault profile")
    b.add_argument("--inprocess", action="store_true", help="run the emulator as a thread of this process")
    b.add_argument(
        "--reader",
        choices=("process", "thread"),
        default=None,
        help="where the driver's port reader runs (default: [leader.serial] reader, a process of its own)",
    )
    b.add_argument("--config", default=None, help="TOML configuration (default: the reference leader)")
    b.add_argument("--json", action="store_true", help="print compact JSON on one line")
    b.set_defaults(func=_bench_leader)

    f = bench.add_parser("leader-fuzz", help="decoder fuzz: 10^6 random bytes, 10^5 frames with 1 %% bit flips")
    f.add_argument("--bytes", type=positive_int, default=1_000_000, help="random bytes fed to the decoder")
    f.add_argument("--frames", type=positive_int, default=100_000, help="valid frames fed to the decoder")
    f.add_argument("--flip", type=fraction, default=0.01, help="fraction of frames with a flipped bit")
    f.add_argument("--seed", type=non_negative_int, default=0, help="random seed")
    f.add_argument("--json", action="store_true", help="print compact JSON on one line")
    f.set_defaults(func=_bench_fuzz)
