"""Fine-tune recipes (how clips are weighed against demos), the held-out check, the recipe study
and the experiment's progress lines in a log file."""

from __future__ import annotations

import dataclasses
import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from copilot.errors import ConfigError
from policy.data import Batch
from policy.train import TrainConfig, _Sampler, clip_loss_weight, clip_share, loss_of
from sim.experiment import RECIPES, TrainSettings
from sim.experiment.jobs import _holdout_verdict
from sim.progress import Progress

REPO = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- the weighting
def test_fixed_share_ignores_how_many_clips_there_are() -> None:
    cfg = TrainConfig(intervention_share=0.5)
    assert clip_share(cfg, 10, 10_000) == clip_share(cfg, 5_000, 5_000) == 0.5
    assert clip_share(cfg, 0, 100) == 0.0 and clip_share(cfg, 100, 0) == 0.0
    assert clip_share(TrainConfig(intervention_weighting=False), 10, 10) == 0.0


def test_proportional_share_follows_the_clips_within_floor_and_cap() -> None:
    cfg = TrainConfig(clip_share_mode="proportional", clip_share_floor=0.1, clip_share_cap=0.5, clip_share_scale=2.0)
    assert clip_share(cfg, 10, 990) == pytest.approx(0.1)  # 2 x 1 % -> the floor
    assert clip_share(cfg, 150, 850) == pytest.approx(0.3)  # 2 x 15 %
    assert clip_share(cfg, 400, 600) == pytest.approx(0.5)  # 2 x 40 % -> the cap


def test_loss_weight_gives_clips_the_share_in_expectation() -> None:
    cfg = TrainConfig(clip_share_mode="loss_weight", intervention_share=0.5)
    w = clip_loss_weight(cfg, 100, 900)
    assert w == pytest.approx(9.0)
    assert 100 * w / (100 * w + 900) == pytest.approx(0.5)
    assert clip_loss_weight(cfg, 600, 400) == 1.0  # never below a demo's weight
    assert clip_loss_weight(TrainConfig(), 100, 900) == 1.0  # resampling modes weigh alike


class _Data:
    def __init__(self, clips: int, demos: int) -> None:
        self.clip_indices = torch.arange(clips)
        self.demo_indices = torch.arange(clips, clips + demos)

    def __len__(self) -> int:
        return self.clip_indices.numel() + self.demo_indices.numel()


@pytest.mark.parametrize(("mode", "expect_clips"), [("fixed", 32), ("proportional", 6), ("loss_weight", None)])
def test_sampler_draws_the_recipes_share(mode: str, expect_clips: int | None) -> None:
    data = _Data(50, 950)  # 5 % clip samples
    cfg = TrainConfig(batch_size=64, clip_share_mode=mode)
    s = _Sampler(data, cfg, seed=1)  # type: ignore[arg-type]
    draws = torch.cat([s.draw() for _ in range(200)])
    clip_frac = float((draws < 50).float().mean())
    if expect_clips is None:  # uniform draws, weighted in the loss instead
        assert s.n_clip == 0 and s.clip_weight == pytest.approx(19.0)
        assert clip_frac == pytest.approx(0.05, abs=0.01)
    else:
        assert s.n_clip == expect_clips and s.clip_weight == 1.0
        assert clip_frac == pytest.approx(expect_clips / 64, abs=1e-9)


def test_loss_weight_weighs_clip_samples_in_the_l1() -> None:
    class Echo(torch.nn.Module):
        def forward(self, state, images, actions=None, pad=None):  # type: ignore[no-untyped-def]
            from types import SimpleNamespace

            pred = torch.zeros_like(actions) if actions is not None else None
            return SimpleNamespace(actions=pred, mu=torch.zeros(state.shape[0], 2), logvar=torch.zeros(state.shape[0], 2))

    class Identity:
        def state(self, x):  # type: ignore[no-untyped-def]
            return x

        def action(self, x):  # type: ignore[no-untyped-def]
            return x

    # Two samples: a clip with |error| 3 and a demo with |error| 1.
    actions = torch.tensor([[[3.0]], [[1.0]]])
    batch = Batch(
        state=torch.zeros(2, 1),
        actions=actions,
        pad=torch.zeros(2, 1, dtype=torch.bool),
        clip=torch.tensor([True, False]),
        images=None,
    )
    import policy.train as train_mod

    orig = train_mod._to
    train_mod._to = lambda b, norm, device: (b.state, None, b.actions, b.pad)
    try:
        _, l1_even, _ = loss_of(Echo(), batch, Identity(), 0.0, torch.device("cpu"))  # type: ignore[arg-type]
        _, l1_w, _ = loss_of(Echo(), batch, Identity(), 0.0, torch.device("cpu"), clip_weight=3.0)  # type: ignore[arg-type]
    finally:
        train_mod._to = orig
    assert float(l1_even) == pytest.approx(2.0)
    assert float(l1_w) == pytest.approx((3 * 3.0 + 1.0) / 4)


def test_bad_recipe_settings_fail_fast() -> None:
    with pytest.raises(ConfigError, match="clip_share_mode"):
        TrainConfig(clip_share_mode="sometimes")
    with pytest.raises(ConfigError, match="floor"):
        TrainConfig(clip_share_floor=0.6, clip_share_cap=0.5)
    with pytest.raises(ConfigError, match="holdout_fraction"):
        TrainSettings(holdout_fraction=1.0)
    assert set(RECIPES) >= {"fixed", "proportional", "loss_weight", "fixed+holdout"}


# ------------------------------------------------------------------------ the held-out check
def test_holdout_keeps_the_base_policy_when_the_fine_tune_is_worse() -> None:
    worse = {"path": "ft.pt", "val_loss": 0.30, "val_loss_before": 0.25}
    better = {"path": "ft.pt", "val_loss": 0.20, "val_loss_before": 0.25}
    none = {"path": "ft.pt", "val_loss": None, "val_loss_before": None}
    assert _holdout_verdict(worse, "base.pt")[0] == "base.pt"
    assert _holdout_verdict(better, "base.pt")[0] == "ft.pt"
    assert _holdout_verdict(none, "base.pt")[0] == "ft.pt"
    assert "kept" in _holdout_verdict(worse, "base.pt")[1]
    # Better pooled, but only by fitting the clips while the held-out demos got worse: "each" keeps
    # the base policy, "pooled" (the frozen recipe's) does not.
    forgets = better | {"val_parts": {"demo": 0.12, "clip": 0.28}, "val_parts_before": {"demo": 0.10, "clip": 0.40}}
    assert _holdout_verdict(forgets, "base.pt")[0] == "ft.pt"
    keep, why = _holdout_verdict(forgets, "base.pt", "each")
    assert keep == "base.pt" and why.startswith("held-out demo L1 0.1200 > 0.1000")
    both = better | {"val_parts": {"demo": 0.09, "clip": 0.30}, "val_parts_before": {"demo": 0.10, "clip": 0.40}}
    assert _holdout_verdict(both, "base.pt", "each")[0] == "ft.pt"
    assert TrainSettings(holdout_check=True, holdout_rule="each").recipe == "fixed+holdout-each"
    assert RECIPES["fixed+holdout-each"]["holdout_rule"] == "each"
    held = TrainSettings(holdout_check=True, hold_goal_end=True)
    assert held.recipe == "fixed+holdout+hold-end"
    assert held.config(steps=5, seed=1, finetune=True).hold_end_reasons == ("goal reached", "shutdown")
    assert held.config(steps=5, seed=1).hold_end_reasons == ()  # the base policy is trained as before
    with pytest.raises(ConfigError, match="holdout_rule"):
        TrainSettings(holdout_rule="median")


@pytest.mark.parametrize(
    "base", [TrainSettings(), TrainSettings(holdout_check=True, holdout_rule="each", clip_share_mode="loss_weight")]
)
def test_a_recipe_decides_its_whole_fine_tune_whatever_the_command_line_said(base: TrainSettings) -> None:
    """The study's recipes on top of the experiment's settings, which since the freeze carry the
    held-out check: "fixed" must still be trained without it (it once ran as "fixed+holdout")."""
    from sim.experiment.recipes import recipe_settings

    base = dataclasses.replace(base, steps=123, finetune_steps=45)
    for name in RECIPES:
        got = recipe_settings(base, name)
        assert got.recipe == name, (name, got)
        assert (got.steps, got.finetune_steps) == (123, 45)  # the budget is the run's, not the recipe's
    assert not recipe_settings(TrainSettings(holdout_check=True), "fixed").holdout_check
    with pytest.raises(ConfigError, match="unknown recipe 'median'.*fixed\\+holdout-each"):
        recipe_settings(base, "median")


# ------------------------------------------------------------------------------- progress
def test_plain_progress_prints_phases_and_a_heartbeat() -> None:
    out = io.StringIO()
    with Progress(True, stream=out, heartbeat_s=0.2) as bar:
        bar.add("demos", "warm-up demos", 2)
        bar.start("demos")
        bar.advance("demos", info="8.1 s")
        deadline = time.monotonic() + 10.0
        while "working:" not in out.getvalue():  # the heartbeat, while nothing else is printed
            assert time.monotonic() < deadline, out.getvalue()
            time.sleep(0.01)
        bar.done("demos")
    lines = out.getvalue().splitlines()
    assert any("warm-up demos: started (0/2)" in line for line in lines)
    assert any("warm-up demos: 1/2 (8.1 s)" in line for line in lines)
    assert any("working: warm-up demos 1/2" in line for line in lines)
    assert lines[-1].endswith("s") and "warm-up demos: done" in lines[-1]


def test_progress_on_a_terminal_is_a_bar_not_lines() -> None:
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    bar = Progress(True, stream=Tty())
    assert not bar.plain and bar.bar is not None
    assert Progress(True, stream=io.StringIO()).plain


# ------------------------------------------------------------------- the study, end to end
def test_tiny_recipe_study_logs_progress_to_a_file(tmp_path: Path) -> None:
    out = tmp_path / "study"
    log = tmp_path / "stderr.log"
    tiny = str(REPO / "tests" / "tiny_experiment.toml")
    argv = [sys.executable, "-m", "copilot.cli", "experiment", "recipes", tiny, "--task", "can", "--seed", "100"]
    argv += ["--out", str(out), "--set", "protocol.added=1"]
    argv += ["--recipes", "fixed,fixed+holdout-each"]
    env = os.environ | {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    with log.open("w") as err:
        proc = subprocess.run(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=err, text=True, timeout=600, env=env)
    text = log.read_text()
    assert proc.returncode == 0, text[-3000:]
    assert "Traceback" not in text
    for phase in (
        "warm-up demos: started",
        "train base policy: done",
        "copilot rollouts: done",
        "fine-tune recipes: done",
        "evaluate base + 2 recipes: done",
    ):
        assert phase in text, text
    res = json.loads((out / "recipes.json").read_text())
    assert set(res["recipes"]) == {"fixed", "fixed+holdout-each"}
    for r in res["recipes"].values():
        assert 0.0 <= r["total"] <= 100.0 and r["verdict"]
    each = res["recipes"]["fixed+holdout-each"]
    assert each["verdict"].startswith("held-out") and set(each["val_parts"]) == set(each["val_parts_before"]) != set()
    assert res["corrected"] <= 1 and "fixed" in proc.stdout
    # "fixed" is trained without the held-out check, though the command line's default has it on.
    assert not res["recipes"]["fixed"]["verdict"].startswith("held-out") and res["recipes"]["fixed"]["val_loss"] is None

    # --reuse adds a recipe to the finished study: same base policy and clips, nothing else redone.
    more = [*argv[: argv.index("--recipes")], "--recipes", "fixed+holdout", "--reuse", *argv[argv.index("--recipes") + 2 :]]
    with log.open("w") as err:
        proc = subprocess.run(more, cwd=REPO, stdout=subprocess.PIPE, stderr=err, text=True, timeout=600, env=env)
    text = log.read_text()
    assert proc.returncode == 0, text[-3000:]
    assert "warm-up demos" not in text and "copilot rollouts" not in text and "evaluate 1 recipes: done" in text
    again = json.loads((out / "recipes.json").read_text())
    assert set(again["recipes"]) == {"fixed", "fixed+holdout", "fixed+holdout-each"}
    assert again["recipes"]["fixed"] == res["recipes"]["fixed"] and again["base_warmup"] == res["base_warmup"]
    assert again["recipes"]["fixed+holdout"]["verdict"].startswith("held-out")
    assert [a["recipes"] for a in again["recipes_added"]] == [["fixed+holdout"]] and again["commit"] == res["commit"]
    # A study of another seed is not this one: said, nothing written.
    other = [*more[: more.index("--seed")], "--seed", "101", *more[more.index("--seed") + 2 :]]
    proc = subprocess.run(other, cwd=REPO, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 2 and "seed 100 there, 101 here" in proc.stderr, proc.stderr[-2000:]
    assert json.loads((out / "recipes.json").read_text()) == again


def test_copilot_experiment_fine_tunes_with_the_frozen_recipe_unless_told_otherwise() -> None:
    from sim.experiment import FROZEN_RECIPE
    from sim.experiment.files import load_experiment_file

    def recipe(*sets: str) -> tuple[str, bool]:
        train = load_experiment_file(REPO / "experiments" / "protocol.toml", sets).config(task="can", seed=0).train
        return train.clip_share_mode, train.holdout_check

    assert FROZEN_RECIPE == "fixed+holdout"
    assert RECIPES[FROZEN_RECIPE] == {
        "clip_share_mode": "fixed",
        "holdout_check": True,
        "holdout_rule": "pooled",
        "hold_goal_end": False,
    }
    assert recipe() == ("fixed", True)
    assert recipe("finetune.holdout_check=false") == ("fixed", False)
    assert recipe("finetune.clip_share_mode=proportional") == ("proportional", True)
    assert recipe("finetune.clip_share_mode=loss_weight", "finetune.holdout_check=false") == ("loss_weight", False)


def test_reuse_finds_a_studys_base_under_either_name(tmp_path: Path) -> None:
    """Studies now name their checkpoints *.safetensors, as `copilot train` does; a study made
    before (base.pt, the same safetensors contents) is still found for --reuse."""
    from sim.experiment.recipes import _study_base

    ckpt = tmp_path / "checkpoints"
    ckpt.mkdir()
    assert _study_base(tmp_path) is None
    (ckpt / "base.pt").write_bytes(b"old")
    assert _study_base(tmp_path) == ckpt / "base.pt"
    (ckpt / "base.safetensors").write_bytes(b"new")
    assert _study_base(tmp_path) == ckpt / "base.safetensors"
