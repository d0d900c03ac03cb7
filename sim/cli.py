"""copilot experiment: the paper's human-in-the-loop experiment, its studies and its report, in MuJoCo.

    copilot experiment run experiments/protocol.toml --task can --seed 0 --out runs/can-0
    copilot experiment run results/can/seed0/results.json --rerun --out runs/can-0-again
    copilot experiment recipes experiments/dev/recipes-can-human.toml --seed 100 --out runs/recipes
    copilot experiment alpha --out runs/alpha
    copilot experiment report results/ [--json] [--png FILE] [--readme FILE] [--interval bootstrap|wilson]

What is run is described by a file (sim.experiment.files; docs/experiment.md); ``--set
section.key=value`` changes one key of it. Registering is cheap: :mod:`sim.experiment` (MuJoCo,
torch) is imported only when a command runs.
"""

from __future__ import annotations

import argparse
import os
import sys
from types import MethodType
from typing import Any, NoReturn

__all__ = ["register"]

MOVED = (
    "the options moved to subcommands and an experiment file: copilot experiment run experiments/protocol.toml "
    "--task can --seed 0 (the other settings are keys of the file, or --set section.key=value; docs/experiment.md)"
)


def _file(args: argparse.Namespace) -> Any:
    """The experiment file the command runs: a TOML file, or with --rerun the one a results file carries."""
    from copilot.errors import ConfigError
    from sim.experiment.files import file_from_results, load_experiment_file

    rerun = getattr(args, "rerun", False)
    if rerun:
        given = [o for o, v in (("--task", args.task), ("--seed", args.seed), ("--set", args.set)) if v is not None]
        if given:
            raise ConfigError(f"--rerun runs what {args.file} records: drop {', '.join(given)}")
        return file_from_results(args.file)[0]
    if str(args.file).endswith(".json"):
        raise ConfigError(f"{args.file}: a results file: add --rerun to run again what it ran")
    return load_experiment_file(args.file, args.set or ())


def _out(args: argparse.Namespace, default: str) -> str:
    from copilot.cliargs import writable_dir

    out = args.out or default
    writable_dir(out, "--out", create=False)
    return out


def _run(args: argparse.Namespace) -> int:
    from sim.experiment.files import resolved_text

    f = _file(args)
    cfg = f.config(task=args.task, seed=args.seed, out=args.out, workers=args.workers)
    if args.show:
        print(resolved_text(cfg, source=f.source), end="")
        return 0
    _out(args, cfg.out)
    if cfg.obs == "image":
        # Offscreen rendering in this process: MuJoCo picks its GL backend when first imported.
        os.environ.setdefault("MUJOCO_GL", "egl")
    from copilot.shutdown import Interrupted, exit_code, signal_name
    from sim.experiment import run_experiment

    try:
        run_experiment(cfg, progress=not args.quiet, echo=print, source=f.source)
    except Interrupted as stop:
        # The workers are ended and every file is closed or under its temporary name by now. The
        # interpreter's own teardown after an episode cut short has crashed (SIGSEGV, in the
        # native libraries' finalisers), which would hide the exit status: leave at once.
        print(f"copilot: stopped by {signal_name(stop.signum)}", file=sys.stderr)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(exit_code(stop.signum))
    print(f"wrote {cfg.out}/results.json", file=sys.stderr)
    return 0


def _recipes(args: argparse.Namespace) -> int:
    from copilot.errors import ConfigError
    from sim.experiment import RECIPES
    from sim.experiment.files import resolved_text

    f = _file(args)
    cfg = f.config(task=args.task, seed=args.seed, out=args.out, workers=args.workers)
    recipes = tuple(args.recipes.split(",")) if args.recipes else (f.recipes() or tuple(RECIPES))
    unknown = [r for r in recipes if r not in RECIPES]
    if unknown:
        raise ConfigError(f"--recipes: unknown recipe {unknown[0]!r}; known: {', '.join(RECIPES)}")
    if args.show:
        print(resolved_text(cfg, source=f.source, recipes=recipes), end="")
        return 0
    _out(args, cfg.out)
    if cfg.obs == "image":
        os.environ.setdefault("MUJOCO_GL", "egl")
    from sim.experiment import run_recipe_study

    res = run_recipe_study(cfg, recipes, progress=not args.quiet, reuse=args.reuse, source=f.source)
    for name, r in res["recipes"].items():
        print(f"{name:>22}: total {r['total']:5.1f} %  (S1 {r['stage1']:.0f}, S2 {r['stage2']:.0f}); {r['verdict']}")
    print(f"{'base (warm-up)':>22}: total {res['base_warmup']['total']:5.1f} %; {res['clips']} clips")
    print(f"wrote {cfg.out}/recipes.json", file=sys.stderr)
    return 0


def _alpha(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from sim.experiment import AlphaConfig, run_alpha_study
    from sim.experiment.files import from_doc, load_experiment_file

    if args.file is not None:
        f = load_experiment_file(args.file, args.set or ())
    else:  # the rig's defaults with the human operator, as the study was run
        f = from_doc({"operator": {"profile": "human"}}, "(no file)", args.set or ())
    rig = f.config(task=f.tasks[0], seed=f.any_seed).rig
    cfg = AlphaConfig(rig=rig, out=_out(args, "runs/alpha"), **f.alpha_table())
    given = {k: v for k, v in (("trials", args.trials), ("seed", args.seed)) if v is not None}
    cfg = replace(cfg, **given)
    run_alpha_study(cfg, progress=not args.quiet, echo=print, source=f.source)
    print(f"wrote {cfg.out}/alpha.json and {cfg.out}/alpha.png", file=sys.stderr)
    return 0


def _report(args: argparse.Namespace) -> int:
    from sim.report import report_command

    return report_command(args.dir, as_json=args.json, png=args.png, interval=args.interval, readme=args.readme)


def _file_options(p: argparse.ArgumentParser, *, optional: bool = False) -> None:
    from copilot.cliargs import non_negative_int

    p.add_argument(
        "file",
        nargs="?" if optional else None,
        metavar="FILE",
        help="the experiment file (experiments/protocol.toml, experiments/dev/*.toml)"
        + (" (default: the rig's defaults, the human operator)" if optional else ""),
    )
    p.add_argument(
        "--set",
        action="append",
        default=None,
        metavar="SECTION.KEY=VALUE",
        help="change one key of the file (repeatable): --set protocol.rollouts=10 --set rig.control_hz=125",
    )
    if not optional:
        p.add_argument("--task", default=None, help="one of the file's [protocol] tasks (needed where it lists several)")
    seeds = "the study's seed (default: the file's [alpha] seed, else 0)" if optional else "one of the file's [protocol] seeds"
    p.add_argument("--seed", type=non_negative_int, default=None, help=seeds)


def _run_options(p: argparse.ArgumentParser, what: str) -> None:
    from copilot.cliargs import positive_int

    p.add_argument(
        "--out", default=None, help=f"output directory ({what}, data, checkpoints) (default: runs/experiment-TASK-SEED)"
    )
    p.add_argument(
        "--workers", type=positive_int, default=None, help="processes for training and evaluation (default: the file's)"
    )
    p.add_argument("--show", action="store_true", help="print the resolved file (every setting) and run nothing")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _one_line_moved(parser: argparse.ArgumentParser) -> None:
    """``copilot experiment --task ...`` (the old spelling) is refused with the new one."""
    plain = parser.error

    def error(self: argparse.ArgumentParser, message: str) -> NoReturn:
        plain(f"{message}; {MOVED}")  # this parser's only errors are a missing or unknown STUDY

    parser.error = MethodType(error, parser)  # type: ignore[method-assign]


def register(sub: argparse._SubParsersAction, bench: argparse._SubParsersAction) -> None:
    """Add ``experiment`` and its subcommands to the ``copilot`` parser."""
    from copilot.cliargs import positive_int

    ex = sub.add_parser(
        "experiment",
        help="the paper's experiment in simulation: run, recipes, alpha, report",
        description=__doc__.splitlines()[0],
    )
    studies = ex.add_subparsers(dest="study", metavar="STUDY", required=True)
    _one_line_moved(ex)

    run = studies.add_parser("run", help="the protocol: warm-up, baseline, copilot, evaluation (results.json)")
    _file_options(run)
    run.add_argument("--rerun", action="store_true", help="FILE is a results.json: run exactly what it ran again")
    _run_options(run, "results.json")
    run.set_defaults(func=_run)

    rec = studies.add_parser("recipes", help="compare fine-tune recipes on one development seed (recipes.json)")
    _file_options(rec)
    rec.add_argument("--rerun", action="store_true", help="FILE is a recipes.json: run exactly what it ran again")
    rec.add_argument(
        "--recipes", default=None, help="comma-separated recipe names (default: the file's [recipes] names, else all)"
    )
    rec.add_argument(
        "--reuse",
        action="store_true",
        help="add the recipes to the finished study in --out (its demos, clips and base policy kept)",
    )
    _run_options(rec, "recipes.json")
    rec.set_defaults(func=_recipes)

    al = studies.add_parser("alpha", help="the alpha study: alignment over the Hanoi pole at alpha 2.0 and 0.5")
    _file_options(al, optional=True)
    al.add_argument("--trials", type=positive_int, default=None, help="trials per alpha (default: the file's [alpha], else 5)")
    al.add_argument("--out", default=None, help="output directory (alpha.json, alpha.png) (default: runs/alpha)")
    al.add_argument("--quiet", action="store_true", help="no progress bar")
    al.set_defaults(func=_alpha)

    rp = studies.add_parser("report", help="aggregate every results.json under DIR: tables, figure, README section")
    rp.add_argument("dir", metavar="DIR", help="the folder searched for results.json")
    rp.add_argument("--json", action="store_true", help="print one JSON object instead of the tables")
    rp.add_argument("--png", default=None, metavar="FILE", help="draw the figure (needs the [plot] extra)")
    rp.add_argument(
        "--readme",
        default=None,
        metavar="FILE",
        help="rewrite FILE's section between its experiment-report markers from the results (with --png, the figure too)",
    )
    rp.add_argument(
        "--interval",
        choices=["bootstrap", "wilson"],
        default="bootstrap",
        help="the 95%% interval shown (bootstrap: over seeds and rollouts)",
    )
    rp.set_defaults(func=_report)

    br = bench.add_parser("rollouts", help="evaluation rollouts one by one against side by side, to the limits against decided")
    br.add_argument("checkpoint", help="a policy checkpoint of the task")
    br.add_argument("--task", required=True, help="the checkpoint's task")
    br.add_argument("--seed", type=positive_int, default=100, help="a development seed: its evaluation stream's rollouts")
    br.add_argument("--rollouts", type=positive_int, default=4, help="rollouts per way")
    br.add_argument("--repeats", type=positive_int, default=1, help="interleaved rounds (the median is reported)")
    br.add_argument("--operator", default="human", help="operator profile (the stage limits and the idle rule follow it)")
    br.add_argument("--ways", default=None, help="comma-separated subset of the ways (default: all four)")
    br.add_argument("--json", action="store_true", help="print compact JSON on one line")
    br.set_defaults(func=_bench_rollouts)


def _bench_rollouts(args: argparse.Namespace) -> int:
    from copilot.jsonio import dumps
    from sim.experiment import RigConfig
    from sim.experiment.bench import WAYS, run_rollout_bench

    ways = tuple(args.ways.split(",")) if args.ways else WAYS
    result = run_rollout_bench(
        args.checkpoint,
        task=args.task,
        seed=args.seed,
        rollouts=args.rollouts,
        repeats=args.repeats,
        rig=RigConfig().with_operator(args.operator),
        ways=ways,
    )
    print(dumps(result) if args.json else dumps(result, indent=2))
    return 0
