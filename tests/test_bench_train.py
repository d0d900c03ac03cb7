"""``copilot bench train``: a training step's FLOPs and time against one core (#34)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from copilot.cli import main
from policy.data import write_synthetic_dataset


def test_bench_train_counts_a_steps_arithmetic_and_times_its_parts(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_synthetic_dataset(tmp_path / "d", demos=2, clips=0, steps=40, joints=7, extra_dim=8, rate_hz=25.0)
    assert main(["bench", "train", "--data", str(tmp_path / "d"), "--steps", "2", "--batch-size", "16", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    # The protocol's model: forward and backward of a step are about three forward passes.
    assert r["parameters"] > 1_000_000 and r["batch_size"] == 16 and r["threads"] == 1
    assert 2.5 < r["flops_per_step"] / r["forward_flops"] < 3.5
    parts = r["forward_flops_by_part"]
    assert {"decoder", "cvae", "encoder"} <= set(parts) and sum(parts.values()) == pytest.approx(r["forward_flops"], rel=0.01)
    assert sum(r["parts_s_median"].values()) == pytest.approx(r["step_s_median"], rel=0.5)
    assert r["samples_per_s"] == pytest.approx(16 / r["step_s_median"], rel=0.01)
    assert r["step_gflops_per_s"] > 0 and r["matmul_gflops_per_s"] > 0
