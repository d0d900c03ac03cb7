"""The worker processes' jobs (training, rollouts, evaluation) and the pool that runs them."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path
from typing import Any

from copilot.policy import Policy
from sim.experiment.config import ExperimentConfig, RigConfig, TrainSettings
from sim.experiment.episodes import EpisodeResult, run_rollout, run_rollouts
from sim.experiment.rig import Rig


def _act_policy(checkpoint: str | Path) -> Policy:
    from policy.runner import ActPolicy

    # In this process: lockstep runs have no control loop to protect from the model's GIL use.
    return ActPolicy(checkpoint, inference="thread", threads=1)


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def _train_job(
    data: list[str],
    out: str,
    steps: int,
    settings: TrainSettings,
    seed: int,
    sizes: dict[str, Any],
    init: str | None,
    run_file: str = "",
) -> dict[str, Any]:
    """One training (``init``: a fine-tune of that checkpoint); ``run_file``: the experiment's
    resolved file, which the checkpoint keeps."""
    from policy.train import train

    t0 = time.perf_counter()
    cfg = settings.config(steps=steps, seed=seed, finetune=init is not None)
    r = train(data, out, cfg=cfg, sizes=None if init else sizes, init=init, run_file=run_file)
    return {
        "path": str(r.path),
        "steps": r.steps,
        "first_loss": r.first_loss,
        "train_loss": r.train_loss,
        "val_loss": _finite(r.val_loss),
        "val_loss_before": _finite(r.val_loss_before),
        "val_parts": {k: _finite(v) for k, v in r.val_parts.items()},
        "val_parts_before": {k: _finite(v) for k, v in r.val_parts_before.items()},
        "seconds": time.perf_counter() - t0,
        "demos": r.demos,
        "clips": r.clips,
        "samples_per_s": r.samples_per_s,
    }


def _finite(x: float) -> float | None:
    """A figure for strict JSON: None for NaN or inf."""
    return float(x) if math.isfinite(x) else None


def _holdout_verdict(ft: dict[str, Any], start: str, rule: str = "pooled") -> tuple[str, str]:
    """(the checkpoint to deploy, why) after a fine-tune checked on held-out clips and demos:
    the fine-tuned one unless it is worse than the policy it started from.

    ``rule``: "pooled" compares the validation L1 with the kinds weighed as the batches weigh
    them; "each" also keeps the base policy when the fine-tuned one is worse on either kind alone
    (a fine-tune that fits the clips and forgets the demos fails it)."""
    before, after = ft.get("val_loss_before"), ft.get("val_loss")
    if before is None or after is None:
        return ft["path"], "no held-out samples: the fine-tuned policy is kept"
    if after > before:
        return start, f"held-out L1 {after:.4f} > {before:.4f} before: the base policy is kept"
    if rule == "each":
        parts, parts_before = ft.get("val_parts") or {}, ft.get("val_parts_before") or {}
        for kind in ("demo", "clip"):
            a, b = parts.get(kind), parts_before.get(kind)
            if a is not None and b is not None and a > b:
                return start, f"held-out {kind} L1 {a:.4f} > {b:.4f} before: the base policy is kept"
    return ft["path"], f"held-out L1 {after:.4f} <= {before:.4f} before: the fine-tuned policy is deployed"


_WORKER_RIGS: dict[tuple[str, str, str], tuple[Rig, Policy]] = {}  # a worker's rig and policy, kept between jobs


def _copilot_job(task: str, rig_cfg: RigConfig, checkpoint: str, seed: int, root: str) -> tuple[EpisodeResult, str]:
    """One copilot rollout of a fixed policy in a worker process (its clips under ``root``). The
    rig and the policy stay loaded for the worker's next rollout of the same run."""
    key = (task, repr(rig_cfg), checkpoint)
    if key not in _WORKER_RIGS:
        for _, old in _WORKER_RIGS.values():
            old.close()
        _WORKER_RIGS.clear()
        _WORKER_RIGS[key] = (Rig(task, rig_cfg), _act_policy(checkpoint))
    rig, policy = _WORKER_RIGS[key]
    return run_rollout(rig, policy, seed, mode="copilot", root=root), str(policy.version)


def _eval_job(
    task: str, rig_cfg: RigConfig, checkpoint: str, seeds: list[int], side_by_side: bool = False
) -> list[EpisodeResult]:
    """Evaluation rollouts of one checkpoint on ``seeds``: one after the other, or with
    ``side_by_side`` all at once in one event loop, sharing batched forward passes."""
    rig = Rig(task, rig_cfg)
    if side_by_side:
        from policy.batch import BatchedModel
        from policy.runner import ActPolicy

        batch = BatchedModel(checkpoint)
        return run_rollouts(rig, [ActPolicy(checkpoint, batch=batch) for _ in seeds], seeds, mode="eval")
    policy = _act_policy(checkpoint)
    try:
        return [run_rollout(rig, policy, s, mode="eval") for s in seeds]
    finally:
        policy.close()


class _Jobs:
    """Training and evaluation jobs in worker processes (or inline with one worker)."""

    def __init__(self, workers: int) -> None:
        import multiprocessing as mp

        self.pool = (
            ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_init_worker)
            if workers > 1
            else None
        )

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        if self.pool is not None:
            from copilot.shutdown import SHUTDOWN, Interrupted

            # A stop signal inside submit() could leave the pool's manager thread created but
            # not started, and the shutdown after it would fail: the signal waits for the block.
            with SHUTDOWN.deferring():
                fut = self.pool.submit(fn, *args)
            if SHUTDOWN.signum is not None:
                raise Interrupted(SHUTDOWN.signum)
            return fut
        f: Future = Future()
        try:
            f.set_result(fn(*args))
        except BaseException as err:  # noqa: BLE001 - handed to the caller through the future
            f.set_exception(err)
        return f

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)

    def abort(self) -> None:
        """End the workers now (a stop signal, a failure): a running training or evaluation job
        is not waited for. Its checkpoint is written to a temporary and renamed when whole, so
        nothing half-written is left under a checkpoint's name."""
        if self.pool is not None:
            for proc in list((getattr(self.pool, "_processes", None) or {}).values()):
                if proc.is_alive():
                    proc.terminate()
            try:
                self.pool.shutdown(wait=True, cancel_futures=True)
            except RuntimeError:
                pass  # a pool stopped half-way through its start: its workers are ended above
            self.pool = None


def run_file(cfg: ExperimentConfig) -> str:
    """The experiment's resolved file, for the checkpoints its trainings write."""
    from sim.experiment.files import resolved_text

    return resolved_text(cfg)


def train_from_scratch(jobs: _Jobs, folders: list[Path], out: Path, cfg: ExperimentConfig, sizes: dict[str, Any]) -> Future:
    """Train a base policy on ``folders`` with the run's budget and seed, in a worker: the
    future of :func:`_train_job`'s figures."""
    folders_ = [str(f) for f in folders]
    return jobs.submit(_train_job, folders_, str(out), cfg.train.steps, cfg.train, cfg.seed, sizes, None, run_file(cfg))


def finetune_job(
    cfg: ExperimentConfig, data: Path, clips_root: Path, out: Path, start: str, count: int, jobs: _Jobs
) -> dict[str, Any]:
    """The final fine-tune of the recipe in ``cfg.train`` (blocking); its figures with
    ``deployed`` (the checkpoint to evaluate) and ``verdict`` (why)."""
    last = jobs.submit(
        _train_job,
        [str(data / "demos" / "warmup"), str(clips_root)],
        str(out),
        cfg.train.finetune_steps,
        cfg.train,
        cfg.seed + count,
        {},
        start,
        run_file(cfg),
    ).result()
    if cfg.train.holdout_check:
        deployed, verdict = _holdout_verdict(last, start, cfg.train.holdout_rule)
    else:
        deployed, verdict = last["path"], "no held-out check"
    return last | {"deployed": deployed, "verdict": verdict, "recipe": cfg.train.recipe}
