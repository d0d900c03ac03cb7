"""Every subcommand with each bad argument: exit status 2, one error line naming the option and
the value, no traceback, before any work. A run that fails (its recorder) exits 1 with its figures.

The table runs in-process through :func:`copilot.cli.main` (a subprocess per row would cost a
second each); ``test_bad_arguments_as_a_user_types_them`` runs a few rows as real subprocesses.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from copilot.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
NOWHERE = "/proc/copilot-nope/x"  # a path no user, root included, can create

# (argv with {tmp} for a fresh directory, expected exit status, text the error line names)
BAD: list[tuple[str, int, str]] = [
    ("", 2, "COMMAND"),
    ("fly", 2, "'fly'"),
    ("bench ik --urdf u --ee e --samples 0", 2, "--samples"),
    ("bench ik --urdf u --ee e --samples -5", 2, "'-5'"),
    ("bench ik --urdf u --ee e --samples many", 2, "'many'"),
    ("bench ik --urdf u --ee e --seed -1", 2, "--seed"),
    ("bench mapping --ticks 0", 2, "--ticks"),
    ("bench mapping --seed -1", 2, "--seed"),
    ("bench loop --duration 0", 2, "--duration"),
    ("bench leader --duration nan", 2, "'nan'"),
    ("bench leader --rate 0", 2, "--rate"),
    ("bench leader-fuzz --flip 2", 2, "--flip"),
    ("bench leader-fuzz --bytes 0", 2, "--bytes"),
    ("bench record --duration -1", 2, "--duration"),
    ("bench record --noise 300", 2, "--noise"),
    ("bench record --cameras -1", 2, "--cameras"),
    ("bench record --load -1", 2, "--load"),
    ("bench soak --minutes 0", 2, "--minutes"),
    ("bench policy --train-steps 0", 2, "--train-steps"),
    ("bench policy --loop-duration inf", 2, "'inf'"),
    ("bench tui --rounds 0", 2, "--rounds"),
    ("bench tui --duration nan", 2, "'nan'"),
    ("run --sim --headless --duration nan", 2, "'nan'"),
    ("run --sim --headless --duration -5", 2, "'-5'"),
    ("run --sim --headless --duration inf", 2, "'inf'"),
    ("run --sim --headless --duration 0", 2, "--duration"),
    ("run --sim --headless --stats-json /nonexistent/dir/s.json", 2, "--stats-json '/nonexistent/dir/s.json'"),
    ("run --sim --headless --stats-json {tmp}", 2, "is a directory"),
    (f"run --sim --headless --record {NOWHERE}", 2, f"--record '{NOWHERE}'"),
    ("run --leader serial --scenario", 2, "the scripted scenario needs the simulated setup"),
    ("run --follower-backend x:Y", 2, "--follower-backend"),
    ("run --sim --headless --config {tmp}/missing.toml", 2, "missing.toml"),
    ("emulate leader --rate 0", 2, "--rate"),
    ("emulate leader --seed -1", 2, "--seed"),
    ("emulate leader --duration -1", 2, "--duration"),
    ("emulate motors --ids 1 --drop 1.5", 2, "--drop"),
    ("emulate motors --ids 1 --id-bits 9", 2, "--id-bits"),
    ("calibrate leader --seconds 0", 2, "--seconds"),
    (f"calibrate leader --out {NOWHERE}/cal.json", 2, "--out"),
    ("dataset info {tmp}/none", 2, "no such file"),
    ("dataset verify {tmp}/none", 2, "no such file"),
    ("dataset verify {tmp}/full", 1, "no episodes"),
    ("dataset export {tmp} --format robomimic {tmp}/out.hdf5 --valid-fraction 2", 2, "--valid-fraction"),
    ("dataset export {tmp} --format robomimic {tmp}/out.hdf5 --seed -1", 2, "--seed"),
    ("dataset export {tmp} --format robomimic {tmp}/taken.hdf5", 2, "--force"),
    ("dataset export {tmp} --format act {tmp}/full", 2, "--force"),
    ("train --data {tmp} --out {tmp}/c.ckpt --steps 0", 2, "--steps"),
    ("train --data {tmp} --out {tmp}/c.ckpt --batch-size -1", 2, "--batch-size"),
    ("train --data {tmp} --out {tmp}/c.ckpt --set train.lr=nan", 2, "[train] lr"),
    ("train --data {tmp} --out {tmp}/c.ckpt --set train.val_fraction=1", 2, "[train] val_fraction"),
    ("train --data {tmp} --out {tmp}/c.ckpt --set train.bogus=1", 2, "[train] bogus: unknown key"),
    ("train --data {tmp} --out {tmp}/c.ckpt --config {tmp}/none.toml", 2, "none.toml: no such file"),
    ("train --data {tmp} --out {tmp}/c.ckpt --seed -3", 2, "--seed"),
    ("train --data {tmp} --out {tmp}/c.ckpt --set model.d_model=0", 2, "[model] d_model"),
    ("train --data {tmp}/none --out {tmp}/c.ckpt", 2, "--data"),
    (f"train --data {{tmp}} --out {NOWHERE}/c.ckpt", 2, "--out"),
    ("finetune --policy {tmp}/none.ckpt --data {tmp} --out {tmp}/f.ckpt", 2, "--policy"),
    (
        "finetune --policy {tmp}/taken.hdf5 --data {tmp} --out {tmp}/f.ckpt --set finetune.intervention_share=1",
        2,
        "[finetune] intervention_share",
    ),
    ("tui --config {tmp}/missing.toml", 2, "missing.toml"),
    (f"tui --record {NOWHERE}", 2, "--record"),
]


def _argv(line: str, tmp: Path) -> list[str]:
    return line.replace("{tmp}", str(tmp)).split()


def _prepare(tmp: Path) -> None:
    (tmp / "taken.hdf5").write_bytes(b"a file the user keeps")
    (tmp / "full").mkdir()
    (tmp / "full" / "notes.txt").write_text("the user's")


def _call(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as stop:  # argparse's own refusals
        return int(stop.code or 0)


@pytest.mark.parametrize(("line", "code", "names"), BAD, ids=[b[0] or "(nothing)" for b in BAD])
def test_bad_argument_is_one_error_line_and_exit_2(tmp_path: Path, capsys, line: str, code: int, names: str) -> None:
    _prepare(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    rc = _call(_argv(line, tmp_path))
    out = capsys.readouterr()
    assert rc == code, out.err
    lines = [ln for ln in out.err.splitlines() if ln.strip()]
    assert len(lines) == 1, out.err
    assert "Traceback" not in out.err + out.out
    assert names.replace("{tmp}", str(tmp_path)) in lines[0], lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == before, "a refused command did work"
    assert (tmp_path / "taken.hdf5").read_bytes() == b"a file the user keeps"


def test_bad_arguments_as_a_user_types_them(tmp_path: Path) -> None:
    for line in ("run --sim --headless --duration nan", "run --sim --headless --stats-json /nonexistent/dir/s.json"):
        p = subprocess.run(
            [sys.executable, "-m", "copilot.cli", *_argv(line, tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=120
        )
        assert p.returncode in (1, 2) and len(p.stderr.strip().splitlines()) == 1, (line, p.stderr)
        assert "Traceback" not in p.stderr


def test_a_run_whose_recorder_failed_exits_1_with_its_figures(tmp_path: Path, capsys) -> None:
    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / "default").write_text("a file where the task's folder would go")
    (tmp_path / "light.toml").write_text(
        '[follower]\ndriver = "kinematic"\n[[recording.cameras]]\nname = "cam"\nsource = "pattern"\nwidth = 32\nheight = 24\n'
    )
    stats = tmp_path / "s.json"
    rc = main(
        [
            "run",
            "--sim",
            "--headless",
            "--duration",
            "1",
            "--config",
            str(tmp_path / "light.toml"),
            "--record",
            str(tmp_path / "rec"),
            "--stats-json",
            str(stats),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 1, err
    assert "Traceback" not in err
    figures = json.loads(stats.read_text())
    assert figures["recording"]["error"] and figures["loops"]["control"]["ticks"] > 0
    assert f"error: {figures['recording']['error']}" in err


def test_every_option_says_its_default() -> None:
    """The help of every option with a default value shows it."""
    import argparse

    def walk(p: argparse.ArgumentParser, name: str):
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for n, sp in a.choices.items():
                    yield from walk(sp, f"{name} {n}")
            elif a.option_strings and a.default not in (None, False, argparse.SUPPRESS):
                yield name, a, p

    missing = []
    for name, action, parser in walk(build_parser(), "copilot"):
        text = parser.formatter_class(parser.prog)._get_help_string(action) % {"default": action.default}
        if "default" not in text:
            missing.append(f"{name} {action.option_strings[0]}")
    assert missing == []


def test_version_and_help_read_as_plain_text() -> None:
    p = subprocess.run([sys.executable, "-m", "copilot.cli", "--version"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and p.stdout.startswith("copilot ")
    text = build_parser().format_help()
    assert "``" not in text and "exit status" in text


def test_json_output_is_strict(tmp_path: Path) -> None:
    import math

    import numpy as np

    from copilot.jsonio import dumps, strict, write_json

    obj = {
        "a": float("nan"),
        "b": [1.0, float("inf"), -math.inf],
        "c": np.float32(2.5),
        "d": np.array([1, 2]),
        "e": (np.nan, "x"),
        "f": {"g": np.float64("nan")},
    }
    assert strict(obj) == {"a": None, "b": [1.0, None, None], "c": 2.5, "d": [1, 2], "e": [None, "x"], "f": {"g": None}}
    text = dumps(obj)
    assert json.loads(text, parse_constant=pytest.fail)["b"] == [1.0, None, None]
    out = tmp_path / "s.json"
    write_json(out, {"x": float("nan")})
    assert json.loads(out.read_text()) == {"x": None}
    with pytest.raises(TypeError):
        write_json(out, {"x": object()})  # not JSON at all: the old file stays whole, no temporary left
    assert json.loads(out.read_text()) == {"x": None} and [p.name for p in tmp_path.iterdir()] == ["s.json"]


def test_a_signal_interrupts_a_command_that_cannot_stop_gracefully_and_not_one_that_can() -> None:
    import os
    import signal

    from copilot.shutdown import SHUTDOWN, Interrupted

    with SHUTDOWN.installed():
        with pytest.raises(Interrupted) as err:
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(1000):  # the handler runs between two bytecodes, at once
                pass
        assert err.value.signum == signal.SIGTERM and SHUTDOWN.exit_code(0) == 143
    assert SHUTDOWN.signum is None and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    from multiprocessing import util

    assert not getattr(util.spawnv_passfds, "copilot_shielded", False)  # children shielded only inside main()
    stops: list[int] = []
    with SHUTDOWN.installed(), SHUTDOWN.stopping_with(stops.append):
        os.kill(os.getpid(), signal.SIGHUP)
        for _ in range(1000):
            pass
        assert stops == [signal.SIGHUP] and SHUTDOWN.exit_code(0) == 129
