"""Training and fine-tuning: overfitting, intervention weighting, resume, the CLI, and DDP on gloo."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from copilot.cli import main
from copilot.errors import CheckpointError, ConfigError, DatasetError
from policy.checkpoint import load_checkpoint
from policy.data import ChunkDataset, load_episodes, write_synthetic_dataset
from policy.train import TrainConfig, _Sampler, finetune, train

TINY = dict(d_model=32, heads=2, ff_dim=64, enc_layers=1, dec_layers=1, cvae_layers=1, latent_dim=4, chunk=5, dropout=0.0)
TINY_ARGS = [
    "--set",
    "model.d_model=32",
    "--set",
    "model.heads=2",
    "--set",
    "model.ff_dim=64",
    "--set",
    "model.enc_layers=1",
    "--set",
    "model.dec_layers=1",
    "--set",
    "model.cvae_layers=1",
    "--set",
    "model.latent_dim=4",
    "--set",
    "model.chunk=5",
]


def fast(**over: object) -> TrainConfig:
    base = dict(steps=30, batch_size=16, val_every=0, log_every=5, threads=1, kl_weight=1.0)
    return TrainConfig(**{**base, **over})


def test_overfits_a_tiny_dataset(tmp_path: Path) -> None:
    write_synthetic_dataset(tmp_path / "d", demos=1, clips=0, steps=40, joints=3, extra_dim=2)
    cfg = fast(steps=250, batch_size=32, lr=1e-3, kl_weight=0.1, val_fraction=0.0, log_every=10)
    r = train([tmp_path / "d"], tmp_path / "p.safetensors", cfg=cfg, sizes=TINY)
    first, last = np.mean(r.losses[:10]), np.mean(r.losses[-10:])
    assert last * 10 <= first, f"loss fell only from {first:.4f} to {last:.4f}"
    assert r.steps == 250 and r.demos == 1 and r.clips == 0 and r.samples_per_s > 0


def test_intervention_weighting_gives_clips_their_share_of_each_batch(tmp_path: Path) -> None:
    write_synthetic_dataset(tmp_path, demos=8, clips=1, steps=40, clip_steps=10)
    ds = ChunkDataset(load_episodes([tmp_path]), chunk=5)
    share = len(ds.clip_indices) / len(ds)
    assert share < 0.05  # few clip samples next to the demos
    weighted = _Sampler(ds, fast(batch_size=40, intervention_share=0.25), seed=1)
    for _ in range(5):
        b = ds.batch(weighted.draw())
        assert int(b.clip.sum()) == 10  # exactly 25 % of every batch
    uniform = _Sampler(ds, fast(batch_size=40, intervention_weighting=False), seed=1)
    drawn = torch.cat([ds.batch(uniform.draw()).clip for _ in range(50)])
    assert float(drawn.float().mean()) == pytest.approx(share, abs=0.03)


def test_resume_continues_exactly(tmp_path: Path) -> None:
    write_synthetic_dataset(tmp_path / "d", demos=3, clips=1, steps=30, joints=2, extra_dim=1)
    sizes = {**TINY, "dropout": 0.1}  # dropout draws random numbers: the generators' states must resume too
    straight = train([tmp_path / "d"], tmp_path / "straight.safetensors", cfg=fast(steps=24), sizes=sizes)
    half = train([tmp_path / "d"], tmp_path / "half.safetensors", cfg=fast(steps=12), sizes=sizes)
    resumed = train([tmp_path / "d"], tmp_path / "half.safetensors", cfg=fast(steps=24), resume=tmp_path / "half.safetensors")
    assert half.losses == straight.losses[:12] and resumed.losses == straight.losses[12:]
    a, b = load_checkpoint(tmp_path / "straight.safetensors"), load_checkpoint(tmp_path / "half.safetensors")
    assert b.step == 24 and all(torch.equal(a.model_state[k], b.model_state[k]) for k in a.model_state)
    with pytest.raises(ConfigError, match="at step 24"):
        train([tmp_path / "d"], tmp_path / "x.safetensors", cfg=fast(steps=20), resume=tmp_path / "straight.safetensors")
    write_synthetic_dataset(tmp_path / "d", demos=0, clips=1, steps=30, joints=2, extra_dim=1, seed=9, task="other")
    with pytest.raises(CheckpointError, match="data fingerprint differs"):
        train([tmp_path / "d"], tmp_path / "x.safetensors", cfg=fast(steps=30), resume=tmp_path / "half.safetensors")


def test_finetune_starts_from_the_policy_and_keeps_its_normalisation(tmp_path: Path) -> None:
    write_synthetic_dataset(tmp_path / "d0", demos=4, clips=0, steps=30, joints=3, extra_dim=1)
    base = train([tmp_path / "d0"], tmp_path / "base.safetensors", cfg=fast(steps=40), sizes=TINY)
    write_synthetic_dataset(tmp_path / "c", demos=0, clips=4, steps=30, joints=3, extra_dim=1, seed=5)
    r = finetune(
        tmp_path / "base.safetensors", [tmp_path / "d0", tmp_path / "c"], tmp_path / "ft.safetensors", cfg=fast(steps=20)
    )
    b, f = load_checkpoint(base.path), load_checkpoint(r.path)
    assert np.array_equal(b.normalizer.state_mean, f.normalizer.state_mean)
    assert f.meta["kind"] == "finetune" and f.meta["parent"] == b.version and f.data_fingerprint != b.data_fingerprint
    assert r.clips >= 1 and np.isfinite(r.val_loss_before) and np.isfinite(r.val_loss)
    # On the base data alone it starts where the base training ended, not from scratch.
    again = finetune(tmp_path / "base.safetensors", [tmp_path / "d0"], tmp_path / "again.safetensors", cfg=fast(steps=5))
    assert again.first_loss < 0.5 * base.first_loss
    write_synthetic_dataset(tmp_path / "six", demos=2, clips=0, steps=10, joints=6, extra_dim=1)
    with pytest.raises(DatasetError, match="the data has 6 joints"):
        finetune(tmp_path / "base.safetensors", [tmp_path / "six"], tmp_path / "x.safetensors", cfg=fast(steps=5))


def test_cli_train_and_finetune(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_synthetic_dataset(tmp_path / "d", demos=3, clips=2, steps=20, joints=2, extra_dim=0)
    out = tmp_path / "p.safetensors"
    args = [
        "train",
        "--data",
        str(tmp_path / "d"),
        "--out",
        str(out),
        "--steps",
        "6",
        "--batch-size",
        "8",
        "--threads",
        "1",
        "--no-progress",
        "--json",
        *TINY_ARGS,
    ]
    assert main(args) == 0
    # Strict JSON: a training has no "before" validation loss, which is null, not NaN.
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1], parse_constant=pytest.fail)
    assert result["val_loss_before"] is None
    assert result["steps"] == 6 and result["samples_per_s"] > 0 and load_checkpoint(out).config.d_model == 32
    ft = tmp_path / "ft.safetensors"
    assert (
        main(
            [
                "finetune",
                "--policy",
                str(out),
                "--data",
                str(tmp_path / "d"),
                "--out",
                str(ft),
                "--steps",
                "4",
                "--batch-size",
                "8",
                "--threads",
                "1",
                "--set",
                "finetune.intervention_share=0.3",
                "--no-progress",
                "--json",
            ]
        )
        == 0
    )
    assert load_checkpoint(ft).meta["train"]["intervention_share"] == 0.3
    capsys.readouterr()
    assert main(["train", "--data", str(tmp_path / "none"), "--out", str(out), "--no-progress"]) == 2
    assert "no such file or directory" in capsys.readouterr().err


def test_cli_train_and_finetune_read_the_model_and_training_sections_of_a_file(tmp_path: Path) -> None:
    """``--config FILE``: its [model] and [train] (or [finetune]) sections, --set and the flags over
    them; the checkpoint keeps the resolved file. An experiment file serves as well."""
    import tomllib

    write_synthetic_dataset(tmp_path / "d", demos=2, clips=1, steps=20, joints=2, extra_dim=0)
    run = tmp_path / "run.toml"
    run.write_text(
        "[model]\nd_model = 32\nheads = 2\nff_dim = 64\nenc_layers = 1\ndec_layers = 1\ncvae_layers = 1\n"
        "latent_dim = 4\nchunk = 5\n[train]\nsteps = 3\nbatch_size = 8\nthreads = 1\nkl_weight = 2.5\n"
        "[protocol]\nwarmup = 3  # not the training's: not read\n"
    )
    out = tmp_path / "p.safetensors"
    argv = ["train", "--data", str(tmp_path / "d"), "--out", str(out), "--config", str(run), "--no-progress"]
    assert main([*argv, "--set", "train.lr=2e-4"]) == 0
    ck = load_checkpoint(out)
    assert (ck.config.d_model, ck.config.chunk, ck.step) == (32, 5, 3)
    assert ck.meta["train"]["kl_weight"] == 2.5 and ck.meta["train"]["lr"] == 2e-4
    resolved = tomllib.loads(ck.meta["run_file"])
    assert resolved["model"]["d_model"] == 32 and resolved["model"]["dropout"] == 0.1  # every size
    assert resolved["train"]["steps"] == 3 and resolved["train"]["lr"] == 2e-4 and resolved["train"]["kl_weight"] == 2.5
    assert main([*argv, "--steps", "2"]) == 0 and load_checkpoint(out).step == 2  # the flag over the file
    protocol = Path(__file__).resolve().parents[1] / "experiments" / "protocol.toml"
    ft = tmp_path / "ft.safetensors"
    argv = ["finetune", "--policy", str(out), "--data", str(tmp_path / "d"), "--out", str(ft), "--config", str(protocol)]
    assert main([*argv, "--steps", "2", "--batch-size", "8", "--threads", "1", "--no-progress"]) == 0
    meta = load_checkpoint(ft).meta
    assert meta["train"]["lr"] == 1e-4 and meta["train"]["steps"] == 2 and meta["train"]["keep_best"] is True
    assert "holdout_check" not in meta["run_file"] and "[model]" not in meta["run_file"]  # the experiment's own keys
    assert "hold_goal_end" not in meta["run_file"]  # off in the protocol: the experiment's own, left out
    # On, it stands for the experiment's episodes' end reasons: refused, naming what finetune takes.
    assert main([*argv, "--set", "finetune.hold_goal_end=true", "--steps", "2", "--no-progress"]) == 2
    assert (
        main(
            [
                *argv,
                "--set",
                "finetune.hold_goal_end=true",
                "--set",
                'finetune.hold_end_reasons=["goal reached"]',
                "--steps",
                "2",
                "--batch-size",
                "8",
                "--threads",
                "1",
                "--no-progress",
            ]
        )
        == 0
    )
    assert load_checkpoint(ft).meta["train"]["hold_end_reasons"] == ["goal reached"]


def test_progress_bar_and_callback_report_loss_and_throughput(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_synthetic_dataset(tmp_path / "d", demos=2, clips=0, steps=20, joints=2, extra_dim=0)
    seen = []
    train([tmp_path / "d"], tmp_path / "p.safetensors", cfg=fast(steps=10), sizes=TINY, progress=True, on_progress=seen.append)
    assert [p.step for p in seen] == [5, 10] and all(p.samples_per_s > 0 and np.isfinite(p.loss) for p in seen)
    assert seen[-1].eta_s == 0.0
    err = capsys.readouterr().err
    assert "samples/s" in err and "loss" in err


def test_ddp_with_two_gloo_processes(tmp_path: Path) -> None:
    write_synthetic_dataset(tmp_path / "d", demos=3, clips=1, steps=20, joints=2, extra_dim=0)
    out = tmp_path / "ddp.safetensors"
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        "-m",
        "copilot.cli",
        "train",
        "--data",
        str(tmp_path / "d"),
        "--out",
        str(out),
        "--steps",
        "8",
        "--batch-size",
        "4",
        "--threads",
        "1",
        "--no-progress",
        "--json",
        *TINY_ARGS,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    assert len(lines) == 1  # rank 0 reports, once
    result = json.loads(lines[0])
    assert result["world_size"] == 2 and result["steps"] == 8
    ck = load_checkpoint(out)
    assert ck.meta["world_size"] == 2 and ck.step == 8
    assert not list(tmp_path.glob(".*.tmp"))  # one writer, atomic rename


def test_keep_best_writes_the_weights_of_the_best_intervention_weighted_validation(tmp_path: Path) -> None:
    from policy.data import split_episodes
    from policy.train import evaluate

    write_synthetic_dataset(tmp_path / "d", demos=6, clips=6, steps=20, joints=2, extra_dim=1)
    cfg = fast(steps=40, val_every=5, keep_best=True, intervention_share=0.7, lr=3e-3)
    r = train([tmp_path / "d"], tmp_path / "p.safetensors", cfg=cfg, sizes=TINY)
    ck = load_checkpoint(r.path)
    assert ck.meta["metrics"]["best_step"] in range(5, 41, 5)
    _, val = split_episodes(load_episodes([tmp_path / "d"]), cfg.val_fraction, cfg.seed)
    part = {
        k: evaluate(ck.build_model(), ChunkDataset([e for e in val if e.kind == k], 5), ck.normalizer, torch.device("cpu"))
        for k in ("demo", "clip")
    }
    assert r.val_loss == pytest.approx(0.7 * part["clip"] + 0.3 * part["demo"], rel=1e-5)


def test_backbone_lr_is_the_heads_for_a_random_resnet_and_1e5_for_pretrained_weights(tmp_path: Path) -> None:
    from tests.test_act import torchvision_resnet18_state

    write_synthetic_dataset(
        tmp_path / "d", demos=2, clips=1, steps=12, joints=2, extra_dim=1, cameras=("cam",), image_hw=(32, 32)
    )
    weights = tmp_path / "r18.pth"
    torch.save(torchvision_resnet18_state(torch.Generator().manual_seed(0)), weights)
    sizes = {**TINY, "cameras": ("cam",), "image_hw": (32, 32)}

    def lrs(ckpt: Path) -> tuple[float, float, bool]:
        ck = load_checkpoint(ckpt)
        head, backbone = (g["lr"] for g in ck.meta["optim_groups"])
        assert ck.meta["train"]["lr_backbone"] == backbone
        return head, backbone, ck.meta["backbone_pretrained"]

    cfg = fast(steps=1, batch_size=4, val_fraction=0.0, lr=2e-4)
    assert lrs(train([tmp_path / "d"], tmp_path / "random.safetensors", cfg=cfg, sizes=sizes).path) == (2e-4, 2e-4, False)
    pre = train([tmp_path / "d"], tmp_path / "pre.safetensors", cfg=cfg, sizes={**sizes, "backbone_weights": str(weights)})
    assert lrs(pre.path) == (2e-4, 1e-5, True)
    # a fine-tune keeps the lineage's rate: slow for a backbone that started pretrained
    assert lrs(finetune(pre.path, [tmp_path / "d"], tmp_path / "ft.safetensors", cfg=cfg).path) == (2e-4, 1e-5, True)
    out = tmp_path / "cli.safetensors"
    assert (
        main(
            [
                "train",
                "--data",
                str(tmp_path / "d"),
                "--out",
                str(out),
                *TINY_ARGS,
                "--cameras",
                "cam",
                "--image-hw",
                "32",
                "32",
                "--steps",
                "1",
                "--batch-size",
                "4",
                "--set",
                "train.val_fraction=0",
                "--threads",
                "1",
                "--set",
                "train.lr_backbone=3e-5",
                "--no-progress",
                "--json",
            ]
        )
        == 0
    )
    assert lrs(out)[1] == 3e-5
    with pytest.raises(ConfigError, match="lr_backbone"):
        TrainConfig(lr_backbone=0.0)


def test_relative_action_frame_trains_on_chunks_minus_the_joints_and_predicts_joint_targets(tmp_path: Path) -> None:
    """``action_frame = "relative"``: each chunk's joint targets are learnt relative to the joints
    its sample starts from (the gripper stays absolute), and the policy adds them back."""
    from policy.runner import load_policy

    write_synthetic_dataset(tmp_path / "d", demos=3, clips=0, steps=30, joints=3, extra_dim=1)
    eps = load_episodes([tmp_path / "d"])
    absolute, relative = ChunkDataset(eps, chunk=5), ChunkDataset(eps, chunk=5, relative_joints=3)
    idx = torch.arange(len(absolute))
    a, r = absolute.batch(idx), relative.batch(idx)
    assert torch.equal(r.actions[..., :3], a.actions[..., :3] - a.state[:, None, :3])
    assert torch.equal(r.actions[..., 3], a.actions[..., 3]) and torch.equal(r.state, a.state)
    states, acts = relative.sample_arrays()  # every unpadded step of every chunk, for the normaliser
    assert len(states) == len(relative) and acts.shape == (int((~r.pad).sum()), 4)
    assert np.allclose(acts, r.actions[~r.pad].numpy())

    out = tmp_path / "rel.safetensors"
    cli = ["train", "--data", str(tmp_path / "d"), "--out", str(out), "--steps", "5", "--batch-size", "8", "--threads", "1"]
    assert main([*cli, "--no-progress", "--set", "model.action_frame=relative", *TINY_ARGS]) == 0
    policy = load_policy(out)
    assert policy.checkpoint.config.action_frame == "relative"
    state = eps[0].state[7].astype(np.float64)
    ck = policy.checkpoint
    with torch.inference_mode():
        raw = ck.normalizer.unaction(
            policy.model(ck.normalizer.state(torch.as_tensor(state, dtype=torch.float32)[None])).actions[0]
        )
    chunk = policy.predict(state)
    assert np.allclose(chunk[:, :3], raw[:, :3].double().numpy() + state[:3], atol=1e-6)
    assert np.allclose(chunk[:, 3], raw[:, 3].double().numpy(), atol=1e-6)
    # A fine-tune keeps its parent's frame and data in it.
    r2 = finetune(out, [tmp_path / "d"], tmp_path / "ft.safetensors", cfg=fast(steps=2))
    assert load_checkpoint(r2.path).config.action_frame == "relative"


def test_action_frame_is_checked_and_old_checkpoints_are_absolute() -> None:
    from policy.act import ActConfig

    with pytest.raises(ConfigError, match="action_frame: must be one of absolute, relative"):
        ActConfig(joints=3, action_frame="delta")
    d = ActConfig(joints=3).to_dict()
    del d["action_frame"]  # written before the field existed
    assert ActConfig.from_dict(d).action_frame == "absolute" and ActConfig.from_dict(d).relative_joints == 0


def test_epochs_budget_gives_twice_the_demos_twice_the_steps(tmp_path: Path) -> None:
    # A fixed step count gives 40 demos half the passes of 20 (issue 33); by epochs both get the same.
    write_synthetic_dataset(tmp_path / "few", demos=2, clips=0, steps=40, joints=2, extra_dim=1)
    write_synthetic_dataset(tmp_path / "many", demos=4, clips=0, steps=40, joints=2, extra_dim=1)
    steps = {}
    for name in ("few", "many"):
        cfg = fast(steps=7, epochs=2.0, batch_size=16, val_fraction=0.0)
        r = train([tmp_path / name], tmp_path / f"{name}.safetensors", cfg=cfg, sizes=TINY)
        samples = 40 * (2 if name == "few" else 4)
        assert r.steps == len(r.losses) == math.ceil(2.0 * samples / 16)  # not the 7 of ``steps``
        meta = load_checkpoint(tmp_path / f"{name}.safetensors").meta
        assert meta["train"]["steps"] == r.steps and meta["train"]["epochs"] == 2.0
        steps[name] = r.steps
    assert steps["many"] == 2 * steps["few"]
    with pytest.raises(ConfigError, match="epochs"):
        TrainConfig(epochs=-1.0)


def test_a_goal_ended_episode_holds_its_last_action_past_its_end_instead_of_padding(tmp_path: Path) -> None:
    # Issue 33: the recording stops 0.3 s after the goal, so the last second (the descent, the
    # fingers opening) fills only the first steps of the last chunks; held, it is their target.
    import h5py

    files = write_synthetic_dataset(tmp_path, demos=1, clips=1, steps=30, clip_steps=12, joints=2, extra_dim=1)
    for f, reason in zip(files, ("goal reached", "hand back (operator)")):
        with h5py.File(f, "r+") as h:
            h.attrs["end_reason"] = reason
    eps = load_episodes([tmp_path])
    assert {e.kind: e.end_reason for e in eps} == {"demo": "goal reached", "clip": "hand back (operator)"}
    masked = ChunkDataset(eps, chunk=8)
    held = ChunkDataset(eps, chunk=8, hold_end=("goal reached",))
    demo_last = int(torch.nonzero(~masked.is_clip).flatten()[-1])  # the demo's last step: 7 steps past its end
    clip_last = int(masked.clip_indices[-1])
    for ds in (masked, held):
        b = ds.batch(torch.tensor([demo_last, clip_last]))
        assert torch.equal(b.actions[0], b.actions[0, :1].expand(8, -1))  # the last action, repeated
    assert masked.batch(torch.tensor([demo_last])).pad[0, 1:].all()
    b = held.batch(torch.tensor([demo_last, clip_last]))
    assert not b.pad[0].any()  # the goal's last action is a target
    assert b.pad[1, 1:].all()  # a hand-back is mid-motion: what came next is not known, still padding
    cfg = fast(steps=3, val_fraction=0.0, hold_end_reasons=("goal reached",))
    r = train([tmp_path], tmp_path / "p.safetensors", cfg=cfg, sizes=TINY)
    assert load_checkpoint(r.path).meta["train"]["hold_end_reasons"] == ["goal reached"]
