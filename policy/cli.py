"""``copilot train``, ``copilot finetune`` and ``copilot bench policy``.

Registering the parsers imports nothing heavy; torch is imported when a command runs.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from copilot.cliargs import (
    non_negative_float,
    non_negative_int,
    positive_int,
    writable_file,
)
from copilot.errors import ConfigError
from copilot.jsonio import dumps

__all__ = ["register", "run_policy_bench"]

BENCH_CAMERA = "agentview"
BENCH_CAMERAS_2 = ("agentview", "wrist")  # the two-camera configuration
BENCH_IMAGE_HW = (96, 128)


# The flags a person types often; every other setting is a key of the file's [model] and
# [train] (or [finetune]) sections, or --set section.key=value (policy.settings).
_FLAG_FIELDS = ("steps", "batch_size", "seed", "threads", "device")


def _train_file(args: argparse.Namespace, section: str, **defaults: Any) -> Any:
    """The file's [model] and [train] (or [finetune]) with --set, then the flags, resolved."""
    from policy.settings import load_train_file

    flags = {k: getattr(args, k) for k in _FLAG_FIELDS if getattr(args, k) is not None}
    if section == "finetune" and args.last:
        flags["keep_best"] = False
    sets = [*(args.set or ()), *(f"{section}.{k}={_toml(v)}" for k, v in flags.items())]
    return load_train_file(args.config, sets, section=section, defaults=defaults)


def _toml(v: Any) -> str:
    return f'"{v}"' if isinstance(v, str) else str(v).lower() if isinstance(v, bool) else str(v)


def _report(result: Any, as_json: bool) -> None:
    if int(os.environ.get("RANK", "0")) != 0:
        return  # one report per torchrun job
    figures = {
        "checkpoint": str(result.path),
        "steps": result.steps,
        "first_loss": result.first_loss,
        "train_loss": result.train_loss,
        "val_loss": result.val_loss,
        "val_loss_before": result.val_loss_before,
        "seconds": round(result.seconds, 2),
        "samples_per_s": round(result.samples_per_s, 1),
        "world_size": result.world_size,
        "demos": result.demos,
        "clips": result.clips,
    }
    print(dumps(figures) if as_json else dumps(figures, indent=2))


def _check_paths(args: argparse.Namespace) -> None:
    """Inputs that exist and an output that can be written, before any work."""
    for d in args.data:
        if not Path(d).exists():
            raise ConfigError(f"--data {d!r}: no such file or directory")
    for opt, value in (("--policy", getattr(args, "policy", None)), ("--resume", getattr(args, "resume", None))):
        if value is not None and not Path(value).is_file():
            raise ConfigError(f"{opt} {value!r}: no such checkpoint file")
    writable_file(args.out, "--out", parents=True)


def _train(args: argparse.Namespace) -> int:
    _check_paths(args)  # before torch is imported: a second or two
    from policy.train import train

    f = _train_file(args, "train")
    sizes = dict(f.sizes)
    if args.cameras is not None:
        sizes["cameras"] = tuple(args.cameras)
    if args.image_hw:
        sizes["image_hw"] = tuple(args.image_hw)
    if args.backbone_weights:
        sizes["backbone_weights"] = args.backbone_weights
    result = train(
        args.data, args.out, cfg=f.train, sizes=sizes, resume=args.resume, progress=not args.no_progress, run_file=f.text
    )
    _report(result, args.json)
    return 0


def _finetune(args: argparse.Namespace) -> int:
    _check_paths(args)
    from policy.train import finetune

    f = _train_file(args, "finetune", steps=2000, val_every=250, keep_best=True)
    result = finetune(args.policy, args.data, args.out, cfg=f.train, progress=not args.no_progress, run_file=f.text)
    _report(result, args.json)
    return 0


def _bench_policy(args: argparse.Namespace) -> int:
    result = run_policy_bench(train_steps=args.train_steps, infer_queries=args.queries, loop_s=args.loop_duration)
    print(dumps(result) if args.json else dumps(result, indent=2))
    return 0


def _bench_train(args: argparse.Namespace) -> int:
    from policy.bench_train import run_train_bench

    result = run_train_bench(args.data, steps=args.steps, batch_size=args.batch_size, threads=args.threads)
    print(dumps(result) if args.json else dumps(result, indent=2))
    return 0


def _common(p: argparse.ArgumentParser, section: str) -> None:
    p.add_argument(
        "--data",
        nargs="+",
        required=True,
        metavar="DIR",
        help="directories (searched recursively) of schema-v1 .hdf5 episodes, or LeRobot v3 datasets "
        "(copilot dataset export --format lerobot)",
    )
    p.add_argument("--out", required=True, metavar="CKPT", help="checkpoint to write (.safetensors)")
    p.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help=f"a TOML file whose [model] and [{section}] sections set ACT's sizes and the training "
        "(policy.train.TrainConfig's fields; an experiment file's too) (default: none, the defaults)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=None,
        metavar="SECTION.KEY=VALUE",
        help=f"change one key (repeatable): --set model.chunk=10 --set {section}.lr=1e-4 --set {section}.kl_weight=5",
    )
    p.add_argument(
        "--steps",
        type=positive_int,
        default=None,
        help=f"optimiser steps in all (default: the file's [{section}] steps, else {3000 if section == 'train' else 2000})",
    )
    p.add_argument("--batch-size", type=positive_int, default=None, help="samples per step and process (default: 64)")
    p.add_argument("--seed", type=non_negative_int, default=None, help="random seed (default: 0)")
    p.add_argument(
        "--threads", type=non_negative_int, default=None, help="torch threads per process (default: cores / processes)"
    )
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default=None, help="where to train (default: auto)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the result as one line of JSON")


def register(sub: argparse._SubParsersAction, bench: argparse._SubParsersAction) -> None:
    """Add ``train``, ``finetune`` and ``bench policy`` to the ``copilot`` parser."""
    tr = sub.add_parser("train", help="train an ACT policy from scratch on recorded demos")
    _common(tr, "train")
    tr.add_argument(
        "--resume", default=None, metavar="CKPT", help="continue this checkpoint's run up to --steps (default: start afresh)"
    )
    tr.add_argument("--cameras", nargs="*", default=None, help="camera names (default: [model] cameras, else none: state only)")
    tr.add_argument(
        "--image-hw",
        nargs=2,
        type=positive_int,
        default=None,
        metavar=("H", "W"),
        help="image size the backbone sees [px] (default: [model] image_hw, else 96 128)",
    )
    tr.add_argument(
        "--backbone-weights", default=None, help="torchvision-format ResNet-18 state dict to start from (default: random weights)"
    )
    tr.set_defaults(func=_train)

    ft = sub.add_parser("finetune", help="fine-tune a policy on the base demos plus the clips")
    ft.add_argument("--policy", required=True, metavar="CKPT", help="the policy to start from")
    _common(ft, "finetune")
    ft.add_argument("--last", action="store_true", help="write the last weights, not those of the best validation")
    ft.set_defaults(func=_finetune)

    bp = bench.add_parser("policy", help="ACT inference latency, parameters and training throughput")
    bp.add_argument("--train-steps", type=positive_int, default=20, help="steps timed for samples_per_s")
    bp.add_argument("--queries", type=positive_int, default=300, help="inferences timed per configuration")
    bp.add_argument(
        "--loop-duration",
        type=non_negative_float,
        default=0.0,
        help="also run the 1 kHz loop this long with replay and with ACT [s]",
    )
    bp.add_argument("--json", action="store_true", help="print compact JSON on one line")
    bp.set_defaults(func=_bench_policy)
    bt = bench.add_parser("train", help="a training step's FLOPs and time against one core's matrix-product rate")
    bt.add_argument("--data", nargs="+", required=True, help="episode folders or files (the protocol's demos)")
    bt.add_argument("--steps", type=positive_int, default=20, help="steps timed (after the warm-up)")
    bt.add_argument("--batch-size", type=positive_int, default=64, help="samples per step")
    bt.add_argument("--threads", type=positive_int, default=1, help="torch threads (the protocol's workers use 1)")
    bt.add_argument("--json", action="store_true", help="print compact JSON on one line")
    bt.set_defaults(func=_bench_train)


# ------------------------------------------------------------------------------------ bench
def _pct(values: list[float], q: float) -> float:
    import numpy as np

    return round(float(np.percentile(values, q)), 3)


def _time_inference(ckpt: Path, queries: int, inference: str = "process") -> dict[str, float]:
    """Latency of ``ActPolicy.act`` with a new data step (so a new inference) at every call [ms]."""
    import numpy as np

    from copilot.policy import Observation
    from policy.runner import ActPolicy

    policy = ActPolicy(ckpt, threads=1, inference=inference)
    cfg = policy.info.config
    images = {c: np.zeros((*cfg.image_hw, 3), np.uint8) for c in cfg.cameras}
    dt_ns = int(1e9 / policy.info.rate_hz)
    q = policy.info.state_mean[: cfg.joints].astype(np.float64)
    times = []
    for i in range(queries + 10):
        obs = Observation(i * dt_ns, q, np.zeros_like(q), 0.0, images, np.zeros(cfg.extra_dim))
        t0 = time.perf_counter()
        policy.act(obs)
        if i >= 10:  # the first calls allocate
            times.append((time.perf_counter() - t0) * 1e3)
    assert policy.inferences == queries + 10
    policy.close()
    return {"infer_ms_p50": _pct(times, 50), "infer_ms_p99": _pct(times, 99)}


def _loop_compare(checkpoints: dict[str, Path], seconds: float) -> dict[str, Any]:
    """The 1 kHz control loop (headless, TELEOP, policy queried at policy_hz) with each policy."""
    import asyncio
    from dataclasses import replace

    import numpy as np

    from copilot.app.run import run_headless
    from copilot.app.session import Session
    from copilot.config import CopilotConfig, PolicyConfig
    from copilot.messages import CameraFrame
    from policy.runner import ActPolicy

    frame = np.zeros((*BENCH_IMAGE_HW, 3), np.uint8)
    frame.setflags(write=False)

    async def feed(session: Session) -> None:
        # The cameras at 30 Hz and the task state, as a simulated scene would provide them.
        bus = session.controller.bus
        policy = session.controller.runner.policy
        if isinstance(policy, ActPolicy):  # the benchmark's policy (the replay policy takes no task state)
            policy.attach(bus, extra=lambda: np.zeros(policy.info.config.extra_dim))
        seq = 0
        while True:
            for camera in BENCH_CAMERAS_2:
                bus.camera.publish(CameraFrame(time.monotonic_ns(), camera, frame, seq))
            seq += 1
            await asyncio.sleep(1 / 30)

    runs = {"replay": CopilotConfig()} | {
        f"act_{k}": replace(CopilotConfig(), policy=PolicyConfig(kind="act", checkpoint=str(p))) for k, p in checkpoints.items()
    }
    out: dict[str, Any] = {"duration_s": seconds}
    for name, cfg in runs.items():
        session, stats = asyncio.run(run_headless(cfg, seconds, scenario=False, log=lambda s: None, extra=feed))
        session.controller.runner.policy.close()
        c = stats["loops"]["control"]
        out[name] = {
            "period_ms_p50": c["period_ms_p50"],
            "period_ms_p99": c["period_ms_p99"],
            "overruns": c["overruns"],
            "policy_queries": stats["policy"]["queries"],
            "policy_errors": stats["policy"]["errors"],
        }
    base = out["replay"]["period_ms_p99"]
    for name in runs:
        if name != "replay":
            out[name]["p99_vs_replay"] = round(out[name]["period_ms_p99"] / base, 3) if base else float("nan")
    return out


def run_policy_bench(train_steps: int = 20, infer_queries: int = 300, loop_s: float = 0.0) -> dict[str, Any]:
    """Parameters, inference latency and training throughput of the state-only, one-camera and
    two-camera ACT.

    Each configuration trains ``train_steps`` steps on a synthetic data set of the same schema
    (7 joints at the Panda's ready pose, 3 object-state values, one 96x128 camera for "image",
    two for "image_2cam"),
    which gives ``samples_per_s``; inference is then timed through ``ActPolicy.act`` with one
    torch thread, as the controller runs it. With ``loop_s`` > 0 the 1 kHz loop also runs
    headless with the replay policy and with each ACT policy, for the period p99 comparison.
    """
    import torch

    from copilot.config import PANDA_READY
    from policy.act import count
    from policy.checkpoint import load_checkpoint
    from policy.data import write_synthetic_dataset
    from policy.train import TrainConfig, train

    result: dict[str, Any] = {"torch": torch.__version__, "cpu_cores": os.cpu_count()}
    checkpoints: dict[str, Path] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for key, cams, batch in (("state", (), 64), ("image", (BENCH_CAMERA,), 16), ("image_2cam", BENCH_CAMERAS_2, 16)):
            data = Path(tmp) / key
            write_synthetic_dataset(data, demos=3, clips=1, steps=60, cameras=cams, image_hw=BENCH_IMAGE_HW, home=PANDA_READY)
            ckpt = Path(tmp) / f"{key}.safetensors"
            cfg = TrainConfig(steps=train_steps, batch_size=batch, val_fraction=0.0, log_every=max(1, train_steps // 2))
            r = train([data], ckpt, cfg=cfg, sizes={"cameras": cams, "image_hw": BENCH_IMAGE_HW})
            threads = torch.get_num_threads()
            model = load_checkpoint(ckpt).build_model()
            result[key] = {
                "params": count(model),
                **_time_inference(ckpt, infer_queries),
                "samples_per_s": round(r.samples_per_s, 1),
                "train_batch_size": batch,
                "train_threads": threads,
            }
            checkpoints[key] = ckpt
        result["samples_per_s"] = result["state"]["samples_per_s"]
        if loop_s > 0:
            result["loop"] = _loop_compare(checkpoints, loop_s)
    return result
