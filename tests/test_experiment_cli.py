"""``copilot experiment`` as a user runs it: bad arguments, and a stop signal in the middle."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TINY = [
    "--d-model",
    "16",
    "--ff-dim",
    "32",
    "--enc-layers",
    "1",
    "--dec-layers",
    "1",
    "--cvae-layers",
    "1",
    "--heads",
    "2",
    "--latent-dim",
    "4",
    "--chunk",
    "5",
    "--batch-size",
    "8",
]


def _copilot(*argv: str, **kw) -> subprocess.CompletedProcess[str]:  # type: ignore[no-untyped-def]
    return subprocess.run(
        [sys.executable, "-m", "copilot.cli", *argv], cwd=REPO, capture_output=True, text=True, timeout=120, **kw
    )


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (["--warmup", "0"], "--warmup"),
        (["--added", "-3"], "--added"),
        (["--rollouts", "nan"], "--rollouts"),
        (["--seed", "-1"], "--seed"),
        (["--workers", "0"], "--workers"),
        (["--train-steps", "0"], "--train-steps"),
        (["--finetune-every", "-2"], "--finetune-every"),
        (["--control-hz", "inf"], "--control-hz"),
        (["--stage-limits", "2", "-1"], "--stage-limits"),
        (["--out", "/proc/nope/run"], "--out"),
        (["--operator", "robot"], "--operator"),
        (["--action-frame", "delta"], "--action-frame"),
        (["--obs", "image", "--image-size", "32", "24"], "image_size"),
    ],
)
def test_bad_arguments_are_one_line_and_exit_2_before_any_work(args: list[str], names: str, tmp_path: Path) -> None:
    r = _copilot("experiment", "--task", "can", *args, "--quiet")
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and names in lines[0], r.stderr
    assert "Traceback" not in r.stderr
    assert not (REPO / "runs" / "experiment-can-0").exists() or names == "--out"


@pytest.mark.parametrize("study", [[], ["recipes"]])
def test_an_out_folder_with_an_earlier_runs_recordings_is_refused_before_any_work(study: list[str], tmp_path: Path) -> None:
    """Its demos would join the new run's training data: the recorders number on from them."""
    old = tmp_path / "run" / "data" / "demos" / "warmup" / "can" / "demos" / "demo_000001.hdf5"
    old.parent.mkdir(parents=True)
    old.write_bytes(b"an earlier run's demo")
    r = _copilot("experiment", *study, "--task", "can", "--seed", "100", "--out", str(tmp_path / "run"), "--quiet", *TINY)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "holds an earlier run's recordings" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and old.read_bytes() == b"an earlier run's demo"
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["data"]  # nothing made beside it


def test_sigterm_mid_run_stops_the_workers_and_exits_143_without_a_traceback(tmp_path: Path) -> None:
    out = tmp_path / "run"
    err = tmp_path / "stderr.log"
    argv = [
        sys.executable,
        "-m",
        "copilot.cli",
        "experiment",
        "--operator",
        "fast",
        "--task",
        "can",
        "--warmup",
        "2",
        "--added",
        "2",
        "--rollouts",
        "2",
        "--seed",
        "5",
        "--out",
        str(out),
        "--workers",
        "2",
        "--train-steps",
        "100000",
        "--finetune-steps",
        "2",
        "--control-hz",
        "125",
        "--stage-limits",
        "2",
        "2",
        *TINY,
    ]
    env = os.environ | {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    with err.open("w") as f:
        proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=f, text=True, env=env)
    try:
        deadline = time.monotonic() + 300
        # The base policy trains in a worker process (100000 steps: it would run for long).
        while "train base policy: started" not in err.read_text():
            assert proc.poll() is None, err.read_text()[-2000:]
            assert time.monotonic() < deadline, "the run never reached the base training"
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = err.read_text()
    assert code == 128 + signal.SIGTERM, text[-2000:]
    assert "Traceback" not in text
    assert not (out / "results.json").exists()  # no figures from a run that did not finish
    # Nothing half-written under a checkpoint's name: the interrupted training left none at all.
    assert not (out / "checkpoints" / "base.pt").exists()
    assert not list((out / "checkpoints").glob("*.tmp"))
