"""Rollouts of one policy side by side, sharing batched forward passes (``policy.batch``, #34)."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest

from copilot.errors import CheckpointError
from copilot.messages import vec
from copilot.policy import Observation
from policy.batch import BatchedModel
from policy.data import write_synthetic_dataset
from policy.runner import ActPolicy, load_policy
from policy.train import TrainConfig, train
from sim.experiment import Rig, RigConfig, episode_seed, run_rollout
from sim.experiment.episodes import run_rollouts
from sim.tasks import make_task

TINY = dict(d_model=32, heads=2, ff_dim=64, enc_layers=1, dec_layers=1, cvae_layers=1, latent_dim=4, chunk=5, dropout=0.0)
RATE = 25.0
STEP_NS = int(1e9 / RATE)
# float32 rounding: a matrix product's summation order depends on the batch size (measured: at
# most 6e-8 of the normalised output, a few 1e-7 rad after the normaliser).
TOL = 1e-5


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A state checkpoint that fits the can rig (7 joints, the can's 8 object values) and a camera one."""
    root = tmp_path_factory.mktemp("batch")
    extra = len(make_task("can").extra_names)
    write_synthetic_dataset(root / "can", demos=2, clips=0, steps=30, joints=7, extra_dim=extra, rate_hz=RATE)
    write_synthetic_dataset(
        root / "cam", demos=1, clips=0, steps=10, joints=2, extra_dim=0, cameras=("front",), image_hw=(32, 32), rate_hz=RATE
    )
    cfg = TrainConfig(steps=10, batch_size=8, val_every=0, log_every=5, threads=1)
    return {
        "can": train([root / "can"], root / "can.safetensors", cfg=cfg, sizes=TINY).path,
        "cam": train(
            [root / "cam"], root / "cam.safetensors", cfg=cfg, sizes={**TINY, "cameras": ("front",), "image_hw": (32, 32)}
        ).path,
    }


def test_a_batch_gives_each_sample_the_chunk_it_gets_alone(ckpts: dict[str, Path]) -> None:
    rng = np.random.default_rng(3)
    for name in ("can", "cam"):
        lp = load_policy(ckpts[name])
        cfg = lp.checkpoint.config
        states = [rng.normal(size=cfg.state_dim) for _ in range(6)]
        images = [[rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)] if cfg.cameras else None for _ in states]
        batch = lp.predict_batch(states, images)
        alone = np.stack([lp.predict(s, im) for s, im in zip(states, images, strict=True)])
        assert batch.shape == (6, cfg.chunk, cfg.action_dim)
        np.testing.assert_allclose(batch, alone, rtol=0, atol=TOL)
        assert np.abs(batch - batch[:1]).max() > 1e-3  # the samples' chunks differ: not one sample's copies


def _trajectory(k: int, n: int, joints: int, extra: int) -> list[Observation]:
    """Observations of rollout ``k``: its own joints, at the data rate and between steps."""
    rng = np.random.default_rng(k)
    q, out = rng.normal(size=joints), []
    for i in range(n):
        q = q + 0.01 * rng.normal(size=joints)
        t = 10**9 + i * STEP_NS // 2  # queried twice a data step, as the 50 Hz runner does
        out.append(Observation(t, vec(q), vec(np.zeros(joints)), 0.3, extra=vec(rng.normal(size=extra))))
    return out


def test_policies_sharing_a_batch_act_as_each_alone(ckpts: dict[str, Path]) -> None:
    # Three rollouts of different lengths side by side; temporal ensembling runs per rollout.
    info = load_policy(ckpts["can"]).info
    trajs = [_trajectory(k, n, info.config.joints, info.config.extra_dim) for k, n in enumerate((40, 25, 33))]
    alone = []
    for tr in trajs:
        p = ActPolicy(ckpts["can"], inference="thread")
        alone.append([p.act(o) for o in tr])
        p.close()
    batch = BatchedModel(ckpts["can"])
    shared = [ActPolicy(ckpts["can"], batch=batch) for _ in trajs]

    async def run(p: ActPolicy, tr: list[Observation]) -> list:
        try:
            return [await p.act_lockstep(o) for o in tr]
        finally:
            p.close()

    async def together() -> list:
        return list(await asyncio.gather(*(run(p, tr) for p, tr in zip(shared, trajs, strict=True))))

    got = asyncio.run(together())
    for a, b in zip(alone, got, strict=True):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            np.testing.assert_allclose(x.q, y.q, rtol=0, atol=TOL)
            assert x.gripper == pytest.approx(y.gripper, abs=TOL)
    # One forward pass per data step while all three ran, fewer once two had ended.
    inferences = sum(p.inferences for p in shared)
    assert inferences == 20 + 13 + 17 and batch.samples == inferences
    assert batch.runs == 20 and batch.members == 0


def test_a_shared_policy_takes_no_hot_swap(ckpts: dict[str, Path]) -> None:
    p = ActPolicy(ckpts["can"], batch=BatchedModel(ckpts["can"]))
    with pytest.raises(CheckpointError, match="batched"):
        p.swap_weights(ckpts["can"])
    p.close()


def test_rollouts_side_by_side_are_the_rollouts_one_by_one(ckpts: dict[str, Path]) -> None:
    rig = Rig("can", RigConfig(control_hz=125.0, policy_hz=25.0, record_hz=25.0, stage_limits_s=(1.5, 1.5)))
    seeds = [episode_seed(5, "eval", i) for i in range(3)]
    one = ActPolicy(ckpts["can"], inference="thread")
    alone = [run_rollout(rig, one, s, mode="eval") for s in seeds]
    one.close()
    batch = BatchedModel(ckpts["can"])
    together = run_rollouts(rig, [ActPolicy(ckpts["can"], batch=batch) for _ in seeds], seeds, mode="eval")
    for a, b in zip(alone, together, strict=True):
        assert (a.seed, a.stage1, a.stage2, a.done) == (b.seed, b.stage1, b.stage2, b.done)
        assert a.sim_s == pytest.approx(b.sim_s, abs=0.05)
        assert [t.reason.split(":")[0] for t in a.takeovers] == [t.reason.split(":")[0] for t in b.takeovers]
    assert batch.samples > batch.runs and batch.members == 0  # forward passes were shared
    wall = sum(r.wall_s for r in together)
    assert all(r.wall_s > 0 for r in together) and sum(r.profile["rest"] for r in together) == pytest.approx(
        wall - sum(sum(v for k, v in r.profile.items() if k != "rest") for r in together), abs=1e-2
    )


def test_rollout_bench_times_the_ways_on_the_same_rollouts(ckpts: dict[str, Path]) -> None:
    from sim.experiment.bench import run_rollout_bench

    rig = RigConfig(control_hz=125.0, policy_hz=25.0, record_hz=25.0, stage_limits_s=(1.0, 1.0))
    r = run_rollout_bench(ckpts["can"], task="can", seed=100, rollouts=2, rig=rig, ways=("one_by_one", "side_by_side"))
    a, b = r["ways"]["one_by_one"], r["ways"]["side_by_side"]
    assert a["ratio"] == 1.0 and b["ratio"] == pytest.approx(b["wall_s"] / a["wall_s"], rel=1e-2)
    assert len(a["outcomes"]) == 2 and r["rates_agree"] is (a["outcomes"] == b["outcomes"])
    assert a["model_s"] > 0 and b["model_s"] > 0 and a["sim_s"] == pytest.approx(b["sim_s"], abs=0.1)


def test_rollout_bench_refuses_an_evaluation_seed(ckpts: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    from copilot.cli import main

    assert main(["bench", "rollouts", str(ckpts["can"]), "--task", "can", "--seed", "1"]) == 2
    assert "evaluation seeds" in capsys.readouterr().err


def test_copilot_rollouts_are_not_run_side_by_side(ckpts: dict[str, Path]) -> None:
    from copilot.errors import ConfigError

    rig = Rig("can", RigConfig(control_hz=125.0, policy_hz=25.0, record_hz=25.0))
    with pytest.raises(ConfigError, match="evaluation rollouts only"):
        run_rollouts(rig, [], [], mode="copilot")
