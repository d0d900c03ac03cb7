"""``copilot experiment report``: aggregation over seeds and the intervals, on hand-made results files with known answers."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from copilot.cli import build_parser, main
from copilot.errors import ConfigError, DatasetError
from sim.report import (
    bootstrap_interval,
    build_report,
    load_results,
    plot_report,
    wilson_interval,
)

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile


def write_run(
    root: Path,
    task: str,
    seed: int,
    totals: dict[str, float],
    *,
    rollouts: int = 50,
    obs: str = "state",
    collection: tuple[float, float] = (500.0, 200.0),
    stage1: float = 100.0,
    sub: str | None = None,
    **extra: Any,
) -> Path:
    """One results.json in the layout run_experiment writes; stage2 equals total (stage 1 precedes stage 2)."""
    data: dict[str, Any] = {"task": task, "rollouts": rollouts, "warmup": 20, "added": 20, "seed": seed, "obs": obs}
    for policy in ("base_warmup", "base_full", "copilot"):
        data[policy] = {"stage1": stage1, "stage2": totals[policy], "total": totals[policy]}
    data["collection_s"] = {"base_full": collection[0], "copilot": collection[1]}
    data["details"] = {"eval_seeds": list(range(rollouts)), "clips": 3}
    data.update(extra)
    path = root / (sub or f"{task}{'-' + obs if obs != 'state' else ''}") / f"seed{seed}" / "results.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2))
    return path


def same(policy_total: float) -> dict[str, float]:
    return {"base_warmup": policy_total, "base_full": policy_total, "copilot": policy_total}


def wilson_by_quadratic(k: int, n: int) -> tuple[float, float]:
    """The Wilson bounds as the roots in p of (k/n - p)^2 = z^2 p (1 - p) / n, solved independently."""
    ph = k / n
    a = 1.0 + Z95**2 / n
    b = -(2.0 * ph + Z95**2 / n)
    c = ph * ph
    disc = math.sqrt(b * b - 4 * a * c)
    return (-b - disc) / (2 * a), (-b + disc) / (2 * a)


# --------------------------------------------------------------------------- intervals, known answers
def test_wilson_matches_the_closed_form() -> None:
    lo, hi = wilson_interval(70, 100)
    want_lo, want_hi = wilson_by_quadratic(70, 100)
    assert lo == pytest.approx(want_lo, abs=1e-12) and hi == pytest.approx(want_hi, abs=1e-12)
    assert (lo, hi) == pytest.approx((0.6041, 0.7810), abs=1e-4)  # the textbook figures for 70 of 100
    lo, hi = wilson_interval(50, 50)  # all successes: upper bound 1, lower bound n / (n + z^2)
    assert hi == 1.0 and lo == pytest.approx(50 / (50 + Z95**2), abs=1e-12)
    lo, hi = wilson_interval(0, 50)
    assert lo == 0.0 and hi == pytest.approx(Z95**2 / (50 + Z95**2), abs=1e-12)
    with pytest.raises(ConfigError):
        wilson_interval(3, 0)
    with pytest.raises(ConfigError):
        wilson_interval(6, 5)


def test_two_seeds_mean_and_pooled_wilson(tmp_path: Path) -> None:
    write_run(tmp_path, "can", 0, {"base_warmup": 40.0, "base_full": 50.0, "copilot": 60.0})
    write_run(tmp_path, "can", 1, {"base_warmup": 60.0, "base_full": 70.0, "copilot": 80.0})
    rep = build_report(load_results(tmp_path), "wilson")
    can = rep["tasks"]["can"]
    assert rep["interval"] == "wilson"
    assert can["seeds"] == [0, 1] and can["obs"] == "state" and can["rollouts"] == [50, 50]
    assert can["copilot"]["mean"] == pytest.approx(70.0)
    assert can["copilot"]["per_seed"] == [60.0, 80.0]
    lo, hi = wilson_by_quadratic(70, 100)  # 30 + 40 successes of 2 x 50 rollouts, pooled
    assert can["copilot"]["ci_lo"] == pytest.approx(100 * lo, abs=1e-9)
    assert can["copilot"]["ci_hi"] == pytest.approx(100 * hi, abs=1e-9)
    assert can["copilot"]["stages"]["total"] == {k: can["copilot"][k] for k in ("mean", "ci_lo", "ci_hi")}
    s1 = can["copilot"]["stages"]["stage1"]
    assert s1["mean"] == 100.0 and s1["ci_hi"] == 100.0
    assert s1["ci_lo"] == pytest.approx(100 * 100 / (100 + Z95**2), abs=1e-9)
    lo, hi = wilson_by_quadratic(50, 100)
    assert can["base_warmup"]["mean"] == pytest.approx(50.0)
    assert (can["base_warmup"]["ci_lo"], can["base_warmup"]["ci_hi"]) == pytest.approx((100 * lo, 100 * hi), abs=1e-9)


def test_single_seed_at_100_percent(tmp_path: Path) -> None:
    write_run(tmp_path, "square", 0, same(100.0))
    loaded = load_results(tmp_path)
    w = build_report(loaded, "wilson")["tasks"]["square"]["copilot"]
    assert w["mean"] == 100.0 and w["ci_hi"] == 100.0
    assert w["ci_lo"] == pytest.approx(100 * 50 / (50 + Z95**2), abs=1e-9)  # 92.86 %
    b = build_report(loaded, "bootstrap")["tasks"]["square"]["copilot"]
    assert b["mean"] == 100.0 and b["ci_hi"] == 100.0 and b["ci_lo"] == 100.0  # documented: zero width at 100 %


def test_bootstrap_contains_the_mean_and_is_deterministic(tmp_path: Path) -> None:
    write_run(tmp_path, "can", 0, {"base_warmup": 40.0, "base_full": 50.0, "copilot": 60.0})
    write_run(tmp_path, "can", 1, {"base_warmup": 60.0, "base_full": 70.0, "copilot": 80.0})
    write_run(tmp_path, "can", 2, {"base_warmup": 50.0, "base_full": 60.0, "copilot": 70.0})
    one = build_report(load_results(tmp_path))
    two = build_report(load_results(tmp_path))
    assert one == two and one["interval"] == "bootstrap"
    for policy in ("base_warmup", "base_full", "copilot"):
        for stage in ("stage1", "stage2", "total"):
            d = one["tasks"]["can"][policy]["stages"][stage]
            assert 0.0 <= d["ci_lo"] <= d["mean"] <= d["ci_hi"] <= 100.0
    c = one["tasks"]["can"]["copilot"]
    assert c["mean"] == pytest.approx(70.0) and c["ci_hi"] - c["ci_lo"] > 5.0


def test_bootstrap_of_one_seed_is_the_binomial_spread() -> None:
    # One seed, 35 of 50: only the rollout level varies, sd = sqrt(p (1 - p) / n) = 6.48 points.
    iv = bootstrap_interval([35], [50])
    sd = 100 * math.sqrt(0.7 * 0.3 / 50)
    assert iv.mean == pytest.approx(70.0)
    assert iv.ci_lo == pytest.approx(70.0 - Z95 * sd, abs=2.1)  # binomial quantiles move in steps of 2 points
    assert iv.ci_hi == pytest.approx(70.0 + Z95 * sd, abs=2.1)


def test_bootstrap_carries_the_seed_to_seed_variance() -> None:
    # Seeds that disagree (20 % and 80 %): the pooled Wilson interval ignores it, the bootstrap does not.
    boot = bootstrap_interval([10, 40], [50, 50])
    lo, hi = wilson_interval(50, 100)
    assert boot.mean == pytest.approx(50.0)
    assert boot.ci_hi - boot.ci_lo > 1.5 * 100 * (hi - lo)
    assert boot.ci_lo < 25.0 and boot.ci_hi > 75.0  # a resample may draw the same seed twice


def test_collection_ratio_and_paired_difference(tmp_path: Path) -> None:
    write_run(tmp_path, "can", 0, {"base_warmup": 40.0, "base_full": 50.0, "copilot": 60.0}, collection=(100.0, 50.0))
    write_run(tmp_path, "can", 1, {"base_warmup": 60.0, "base_full": 86.0, "copilot": 68.0}, collection=(300.0, 70.0))
    can = build_report(load_results(tmp_path))["tasks"]["can"]
    cs = can["collection_s"]
    assert cs["base_full"] == 200.0 and cs["copilot"] == 60.0 and cs["ratio"] == 0.3
    assert cs["per_seed"] == {"base_full": [100.0, 300.0], "copilot": [50.0, 70.0]}
    d = can["copilot_minus_base_full"]
    assert d["per_seed"] == [pytest.approx(10.0), pytest.approx(-18.0)]
    assert d["mean"] == pytest.approx(-4.0)
    assert d["seeds_won"] == 1 and d["seeds_lost"] == 1 and d["interval"] == "bootstrap"
    assert d["ci_lo"] < -18.0 < 10.0 < d["ci_hi"]  # seeds this different: the interval spans both


def test_zero_base_time_gives_a_null_ratio(tmp_path: Path) -> None:
    write_run(tmp_path, "can", 0, same(50.0), collection=(0.0, 10.0))
    rep = build_report(load_results(tmp_path))
    assert rep["tasks"]["can"]["collection_s"]["ratio"] is None
    json.dumps(rep, allow_nan=False)


def test_image_runs_are_keyed_apart_and_tasks_in_paper_order(tmp_path: Path) -> None:
    write_run(tmp_path, "hanoi", 0, same(10.0))
    write_run(tmp_path, "can", 0, same(50.0), obs="image")
    write_run(tmp_path, "can", 0, same(60.0))
    write_run(tmp_path, "square", 3, same(20.0))
    tasks = build_report(load_results(tmp_path))["tasks"]
    assert list(tasks) == ["can", "can-image", "square", "hanoi"]
    assert tasks["can-image"]["obs"] == "image" and tasks["can-image"]["task"] == "can"
    assert tasks["can-image"]["copilot"]["mean"] == 50.0 and tasks["can"]["copilot"]["mean"] == 60.0
    assert tasks["square"]["seeds"] == [3]


# ------------------------------------------------------------------------------------- damaged input
def test_a_damaged_file_is_skipped_with_a_warning(tmp_path: Path) -> None:
    write_run(tmp_path, "can", 0, same(60.0))
    bad = write_run(tmp_path, "can", 1, same(80.0))
    raw = json.loads(bad.read_text())
    del raw["base_full"]["stage2"]
    bad.write_text(json.dumps(raw))
    broken = tmp_path / "square" / "seed0" / "results.json"
    broken.parent.mkdir(parents=True)
    broken.write_text('{"task": "square", "rollouts": 50,')
    off = write_run(tmp_path, "cubes", 0, {"base_warmup": 61.0, "base_full": 50.0, "copilot": 50.0})
    warnings: list[str] = []
    loaded = load_results(tmp_path, warn=warnings.append)
    assert [r.seed for r in loaded.runs] == [0] and loaded.runs[0].task == "can"
    assert len(warnings) == 3
    joined = "\n".join(warnings)
    assert f"{bad}: missing key 'base_full.stage2'" in joined
    assert f"{broken}: not valid JSON" in joined
    assert f"{off}: key 'base_warmup.stage2' is 61.0 %, not a whole number of 50 rollouts" in joined
    rep = build_report(loaded)
    assert list(rep["tasks"]) == ["can"] and len(rep["skipped"]) == 3


def test_newer_keys_are_accepted_and_a_duplicate_seed_is_skipped(tmp_path: Path) -> None:
    write_run(
        tmp_path,
        "can",
        0,
        same(60.0),
        command="copilot experiment --task can --seed 0",
        commit="abc123",
        episodes={"copilot": [True, False]},
    )
    dup = write_run(tmp_path, "can", 0, same(90.0), sub="copy")
    warnings: list[str] = []
    loaded = load_results(tmp_path, warn=warnings.append)
    assert len(loaded.runs) == 1 and loaded.runs[0].rate("copilot", "total") == 60.0
    assert len(warnings) == 1 and str(dup) in warnings[0] and "already read" in warnings[0]


def test_no_results_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no results.json"):
        load_results(tmp_path)
    bad = tmp_path / "x" / "results.json"
    bad.parent.mkdir()
    bad.write_text("[]")
    with pytest.raises(DatasetError, match="none of its 1 results.json"):
        load_results(tmp_path, warn=lambda s: None)


def test_empty_dir_exits_non_zero_with_one_error_line(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "copilot.cli", "experiment", "report", str(tmp_path)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode != 0
    assert proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("copilot: error:") and "no results.json" in lines[0]


# ------------------------------------------------------------------------------------------- the CLI
def test_cli_json_layout(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_run(tmp_path, "can", 0, {"base_warmup": 40.0, "base_full": 50.0, "copilot": 60.0})
    write_run(tmp_path, "can", 1, {"base_warmup": 60.0, "base_full": 70.0, "copilot": 80.0})
    write_run(tmp_path, "can", 0, same(30.0), obs="image")
    assert main(["experiment", "report", str(tmp_path), "--json"]) == 0
    out = capsys.readouterr().out

    def no_constants(name: str) -> None:
        raise AssertionError(f"non-strict JSON constant {name}")

    rep = json.loads(out, parse_constant=no_constants)
    assert rep["interval"] == "bootstrap" and rep["confidence"] == 0.95
    assert set(rep["tasks"]) == {"can", "can-image"}
    for key in ("can", "can-image"):
        t = rep["tasks"][key]
        for policy in ("base_warmup", "base_full", "copilot"):
            assert {"mean", "ci_lo", "ci_hi", "stages"} <= set(t[policy])
            assert set(t[policy]["stages"]) == {"stage1", "stage2", "total"}
            for stage in t[policy]["stages"].values():
                assert set(stage) == {"mean", "ci_lo", "ci_hi"}
        assert {"base_full", "copilot", "ratio"} <= set(t["collection_s"])
        assert isinstance(t["seeds"], list) and t["obs"] in ("state", "image")
    assert rep["tasks"]["can"]["seeds"] == [0, 1] and rep["tasks"]["can-image"]["obs"] == "image"
    assert main(["experiment", "report", str(tmp_path), "--json", "--interval", "wilson"]) == 0
    wil = json.loads(capsys.readouterr().out)
    lo, _ = wilson_by_quadratic(70, 100)
    assert wil["interval"] == "wilson" and wil["tasks"]["can"]["copilot"]["ci_lo"] == pytest.approx(100 * lo)


def test_cli_tables(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_run(tmp_path, "can", 0, {"base_warmup": 40.0, "base_full": 50.0, "copilot": 60.0}, collection=(100.0, 50.0))
    write_run(tmp_path, "can", 1, {"base_warmup": 60.0, "base_full": 70.0, "copilot": 80.0}, collection=(300.0, 70.0))
    assert main(["experiment", "report", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "Table I" in out and "Table III" in out and "two-level bootstrap" in out
    assert "70.0" in out and "0.30" in out and "200.0" in out and "60.0" in out
    assert "(0, 1)" in out  # the seeds per task
    assert main(["experiment", "report", str(tmp_path), "--interval", "wilson"]) == 0
    assert "Wilson score interval" in capsys.readouterr().out


def test_cli_png(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("matplotlib")
    import matplotlib.image

    write_run(tmp_path / "r", "can", 0, same(60.0))
    write_run(tmp_path / "r", "square", 0, same(40.0), collection=(700.0, 150.0))
    png = tmp_path / "fig" / "report.png"
    assert main(["experiment", "report", str(tmp_path / "r"), "--png", str(png)]) == 0
    assert "Table I" in capsys.readouterr().out
    img = matplotlib.image.imread(str(png))
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 400
    assert img.std() > 0.01  # something was drawn


def test_png_without_matplotlib_names_the_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    write_run(tmp_path, "can", 0, same(60.0))
    rep = build_report(load_results(tmp_path))
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now raises ImportError
    with pytest.raises(ConfigError, match=r"copilot\[plot\]"):
        plot_report(rep, tmp_path / "f.png")
    assert not (tmp_path / "f.png").exists()


def test_experiment_command_line_keeps_its_forms(tmp_path: Path) -> None:
    p = build_parser()
    a = p.parse_args(["experiment", "run", "experiments/protocol.toml", "--task", "can", "--seed", "2"])
    assert (a.study, a.file, a.task, a.seed) == ("run", "experiments/protocol.toml", "can", 2)
    a = p.parse_args(["experiment", "alpha", "--trials", "3"])
    assert (a.study, a.file, a.trials) == ("alpha", None, 3)
    a = p.parse_args(["experiment", "report", "results/", "--json", "--png", "f.png"])
    assert (a.study, a.dir, a.json, a.png, a.interval) == ("report", "results/", True, "f.png", "bootstrap")
    # Misuse is refused (exit 2), not a silent experiment run: an option of another subcommand
    # does not exist here.
    for argv in (
        ["experiment", "report"],
        ["experiment", "--task", "can", "--json"],
        ["experiment", "report", "r", "--task", "can"],
    ):
        with pytest.raises(SystemExit) as stop:
            main(argv)
        assert stop.value.code == 2, argv
    assert main(["experiment", "alpha", str(tmp_path)]) == 2  # a folder is not an experiment file
