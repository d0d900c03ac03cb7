"""A task on the console's table (``--task``): the scene, the stand-in operator, a reset, and the
whole loop headless: the policy drives, a takeover, the stand-in mends, a hand-back, a fine-tune
on the session's clip (with the object state) and the policy's own demos, the swap.

The follower is the realtime MuJoCo one with the can task's objects in its physics process; the
policy is a tiny ACT trained here on synthetic demos with the can task's object state size, at
the rig's start pose and recording rate. Recording cameras are generated patterns (the render
cameras cost seconds of CPU that this test does not need).
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from copilot.app.run import run_headless
from copilot.app.session import build_session, session_config
from copilot.config import CameraConfig, CopilotConfig, PolicyConfig
from copilot.kinematics import RobotModel
from copilot.messages import Mode, OperatorAction
from policy.data import write_synthetic_dataset
from policy.train import TrainConfig, train
from sim.console_task import TaskScene, task_config

TINY = dict(d_model=32, heads=2, ff_dim=64, enc_layers=1, dec_layers=1, cvae_layers=1, latent_dim=4, chunk=5, dropout=0.0)
PANDA = RobotModel(CopilotConfig().follower.urdf, CopilotConfig().follower.ee_frame).joint_names


async def until(cond: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.02)


@pytest.fixture(scope="module")
def can_policy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A state policy for the can task: its object state, the rig's start pose and rate."""
    root = tmp_path_factory.mktemp("can")
    cfg = task_config(CopilotConfig(), "can")
    n = TaskScene.state_sizes("can")[0]
    write_synthetic_dataset(
        root / "d0",
        demos=2,
        clips=0,
        steps=30,
        joints=7,
        extra_dim=n,
        home=cfg.follower.home,
        joint_names=PANDA,
        rate_hz=cfg.recording.rate_hz,
    )
    tc = TrainConfig(steps=5, batch_size=8, val_every=0, log_every=5, threads=1)
    return train([root / "d0"], root / "can.safetensors", cfg=tc, sizes=TINY).path


def test_the_task_config_is_the_rigs_and_a_mismatched_state_policy_is_refused(can_policy: Path, tmp_path: Path) -> None:
    from copilot.errors import ConfigError

    cfg = session_config(CopilotConfig(), task="can")
    assert cfg.follower.driver == "mujoco" and cfg.recording.task == "can" and cfg.loops.control_hz == 250.0
    assert session_config(cfg, task="can") == cfg
    # The can policy on the empty table: refused before anything starts, naming both sides.
    with pytest.raises(ConfigError, match=r"needs 8 extra state values, object poses \(the setup gives none"):
        build_session(session_config(CopilotConfig(), policy=can_policy))


def test_the_loop_headless_on_the_can(can_policy: Path, tmp_path: Path) -> None:
    policy = PolicyConfig(
        kind="act", checkpoint=str(can_policy), inference="thread", finetune_k=0, finetune_steps=4, finetune_max_regression=1e6
    )
    cams = (CameraConfig(name="agentview", source="pattern", width=64, height=48),)
    base = replace(CopilotConfig(), policy=policy)
    base = replace(base, recording=replace(base.recording, cameras=cams))
    record = tmp_path / "rec"
    stop = asyncio.Event()
    seen: dict[str, Any] = {}

    async def drive(session: Any) -> None:
        c, scene = session.controller, session.task
        try:
            await c.ticking()
            await until(lambda: c.mode is Mode.TELEOP, 30, "TELEOP (the run resumes)")
            before = scene.extra().copy()
            seen["reset"] = await asyncio.to_thread(scene.reset)  # HOLD, the can elsewhere
            await until(lambda: not np.allclose(scene.extra()[:3], before[:3], atol=1e-3), 10, "the can to move")
            c.send(OperatorAction.RESUME, origin="test")
            await until(lambda: c.mode is Mode.TELEOP, 10, "TELEOP again")
            c.send(OperatorAction.HAND_BACK, origin="test")
            await until(lambda: c.mode is Mode.POLICY and c.runner.queries > 10, 30, "the policy driving")
            version = c.runner.policy.version
            c.send(OperatorAction.TAKE_OVER, origin="test")
            await until(lambda: c.mode is Mode.TELEOP, 10, "the takeover")
            await until(lambda: session.hand._op is not None and session.hand._op.key.startswith("grasp"), 20, "the mend")
            await asyncio.sleep(1.0)  # the stand-in reaches for the can, from where the policy left the arm
            c.send(OperatorAction.HAND_BACK, origin="test")
            await until(lambda: (st := c.bus.recorder.latest()) is not None and st.clips >= 1, 20, "the clip")
            c.send(OperatorAction.FINETUNE, origin="test")
            await until(
                lambda: (ft := c.bus.finetune.latest()) is not None and ft.state in ("done", "failed"), 240, "the fine-tune"
            )
            await until(lambda: c.runner.policy.version != version or c.bus.finetune.latest().state == "failed", 20, "the swap")
            seen["finetune"] = c.bus.finetune.latest()
            seen["swapped"] = c.runner.policy.version != version
            seen["errors"] = c.runner.errors
        finally:
            stop.set()

    async def main() -> dict[str, Any]:
        _, stats = await run_headless(base, None, scenario=False, record=record, task="can", extra=drive, stop=stop)
        return stats

    stats = asyncio.run(main())
    assert "objects at layout 2" in seen["reset"]
    assert seen["finetune"].state == "done", seen["finetune"].message
    assert seen["swapped"] and seen["errors"] == 0 and stats["policy"]["last_error"] is None
    clips = sorted((record / "can" / "clips").glob("clip_*.hdf5"))
    assert clips
    with h5py.File(clips[0]) as h:
        extra = np.asarray(h["obs/extra"])
        assert extra.shape == (h["time_ns"].shape[0], TaskScene.state_sizes("can")[0]) and np.isfinite(extra).all()


def test_the_console_on_the_can_task_the_stand_in_mends_n_resets_and_the_camera_shows_it() -> None:
    from tui.app import CopilotApp

    async def main() -> None:
        app = CopilotApp(CopilotConfig(), task="can")
        async with app.run_test(size=(160, 40)):
            await until(lambda: app.status == "running" and app.controller.bus.mode.latest() is not None, 90, "the start")
            c, scene = app.controller, app.session.task
            assert scene is not None and scene.name == "can" and app.cfg.recording.task == "can"
            app.simulate_key("g")
            await until(lambda: c.mode is Mode.TELEOP, 20, "TELEOP")
            await until(
                lambda: app.session.hand._op is not None and app.session.hand._op.key.startswith("grasp"), 20, "the stand-in"
            )
            col = app.view_column
            await until(lambda: col.display and col.camera_panel.frames_drawn >= 1, 60, "a camera frame of the task's scene")
            app.simulate_key("n")
            await until(lambda: any("objects at layout 2" in t for t in app.dashboard.events.texts()), 20, "the reset")
            await until(lambda: c.mode is Mode.HOLD, 5, "HOLD after the reset")
            await app.quit_safely()

    asyncio.run(main())


def test_demos_the_stand_in_records_carry_the_object_state(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from copilot.cli import main

    assert main(["run", "--sim", "--headless", "--task", "can", "--demos", "1", "--record", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "demo 1/1: " in err and "demos: " in err
    for f in (tmp_path / "can" / "demos").glob("demo_*.hdf5"):
        with h5py.File(f) as h:
            assert h["obs/extra"].shape == (h["time_ns"].shape[0], TaskScene.state_sizes("can")[0])
