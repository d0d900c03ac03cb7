"""ACT behind the policy interface: ensembling, chunk queue, inference process, hot swap, live fine-tune."""

from __future__ import annotations

import asyncio
import json
import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from copilot.bus import Bus
from copilot.config import PANDA_READY, CopilotConfig
from copilot.controller import Controller
from copilot.errors import CheckpointError, PolicyError
from copilot.messages import (
    CameraFrame,
    FinetuneStatus,
    FollowerState,
    Mode,
    OperatorAction,
    OperatorCommand,
    RecorderStatus,
    now_ns,
    vec,
)
from copilot.policy import Observation, Policy, PolicyRunner, make_policy
from policy.data import write_synthetic_dataset
from policy.finetune import Finetuner, FinetuneSettings
from policy.runner import ActPolicy, PolicyInfo, temporal_ensemble
from policy.train import TrainConfig, train
from sim.kinematic_follower import KinematicFollower
from sim.leader import ScriptedHand, SimLeader
from tests.conftest import robot

TINY = dict(d_model=32, heads=2, ff_dim=64, enc_layers=1, dec_layers=1, cvae_layers=1, latent_dim=4, chunk=5, dropout=0.0)
RATE = 50.0
STEP_NS = int(1e9 / RATE)


def _train(data: Path, out: Path, steps: int = 5, **sizes: object) -> Path:
    cfg = TrainConfig(steps=steps, batch_size=8, val_every=0, log_every=5, threads=1)
    return train([data], out, cfg=cfg, sizes={**TINY, **sizes}).path


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Checkpoints for the Panda (7 joints, no extra state) and one with object state."""
    root = tmp_path_factory.mktemp("ckpts")
    write_synthetic_dataset(root / "panda", demos=3, clips=1, steps=30, joints=7, extra_dim=0, home=PANDA_READY, rate_hz=RATE)
    write_synthetic_dataset(root / "obj", demos=2, clips=0, steps=20, joints=3, extra_dim=2, rate_hz=RATE)
    write_synthetic_dataset(
        root / "cam", demos=1, clips=0, steps=10, joints=2, extra_dim=0, cameras=("front",), image_hw=(32, 32), rate_hz=RATE
    )
    out = {
        "a": _train(root / "panda", root / "a.safetensors"),
        "b": _train(root / "panda", root / "b.safetensors", steps=15),
        "obj": _train(root / "obj", root / "obj.safetensors"),
        "cam": _train(root / "cam", root / "cam.safetensors", steps=1, cameras=("front",), image_hw=(32, 32)),
    }
    raw = out["a"].read_bytes()
    out["truncated"] = root / "truncated.safetensors"
    out["truncated"].write_bytes(raw[: len(raw) * 2 // 3])
    out["other_size"] = _train(root / "panda", root / "other.safetensors", d_model=64)
    # A complete file whose weights do not fit its config: only a full load finds out.
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    with safe_open(str(out["a"]), "pt") as f:
        meta = json.loads(f.metadata()["copilot"])
    meta["config"]["ff_dim"] = 96
    out["shapes"] = root / "shapes.safetensors"
    save_file(load_file(str(out["a"])), str(out["shapes"]), metadata={"copilot": json.dumps(meta)})
    return out


def obs_at(step: int, q: np.ndarray, **kw: object) -> Observation:
    return Observation(step * STEP_NS + 10**9, vec(q), vec(np.zeros_like(q)), 0.0, **kw)  # type: ignore[arg-type]


class Scripted:
    """A backend that returns the chunks it is given, in order (to check the bookkeeping by hand)."""

    def __init__(self, info: PolicyInfo, chunks: list[np.ndarray]) -> None:
        self.info, self.chunks, self.calls = info, list(chunks), 0

    def predict(self, state: np.ndarray, images: object) -> np.ndarray:
        self.calls += 1
        return self.chunks.pop(0)

    def close(self) -> None:
        pass


def scripted_policy(ck: Path, chunks: list[np.ndarray], **kw: object) -> tuple[ActPolicy, Scripted]:
    p = ActPolicy(ck, inference="thread", **kw)  # type: ignore[arg-type]
    s = Scripted(p.info, chunks)
    p._backend = s  # the real model's numbers are not hand-computable; its bookkeeping is
    return p, s


def const_chunk(value: float, k: int = 5, a: int = 8) -> np.ndarray:
    return np.full((k, a), value)


# ------------------------------------------------------------------------------------ ensembling
def test_temporal_ensemble_against_a_hand_computed_example() -> None:
    # Three predictions for one step, oldest first: 1, 2, 4 with m = 0.5.
    # w = (1, e^-0.5, e^-1) = (1, 0.60653066, 0.36787944); sum = 1.97441010
    # (1 * 1 + 0.60653066 * 2 + 0.36787944 * 4) / 1.97441010 = 3.68457908 / 1.97441010 = 1.86616706
    got = temporal_ensemble([np.array([1.0]), np.array([2.0]), np.array([4.0])], m=0.5)
    assert got[0] == pytest.approx(1.86616706, abs=1e-8)
    assert temporal_ensemble([np.array([1.0]), np.array([5.0])], m=0.0)[0] == 3.0  # m = 0: the plain mean
    assert temporal_ensemble([np.array([1.0]), np.array([5.0])], m=50.0)[0] == pytest.approx(1.0)  # the oldest wins


def test_act_policy_ensembles_the_chunks_that_cover_each_step(ckpts: dict[str, Path]) -> None:
    p, s = scripted_policy(ckpts["a"], [const_chunk(1.0), const_chunk(2.0), const_chunk(4.0)], m=0.5)
    q = np.array(PANDA_READY)
    assert p.act(obs_at(0, q)).q[0] == 1.0
    assert p.act(obs_at(1, q)).q[0] == pytest.approx((1 + 0.60653066 * 2) / 1.60653066)
    out = p.act(obs_at(2, q))
    assert out.q[0] == pytest.approx(1.86616706, abs=1e-7) and s.calls == 3
    assert out.q.shape == (7,) and 0.0 <= out.gripper <= 1.0


def test_act_policy_runs_once_per_data_step(ckpts: dict[str, Path]) -> None:
    p, s = scripted_policy(ckpts["a"], [const_chunk(1.0), const_chunk(2.0)])
    q = np.array(PANDA_READY)
    half = STEP_NS // 2
    first = p.act(obs_at(0, q))
    again = p.act(Observation(10**9 + half, vec(q), vec(np.zeros(7))))  # queried at twice the data rate
    assert again is first and s.calls == 1
    p.act(obs_at(1, q))
    assert s.calls == 2


def test_chunk_queue_plays_each_chunk_in_order(ckpts: dict[str, Path]) -> None:
    a = np.arange(5.0)[:, None] * np.ones((5, 8))
    b = 10 + a
    p, s = scripted_policy(ckpts["a"], [a, b], ensemble="queue", execute=3)
    q = np.array(PANDA_READY)
    got = [p.act(obs_at(i, q)).q[0] for i in range(5)]
    assert got == [0.0, 1.0, 2.0, 10.0, 11.0] and s.calls == 2


def test_reset_restarts_the_step_grid(ckpts: dict[str, Path]) -> None:
    p, s = scripted_policy(ckpts["a"], [const_chunk(1.0), const_chunk(3.0), const_chunk(7.0)])
    q = np.array(PANDA_READY)
    p.act(obs_at(0, q))
    p.act(obs_at(1, q))
    p.reset(obs_at(40, q))  # the arbiter hands control to the policy: old chunks no longer apply
    assert p.act(obs_at(40, q)).q[0] == 7.0 and s.calls == 3


# ------------------------------------------------------------------------------------ inference
def test_thread_and_process_inference_give_identical_outputs(ckpts: dict[str, Path]) -> None:
    q = np.array([0.1, -0.2, 0.3])
    extra = vec([0.5, -0.5])
    thread = ActPolicy(ckpts["obj"], inference="thread")
    proc = ActPolicy(ckpts["obj"], inference="process")
    try:
        assert proc.version == thread.version and proc.info.joint_names == thread.info.joint_names
        for i in range(3):
            a, b = thread.act(obs_at(i, q, extra=extra)), proc.act(obs_at(i, q, extra=extra))
            assert np.array_equal(a.q, b.q) and a.gripper == b.gripper
    finally:
        proc.close()


def test_missing_inputs_give_clear_policy_errors(ckpts: dict[str, Path]) -> None:
    p = ActPolicy(ckpts["obj"], inference="thread")
    with pytest.raises(PolicyError, match="takes 2 extra state values"):
        p.act(obs_at(0, np.zeros(3)))
    with pytest.raises(PolicyError, match="takes 3 joints"):
        p.act(obs_at(0, np.zeros(4), extra=vec([0.0, 0.0])))
    p.attach(extra=lambda: np.array([0.2, 0.1]))
    assert p.act(obs_at(0, np.zeros(3))).q.shape == (3,)
    cam = ActPolicy(ckpts["cam"], inference="thread")
    with pytest.raises(PolicyError, match="no image from camera"):
        cam.act(obs_at(0, np.zeros(2)))
    bus = Bus()
    cam.attach(bus)
    bus.camera.publish(CameraFrame(now_ns(), "front", np.full((48, 64, 3), 200, np.uint8)))  # resized to 32x32
    assert cam.act(obs_at(1, np.zeros(2))).q.shape == (2,)


def test_replay_and_act_serve_the_same_interface(ckpts: dict[str, Path]) -> None:
    async def main() -> None:
        for policy in (make_policy("replay"), make_policy("act", checkpoint=str(ckpts["a"]), inference="thread")):
            assert isinstance(policy, Policy)
            sent = []
            runner = PolicyRunner(policy, sent.append)
            q = vec(PANDA_READY)
            cmd = await runner.query(FollowerState(now_ns(), q, vec(np.zeros(7))))
            assert cmd is not None and cmd.q.shape == (7,) and sent == [cmd] and runner.errors == 0

    asyncio.run(main())


# ------------------------------------------------------------------------------------ hot swap
def _controller(policy: Policy) -> Controller:
    cfg = CopilotConfig()
    lm, fm = robot("leader"), robot("panda")
    leader = SimLeader(lm, ScriptedHand(speed=0.1), np.asarray(cfg.leader.home))
    follower = KinematicFollower(fm, cfg.follower.home, tau_s=0.005)
    return Controller(cfg, leader=leader, follower=follower, leader_model=lm, follower_model=fm, policy=policy)


def test_hot_swap_under_a_running_loop(ckpts: dict[str, Path]) -> None:
    policy = ActPolicy(ckpts["a"])  # an inference process, as in a real run
    c = _controller(policy)
    old = policy.version
    report: dict[str, object] = {}

    async def scenario() -> None:
        c.send(OperatorAction.RESUME)
        await asyncio.sleep(0.3)
        c.send(OperatorAction.HAND_BACK)
        await asyncio.sleep(0.3)
        before = policy.inferences
        t0 = time.monotonic()
        report["staged"] = await asyncio.to_thread(policy.swap_weights, ckpts["b"])
        report["load_s"] = time.monotonic() - t0
        while policy.version == old:
            await asyncio.sleep(0.01)
        report["inferences_before"] = before
        await asyncio.sleep(0.3)
        try:
            await asyncio.to_thread(policy.swap_weights, ckpts["truncated"])
        except CheckpointError as err:
            report["bad"] = str(err)
        await asyncio.sleep(0.3)
        c.stop()

    async def main() -> None:
        task = asyncio.create_task(scenario())
        await c.run(30.0)
        await task

    try:
        asyncio.run(main())
    finally:
        policy.close()
    assert c.mode is Mode.HOLD  # shut down safely
    assert policy.version == report["staged"] != old and policy.swaps == 1
    assert "truncated or corrupt" in str(report["bad"])
    assert c.runner.errors == 0 and policy.inferences > int(report["inferences_before"])  # type: ignore[arg-type]
    # Loading took a new inference process (>= 0.5 s); the 1 kHz loop never waited for it.
    periods = c.meters["control"].periods_ms()
    assert report["load_s"] > 0.5 and periods.size > 1000  # type: ignore[operator]
    assert periods.max() < 250.0, f"the control loop stalled for {periods.max():.0f} ms"
    assert any(s.mode is Mode.POLICY for s in c.metrics.switches)


def test_a_bad_checkpoint_keeps_the_old_policy(ckpts: dict[str, Path]) -> None:
    p = ActPolicy(ckpts["a"], inference="thread")
    q = np.array(PANDA_READY)
    first = p.act(obs_at(0, q))
    version = p.version
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        p.swap_weights(ckpts["truncated"])
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        p.swap_weights(ckpts["a"].parent / "missing.safetensors")
    with pytest.raises(CheckpointError, match="joints .* differ from the running policy"):
        p.swap_weights(ckpts["obj"])
    assert p.pending_version is None and p.version == version
    assert np.all(np.isfinite(p.act(obs_at(1, q)).q)) and first.q.shape == (7,)
    # A checkpoint of another size is a good checkpoint: it fits and swaps in.
    p.swap_weights(ckpts["other_size"])
    p.act(obs_at(2, q))
    assert p.version != version and p.swaps == 1
    with pytest.raises(CheckpointError, match="wrong shapes"):
        p.swap_weights(ckpts["shapes"])
    assert p.swaps == 1
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        ActPolicy(ckpts["truncated"], inference="thread")
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        ActPolicy(ckpts["truncated"])  # found from the header, before a process starts
    with pytest.raises(CheckpointError, match="weights do not fit the checkpoint's config"):
        ActPolicy(ckpts["shapes"])  # found by the inference process, reported through the pipe


# ------------------------------------------------------------------------------------ live fine-tune
async def _ticker(gaps: list[float], stop: asyncio.Event) -> None:
    """A 1 kHz loop that records its largest gap (the event loop must never block)."""
    last = time.monotonic()
    while not stop.is_set():
        await asyncio.sleep(0.001)
        now = time.monotonic()
        gaps.append(now - last)
        last = now


async def _serve(policy: ActPolicy, stop: asyncio.Event) -> None:
    """The policy channel at 100 Hz, as the controller's policy loop serves it."""
    q = vec(PANDA_READY)
    while not stop.is_set():
        await asyncio.to_thread(policy.act, Observation(now_ns(), q, vec(np.zeros(7))))
        await asyncio.sleep(0.01)


def test_live_finetune_on_operator_command_swaps_in_without_stalling(ckpts: dict[str, Path], tmp_path: Path) -> None:
    data = ckpts["a"].parent / "panda"
    policy = ActPolicy(ckpts["a"], inference="thread")
    old = policy.version
    bus = Bus()
    ft = Finetuner(bus, policy, FinetuneSettings(data=(str(data),), out_dir=str(tmp_path), k=0, steps=20, batch_size=8))
    statuses = bus.finetune.subscribe()
    gaps: list[float] = []

    async def main() -> FinetuneStatus:
        stop = asyncio.Event()
        tasks = [asyncio.create_task(x) for x in (ft.run(), _ticker(gaps, stop), _serve(policy, stop))]
        await asyncio.sleep(0.05)
        bus.operator.publish(OperatorCommand(now_ns(), OperatorAction.FINETUNE, origin="test"))
        await asyncio.sleep(0.05)
        assert ft.running
        last = await asyncio.wait_for(ft.wait(), 120)
        stop.set()
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        return last

    last = asyncio.run(main())
    seen = statuses.drain()
    assert last.state == "done", last.message
    assert policy.version != old and last.policy_version == policy.version and "in use" in last.message
    running = [s for s in seen if s.state == "running" and s.step > 0]
    assert running and running[-1].step == 20 and math.isfinite(running[-1].loss) and math.isfinite(running[-1].eta_s)
    assert list(tmp_path.glob("finetune_*.safetensors"))
    # The fine-tune is seconds of work (a process that imports torch, reads the clips, trains and
    # saves) and the swap loads a checkpoint; done on the loop, any of it would stall the ticker
    # that long. The bound leaves room for a loaded machine's scheduling (250 ms failed a run
    # beside two other heavy jobs), not for the work itself.
    assert max(gaps) < 1.0, f"the event loop stalled for {max(gaps) * 1e3:.0f} ms"


def test_auto_trigger_after_k_clips_and_a_failed_finetune_keeps_the_old_policy(ckpts: dict[str, Path], tmp_path: Path) -> None:
    policy = ActPolicy(ckpts["a"], inference="thread")
    old = policy.version
    bus = Bus()
    empty = tmp_path / "no-data"
    empty.mkdir()
    ft = Finetuner(bus, policy, FinetuneSettings(data=(str(empty),), out_dir=str(tmp_path), k=3, steps=5))

    async def main() -> FinetuneStatus:
        task = asyncio.create_task(ft.run())
        await asyncio.sleep(0.05)
        bus.recorder.publish(RecorderStatus(now_ns(), False, clips=2, clips_since_finetune=2))
        await asyncio.sleep(0.05)
        assert not ft.running  # K = 3 not reached
        bus.recorder.publish(RecorderStatus(now_ns(), False, clips=3, clips_since_finetune=3))
        await asyncio.sleep(0.05)
        assert ft.count == 1  # triggered (it fails at once: the folder holds nothing)
        last = await asyncio.wait_for(ft.wait(), 120)
        # Refused for want of data: the same count again does not ask again, a new clip does.
        bus.recorder.publish(RecorderStatus(now_ns(), False, clips=3, clips_since_finetune=3))
        await asyncio.sleep(0.05)
        assert ft.count == 1
        bus.recorder.publish(RecorderStatus(now_ns(), False, clips=4, clips_since_finetune=4))
        await asyncio.sleep(0.05)
        assert ft.count == 2
        last = await asyncio.wait_for(ft.wait(), 120)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        return last

    last = asyncio.run(main())
    assert last.state == "failed" and "nothing to fine-tune on yet: no demos or clips under" in last.message
    assert policy.version == old and np.all(np.isfinite(policy.act(obs_at(0, np.array(PANDA_READY))).q))


def test_the_validation_check_rejects_a_regression(ckpts: dict[str, Path], tmp_path: Path) -> None:
    policy = ActPolicy(ckpts["a"], inference="thread")
    old = policy.version
    ft = Finetuner(Bus(), policy, FinetuneSettings(data=(str(tmp_path),), out_dir=str(tmp_path), max_regression=0.1))

    async def main() -> None:
        await ft._deploy(("done", str(ckpts["b"]), 0.5, 0.4, 0.3, 1.0))  # 25 % worse than the running policy
        assert ft.history[-1].state == "failed" and "worse than the running policy" in ft.history[-1].message
        await ft._deploy(("done", str(ckpts["truncated"]), 0.3, 0.4, 0.3, 1.0))
        assert ft.history[-1].state == "failed" and "rejected" in ft.history[-1].message

    asyncio.run(main())
    assert policy.version == old and policy.pending_version is None
    settings = FinetuneSettings.from_config(replace(CopilotConfig()))
    assert settings.data == () and settings.k == 10  # a session that records nowhere names no data
