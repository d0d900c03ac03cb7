"""Does ending a decided evaluation stage early change the rates? A check beside the protocol (#34).

On one development seed: warm-up demonstrations of the run's operator and a base policy trained
on them (the protocol's parts: ``_collect_demos``, ``_train_job``), then the same evaluation
rollouts of that policy run twice each, in this one process and interleaved (so the machine's
load falls on both alike): once to the stage limits (``RigConfig.end_decided`` off, the frozen
protocol) and once ending each stage when its outcome is decided (on). A state policy's lockstep
rollout depends only on its seed, so the pairs differ only by the rule: the JSON gives both
rates, every rollout whose outcome changed, and the wall and simulated time of each way.

    python scripts/decided_check.py --task can --seed 100 --demos 10 --steps 600 --rollouts 30 \
        --out /tmp/decided-can   # then results/dev/decided/<task>-seed<k>.json

A finished run's demos and checkpoint are kept under ``--out`` and reused by the next call with
the same ``--out`` (only the rollouts are run again). Never run it on an evaluation seed (0, 1, 2).
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from copilot.jsonio import write_json
from sim.experiment import ExperimentConfig, RigConfig, TrainSettings
from sim.experiment.config import episode_seed
from sim.experiment.episodes import run_rollout
from sim.experiment.jobs import _act_policy, _train_job
from sim.experiment.protocol import _collect_demos, _plain, provenance
from sim.experiment.rig import Rig
from sim.progress import Progress

EVAL_SEEDS = (0, 1, 2)  # the report's seeds: this check must not see them


def _policy(cfg: ExperimentConfig, out: Path, steps: int) -> tuple[str, dict[str, Any]]:
    """The base policy's checkpoint (made here unless ``out`` holds one) and its figures."""
    ckpt = out / "checkpoints" / "base.safetensors"
    if ckpt.exists():
        return str(ckpt), {"reused": True}
    rig = Rig(cfg.task, cfg.rig)
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    log: list[dict[str, Any]] = []
    with Progress(True) as bar:
        bar.add("demos", "demos", cfg.warmup)
        bar.start("demos")
        demos, _ = _collect_demos(rig, cfg, cfg.warmup, 0, out / "data" / "demos" / "warmup", bar, "demos", log)
    trained = _train_job(
        [str(out / "data" / "demos" / "warmup")], str(ckpt), steps, cfg.train, cfg.seed, cfg.policy_sizes(), None
    )
    return str(ckpt), trained | {"demo_sim_s": [round(r.sim_s, 1) for r in demos]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="can")
    ap.add_argument("--seed", type=int, default=100, help="a development seed")
    ap.add_argument("--demos", type=int, default=10)
    ap.add_argument("--steps", type=int, default=600, help="the base policy's training [optimiser steps]")
    ap.add_argument("--rollouts", type=int, default=30)
    ap.add_argument("--operator", default="human")
    ap.add_argument("--make-only", action="store_true", help="make the demos and the policy, run no rollouts")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    if args.seed in EVAL_SEEDS:
        raise SystemExit("seeds 0, 1, 2 are evaluation seeds; use development seeds (100-199)")
    import torch

    torch.set_num_threads(1)  # as in the protocol's workers
    cfg = ExperimentConfig(
        task=args.task,
        warmup=args.demos,
        rollouts=args.rollouts,
        seed=args.seed,
        out=args.out,
        workers=1,
        rig=RigConfig().with_operator(args.operator),
        train=TrainSettings(),
    )
    out = Path(args.out)
    t0 = time.perf_counter()
    ckpt, trained = _policy(cfg, out, args.steps)
    if args.make_only:
        print(f"policy {ckpt}: {trained}")
        return
    rigs = {way: Rig(cfg.task, replace(cfg.rig, end_decided=way == "decided")) for way in ("full", "decided")}
    policy = _act_policy(ckpt)
    rows: list[dict[str, Any]] = []
    try:
        for i in range(args.rollouts):
            seed = episode_seed(cfg.seed, "eval", i)
            row: dict[str, Any] = {"index": i, "seed": seed}
            for way in ("full", "decided") if i % 2 == 0 else ("decided", "full"):  # interleaved, alternating order
                r = run_rollout(rigs[way], policy, seed, mode="eval")
                row[way] = {
                    "stage1": r.stage1,
                    "stage2": r.stage2,
                    "sim_s": round(r.sim_s, 2),
                    "wall_s": round(r.wall_s, 3),
                    "notes": r.notes,
                }
            rows.append(row)
            print(f"{i:3d} full {row['full']} | decided {row['decided']}", flush=True)
    finally:
        policy.close()
    result = {
        "what": f"development seed {args.seed}, {args.task}, {args.operator} operator: {args.rollouts} evaluation rollouts of "
        f"one base policy ({args.demos} demos, {args.steps} steps), each run to the stage limits and with decided stages ended",
        **provenance(),
        "train": trained,
        "summary": _summary(rows),
        "rollouts": rows,
        "wall_s": round(time.perf_counter() - t0, 1),
        "config": _plain(asdict(cfg)),
    }
    write_json(out / "decided.json", _plain(result))
    print(result["summary"])
    print(f"wrote {out / 'decided.json'}")


def _summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    n = len(rows)
    out: dict[str, Any] = {"rollouts": n}
    for way in ("full", "decided"):
        s1 = sum(r[way]["stage1"] for r in rows)
        s2 = sum(r[way]["stage2"] for r in rows)
        tot = sum(r[way]["stage1"] and r[way]["stage2"] for r in rows)
        walls = [r[way]["wall_s"] for r in rows]
        out[way] = {
            "stage1_pct": round(100 * s1 / n, 1),
            "stage2_pct": round(100 * s2 / n, 1),
            "total_pct": round(100 * tot / n, 1),
            "sim_s": round(sum(r[way]["sim_s"] for r in rows), 1),
            "wall_s": round(sum(walls), 1),
            "wall_s_median": round(statistics.median(walls), 3),
        }
    out["changed"] = [
        r["index"] for r in rows if (r["full"]["stage1"], r["full"]["stage2"]) != (r["decided"]["stage1"], r["decided"]["stage2"])
    ]
    ratios = [r["decided"]["wall_s"] / r["full"]["wall_s"] for r in rows if r["full"]["wall_s"] > 0]
    out["wall_ratio_median"] = round(statistics.median(ratios), 3) if ratios else None
    out["wall_ratio_total"] = round(out["decided"]["wall_s"] / out["full"]["wall_s"], 3) if out["full"]["wall_s"] else None
    return out


if __name__ == "__main__":
    main()
