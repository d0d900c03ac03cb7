"""``copilot experiment``: the paper's human-in-the-loop experiment and its alpha study, in MuJoCo.

    copilot experiment --task can --warmup 20 --added 20 --rollouts 50 --seed 0 --out runs/can
    copilot experiment alpha --out runs/alpha
    copilot experiment report results/ [--json] [--png FILE] [--readme FILE] [--interval bootstrap|wilson]

Registering is cheap: :mod:`sim.experiment` (MuJoCo, torch) is imported only when a command runs.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

__all__ = ["register"]


def _sizes(args: argparse.Namespace) -> tuple[tuple[str, object], ...]:
    out = []
    for name in (
        "chunk",
        "d_model",
        "ff_dim",
        "enc_layers",
        "dec_layers",
        "cvae_layers",
        "latent_dim",
        "heads",
        "backbone_width",
        "action_frame",
    ):
        v = getattr(args, name)
        if v is not None:
            out.append((name, v))
    return tuple(out)


def _recipes() -> tuple[str, ...]:
    from sim.experiment import RECIPES

    return tuple(RECIPES)


def _recipe(args: argparse.Namespace) -> tuple[str, bool]:
    """(clip_share_mode, holdout_check): the frozen recipe's, with what the command line overrides."""
    from sim.experiment import FROZEN_RECIPE, RECIPES

    frozen = RECIPES[FROZEN_RECIPE]
    mode = args.clip_share_mode if args.clip_share_mode is not None else str(frozen["clip_share_mode"])
    check = args.holdout_check if args.holdout_check is not None else bool(frozen.get("holdout_check", False))
    return mode, check


def _experiment(args: argparse.Namespace) -> int:
    import os

    if args.study == "report" or args.dir is not None or args.json or args.png or args.readme or args.interval:
        from sim.report import command_from_args

        return command_from_args(args)
    if args.obs == "image":
        # Offscreen rendering in this process: MuJoCo picks its GL backend when first imported.
        os.environ.setdefault("MUJOCO_GL", "egl")
    from copilot.errors import ConfigError
    from sim.experiment import (
        AlphaConfig,
        ExperimentConfig,
        RigConfig,
        TrainSettings,
        run_alpha_study,
        run_experiment,
    )

    rig = RigConfig(
        control_hz=args.control_hz,
        record_hz=args.record_hz,
        policy_hz=max(args.record_hz, min(50.0, args.control_hz)),
        stage_limits_s=tuple(args.stage_limits) if args.stage_limits else None,
        relative_state=args.relative_state,
        end_decided=args.end_decided,
    ).with_operator(args.operator)
    echo = lambda s: print(s)  # noqa: E731 - the tables go to stdout, the progress to stderr
    if args.study == "alpha":
        alpha_cfg = AlphaConfig(trials=args.trials, seed=args.seed, rig=rig, out=args.out or "runs/alpha")
        run_alpha_study(alpha_cfg, progress=not args.quiet, echo=echo)
        print(f"wrote {alpha_cfg.out}/alpha.json and {alpha_cfg.out}/alpha.png", file=sys.stderr)
        return 0
    if args.task is None:
        raise ConfigError("copilot experiment needs --task (one of can, square, cubes, hanoi) or the 'alpha' study")
    from copilot.cliargs import writable_dir

    writable_dir(args.out or f"runs/experiment-{args.task}-{args.seed}", "--out", create=False)
    mode, check = _recipe(args)
    train = TrainSettings(
        steps=args.train_steps,
        finetune_steps=args.finetune_steps,
        batch_size=args.batch_size,
        sizes=_sizes(args),
        clip_share_mode=mode,
        holdout_check=check,
    )
    cfg = ExperimentConfig(
        task=args.task,
        warmup=args.warmup,
        added=args.added,
        rollouts=args.rollouts,
        seed=args.seed,
        obs=args.obs,
        finetune_every=args.finetune_every,
        workers=args.workers,
        leader=args.leader,
        rig=rig,
        train=train,
        out=args.out or f"runs/experiment-{args.task}-{args.seed}",
        side_by_side=args.side_by_side,
    )
    if args.obs == "image" and args.image_size is not None:
        cfg = replace(cfg, rig=replace(cfg.rig, image_size=tuple(args.image_size)))
    if args.study == "recipes":
        from sim.experiment import run_recipe_study

        recipes = tuple(args.recipes.split(",")) if args.recipes else _recipes()
        res = run_recipe_study(cfg, recipes, progress=not args.quiet, reuse=args.reuse)
        for name, r in res["recipes"].items():
            print(f"{name:>22}: total {r['total']:5.1f} %  (S1 {r['stage1']:.0f}, S2 {r['stage2']:.0f}); {r['verdict']}")
        print(f"{'base (warm-up)':>22}: total {res['base_warmup']['total']:5.1f} %; {res['clips']} clips")
        print(f"wrote {cfg.out}/recipes.json", file=sys.stderr)
        return 0
    from copilot.shutdown import Interrupted, exit_code, signal_name

    try:
        run_experiment(cfg, progress=not args.quiet, echo=echo)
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


def register(sub: argparse._SubParsersAction, bench: argparse._SubParsersAction) -> None:
    """Add ``experiment`` to the ``copilot`` parser."""
    from copilot.cliargs import non_negative_int, positive_float, positive_int

    ex = sub.add_parser(
        "experiment", help="the paper's experiment in simulation (or: experiment alpha)", description=__doc__.splitlines()[0]
    )
    ex.add_argument(
        "study",
        nargs="?",
        choices=["alpha", "report", "recipes"],
        help="run the alpha study instead of the protocol, report the results under DIR, or compare "
        "fine-tune recipes on one (development) seed",
    )
    ex.add_argument("dir", nargs="?", metavar="DIR", help="report: the folder searched for results.json")
    ex.add_argument("--json", action="store_true", help="report: print one JSON object instead of the tables")
    ex.add_argument("--png", default=None, metavar="FILE", help="report: draw the figure (needs the [plot] extra)")
    ex.add_argument(
        "--readme",
        default=None,
        metavar="FILE",
        help="report: rewrite FILE's section between its experiment-report markers from the results (with --png, the figure too)",
    )
    ex.add_argument(
        "--interval",
        choices=["bootstrap", "wilson"],
        default=None,
        help="report: the 95%% interval shown (default: bootstrap over seeds and rollouts)",
    )
    ex.add_argument("--task", choices=["can", "square", "cubes", "hanoi"], default=None)
    ex.add_argument("--warmup", type=positive_int, default=20, help="demonstrations of the base policy")
    ex.add_argument("--added", type=positive_int, default=20, help="trajectories each method adds")
    ex.add_argument("--rollouts", type=positive_int, default=50, help="evaluation rollouts per policy")
    ex.add_argument("--seed", type=non_negative_int, default=0)
    ex.add_argument("--obs", choices=["state", "image"], default="state", help="what the policy sees")
    ex.add_argument("--out", default=None, help="output directory (results.json, data, checkpoints)")
    ex.add_argument(
        "--finetune-every",
        type=non_negative_int,
        default=0,
        metavar="K",
        help="Algorithm 1's K: fine-tune after every K clips (0: once, after all of them)",
    )
    ex.add_argument("--workers", type=positive_int, default=2, help="processes for training and evaluation")
    ex.add_argument(
        "--leader",
        choices=["sim", "emulated"],
        default="sim",
        help="what the demonstrations go through: the simulated leader in lockstep time, or the "
        "serial driver on the firmware emulator in real time",
    )
    ex.add_argument("--train-steps", type=positive_int, default=2000, help="optimiser steps of a from-scratch training")
    ex.add_argument("--finetune-steps", type=positive_int, default=1000, help="optimiser steps of a fine-tune")
    ex.add_argument("--batch-size", type=positive_int, default=64)
    ex.add_argument(
        "--operator",
        choices=["fast", "human"],
        default="human",
        help="the scripted operator: human (calibrated to the paper's people: ~25 s a can demo, a "
        "reaction delay before each takeover; docs/experiment.md) or fast (a deft hand, ~8 s a can "
        "demo) (default: %(default)s)",
    )
    ex.add_argument(
        "--clip-share-mode",
        choices=["fixed", "proportional", "loss_weight"],
        default=None,
        help="the fine-tune's clip weighting (default: the frozen recipe's, sim.experiment.FROZEN_RECIPE)",
    )
    ex.add_argument(
        "--holdout-check",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="keep the base policy when the fine-tuned one is worse on held-out clips and demos "
        "(default: the frozen recipe's, sim.experiment.FROZEN_RECIPE)",
    )
    ex.add_argument("--recipes", default=None, help="recipes: comma-separated recipe names (default: all)")
    ex.add_argument(
        "--reuse",
        action="store_true",
        help="recipes: add the named recipes to the finished study in --out (its demos, clips and base policy kept)",
    )
    for name in ("chunk", "d_model", "ff_dim", "enc_layers", "dec_layers", "cvae_layers", "latent_dim", "heads"):
        ex.add_argument(f"--{name.replace('_', '-')}", dest=name, type=positive_int, default=None, help="ACT size")
    ex.add_argument(
        "--backbone-width",
        type=positive_int,
        default=None,
        help="channels of the image backbone's first stage (default: 64, ResNet-18; narrower only for quick tests)",
    )
    ex.add_argument(
        "--action-frame",
        choices=["absolute", "relative"],
        default=None,
        help="the policy's joint actions: absolute targets (default, ACT's) or relative to the joints it sees",
    )
    ex.add_argument("--image-size", nargs=2, type=positive_int, default=None, metavar=("W", "H"), help="recorded image size [px]")
    ex.add_argument("--control-hz", type=positive_float, default=250.0, help="simulated control rate [Hz]")
    ex.add_argument("--record-hz", type=positive_float, default=25.0, help="recording (and chunk) rate [Hz]")
    ex.add_argument(
        "--stage-limits",
        nargs=2,
        type=positive_float,
        default=None,
        metavar=("S1", "S2"),
        help="time a policy gets for stage 1 and for stage 2 in an evaluation [s] (default: the task's)",
    )
    ex.add_argument(
        "--relative-state",
        action="store_true",
        help="state runs: the policy also sees each object's position relative to the fingertips (robomimic's object-to-eef)",
    )
    ex.add_argument(
        "--end-decided",
        action="store_true",
        help="end an evaluation stage once its outcome is decided (object off the table or tipped, arm idle: RigConfig.end_decided)",
    )
    ex.add_argument(
        "--side-by-side",
        action="store_true",
        help="evaluation: a job's rollouts of one policy run together, one batched forward pass per tick (ExperimentConfig.side_by_side)",
    )
    ex.add_argument("--trials", type=positive_int, default=5, help="alpha study: trials per alpha")
    ex.add_argument("--quiet", action="store_true", help="no progress bar")
    ex.set_defaults(func=_experiment)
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
