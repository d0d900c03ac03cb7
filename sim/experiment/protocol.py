"""The paper's protocol end to end (:func:`run_experiment`): warm-up, baseline, copilot, evaluation."""

from __future__ import annotations

import math
import shutil
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from copilot import jsonio
from copilot.errors import ConfigError, CopilotError
from copilot.jsonio import write_json
from sim.experiment.config import ExperimentConfig, episode_seed
from sim.experiment.episodes import EpisodeResult, _remove, collect_demo, run_rollout
from sim.experiment.jobs import (
    _act_policy,
    _copilot_job,
    _eval_job,
    _Jobs,
    _train_job,
    finetune_job,
    run_file,
    train_from_scratch,
)
from sim.experiment.rig import Rig
from sim.experiment.tables import format_tables
from sim.progress import Progress

__all__ = ["run_experiment"]

# What an experiment names its checkpoints: they are safetensors files (policy/checkpoint.py), as
# `copilot train` writes them; studies made before session 13 named them *.pt (same contents).
CHECKPOINT_SUFFIX = ".safetensors"


def _pct(values: Sequence[bool]) -> float:
    return round(100.0 * sum(values) / len(values), 1) if values else 0.0


def _scores(results: Sequence[EpisodeResult]) -> dict[str, float]:
    return {
        "stage1": _pct([r.stage1 for r in results]),
        "stage2": _pct([r.stage2 for r in results]),
        "total": _pct([r.total for r in results]),
    }


def _collect_demos(
    rig: Rig, cfg: ExperimentConfig, count: int, start: int, root: Path, progress: Progress, key: str, log: list[dict[str, Any]]
) -> tuple[list[EpisodeResult], int]:
    """``count`` successful demos from demo seeds ``start``...; failures are retried with new seeds."""
    kept: list[EpisodeResult] = []
    i = start
    limit = start + 3 * count + 5
    while len(kept) < count:
        if i >= limit:
            raise CopilotError(f"{cfg.task}: only {len(kept)} of {count} scripted demonstrations succeeded in {i - start} tries")
        r = collect_demo(rig, episode_seed(cfg.seed, "demo", i), root, leader=cfg.leader)
        log.append(r.to_dict() | {"index": i})
        i += 1
        if r.done:
            kept.append(r)
            progress.advance(key, info=f"{r.sim_s:.1f} s")
        else:
            progress.advance(key, 0, info=f"attempt failed ({i - start - len(kept)} so far)")
    return kept, i


def refuse_old_recordings(out: Path) -> None:
    """Raise ConfigError when ``out/data`` already holds recordings: an earlier run's files would
    join this run's training data unnoticed (the recorders number on from them)."""
    data = out / "data"
    if data.is_dir() and any(p.is_file() for p in data.rglob("*")):
        raise ConfigError(
            f"out {str(out)!r}: holds an earlier run's recordings ({data}); give a new --out or remove it "
            "(the recipe study's --reuse adds recipes to a finished study)"
        )


def run_experiment(
    cfg: ExperimentConfig, *, progress: bool = True, echo: Callable[[str], None] | None = None, source: str = ""
) -> dict[str, Any]:
    """Run the whole protocol; writes ``<out>/results.json`` and returns what it holds.

    The results carry the run's resolved file (``details.experiment_file``, also written to
    ``<out>/experiment.toml``; ``source``: the file it was resolved from, for its header), which
    ``copilot experiment run results.json --rerun`` runs again.

    Raises:
        ConfigError: ``out`` holds an earlier run's recordings (before any work).
    """
    from sim.experiment.files import resolved_text

    out = Path(cfg.out)
    refuse_old_recordings(out)
    out.mkdir(parents=True, exist_ok=True)
    resolved = resolved_text(cfg, source=source)
    (out / "experiment.toml").write_text(resolved)
    data = out / "data"
    ckpt = out / "checkpoints"
    ckpt.mkdir(parents=True, exist_ok=True)
    rig = Rig(cfg.task, cfg.rig)
    sizes = cfg.policy_sizes()
    log: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    jobs = _Jobs(cfg.workers)
    timings: dict[str, float] = {}
    try:
        with Progress(progress) as bar:
            bar.add("warmup", "warm-up demos", cfg.warmup)
            bar.add("base", "train base policy", 1)
            bar.add("added", "added demos (baseline)", cfg.added)
            bar.add("full", "train baseline policy", 1)
            bar.add("copilot", "copilot rollouts", cfg.added)
            bar.add("finetune", "fine-tune (copilot)", 1)
            bar.add("eval", "evaluate 3 policies", 3 * cfg.rollouts)
            t = time.perf_counter()
            bar.start("warmup")
            # The demos of both sets live under one folder: a trainer given several folders names
            # each file relative to its own folder, and two recorders both start at demo_000001.
            warm, nxt = _collect_demos(rig, cfg, cfg.warmup, 0, data / "demos" / "warmup", bar, "warmup", log)
            timings["warmup_demos_s"] = time.perf_counter() - t
            bar.done("warmup", f"{timings['warmup_demos_s']:.0f} s wall")
            bar.start("base", "in a worker process")
            base_f = train_from_scratch(jobs, [data / "demos" / "warmup"], ckpt / f"base{CHECKPOINT_SUFFIX}", cfg, sizes)
            t = time.perf_counter()
            bar.start("added")
            added, _ = _collect_demos(rig, cfg, cfg.added, nxt, data / "demos" / "added", bar, "added", log)
            timings["added_demos_s"] = time.perf_counter() - t
            bar.done("added", f"{timings['added_demos_s']:.0f} s wall")
            bar.start("full", "in a worker process")
            full_f = train_from_scratch(jobs, [data / "demos"], ckpt / f"base_full{CHECKPOINT_SUFFIX}", cfg, sizes)
            base = base_f.result()
            bar.done("base", f"loss {base['train_loss']:.3f}, {base['seconds']:.0f} s")
            t = time.perf_counter()
            copilot_res, ft = _copilot(rig, cfg, base["path"], data, ckpt, jobs, bar, log)
            timings["copilot_s"] = time.perf_counter() - t
            full = full_f.result()
            bar.done("full", f"loss {full['train_loss']:.3f}, {full['seconds']:.0f} s")
            t = time.perf_counter()
            bar.start("eval")
            evals = _evaluate(cfg, {"base_warmup": base["path"], "base_full": full["path"], "copilot": ft["path"]}, jobs, bar)
            timings["evaluation_s"] = time.perf_counter() - t
            bar.done("eval", f"{timings['evaluation_s']:.0f} s wall")
    except BaseException:
        jobs.abort()  # a signal or a failure: do not wait for a job that is running
        raise
    finally:
        jobs.close()
    for name, rs in evals.items():
        log += [r.to_dict() | {"policy": name} for r in rs]
    interventions = [r for r in copilot_res if r.files]
    results = {
        "task": cfg.task,
        "rollouts": cfg.rollouts,
        "warmup": cfg.warmup,
        "added": cfg.added,
        "seed": cfg.seed,
        "obs": cfg.obs,
        "operator": cfg.rig.operator,
        "recipe": cfg.train.recipe,
        "end_decided": cfg.rig.end_decided,
        "side_by_side": cfg.side_by_side,
        **provenance(),
        "base_warmup": _scores(evals["base_warmup"]),
        "base_full": _scores(evals["base_full"]),
        "copilot": _scores(evals["copilot"]),
        "collection_s": {
            "base_full": round(sum(r.operator_s for r in added), 1),
            "copilot": round(sum(r.operator_s for r in copilot_res), 1),
        },
        "details": {
            "copilot_rollouts": len(copilot_res),
            "copilot_trajectories_with_interventions": len(interventions),
            "copilot_shortfall": max(0, cfg.added - len(interventions)),
            "clips": sum(len(r.files) for r in copilot_res),
            "takeover_reasons": _reasons(copilot_res),
            "finetunes": ft["count"],
            "demo_sim_s_mean": round(float(np.mean([r.sim_s for r in warm + added])), 2),
            "train": {"base": base, "base_full": full, "copilot": ft["last"]},
            "eval_seeds": [episode_seed(cfg.seed, "eval", i) for i in range(cfg.rollouts)],
            "timings_s": {k: round(v, 1) for k, v in timings.items()} | {"total": round(time.perf_counter() - t_start, 1)},
            "decided": decided_counts(_distinct(evals)),
            "profile": wall_profile({"demo": warm + added, "copilot": copilot_res, "eval": _distinct(evals)}),
            "config": _plain(asdict(cfg)),
            "experiment_file": resolved,
        },
    }
    write_json(out / "results.json", _plain(results))
    (out / "episodes.jsonl").write_text("".join(jsonio.dumps(_plain(e)) + "\n" for e in log))
    if echo is not None:
        echo(format_tables(results))
    return results


def provenance() -> dict[str, Any]:
    """``command``: the command line that runs this; ``commit``: the source tree's git commit
    (with ``-dirty`` when it has uncommitted changes; None outside a git checkout)."""
    import shlex
    import subprocess
    import sys

    argv = ["copilot", *sys.argv[1:]] if Path(sys.argv[0]).name in ("copilot", "cli.py") else sys.argv
    root = Path(__file__).resolve().parents[1]
    commit: str | None = None
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        if head.returncode == 0:
            dirty = subprocess.run(
                ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                capture_output=True,
                text=True,
                timeout=10,
            ).stdout.strip()
            commit = head.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        commit = None
    return {"command": shlex.join(argv), "commit": commit}


def wall_profile(groups: dict[str, Sequence[EpisodeResult]]) -> dict[str, dict[str, float]]:
    """Per kind of episode: how many, their simulated and wall time and where the wall time went
    (sums of ``EpisodeResult.profile``) [s]; the episodes ran in this process and the workers."""
    out: dict[str, dict[str, float]] = {}
    for kind, rs in groups.items():
        parts: Counter[str] = Counter()
        for r in rs:
            parts.update(r.profile)  # adds the seconds per part
        out[kind] = {
            "episodes": len(rs),
            "sim_s": round(sum(r.sim_s for r in rs), 3),
            "wall_s": round(sum(r.wall_s for r in rs), 3),
        }
        out[kind] |= {f"{k}_s": round(v, 3) for k, v in parts.items()}
    return out


_DECIDED_KINDS = (("tipped", "tipped over"), ("fell off", "fell off"), ("idle", "idle"))


def decided_counts(results: Sequence[EpisodeResult]) -> dict[str, int]:
    """How many evaluation rollouts had a stage ended as decided (``RigConfig.end_decided``), by
    where and why ("stage 1: idle", "stage 2: fell off", ...)."""
    out: Counter[str] = Counter()
    for r in results:
        for part in r.notes.split("; "):
            if part.startswith("decided in "):
                where, why = part[len("decided in ") :].split(": ", 1)
                kind = next((k for k, words in _DECIDED_KINDS if words in why), "gave up")
                out[f"{where}: {kind}"] += 1
    return dict(sorted(out.items()))


def _distinct(evals: dict[str, list[EpisodeResult]]) -> list[EpisodeResult]:
    """The evaluation's episodes, each once (a policy kept by its held-out check shares its list)."""
    lists = {id(rs): rs for rs in evals.values()}
    return [r for rs in lists.values() for r in rs]


def _reasons(results: Sequence[EpisodeResult]) -> dict[str, int]:
    out: dict[str, int] = {}
    for r in results:
        for t in r.takeovers:
            kind = t.reason.split(":")[0]
            out[kind] = out.get(kind, 0) + 1
    return out


def _plain(x: Any) -> Any:
    """JSON-ready data: tuples as lists, numpy scalars as numbers, dataclasses as dicts."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return x


def _copilot(
    rig: Rig,
    cfg: ExperimentConfig,
    base_ckpt: str,
    data: Path,
    ckpt: Path,
    jobs: _Jobs,
    bar: Progress,
    log: list[dict[str, Any]],
    final_finetune: bool = True,
) -> tuple[list[EpisodeResult], dict[str, Any]]:
    """Algorithm 1: deploy, intervene, record clips, fine-tune every K clips, redeploy (and,
    with ``final_finetune``, the last fine-tune on all the clips)."""
    clips_root = data / "clips"
    current = base_ckpt
    limit = cfg.max_copilot_rollouts or 5 * cfg.added
    bar.start("copilot", f"at most {limit} rollouts")
    count = 0
    last: dict[str, Any] = {}
    if cfg.finetune_every or cfg.workers < 2:
        results, current, count, last = _copilot_rollouts_redeploying(
            rig, cfg, current, data, clips_root, ckpt, jobs, bar, log, limit
        )
    else:
        results = _copilot_rollouts_parallel(cfg, current, clips_root, jobs, bar, log, limit)
    with_interventions = sum(1 for r in results if r.files)
    bar.done("copilot", f"{len(results)} rollouts, {with_interventions} corrected")
    if not any(r.files for r in results):
        # The base policy never needed help in ``limit`` rollouts: there is nothing to fine-tune on,
        # and the copilot policy is the base policy (the results say so).
        bar.done("finetune", "no clips: the base policy is kept")
        return results, {"path": current, "count": count, "last": last}
    if not final_finetune:
        return results, {"path": current, "count": count, "last": last}
    count += 1
    bar.start("finetune", cfg.train.recipe)
    last = finetune_job(cfg, data, clips_root, ckpt / f"copilot{CHECKPOINT_SUFFIX}", current, count, jobs)
    bar.done("finetune", f"loss {last['train_loss']:.3f}, {last['seconds']:.0f} s; {last['verdict']}")
    return results, {"path": last["deployed"], "count": count, "last": last}


def _count_rollout(results: list[EpisodeResult], r: EpisodeResult, bar: Progress) -> None:
    """Account one copilot rollout, in rollout order."""
    results.append(r)
    if r.files:  # a trajectory carries an intervention once a clip of it is kept
        clips = sum(len(x.files) for x in results)
        bar.advance("copilot", info=f"{clips} clips, {sum(x.operator_s for x in results):.0f} s")
    else:
        bar.advance("copilot", 0, info=f"rollout {len(results)}: {'given up' if r.takeovers else 'no help needed'}")


def _copilot_rollouts_parallel(
    cfg: ExperimentConfig, policy_path: str, clips_root: Path, jobs: _Jobs, bar: Progress, log: list[dict[str, Any]], limit: int
) -> list[EpisodeResult]:
    """The copilot rollouts of one fixed policy (K = 0), run by the workers a few ahead and taken in
    rollout order: the same rollouts, results and stopping point as one after the other, since a
    lockstep rollout depends only on its seed and the policy. Rollouts started past the stopping
    point are discarded with their clips. Each rollout records under a folder of its own, so two
    at once never pick the same clip number."""
    ahead = 2 * cfg.workers
    pending: deque[tuple[int, Future]] = deque()
    results: list[EpisodeResult] = []
    nxt = 0
    try:
        while sum(1 for r in results if r.files) < cfg.added and len(results) < limit:
            while len(pending) < ahead and nxt < limit:
                root = clips_root / f"rollout_{nxt:03d}"
                seed = episode_seed(cfg.seed, "copilot", nxt)
                pending.append((nxt, jobs.submit(_copilot_job, cfg.task, cfg.rig, policy_path, seed, str(root))))
                nxt += 1
            i, fut = pending.popleft()
            r, version = fut.result()
            log.append(r.to_dict() | {"index": i, "policy_version": version})
            _count_rollout(results, r, bar)
    except BaseException:
        for _, fut in pending:  # a failure or a signal: the caller ends the workers
            fut.cancel()
        raise
    for _, fut in pending:
        fut.cancel()
    for i, fut in pending:  # started past the stopping point: not part of the run
        if not fut.cancelled():
            try:
                _remove(fut.result()[0].files)
            except Exception:  # noqa: BLE001 - a discarded rollout's failure is not the run's
                pass
        shutil.rmtree(clips_root / f"rollout_{i:03d}", ignore_errors=True)
    return results


def _copilot_rollouts_redeploying(
    rig: Rig,
    cfg: ExperimentConfig,
    current: str,
    data: Path,
    clips_root: Path,
    ckpt: Path,
    jobs: _Jobs,
    bar: Progress,
    log: list[dict[str, Any]],
    limit: int,
) -> tuple[list[EpisodeResult], str, int, dict[str, Any]]:
    """The copilot rollouts one after the other in this process, fine-tuning every K clips and
    redeploying (Algorithm 1 with K > 0): (results, the policy deployed last, fine-tunes, the last
    fine-tune's figures)."""
    policy = _act_policy(current)
    results: list[EpisodeResult] = []
    since = count = 0
    last: dict[str, Any] = {}
    try:
        i = 0
        while sum(1 for r in results if r.files) < cfg.added and i < limit:
            r = run_rollout(rig, policy, episode_seed(cfg.seed, "copilot", i), mode="copilot", root=clips_root)
            log.append(r.to_dict() | {"index": i, "policy_version": policy.version})
            _count_rollout(results, r, bar)
            i += 1
            since += len(r.files)
            k = cfg.finetune_every
            if k and since >= k and sum(1 for x in results if x.files) < cfg.added:
                count += 1
                out = ckpt / f"copilot_{count}{CHECKPOINT_SUFFIX}"
                last = jobs.submit(
                    _train_job,
                    [str(data / "demos" / "warmup"), str(clips_root)],
                    str(out),
                    cfg.train.finetune_steps,
                    cfg.train,
                    cfg.seed + count,
                    {},
                    current,
                    run_file(cfg),
                ).result()
                current = last["path"]
                policy.close()
                policy = _act_policy(current)  # redeploy the fine-tuned policy
                since = 0
    finally:
        policy.close()
    return results, current, count, last


def _evaluate(cfg: ExperimentConfig, checkpoints: dict[str, str], jobs: _Jobs, bar: Progress) -> dict[str, list[EpisodeResult]]:
    seeds = [episode_seed(cfg.seed, "eval", i) for i in range(cfg.rollouts)]
    per = max(1, math.ceil(len(seeds) / max(1, 2 * cfg.workers)))  # small jobs: the bar moves, the load balances
    futures: list[tuple[str, Future]] = []
    evaluated_as: dict[str, str] = {}  # checkpoint path -> the first name it is evaluated under
    evaluated: set[str] = set()
    for name, path in checkpoints.items():
        if path in evaluated_as:
            continue
        evaluated_as[path] = name
        evaluated.add(name)
        for j in range(0, len(seeds), per):
            futures.append((name, jobs.submit(_eval_job, cfg.task, cfg.rig, path, seeds[j : j + per], cfg.side_by_side)))
    out: dict[str, list[EpisodeResult]] = {name: [] for name in checkpoints}
    for name, path in checkpoints.items():
        if name not in evaluated:  # the same checkpoint as an earlier name (a held-out check kept the base)
            out[name] = out[evaluated_as[path]]  # the same list, filled below
            bar.advance("eval", len(seeds), info=f"{name}: same policy as {evaluated_as[path]}")
    for name, f in futures:
        res = f.result()
        out[name] += res
        bar.advance("eval", len(res), info=name)
    return out
