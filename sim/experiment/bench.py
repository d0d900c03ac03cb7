"""``copilot bench rollouts``: what the evaluation's ways of running rollouts cost (#34).

The same evaluation rollouts of one checkpoint, run one after the other (the protocol's
``_eval_job``) and side by side sharing batched forward passes (``ExperimentConfig.side_by_side``),
each with the stages run to their limits or ended once decided (``RigConfig.end_decided``), in
this one process and interleaved round by round (the order rotating), so that a shared machine's
load falls on every way alike. Seeds are a development seed's evaluation stream.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from copilot.errors import ConfigError
from sim.experiment.config import RigConfig, episode_seed
from sim.experiment.episodes import EpisodeResult, run_rollout, run_rollouts
from sim.experiment.rig import Rig

__all__ = ["WAYS", "run_rollout_bench"]

EVAL_SEEDS = (0, 1, 2)  # the report's seeds: never benchmarked on
WAYS = ("one_by_one", "side_by_side", "one_by_one+decided", "side_by_side+decided")


def _run(way: str, rigs: dict[bool, Rig], checkpoint: str, seeds: list[int]) -> tuple[list[EpisodeResult], float, float]:
    """(results, wall [s], model [s]) of one way over ``seeds``."""
    from policy.batch import BatchedModel
    from policy.runner import ActPolicy

    rig = rigs[way.endswith("+decided")]
    t0 = time.perf_counter()
    if way.startswith("side_by_side"):
        batch = BatchedModel(checkpoint)
        t0 = time.perf_counter()  # the load is not a rollout's cost (one per job either way)
        res = run_rollouts(rig, [ActPolicy(checkpoint, batch=batch) for _ in seeds], seeds, mode="eval")
        return res, time.perf_counter() - t0, batch.model_s
    policy = ActPolicy(checkpoint, inference="thread", threads=1)
    t0 = time.perf_counter()
    try:
        res = [run_rollout(rig, policy, s, mode="eval") for s in seeds]
    finally:
        policy.close()
    return res, time.perf_counter() - t0, policy.inference_s


def run_rollout_bench(
    checkpoint: str | Path,
    *,
    task: str,
    seed: int = 100,
    rollouts: int = 4,
    repeats: int = 1,
    rig: RigConfig | None = None,
    ways: tuple[str, ...] = WAYS,
) -> dict[str, Any]:
    """Run ``rollouts`` evaluation rollouts of ``checkpoint`` each way, ``repeats`` rounds.

    Returns per way: ``wall_s`` (median over rounds of the whole set's wall), ``model_s``,
    ``sim_s``, ``rollout_wall_s_median`` and ``_p99`` (one rollout's, first round), the outcomes
    (stage 1, stage 2 per rollout), and ``ratio`` (its wall against the first way's). The
    protocol's outcome of each rollout is the same in every way when ``rates_agree``.

    Raises:
        ConfigError: an evaluation seed (0, 1, 2), an unknown way, or counts below 1.
    """
    if seed in EVAL_SEEDS:
        raise ConfigError("bench rollouts: seeds 0, 1, 2 are evaluation seeds; use a development seed (100-199)")
    bad = [w for w in ways if w not in WAYS]
    if bad or not ways:
        raise ConfigError(f"bench rollouts: ways must be among {', '.join(WAYS)}, got {', '.join(bad) or 'none'}")
    if rollouts < 1 or repeats < 1:
        raise ConfigError(f"bench rollouts: rollouts and repeats must be >= 1, got {rollouts} and {repeats}")
    import torch

    torch.set_num_threads(1)  # as in the protocol's workers
    base = rig or RigConfig()
    rigs = {flag: Rig(task, replace(base, end_decided=flag)) for flag in (False, True)}
    seeds = [episode_seed(seed, "eval", i) for i in range(rollouts)]
    walls: dict[str, list[float]] = {w: [] for w in ways}
    first: dict[str, tuple[list[EpisodeResult], float]] = {}
    for r in range(repeats):
        order = ways[r % len(ways) :] + ways[: r % len(ways)]  # rotated: no way always runs first
        for way in order:
            res, wall, model = _run(way, rigs, str(checkpoint), seeds)
            walls[way].append(wall)
            first.setdefault(way, (res, model))
    out: dict[str, Any] = {}
    for way in ways:
        res, model = first[way]
        per = sorted(x.wall_s for x in res)
        out[way] = {
            "wall_s": round(statistics.median(walls[way]), 3),
            "wall_s_rounds": [round(w, 3) for w in walls[way]],
            "model_s": round(model, 3),
            "sim_s": round(sum(x.sim_s for x in res), 2),
            "rollout_wall_s_median": round(statistics.median(per), 3),
            "rollout_wall_s_p99": round(per[min(len(per) - 1, int(0.99 * len(per)))], 3),
            "outcomes": [[x.stage1, x.stage2] for x in res],
        }
    ref = out[ways[0]]["wall_s"]
    for way in ways:
        out[way]["ratio"] = round(out[way]["wall_s"] / ref, 3) if ref > 0 else None
    return {
        "task": task,
        "seed": seed,
        "rollouts": rollouts,
        "repeats": repeats,
        "checkpoint": str(checkpoint),
        "operator": base.operator,
        "ways": out,
        "rates_agree": len({str(out[w]["outcomes"]) for w in ways}) == 1,
    }
