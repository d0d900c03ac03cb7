"""The whole loop from the command line: ``--policy``, a fine-tune on the session's recordings, failures said.

The console runs the real session (simulated leader, the physics-free follower) with a tiny ACT
policy trained here on synthetic demos of the Panda's joints; its recorder writes under a
temporary ``--record`` directory, and ``f`` fine-tunes on what that directory holds plus, where
it holds clips but no demos, the policy's own training data named in its checkpoint.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from copilot.app.session import session_config
from copilot.cli import main
from copilot.config import PANDA_READY, CopilotConfig, FollowerConfig, PolicyConfig
from copilot.errors import PolicyError
from copilot.kinematics import RobotModel
from copilot.messages import Mode
from copilot.policy import Observation, Policy, PolicyOutput
from policy.data import write_synthetic_dataset
from policy.finetune import FinetuneSettings, finetune_data
from policy.train import TrainConfig, train
from tui.app import CopilotApp

TINY = dict(d_model=32, heads=2, ff_dim=64, enc_layers=1, dec_layers=1, cvae_layers=1, latent_dim=4, chunk=5, dropout=0.0)
RATE = 30.0  # the recorder's default rate: the session's clips and the base demos train together
PANDA = RobotModel(CopilotConfig().follower.urdf, CopilotConfig().follower.ee_frame).joint_names
KINEMATIC = CopilotConfig(follower=FollowerConfig(driver="kinematic"))


def _train(data: Path, out: Path, **sizes: object) -> Path:
    cfg = TrainConfig(steps=5, batch_size=8, val_every=0, log_every=5, threads=1)
    return train([data], out, cfg=cfg, sizes={**TINY, **sizes}).path


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A policy for the Panda (its joint names, no extra state), one with object state, one with
    a camera, one for three joints; each trained on its own synthetic demos."""
    root = tmp_path_factory.mktemp("loop")
    common = dict(demos=2, clips=0, steps=30, rate_hz=RATE)
    write_synthetic_dataset(root / "d0", joints=7, extra_dim=0, home=PANDA_READY, joint_names=PANDA, **common)
    write_synthetic_dataset(root / "obj", joints=7, extra_dim=8, home=PANDA_READY, joint_names=PANDA, **common)
    write_synthetic_dataset(
        root / "cam", joints=7, extra_dim=0, home=PANDA_READY, joint_names=PANDA, cameras=("front",), image_hw=(32, 32), **common
    )
    write_synthetic_dataset(root / "three", joints=3, extra_dim=0, **common)
    return {
        "panda": _train(root / "d0", root / "panda.safetensors"),
        "obj": _train(root / "obj", root / "obj.safetensors"),
        "cam": _train(root / "cam", root / "cam.safetensors", cameras=("front",), image_hw=(32, 32)),
        "three": _train(root / "three", root / "three.safetensors"),
        "d0": root / "d0",
    }


async def wait_for(cond: Any, timeout_s: float, what: str, app: CopilotApp | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            log = "\n".join(app.dashboard.events.texts()) if app is not None else ""
            raise AssertionError(f"timed out waiting for {what}; events:\n{log}")
        await asyncio.sleep(0.02)


def _logged(app: CopilotApp, text: str) -> bool:
    return any(text in t for t in app.dashboard.events.texts())


# ------------------------------------------------------------------ the fine-tune's data
def test_f_with_record_fine_tunes_on_the_session_clips_and_the_policys_own_demos(ckpts: dict[str, Path], tmp_path: Path) -> None:
    """--record DIR, an ACT policy, a takeover: f trains on DIR's clip plus the checkpoint's D0, and swaps."""
    policy = PolicyConfig(
        kind="act",
        checkpoint=str(ckpts["panda"]),
        inference="thread",
        finetune_k=0,
        finetune_steps=4,
        finetune_max_regression=1e6,
    )
    cfg = replace(KINEMATIC, policy=policy)
    record = tmp_path / "rec"

    async def main_() -> None:
        app = CopilotApp(cfg, record=record)
        async with app.run_test(size=(120, 36)):
            await wait_for(lambda: app.status == "running" and app.controller.bus.mode.latest() is not None, 60, "the start", app)
            c = app.controller
            version = c.runner.policy.version
            app.simulate_key("g")
            await wait_for(lambda: c.mode is Mode.TELEOP, 20, "TELEOP", app)
            app.simulate_key("space")
            await wait_for(lambda: c.mode is Mode.POLICY and c.runner.queries > 5, 20, "the policy driving", app)
            app.simulate_key("space")  # take over: a clip opens
            await wait_for(lambda: c.mode is Mode.TELEOP, 10, "the takeover", app)
            await asyncio.sleep(0.5)  # half a second of the stand-in person mending
            app.simulate_key("space")  # hand back: the clip closes
            await wait_for(lambda: (st := c.bus.recorder.latest()) is not None and st.clips == 1, 20, "the clip", app)
            app.simulate_key("f")
            await wait_for(lambda: _logged(app, "policy swapped") or _logged(app, "fine-tune failed"), 180, "the swap", app)
            assert _logged(app, "policy swapped"), app.dashboard.events.texts()
            assert c.runner.policy.version != version
            assert not _logged(app, "fine-tune failed")
            await app.quit_safely()

    asyncio.run(main_())
    assert list((record / "default" / "clips").glob("clip_*.hdf5"))


def test_the_fine_tune_reads_only_what_the_session_names(ckpts: dict[str, Path], tmp_path: Path) -> None:
    cfg = replace(KINEMATIC, policy=PolicyConfig(kind="act", checkpoint=str(ckpts["panda"]), finetune_data=("extra/demos",)))
    assert FinetuneSettings.from_config(CopilotConfig()).data == ()  # not [recording] dir's default folder
    assert FinetuneSettings.from_config(cfg).data == ("extra/demos",)
    mine = session_config(cfg, record=tmp_path / "rec")
    assert FinetuneSettings.from_config(mine).data == (str(tmp_path / "rec" / "default"), "extra/demos")
    assert session_config(mine, record=tmp_path / "rec") == mine  # applied twice: the same
    with pytest.raises(PolicyError, match=r"^nothing to fine-tune on: this session records nowhere \(start it with --record"):
        finetune_data((), ckpts["panda"])


def test_clips_without_demos_take_the_checkpoints_own_data_or_say_what_is_missing(ckpts: dict[str, Path], tmp_path: Path) -> None:
    session = tmp_path / "rec" / "default"
    with pytest.raises(PolicyError, match="no such directory"):
        finetune_data((str(session),), ckpts["panda"])
    (session / "clips").mkdir(parents=True)
    with pytest.raises(PolicyError, match="nothing to fine-tune on yet: no demos or clips under"):
        finetune_data((str(session),), ckpts["panda"])
    write_synthetic_dataset(
        tmp_path / "x", demos=0, clips=2, steps=20, joint_names=PANDA, home=PANDA_READY, extra_dim=0, rate_hz=RATE
    )
    for f in (tmp_path / "x" / "synthetic" / "clips").iterdir():
        f.rename(session / "clips" / f.name)
    assert finetune_data((str(session),), ckpts["panda"]) == (str(session), str(ckpts["d0"].resolve()))
    # A checkpoint whose training data is gone: one line naming what is missing.
    gone = tmp_path / "gone"
    write_synthetic_dataset(gone, demos=2, clips=0, steps=20, joint_names=PANDA, home=PANDA_READY, extra_dim=0, rate_hz=RATE)
    ck = _train(gone, tmp_path / "gone.safetensors")
    for f in sorted(gone.rglob("*"), reverse=True):
        f.unlink() if f.is_file() else f.rmdir()
    with pytest.raises(PolicyError) as err:
        finetune_data((str(session),), ck)
    msg = str(err.value)
    assert "2 clips under" in msg and f"training data ({gone.resolve()}) is gone" in msg and "finetune_data" in msg
    assert "\n" not in msg
    # With demos in the session's folder, those are the base: nothing else is added.
    (session / "demos").mkdir()
    (session / "clips" / "clip_000001.hdf5").rename(session / "demos" / "demo_000001.hdf5")
    assert finetune_data((str(session),), ck) == (str(session),)


# ------------------------------------------------------------------ --policy on the command line
def test_policy_option_refuses_a_checkpoint_that_does_not_fit_before_anything_starts(
    ckpts: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "setup.toml"
    cfg.write_text('[follower]\ndriver = "kinematic"\n')
    cases = {
        "three": ("3 joints", "joints joint1, joint2, joint3 (the follower has panda_joint1"),
        "obj": ("extra state", "8 extra state values, object poses (the setup gives none"),
        "cam": ("camera", "cameras front (the setup gives none (cameras run with --record DIR"),
    }
    for name, (_, expected) in cases.items():
        for cmd in (["run", "--duration", "1"], ["tui"]):
            assert main([*cmd, "--config", str(cfg), "--policy", str(ckpts[name])]) == 2, (name, cmd)
            err = [x for x in capsys.readouterr().err.strip().splitlines() if "first start: compiling" not in x]
            assert len(err) == 1 and "does not fit this setup: the policy needs" in err[0] and expected in err[0], err
    # With a recorder the pattern cameras run, but under other names: still refused, naming them.
    rec = tmp_path / "rec"
    assert main(["run", "--duration", "1", "--config", str(cfg), "--record", str(rec), "--policy", str(ckpts["cam"])]) == 2
    assert "the setup gives agentview, wrist" in capsys.readouterr().err


def test_policy_option_runs_the_checkpoint(ckpts: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    cfg = tmp_path / "setup.toml"
    cfg.write_text('[follower]\ndriver = "kinematic"\n[policy]\ninference = "thread"\n')
    stats = tmp_path / "stats.json"
    args = ["run", "--config", str(cfg), "--policy", str(ckpts["panda"]), "--duration", "2", "--stats-json", str(stats)]
    assert main(args) == 0, capsys.readouterr().err
    s = json.loads(stats.read_text())
    assert s["policy"]["name"] == "act" and s["policy"]["queries"] > 0 and s["policy"]["errors"] == 0


# ------------------------------------------------------------------ failures said
class Failing(Policy):
    """A policy whose every query fails, as a checkpoint for another scene's inputs does."""

    name = "failing"

    def act(self, obs: Observation) -> PolicyOutput:
        raise PolicyError("the policy takes 8 extra state values (obs/extra), got 0")


def test_a_run_whose_policy_never_acts_says_why_and_exits_1(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    import copilot.app.session as session

    monkeypatch.setattr(session, "policy_from_config", lambda cfg: Failing())
    cfg = tmp_path / "setup.toml"
    cfg.write_text('[follower]\ndriver = "kinematic"\n')
    stats = tmp_path / "stats.json"
    assert main(["run", "--config", str(cfg), "--duration", "1", "--stats-json", str(stats)]) == 1
    err = capsys.readouterr().err
    assert "policy failing: 0 actions" in err and "last error: PolicyError: the policy takes 8 extra state values" in err
    assert "never produced an action" in err
    s = json.loads(stats.read_text())
    assert s["policy"]["queries"] == 0 and s["policy"]["errors"] > 0 and "8 extra state values" in s["policy"]["last_error"]


def test_the_console_logs_the_policys_last_error(monkeypatch: pytest.MonkeyPatch) -> None:
    async def main_() -> None:
        app = CopilotApp(KINEMATIC)
        async with app.run_test(size=(120, 36)):
            await wait_for(lambda: app.status == "running", 60, "the start", app)
            app.controller.runner.swap(Failing())
            await wait_for(lambda: _logged(app, "last error: PolicyError: the policy takes 8"), 10, "the error", app)
            line = next(t for t in app.dashboard.events.texts() if "last error" in t)
            assert "policy failing:" in line and "failed quer" in line
            await asyncio.sleep(0.5)  # the same reason again within 5 s: not logged again
            assert sum("last error" in t for t in app.dashboard.events.texts()) == 1
            await app.quit_safely()

    asyncio.run(main_())


def test_run_summary_counts_in_words() -> None:
    from copilot.cliargs import counted

    assert [counted(1, "demo"), counted(2, "demo"), counted(1, "switch", "switches"), counted(0, "switch", "switches")] == [
        "1 demo",
        "2 demos",
        "1 switch",
        "0 switches",
    ]


# ------------------------------------------------------------------ r and q during a takeover
def test_r_during_a_takeover_says_it_starts_a_demo_and_q_right_after_a_takeover_asks(tmp_path: Path) -> None:
    from tui.dialogs import ConfirmQuit

    async def main_() -> None:
        app = CopilotApp(KINEMATIC, record=tmp_path)
        async with app.run_test(size=(120, 36)):
            await wait_for(lambda: app.status == "running" and app.controller.bus.mode.latest() is not None, 60, "the start", app)
            c = app.controller
            app.simulate_key("g")
            await wait_for(lambda: c.mode is Mode.TELEOP, 20, "TELEOP", app)
            app.simulate_key("space")
            await wait_for(lambda: c.mode is Mode.POLICY, 10, "POLICY", app)
            await asyncio.sleep(0.3)
            app.simulate_key("space")
            # q as soon as the bus says TELEOP, before the recorder's next step has opened the clip.
            await wait_for(lambda: (m := c.bus.mode.latest()) is not None and m.mode is Mode.TELEOP, 10, "the takeover", app)
            app.simulate_key("q")
            await wait_for(lambda: isinstance(app.screen, ConfirmQuit), 5, "the question", app)
            app.simulate_key("n")
            await wait_for(lambda: not isinstance(app.screen, ConfirmQuit), 5, "the answer", app)
            await wait_for(lambda: (st := c.bus.recorder.latest()) is not None and st.kind == "clip", 10, "the clip", app)
            app.simulate_key("r")
            await wait_for(lambda: _logged(app, "record: "), 5, "the record notice", app)
            line = next(t for t in app.dashboard.events.texts() if "record: " in t)
            assert "record: starting a demo" in line and "clip records on" in line, line
            await wait_for(lambda: (st := c.bus.recorder.latest()) is not None and st.kind == "demo+clip", 10, "the demo", app)
            await app.quit_safely()

    asyncio.run(main_())


# ------------------------------------------------------------------ the smaller things
def test_a_reader_that_goes_away_ends_the_command_quietly(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``copilot dataset info DIR | head -1``: the pipe closes under the writer; no traceback, exit 0."""
    import io
    import os
    import sys

    write_synthetic_dataset(tmp_path, demos=3, clips=1, steps=10, extra_dim=0)
    r, w = os.pipe()
    os.close(r)  # the reader is gone before the first line
    out = io.TextIOWrapper(os.fdopen(w, "wb"), line_buffering=True)
    monkeypatch.setattr(sys, "stdout", out)
    assert main(["dataset", "info", str(tmp_path)]) == 0
    monkeypatch.undo()
    out.close()  # the final flush goes to /dev/null now: no second BrokenPipeError


def test_dataset_view_without_a_viewer_says_so_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("rerun")
    import os

    write_synthetic_dataset(tmp_path, demos=1, clips=0, steps=5, extra_dim=0)
    env = dict(os.environ)
    os.environ["PATH"] = str(tmp_path)  # no rerun viewer binary to spawn
    try:
        code = main(["dataset", "view", str(tmp_path)])
    finally:
        os.environ.clear()
        os.environ.update(env)
    err = capsys.readouterr().err
    assert code == 2 and "could not open the rerun viewer" in err and "--save" in err and "Traceback" not in err


def test_the_footer_names_every_key_at_80x24_and_the_camera_key_hides_the_view_column_again() -> None:
    from tests.test_tui import svg_text

    async def main_() -> None:
        app = CopilotApp(KINEMATIC)
        async with app.run_test(size=(80, 24)) as pilot:
            await wait_for(lambda: app.status == "running", 60, "the start", app)
            await pilot.pause()
            footer = svg_text(app.export_screenshot())[-1]
            for shown in ("q quit", "h HOLD", "g resume", "space switch", "+ α×", "- α÷", "r record", "f fine-tune"):
                assert shown in footer, footer
            col = app.view_column
            assert not col.display  # 80 columns: the column starts hidden
            for _ in range(len(col.camera_panel.names) + 2):  # each camera, then the camera panel hidden
                app.simulate_key("c")
                await pilot.pause()
                assert col.display  # the column stays (the plots)
                if col.camera_panel.selected < 0:
                    break
            assert col.camera_panel.selected < 0
            app.simulate_key("c")  # once more: the whole column goes
            await pilot.pause()
            assert not col.display
            await app.quit_safely()

    asyncio.run(main_())


def test_a_corrupt_checkpoint_is_named_once(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"garbage" * 3)
    assert main(["run", "--policy", str(bad), "--duration", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count(str(bad)) == 1 and err.count("not a valid checkpoint") == 1 and "bad header length" in err, err
