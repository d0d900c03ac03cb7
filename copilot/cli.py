"""The copilot command line.

Parsers are declared here; each subcommand's implementation is imported only when it runs, so
``copilot bench ik`` does not pay for MuJoCo, torch or Textual.

Exit status: 0 done; 1 the command ran but failed (a recording error, a problem found by
``dataset verify``); 2 a bad argument or configuration (one line on stderr, before any work);
128 + N stopped by signal N (130 SIGINT, 143 SIGTERM, 129 SIGHUP) after the same safe shutdown
as the command's own quit (:mod:`copilot.shutdown`).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

from copilot.cliargs import Parser, counted, non_negative_int, positive_float, positive_int, writable_dir, writable_file
from copilot.errors import CopilotError
from copilot.jsonio import dumps

__all__ = ["main", "build_parser", "version"]

DESCRIPTION = "copilot: human-in-the-loop imitation learning with a tabletop leader and any follower arm"


def version() -> str:
    """copilot's installed version ("unknown" when run from a bare source tree)."""
    import importlib.metadata

    try:
        return importlib.metadata.version("copilot")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _emit(result: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(dumps(result))
    else:
        print(dumps(result, indent=2))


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

    from copilot.app.run import run_headless
    from copilot.app.session import is_simulated
    from copilot.app.stats import write_stats
    from copilot.shutdown import SHUTDOWN, signal_name

    cfg = _run_config(args)
    leader_options = None
    if args.leader_faults:
        if cfg.leader.driver != "emulated":
            raise CopilotError("--leader-faults injects faults into the emulated device: add --leader emulated")
        leader_options = {"faults": args.leader_faults}
    if cfg.leader.driver == "emulated":
        # The firmware is a microcontroller of its own: its emulator runs in a process of its own.
        leader_options = (leader_options or {}) | {"process": True}
    follower_options = None
    if args.follower_backend:
        if cfg.follower.driver != "franka":
            raise CopilotError(f"--follower-backend names the Franka's backend; this follower is {cfg.follower.driver!r}")
        follower_options = {"backend": args.follower_backend}
    scenario = is_simulated(cfg) if args.scenario is None else args.scenario
    commands = args.commands or ("none" if scenario else "stdin")
    if args.stats_json:
        writable_file(args.stats_json, "--stats-json")
    if args.record:
        writable_dir(args.record, "--record")
    log: Callable[[str], None] = lambda s: print(s, file=sys.stderr)  # noqa: E731

    async def run() -> tuple[Any, dict[str, Any]]:
        stop = asyncio.Event()

        def on_signal(signum: int) -> None:
            log(
                f"copilot run: {signal_name(signum)}: stopping (HOLD, closing the open files, stopping the devices); "
                "a second signal forces the exit"
            )
            stop.set()

        with SHUTDOWN.stopping_with(on_signal, asyncio.get_running_loop()):
            return await run_headless(
                cfg,
                args.duration,
                scenario=scenario,
                log=log,
                record=args.record,
                task=args.task,
                demos=args.demos,
                leader_options=leader_options,
                follower_options=follower_options,
                commands=sys.stdin if commands == "stdin" else None,
                stop=stop,
            )

    # A signal while the figures are written is noted; the shutdown is under way already.
    with SHUTDOWN.deferring():
        session, stats = asyncio.run(run())
        if SHUTDOWN.signum is not None:
            stats["stopped_by"] = signal_name(SHUTDOWN.signum)
        if args.stats_json:
            write_stats(stats, args.stats_json)
        _run_summary(stats)
    if SHUTDOWN.signum is not None:
        log(f"copilot run: stopped by {signal_name(SHUTDOWN.signum)}")
    failed = bool(stats.get("recording", {}).get("error")) or _policy_never_acted(stats)
    return 1 if failed else 0


def _policy_never_acted(stats: dict[str, Any]) -> bool:
    """The policy was asked and never gave an action (every query failed)."""
    return bool(stats["loops"].get("policy", {}).get("ticks", 0) > 0 and stats["policy"]["queries"] == 0)


def _run_config(args: argparse.Namespace) -> Any:
    """The configuration ``copilot run`` uses: ``--config`` (default: the simulated setup), with
    ``--sim`` (a real leader becomes the simulated one and a real follower the MuJoCo one; the
    config's simulated drivers stay) and then ``--leader`` applied."""
    from copilot.app.session import SIMULATED_FOLLOWERS, SIMULATED_LEADERS
    from copilot.config import load_config

    cfg = load_config(args.config)
    if args.sim:
        if cfg.leader.driver not in SIMULATED_LEADERS:
            cfg = dataclasses.replace(cfg, leader=dataclasses.replace(cfg.leader, driver="sim"))
        if cfg.follower.driver not in SIMULATED_FOLLOWERS:
            cfg = dataclasses.replace(cfg, follower=dataclasses.replace(cfg.follower, driver="mujoco"))
    if args.leader:
        cfg = dataclasses.replace(cfg, leader=dataclasses.replace(cfg.leader, driver=args.leader))
    if args.policy or args.task:
        from copilot.app.session import session_config

        cfg = session_config(cfg, policy=args.policy, task=args.task)
    return cfg


def _run_summary(stats: dict[str, Any]) -> None:
    control = stats["loops"]["control"]
    print(
        f"control {control['hz']:.1f} Hz, p99 {control['period_ms_p99']:.3f} ms, {control['overruns']} overruns; "
        f"tracking p99 {stats['tracking_err_mm_p99']:.2f} mm; {counted(len(stats['switches']), 'switch', 'switches')}, "
        f"{counted(len(stats['holds']), 'hold')}",
        file=sys.stderr,
    )
    holds = [h for h in stats["holds"] if h["reason"] != "shutdown"]
    if holds:  # each HOLD but the final one, with its reason (a fault's, the operator's)
        print("holds: " + "; ".join(f"{h['t_s']:.2f} s {h['reason']}" for h in holds), file=sys.stderr)
    p = stats["policy"]
    if p["errors"] or _policy_never_acted(stats):
        print(
            f"policy {p['name']}: {counted(p['queries'], 'action')}, {counted(p['errors'], 'failed query', 'failed queries')}"
            + (f"; last error: {p['last_error']}" if p["last_error"] else "")
            + ("; it never produced an action (exit status 1)" if _policy_never_acted(stats) else ""),
            file=sys.stderr,
        )
    ft = stats.get("finetune")
    if ft is not None and ft["state"] in ("done", "failed"):
        print(f"fine-tune {ft['state']}: {ft['message']}", file=sys.stderr)
    link = stats.get("leader", {})
    if link.get("frames_ok"):
        print(
            f"leader link: {link['frames_ok']} frames ok, {link['frames_bad_crc']} bad CRC, "
            f"{link['bytes_skipped']} bytes skipped, {link['seq_gaps']} sequence gaps, {link['reconnects']} reconnects",
            file=sys.stderr,
        )
    if "recording" in stats:
        r = stats["recording"]
        print(
            f"recorded {counted(r['demos'], 'demo')}, {counted(r['clips'], 'clip')}, {r['steps']} steps, {r['dropped']} dropped "
            f"under {r['dir']}" + (f"; error: {r['error']}" if r["error"] else ""),
            file=sys.stderr,
        )
        if r["cameras"]:
            print(f"camera frames missing: {missing_frames_line(r)}", file=sys.stderr)


def missing_frames_line(recording: dict[str, Any]) -> str:
    """Per camera, the recorded steps that have no frame: "agentview 3 of 600 (0.5 %), wrist 0 of 600 (0.0 %)"."""
    steps = int(recording["steps"])
    parts = []
    for cam in recording["cameras"]:
        n = int(cam.get("missing_frames", 0))
        parts.append(f"{cam['name']} {n} of {steps} ({100.0 * n / steps if steps else 0.0:.1f} %)")
    return ", ".join(parts)


def _bench_loop(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from copilot.app.bench_loop import run_loop_bench_pair
    from copilot.config import CopilotConfig, load_config

    cfg = load_config(args.config) if args.config else CopilotConfig()
    if args.realtime is not None:
        cfg = replace(cfg, loops=replace(cfg.loops, realtime=args.realtime))
    _emit(run_loop_bench_pair(args.duration, load=args.load, during_finetune=args.during_finetune, cfg=cfg), args.json)
    return 0


def _add_run(sub: argparse._SubParsersAction[Parser]) -> None:
    run = sub.add_parser(
        "run",
        help="run the controller headless on the configured devices (the simulated setup by default)",
        description="Run the controller without a console on whatever --config names. On the simulated setup the "
        "scripted scenario plays; on real devices the controller starts in HOLD and takes the operator's commands "
        "from stdin, one per line (resume, takeover, handback, toggle, hold, recentre, alpha <value>, record start, "
        "record stop, quit), until a signal, quit or --duration.",
    )
    run.add_argument(
        "--sim",
        action="store_true",
        help="the simulated setup whatever the config says: a simulated leader and the MuJoCo follower",
    )
    run.add_argument("--headless", action="store_true", help="no console (always so: the console is `copilot tui`)")
    run.add_argument(
        "--duration",
        type=positive_float,
        default=None,
        help="run length [s] (default: 10 s for the scenario; on real devices until a signal or quit)",
    )
    run.add_argument(
        "--scenario",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="play the scripted scenario (default: on the simulated setup only; it needs a simulated leader and follower)",
    )
    run.add_argument(
        "--commands",
        choices=("stdin", "none"),
        default=None,
        help="where the operator's commands come from (default: stdin without the scenario, none with it)",
    )
    run.add_argument(
        "--follower-backend",
        default=None,
        metavar="SPEC",
        help="the Franka's backend, module:factory (sim.emulators.franka:FakeFranka: the fake arm; default: pylibfranka)",
    )
    run.add_argument(
        "--stats-json",
        default=None,
        metavar="FILE",
        help="write the run statistics to this file (checked writable before the run; default: none)",
    )
    run.add_argument("--config", default=None, help="TOML configuration (default: the simulated setup)")
    run.add_argument(
        "--record", default=None, metavar="DIR", help="record demos and takeover clips under DIR (created; default: no recording)"
    )
    run.add_argument(
        "--policy",
        metavar="CHECKPOINT",
        default=None,
        help="an ACT policy from this checkpoint (.safetensors, from copilot train or copilot experiment; "
        "default: the config's [policy], else replay)",
    )
    from sim.tasks import TASKS  # the names only; a task's module is imported when it is made

    run.add_argument(
        "--task",
        choices=tuple(TASKS),
        default=None,
        help="put a task's objects on the table (the experiment's scene; its scripted operator plays the person; "
        "default: the empty table)",
    )
    run.add_argument(
        "--demos",
        type=non_negative_int,
        default=0,
        metavar="N",
        help="with --task and --record: the scripted operator records N demonstrations, a new layout each, "
        "then the run ends (default: 0, the scenario)",
    )
    run.add_argument(
        "--leader",
        default=None,
        metavar="DRIVER",
        help="leader driver, overriding the config (sim, emulated: the real serial driver on the firmware emulator; "
        "default: the config's)",
    )
    run.add_argument(
        "--leader-faults",
        default=None,
        metavar="PROFILE",
        help="faults of the emulated leader: noisy (bit flips, garbage) or disconnect (the port goes away for 2 s, 5 s after "
        "the emulator starts: earlier on the run's clock, which starts once the devices connect; the controller "
        "holds; default: none)",
    )
    run.set_defaults(func=_run)


def _add_bench(sub: argparse._SubParsersAction[Parser]) -> argparse._SubParsersAction[Parser]:
    bench = sub.add_parser("bench", help="benchmarks that print one JSON object")
    bsub = bench.add_subparsers(dest="bench", required=True)

    ik = bsub.add_parser("ik", help="IK success, accuracy and time on a URDF")
    ik.add_argument("--urdf", required=True, help="URDF path, or relative to example-robot-data's robots/")
    ik.add_argument("--ee", required=True, help="end-effector frame name")
    ik.add_argument("--samples", type=positive_int, default=2000, help="poses tried in each test")
    ik.add_argument("--seed", type=non_negative_int, default=0, help="random seed")
    ik.add_argument("--json", action="store_true", help="print compact JSON on one line")
    ik.set_defaults(func=_bench_ik)

    mp = bsub.add_parser("mapping", help="one full mapping tick: reference leader and Panda")
    mp.add_argument("--ticks", type=positive_int, default=5000, help="ticks timed")
    mp.add_argument("--seed", type=non_negative_int, default=0, help="random seed")
    mp.add_argument("--json", action="store_true", help="print compact JSON on one line")
    mp.set_defaults(func=_bench_mapping)

    lp = bsub.add_parser("loop", help="the 1 kHz control loop on the simulated devices")
    lp.add_argument("--duration", type=positive_float, default=10.0, help="measured time [s], per run")
    lp.add_argument(
        "--load",
        type=non_negative_int,
        default=0,
        help="also run beside this many CPU-hog processes; both runs in one JSON (quiet, loaded) "
        "(default: 0, the quiet run only)",
    )
    lp.add_argument(
        "--during-finetune", action="store_true", help="the second run beside a real fine-tune instead of hogs (default: off)"
    )
    lp.add_argument(
        "--realtime",
        choices=("auto", "off", "required"),
        default=None,
        help="override [loops] realtime (default: the config's, auto)",
    )
    lp.add_argument("--config", default=None, help="TOML configuration (default: the simulated setup)")
    lp.add_argument("--json", action="store_true", help="print compact JSON on one line")
    lp.set_defaults(func=_bench_loop)
    return bsub


# Packages that add subcommands: each module defines ``register(sub, bench)`` that adds parsers to
# the top-level subparsers and to the ``bench`` subparsers. Registering must stay cheap: the
# implementation of a command is imported only when it runs.
EXTENSIONS: tuple[str, ...] = (
    "drivers.cli",
    "drivers.can_motors.cli",
    "copilot.recording.cli",
    "policy.cli",
    "tui.cli",
    "sim.cli",
)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser (also used by the tests)."""
    parser = Parser(
        prog="copilot",
        description=DESCRIPTION,
        epilog="exit status: 0 done, 1 failed, 2 bad argument or configuration, "
        "128+N stopped by signal N (130 Ctrl-C, 143 SIGTERM) after a safe shutdown",
    )
    parser.add_argument("--version", action="version", version=f"copilot {version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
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
    """Entry point of the ``copilot`` console script; returns the exit status.

    SIGINT, SIGTERM and SIGHUP go through :data:`copilot.shutdown.SHUTDOWN` for the whole
    command: 128 + the signal number after a safe stop, no traceback.
    """
    from copilot.shutdown import SHUTDOWN, Interrupted, exit_code, signal_name

    with SHUTDOWN.installed():
        try:
            args = build_parser().parse_args(argv)
            try:
                code = int(args.func(args) or 0)
            except CopilotError as err:
                print(f"copilot: error: {err}", file=sys.stderr)
                code = 2
            except BrokenPipeError:
                # The reader of stdout went away (``copilot dataset info ... | head -1``): that
                # is the reader's choice, not an error. Point stdout at /dev/null so that the
                # interpreter's final flush does not fail again.
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
                code = 0
            return SHUTDOWN.exit_code(code)
        except Interrupted as stop:
            # A command that cannot stop gracefully (training, an export) was interrupted: its
            # ``finally`` blocks ran, a file being written stays under its temporary name.
            with SHUTDOWN.deferring():
                print(f"copilot: stopped by {signal_name(stop.signum)}", file=sys.stderr)
            return exit_code(stop.signum)
        except KeyboardInterrupt:  # SIGINT before the handler was installed (start-up)
            return exit_code(2)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
