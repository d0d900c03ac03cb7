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
TINY_FILE = str(REPO / "tests" / "tiny_experiment.toml")


def _copilot(*argv: str, **kw) -> subprocess.CompletedProcess[str]:  # type: ignore[no-untyped-def]
    return subprocess.run(
        [sys.executable, "-m", "copilot.cli", *argv], cwd=REPO, capture_output=True, text=True, timeout=120, **kw
    )


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (["--set", "protocol.warmup=0"], "[protocol] warmup"),
        (["--set", "protocol.added=-3"], "[protocol] added"),
        (["--set", "protocol.rollouts=nan"], "[protocol] rollouts"),
        (["--seed", "-1"], "--seed"),
        (["--seed", "7"], "--seed 7"),
        (["--workers", "0"], "--workers"),
        (["--set", "train.steps=0"], "[train] steps"),
        (["--set", "finetune.lr=-1"], "[finetune] lr"),
        (["--set", "protocol.finetune_every=-2"], "[protocol] finetune_every"),
        (["--set", "rig.control_hz=inf"], "[rig] control_hz"),
        (["--set", "rig.stage_limits_s=[2, -1]"], "[rig] stage_limits_s"),
        (["--set", "rig.bogus=1"], "[rig] bogus: unknown key"),
        (["--set", "nosection.key=1"], "[nosection]: unknown section"),
        (["--set", "protocol.warmup"], "--set 'protocol.warmup'"),
        (["--out", "/proc/nope/run"], "--out"),
        (["--set", "operator.profile=robot"], "[operator] profile"),
        (["--set", "finetune.holdout_check=yes"], "[finetune] holdout_check: must be true or false"),
        (["--set", "model.action_frame=delta"], "[model] action_frame"),
        (["--set", "model.cameras=['a']"], "[model] cameras"),
        (["--set", "protocol.obs=image", "--set", "rig.image_size=[32, 24]"], "[rig] image_size"),
    ],
)
def test_bad_settings_are_one_line_naming_file_section_and_key_and_exit_2_before_any_work(
    args: list[str], names: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from copilot.cli import main

    out = [] if "--out" in args else ["--out", str(tmp_path / "run")]
    try:
        rc = main(["experiment", "run", TINY_FILE, "--task", "can", "--seed", "3", *args, *out, "--quiet"])
    except SystemExit as stop:  # argparse's own refusals
        rc = int(stop.code or 0)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2, err
    assert len(lines) == 1 and names in lines[0], err
    assert names.startswith("--") or "tiny_experiment.toml" in lines[0], lines[0]  # the file is named
    assert "Traceback" not in err
    assert not (tmp_path / "run").exists()


def test_a_bad_setting_as_a_user_types_it(tmp_path: Path) -> None:
    r = _copilot("experiment", "run", TINY_FILE, "--task", "can", "--seed", "3", "--set", "protocol.warmup=0", "--quiet")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip() == f"copilot: error: {TINY_FILE}: [protocol] warmup: must be an integer >= 1, got 0"


@pytest.mark.parametrize("study", [["run"], ["recipes"]])
def test_an_out_folder_with_an_earlier_runs_recordings_is_refused_before_any_work(study: list[str], tmp_path: Path) -> None:
    """Its demos would join the new run's training data: the recorders number on from them."""
    old = tmp_path / "run" / "data" / "demos" / "warmup" / "can" / "demos" / "demo_000001.hdf5"
    old.parent.mkdir(parents=True)
    old.write_bytes(b"an earlier run's demo")
    r = _copilot("experiment", *study, TINY_FILE, "--task", "can", "--seed", "100", "--out", str(tmp_path / "run"), "--quiet")
    assert r.returncode == 2, r.stderr[-2000:]
    assert "holds an earlier run's recordings" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and old.read_bytes() == b"an earlier run's demo"
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["data"]  # nothing made beside it


def test_sigterm_mid_run_stops_the_workers_and_exits_143_without_a_traceback(tmp_path: Path) -> None:
    out = tmp_path / "run"
    err = tmp_path / "stderr.log"
    argv = [sys.executable, "-m", "copilot.cli", "experiment", "run", TINY_FILE, "--task", "can", "--seed", "5"]
    argv += ["--out", str(out), "--workers", "2", "--set", "train.steps=100000"]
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
    assert not (out / "checkpoints" / "base.safetensors").exists()
    assert not list((out / "checkpoints").glob("*.tmp"))
