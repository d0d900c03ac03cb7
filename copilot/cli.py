"""The ``copilot`` command line.

Parsers are declared here; each subcommand's implementation is imported only when it runs, so
``copilot bench ik`` does not pay for MuJoCo, torch or Textual.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import sys
from typing import Any, Sequence

from copilot.errors import CopilotError

__all__ = ["main", "build_parser"]


def _emit(result: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(result))
    else:
        print(json.dumps(result, indent=2))


def _bench_ik(args: argparse.Namespace) -> int:
    from copilot.bench.ik import IKBenchConfig, run_ik_bench

    cfg = IKBenchConfig(samples=args.samples, seed=args.seed)
    _emit(run_ik_bench(args.urdf, args.ee, cfg), args.json)
    return 0


def _bench_mapping(args: argparse.Namespace) -> int:
    from copilot.bench.mapping import MappingBenchConfig, run_mapping_bench

    _emit(run_mapping_bench(MappingBenchConfig(ticks=args.ticks, seed=args.seed)), args.json)
    return 0


def _run(args: argparse.Namespace) -> int:
    import asyncio

    from copilot.config import load_config
    from sim.headless import run_headless, write_stats

    if not args.sim:
        raise CopilotError("copilot run needs --sim for now (hardware drivers come with their config)")
    if not args.headless:
        raise CopilotError("copilot run without --headless is the console: use `copilot tui`")
    cfg = load_config(args.config)
    if args.leader:
        cfg = dataclasses.replace(cfg, leader=dataclasses.replace(cfg.leader, driver=args.leader))
    leader_options = None
    if args.leader_faults:
        if cfg.leader.driver != "emulated":
            raise CopilotError("--leader-faults injects faults into the emulated device: add --leader emulated")
        leader_options = {"faults": args.leader_faults}
    session, stats = asyncio.run(
        run_headless(
            cfg, args.duration, log=lambda s: print(s, file=sys.stderr), record=args.record,
            leader_options=leader_options,
        )
    )
    if args.stats_json:
        write_stats(stats, args.stats_json)
    control = stats["loops"]["control"]
    print(
        f"control {control['hz']:.1f} Hz, p99 {control['period_ms_p99']:.3f} ms, {control['overruns']} overruns; "
        f"tracking p99 {stats['tracking_err_mm_p99']:.2f} mm; {len(stats['switches'])} switches, "
        f"{len(stats['holds'])} holds",
        file=sys.stderr,
    )
    link = stats.get("leader", {})
    if link.get("frames_ok"):
        print(
            f"leader link: {link['frames_ok']} frames ok, {link['frames_bad_crc']} bad CRC, "
            f"{link['bytes_skipped']} bytes skipped, {link['seq_gaps']} sequence gaps, {link['reconnects']} reconnects",
            file=sys.stderr,
        )
    if "recording" in stats:
        r = stats["recording"]
        print(f"recorded {r['demos']} demos, {r['clips']} clips, {r['steps']} steps, {r['dropped']} dropped "
              f"under {r['dir']}" + (f"; error: {r['error']}" if r["error"] else ""), file=sys.stderr)
    return 0


def _bench_loop(args: argparse.Namespace) -> int:
    from sim.bench_loop import run_loop_bench

    _emit(run_loop_bench(duration_s=args.duration), args.json)
    return 0


def _add_run(sub: argparse._SubParsersAction) -> None:
    run = sub.add_parser("run", help="run the controller (headless, on the simulated devices)")
    run.add_argument("--sim", action="store_true", help="simulated leader and MuJoCo follower")
    run.add_argument("--headless", action="store_true", help="no console: run the scenario and exit")
    run.add_argument("--duration", type=float, default=10.0, help="run length [s]")
    run.add_argument("--stats-json", default=None, help="write the run statistics to this file")
    run.add_argument("--config", default=None, help="TOML configuration (default: the simulated setup)")
    run.add_argument("--record", default=None, metavar="DIR", help="record demos and takeover clips under DIR")
    run.add_argument(
        "--leader", default=None, metavar="DRIVER",
        help="leader driver, overriding the config (sim, emulated: the real serial driver on the firmware emulator)",
    )
    run.add_argument(
        "--leader-faults", default=None, metavar="PROFILE",
        help="faults of the emulated leader: noisy (bit flips, garbage) or disconnect (port away at 5 s for 2 s)",
    )
    run.set_defaults(func=_run)


def _add_bench(sub: argparse._SubParsersAction) -> argparse._SubParsersAction:
    bench = sub.add_parser("bench", help="benchmarks that print one JSON object")
    bsub = bench.add_subparsers(dest="bench", required=True)

    ik = bsub.add_parser("ik", help="IK success, accuracy and time on a URDF")
    ik.add_argument("--urdf", required=True, help="URDF path, or relative to example-robot-data's robots/")
    ik.add_argument("--ee", required=True, help="end-effector frame name")
    ik.add_argument("--samples", type=int, default=2000)
    ik.add_argument("--seed", type=int, default=0)
    ik.add_argument("--json", action="store_true", help="print compact JSON on one line")
    ik.set_defaults(func=_bench_ik)

    mp = bsub.add_parser("mapping", help="one full mapping tick: reference leader and Panda")
    mp.add_argument("--ticks", type=int, default=5000)
    mp.add_argument("--seed", type=int, default=0)
    mp.add_argument("--json", action="store_true")
    mp.set_defaults(func=_bench_mapping)

    lp = bsub.add_parser("loop", help="the 1 kHz control loop on the simulated devices")
    lp.add_argument("--duration", type=float, default=10.0)
    lp.add_argument("--json", action="store_true")
    lp.set_defaults(func=_bench_loop)
    return bsub


# Packages that add subcommands: each module defines ``register(sub, bench)`` that adds parsers to
# the top-level subparsers and to the ``bench`` subparsers. Registering must stay cheap: the
# implementation of a command is imported only when it runs.
EXTENSIONS: tuple[str, ...] = ("drivers.cli", "drivers.can_cli", "copilot.recording.cli", "policy.cli", "tui.cli", "sim.cli")


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser (also used by the tests)."""
    parser = argparse.ArgumentParser(prog="copilot", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _add_run(sub)
    bench = _add_bench(sub)
    for name in EXTENSIONS:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name is None or not (name == err.name or name.startswith(err.name + ".")):
                raise  # a real import error inside an existing package must surface
            continue  # that package adds no commands (yet)
        module.register(sub, bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``copilot`` console script; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CopilotError as err:
        print(f"copilot: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
