"""``copilot run --config`` on devices that are not simulations: the CAN arm and the Franka.

The CAN arm runs on python-can's virtual bus with the motor emulator on the same channel (the
virtual bus reaches only this process, so the emulator runs here, in its own thread, in real
time); the Franka runs the shipped ``configs/panda.toml`` on the fake arm, built by name in the
driver's RT process. The operator's commands come on stdin, one per line, as a person would type
them: the run starts in HOLD, resumes on ``resume``, and ends at ``--duration`` or ``quit``.
"""

from __future__ import annotations

import io
import json
import os
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from copilot.app.commands import Command, parse_command
from copilot.cli import main
from copilot.errors import ConfigError
from copilot.kinematics import RobotModel
from copilot.messages import OperatorAction
from drivers.can_motors.arm import CanArmConfig
from sim.emulators.can_motors import JointPhysics, MotorEmulator
from tests.test_can import Z1, Z1_HOME, Z1_PHYSICS, channel

ROOT = Path(__file__).resolve().parents[1]


def _stdin(monkeypatch: pytest.MonkeyPatch, text: str) -> None:
    """The operator's lines on a real pipe, closed after them (the reader thread then ends)."""
    r, w = os.pipe()
    os.write(w, text.encode())
    os.close(w)
    monkeypatch.setattr(sys, "stdin", os.fdopen(r, "r"))


def _can_arm_config(tmp_path: Path, ch: str) -> Path:
    """configs/can_arm.toml with its bus moved to python-can's virtual interface."""
    text = (ROOT / "configs" / "can_arm.toml").read_text()
    text = text.replace('interface = "socketcan"', 'interface = "virtual"').replace('channel = "can0"', f'channel = "{ch}"')
    path = tmp_path / "can_arm.toml"
    path.write_text(text)
    return path


def test_parse_command_reads_the_operators_lines_and_names_the_commands_on_a_typo() -> None:
    assert parse_command("resume") == Command(OperatorAction.RESUME)
    assert parse_command("  TakeOver  # the person grabs the handle") == Command(OperatorAction.TAKE_OVER)
    assert parse_command("alpha 0.5") == Command(OperatorAction.SET_ALPHA, 0.5)
    assert parse_command("record start") == Command(OperatorAction.RECORD_START)
    assert parse_command("quit") == Command(None)
    assert parse_command("") is None and parse_command("# a comment") is None
    with pytest.raises(ConfigError, match=r"'jump': not a command; commands: .*handback.*alpha <value>.*quit"):
        parse_command("jump")
    for bad in ("alpha", "alpha x", "alpha -1", "alpha inf", "alpha nan", "alpha 1 2"):
        with pytest.raises(ConfigError, match="alpha"):
            parse_command(bad)


def test_run_on_the_can_arm_over_the_virtual_bus_starts_in_hold_and_takes_stdin(tmp_path, monkeypatch, capsys) -> None:
    ch = channel()
    path = _can_arm_config(tmp_path, ch)
    table = tomllib.loads(path.read_text())["follower"]["can"]
    arm_cfg = CanArmConfig.from_table(table)
    model = RobotModel(*Z1)
    home = np.asarray(Z1_HOME)
    physics = Z1_PHYSICS if len(Z1_PHYSICS) == model.dof else [JointPhysics()] * model.dof
    emu = MotorEmulator([j.motor_map() for j in arm_cfg.joints], settings=arm_cfg.settings, model=model, q0=home, physics=physics)
    _stdin(monkeypatch, "resume\nalpha 0.5\nwave\n")
    stats_path = tmp_path / "stats.json"
    with emu:
        rc = main(["run", "--config", str(path), "--duration", "2", "--stats-json", str(stats_path)])
        err = capsys.readouterr().err
        assert rc == 0, err
        # The run's end sent every motor a disable; the emulator's thread takes them off the bus
        # in its own time (later on a loaded machine): wait for it, with a deadline.
        deadline = time.monotonic() + 10.0
        while any(emu.motor(i).enabled for i in range(1, 7)) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not any(emu.motor(i).enabled for i in range(1, 7)), "the run's end disables the motors"
    stats = json.loads(stats_path.read_text())
    assert "'wave': not a command" in err  # a typo is answered, skipped, and moves nothing
    modes = [(s["from"], s["to"]) for s in stats["switches"]]
    assert modes[0] == ("hold", "teleop"), modes  # held until the operator's resume
    assert all(s["reason"] != "scenario" for s in stats["switches"])
    assert [(a["from"], a["to"]) for a in stats["alpha_changes"]] == [(2.0, 0.5)]
    assert stats["loops"]["control"]["ticks"] > 500
    assert stats["devices"]["follower"]["commands"] > 0, stats["devices"]["follower"]
    assert [f for f in stats["faults"] if f["source"] == "follower"] == []


def test_run_on_the_franka_fake_with_the_shipped_config_and_quit(tmp_path, monkeypatch, capsys) -> None:
    _stdin(monkeypatch, "resume\nhold\nquit\n")
    stats_path = tmp_path / "stats.json"
    rc = main(
        [
            "run",
            "--config",
            str(ROOT / "configs" / "panda.toml"),
            "--follower-backend",
            "sim.emulators.franka:FakeFranka",
            "--duration",
            "60",
            "--stats-json",
            str(stats_path),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "quit: stopping" in err  # quit ended the run long before its 60 s
    stats = json.loads(stats_path.read_text())
    # Each line is applied in turn once the loops run (the lines were all there at the start).
    assert "copilot run: resume\n" in err and "copilot run: hold\n" in err and "refused" not in err, err
    assert [h["reason"] for h in stats["holds"]] == ["operator stop (stdin)"]
    assert stats["loops"]["control"]["ticks"] < 60_000


def test_a_real_setup_without_scenario_or_commands_waits_in_hold(tmp_path, monkeypatch, capsys) -> None:
    # --commands none: nobody to resume, so the arm is held for the whole run.
    stats_path = tmp_path / "stats.json"
    monkeypatch.setattr(sys, "stdin", io.StringIO("resume\n"))  # not read
    argv = ["run", "--config", str(ROOT / "configs" / "panda.toml"), "--follower-backend", "sim.emulators.franka:FakeFranka"]
    assert main([*argv, "--commands", "none", "--duration", "1", "--stats-json", str(stats_path)]) == 0, capsys.readouterr().err
    stats = json.loads(stats_path.read_text())
    assert stats["switches"] == [] or all(s["to"] == "hold" for s in stats["switches"])
