"""``copilot bench train``: a training step's arithmetic against what one core does (#34).

On the given demos and the protocol's training settings: the floating-point operations of one
optimiser step (forward, backward; ``torch.utils.flop_counter``), the step's wall time split into
the batch, forward, backward and optimiser (medians and p99 over ``steps`` steps after a warm-up),
and the single-thread rate of a large float32 matrix product in the same process: the step's
GFLOP/s against that rate says how far the step is from what the core can do.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from policy.act import kl_divergence
from policy.train import TrainConfig, _masked_l1, _optimizer, _prepare, _Sampler, _setup, _to

__all__ = ["run_train_bench"]


def _matmul_gflops(threads: int, n: int = 512, reps: int = 20) -> float:
    """float32 GFLOP/s of an n x n matrix product on ``threads`` torch threads (median of ``reps``)."""
    torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        torch.mm(a, b)
        times.append(time.perf_counter() - t0)
    return 2 * n**3 / statistics.median(times) / 1e9


def _p99(xs: list[float]) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(0.99 * len(s)))]


def run_train_bench(
    data: Sequence[str | Path], *, steps: int = 20, warmup: int = 3, batch_size: int = 64, threads: int = 1, seed: int = 100
) -> dict[str, Any]:
    """Time ``steps`` training steps (after ``warmup``) of the protocol's ACT on ``data``."""
    cfg = TrainConfig(steps=steps + warmup, batch_size=batch_size, threads=threads, val_every=0, seed=seed, device="cpu")
    d = _setup(cfg)
    run = _prepare(data, cfg, d, sizes={}, init=None, resume=None)
    model, norm = run.model, run.norm
    opt = _optimizer(model, run.cfg)
    sampler = _Sampler(run.train, run.cfg, seed=seed)
    model.train()
    parts: dict[str, list[float]] = {"batch": [], "forward": [], "backward": [], "optimizer": []}

    def step(timed: bool) -> None:
        t0 = time.perf_counter()
        state, images, actions, pad = _to(run.train.batch(sampler.draw()), norm, d.device)
        t1 = time.perf_counter()
        out = model(state, images, actions, pad)
        loss = _masked_l1(out.actions, actions, pad).mean() + run.cfg.kl_weight * kl_divergence(out.mu, out.logvar).mean()
        t2 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        t3 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(model.parameters(), run.cfg.grad_clip)
        opt.step()
        t4 = time.perf_counter()
        if timed:
            for k, v in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
                parts[k].append(v)

    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        step(False)
    flops = fc.get_total_flops()
    # Where the arithmetic is: the forward pass alone, by the model's parts (the backward's
    # attribution to modules is not reliable; it is about twice the forward).
    with FlopCounterMode(display=False) as fwd:  # no backward: the forward alone
        state, images, actions, pad = _to(run.train.batch(sampler.draw()), norm, d.device)
        model(state, images, actions, pad)
    by_part = {
        name.split(".", 1)[1]: sum(ops.values())
        for name, ops in fwd.get_flop_counts().items()
        if name.count(".") == 1 and sum(ops.values()) > 0
    }
    for _ in range(max(0, warmup - 1)):
        step(False)
    before = _matmul_gflops(threads)  # the core's rate before and after the steps: a shared machine's load moves
    for _ in range(steps):
        step(True)
    totals = [sum(p) for p in zip(*parts.values(), strict=True)]
    med = statistics.median(totals)
    after = _matmul_gflops(threads)
    peak = max(before, after)
    return {
        "batch_size": batch_size,
        "threads": threads,
        "steps": steps,
        "parameters": sum(p.numel() for p in model.parameters()),
        "samples": len(run.train),
        "flops_per_step": flops,
        "forward_flops": fwd.get_total_flops(),
        "forward_flops_by_part": dict(sorted(by_part.items(), key=lambda kv: -kv[1])),
        "step_s_median": round(med, 5),
        "step_s_p99": round(_p99(totals), 5),
        "parts_s_median": {k: round(statistics.median(v), 5) for k, v in parts.items()},
        "samples_per_s": round(batch_size / med, 1),
        "step_gflops_per_s": round(flops / med / 1e9, 2),
        "matmul_gflops_per_s": round(peak, 2),
        "matmul_gflops_per_s_before_after": [round(before, 2), round(after, 2)],
        "share_of_matmul_rate": round(flops / med / 1e9 / peak, 3),
    }
