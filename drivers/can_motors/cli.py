"""``copilot emulate motors``: MIT-mode CAN motors emulated on a python-can bus.

On a SocketCAN virtual interface (``sudo ip link add dev vcan0 type vcan && sudo ip link set up
vcan0``) the emulator answers the real drivers of another process, exactly as motors would. The
``virtual`` interface reaches only its own process (the tests use it that way).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from copilot.cliargs import fraction, int_range, non_negative_float, non_negative_int, positive_float, positive_int
from copilot.jsonio import dumps

__all__ = ["register"]


def _emulate_subparsers(sub: argparse._SubParsersAction) -> argparse._SubParsersAction:
    """The ``emulate`` command's subcommands, shared with the other drivers' emulators."""
    parser = sub.choices.get("emulate")
    if parser is None:
        parser = sub.add_parser("emulate", help="device emulators that the real drivers can talk to")
        return parser.add_subparsers(dest="emulated", required=True)
    for action in parser._actions:  # registered by another module first: add to its subcommands
        if isinstance(action, argparse._SubParsersAction):
            return action
    return parser.add_subparsers(dest="emulated", required=True)


def _ids(text: str) -> list[int]:
    try:
        ids = [int(t, 0) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"motor ids must be integers separated by commas, got {text!r}") from None
    if not ids:
        raise argparse.ArgumentTypeError("at least one motor id")
    return ids


def _emulate_motors(args: argparse.Namespace) -> int:
    import threading

    from copilot.errors import ConfigError
    from drivers.can_motors.bus import CanSettings, joint_motors
    from drivers.can_motors.mit import motor_limits
    from sim.emulators.can_motors import EmulatorConfig, JointPhysics, MotorEmulator

    settings = CanSettings(
        interface=args.interface, channel=args.channel, bitrate=args.bitrate, host_id=args.host_id, id_bits=args.id_bits
    )
    try:
        joints = joint_motors(args.ids, [motor_limits(args.motor, "--motor")] * len(args.ids))
        config = EmulatorConfig(drop_replies=args.drop, corrupt_ids=args.corrupt, heartbeat_s=args.heartbeat_ms * 1e-3)
        physics = JointPhysics(inertia=args.inertia)
    except ConfigError as err:
        raise ConfigError(f"emulate motors: {err}") from err
    emu = MotorEmulator(joints, settings=settings, physics=physics, config=config)
    try:
        emu.start()
    except Exception as err:  # python-can raises many kinds; the message says what and where
        from copilot.errors import ConnectionLost

        raise ConnectionLost(f"emulate motors: cannot open {args.interface} {args.channel}: {err}") from err
    print(
        f"emulating MIT motors {', '.join(map(str, args.ids))} ({args.motor}) on {args.interface} {args.channel}; "
        f"replies on id {args.host_id}" + ("" if args.duration else "; Ctrl-C stops"),
        file=sys.stderr,
        flush=True,
    )
    done = threading.Event()
    try:
        done.wait(args.duration if args.duration else None)
    except KeyboardInterrupt:
        pass
    finally:
        emu.stop()
    result: dict[str, Any] = {"counters": emu.counters, "motors": {}}
    for mid in args.ids:
        m = emu.motor(mid)
        result["motors"][str(mid)] = {"enabled": m.enabled, "position_rad": m.position, "torque_nm": m.torque}
    print(dumps(result))
    return 0


def register(sub: argparse._SubParsersAction, bench: argparse._SubParsersAction) -> None:
    """Add ``copilot emulate motors``."""
    esub = _emulate_subparsers(sub)
    p = esub.add_parser("motors", help="MIT-mode CAN motors on a python-can bus (prints their counters at exit)")
    p.add_argument("--ids", type=_ids, required=True, help="motor CAN ids, e.g. 1,2,3")
    p.add_argument("--interface", default="socketcan", help="python-can interface (default: socketcan)")
    p.add_argument("--channel", default="vcan0", help="interface channel (default: vcan0)")
    p.add_argument("--bitrate", type=positive_int, default=1_000_000, help="bit rate [bit/s]")
    p.add_argument("--motor", default="DM4310", help="motor model (sets the fixed-point ranges)")
    p.add_argument("--host-id", type=non_negative_int, default=0, help="arbitration id of the replies (the motors' master id)")
    p.add_argument("--id-bits", type=int_range(1, 8), default=8, help="bits of the reply's first byte holding the motor id")
    p.add_argument("--inertia", type=positive_float, default=0.005, help="inertia of each emulated joint [kg m^2]")
    p.add_argument(
        "--heartbeat-ms", type=positive_float, default=100.0, help="torque off after this long without set-points [ms]"
    )
    p.add_argument("--drop", type=fraction, default=0.0, help="probability of dropping a reply (fault injection)")
    p.add_argument("--corrupt", type=fraction, default=0.0, help="probability of a reply with a wrong motor id")
    p.add_argument("--duration", type=non_negative_float, default=0.0, help="stop after this long [s] (default: 0, until Ctrl-C)")
    p.set_defaults(func=_emulate_motors)
