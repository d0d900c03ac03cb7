"""Does a base policy learn a task's first stage at all? A diagnosis beside the protocol (#14).

The protocol's own parts on one development seed: the warm-up demonstrations of the run's
operator (``_collect_demos``), base trainings from scratch with several step budgets in the
worker processes (``_train_job``, the protocol's recipe otherwise), and an evaluation of each
(``_evaluate``) with the stage-2 time cut to almost nothing, so a rollout ends soon after stage 1
is judged: stage 1 is what this measures.

    python scripts/learnability.py --task cubes --seed 100 --steps 2000,6000 --rollouts 20 \
        --out /tmp/learn-cubes   # then results/dev/<task>-learnability.json

Never run it on an evaluation seed (0, 1, 2): it exists to decide how those are run.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from copilot.jsonio import write_json
from sim.experiment import ExperimentConfig, RigConfig, TrainSettings
from sim.experiment.jobs import _Jobs, _train_job
from sim.experiment.protocol import _collect_demos, _evaluate, _plain, _scores, provenance, refuse_old_recordings
from sim.experiment.rig import Rig
from sim.progress import Progress
from sim.tasks import make_task

EVAL_SEEDS = (0, 1, 2)  # the report's seeds: this diagnosis must not see them


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="cubes")
    ap.add_argument("--seed", type=int, default=100, help="a development seed")
    ap.add_argument("--demos", type=int, default=20)
    ap.add_argument("--steps", default="2000,6000", help="training budgets, comma-separated [optimiser steps]")
    ap.add_argument("--rollouts", type=int, default=20)
    ap.add_argument("--operator", default="human")
    ap.add_argument("--relative-state", action="store_true", help="objects also relative to the fingertips")
    ap.add_argument("--action-frame", default="absolute", choices=["absolute", "relative"], help="ActConfig.action_frame")
    ap.add_argument(
        "--layout-seed",
        type=int,
        default=None,
        help="every demo and rollout meets the layout this seed draws (RigConfig.layout_seed): can it learn one layout?",
    )
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    if args.seed in EVAL_SEEDS or args.layout_seed in EVAL_SEEDS:
        raise SystemExit("seeds 0, 1, 2 are evaluation seeds; use development seeds (100, 101, 102, ...)")
    budgets = [int(s) for s in args.steps.split(",")]
    cfg = ExperimentConfig(
        task=args.task,
        warmup=args.demos,
        rollouts=args.rollouts,
        seed=args.seed,
        out=args.out,
        rig=RigConfig(relative_state=args.relative_state, layout_seed=args.layout_seed).with_operator(args.operator),
        train=TrainSettings(sizes=(("action_frame", args.action_frame),)),
    )
    out = Path(args.out)
    refuse_old_recordings(out)  # an earlier check's demos would join this one's
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    rig = Rig(cfg.task, cfg.rig)
    s1_limit, _ = cfg.rig.stage_limits(make_task(cfg.task))
    stage1_only = replace(cfg, rig=replace(cfg.rig, stage_limits_s=(s1_limit, 0.5)))
    log: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    jobs = _Jobs(cfg.workers)
    try:
        with Progress(True) as bar:
            bar.add("demos", "demos", args.demos)
            bar.add("train", "trainings", len(budgets))
            bar.add("eval", "evaluations (stage 1)", len(budgets) * args.rollouts)
            bar.start("demos")
            demos, _ = _collect_demos(rig, cfg, args.demos, 0, out / "data" / "demos" / "warmup", bar, "demos", log)
            demo_wall = time.perf_counter() - t0
            bar.start("train")
            futures = {
                n: jobs.submit(
                    _train_job,
                    [str(out / "data" / "demos" / "warmup")],
                    str(out / "checkpoints" / f"base-{n}.safetensors"),
                    n,
                    cfg.train,
                    cfg.seed,
                    cfg.policy_sizes(),
                    None,
                )
                for n in budgets
            }
            trained = {}
            for n, f in futures.items():
                trained[n] = f.result()
                bar.advance("train", info=f"{n} steps: loss {trained[n]['train_loss']:.3f}")
            bar.start("eval")
            evals = _evaluate(stage1_only, {f"steps_{n}": trained[n]["path"] for n in budgets}, jobs, bar)
    finally:
        jobs.close()
    result = {
        "what": f"development seed {args.seed}, {args.task}: does a base policy on {args.demos} {args.operator} demos learn stage 1 "
        f"({s1_limit:.0f} s) with training budgets of {', '.join(map(str, budgets))} steps"
        + (f", every episode on the one layout of seed {args.layout_seed}" if args.layout_seed is not None else ""),
        **provenance(),  # the command line and the commit
        "demo_sim_s": [round(r.sim_s, 1) for r in demos],
        "demo_wall_s": round(demo_wall, 1),
        "budgets": {
            str(n): {
                "stage1_pct": _scores(evals[f"steps_{n}"])["stage1"],
                "episode_sim_s": [round(r.sim_s, 1) for r in evals[f"steps_{n}"]],
                "notes": sorted({r.notes for r in evals[f"steps_{n}"] if r.notes}),
                "train": trained[n],
            }
            for n in budgets
        },
        "eval_seeds_of_run_seed": args.seed,
        "wall_s": round(time.perf_counter() - t0, 1),
        "config": _plain(asdict(stage1_only)),
    }
    write_json(out / "learnability.json", _plain(result))
    for n in budgets:
        b = result["budgets"][str(n)]
        print(
            f"{n:>6} steps: stage 1 {b['stage1_pct']:5.1f} %  (train loss {b['train']['train_loss']:.3f}, val {b['train']['val_loss']})"
        )
    print(f"wrote {out / 'learnability.json'}")


if __name__ == "__main__":
    main()
