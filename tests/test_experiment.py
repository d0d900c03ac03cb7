"""The scripted operator, its gating, the evaluation protocol and tiny runs of ``copilot experiment``."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
from pathlib import Path

import h5py
import numpy as np
import pytest

from copilot.cli import main
from copilot.clock import SimClock
from copilot.errors import ConfigError
from copilot.messages import FollowerCommand, OperatorAction
from copilot.policy import Observation, Policy, PolicyOutput
from copilot.recording.dataset import verify
from sim.experiment import (
    ExperimentConfig,
    Rig,
    RigConfig,
    TrainSettings,
    alignment_phase,
    collect_demo,
    episode_seed,
    format_tables,
    run_rollout,
)
from sim.mujoco_follower import MujocoFollower
from sim.mujoco_scene import SceneConfig
from sim.operator import Gate, GateConfig, ScriptedOperator, path_distance
from sim.tasks import make_task
from tests.conftest import robot

# A coarser control rate keeps the tests fast; the physics still steps at 1 kHz.
FAST = RigConfig(control_hz=125.0, policy_hz=25.0, record_hz=25.0, stage_limits_s=(2.0, 2.0))
REPO = Path(__file__).resolve().parents[1]
TINY_FILE = str(REPO / "tests" / "tiny_experiment.toml")  # the tiny ACT, budget and rig of these runs


@pytest.fixture(scope="module")
def rigs() -> dict[str, Rig]:
    return {}


def rig_for(rigs: dict[str, Rig], task: str) -> Rig:
    if task not in rigs:
        rigs[task] = Rig(task, FAST)
    return rigs[task]


# ------------------------------------------------------------------------- the operator
@pytest.mark.parametrize("task", ["can", "square", "cubes", "hanoi"])
def test_scripted_operator_solves_the_task_through_the_leader(task: str, rigs: dict[str, Rig], tmp_path: Path) -> None:
    rig = rig_for(rigs, task)
    r = collect_demo(rig, episode_seed(0, "demo", 0), tmp_path)
    assert r.done and r.stage1 and r.operator_s == r.sim_s
    assert r.sim_s < make_task(task).demo_limit_s
    (path,) = r.files
    files, problems, incomplete = verify(tmp_path)
    assert [str(f) for f in files] == [path] and not problems and not incomplete
    with h5py.File(path) as h:
        n = int(h.attrs["steps"])
        assert h.attrs["kind"] == "demo" and h.attrs["task"] == task
        assert h["obs/extra"].shape == (n, len(make_task(task).extra_names))
        assert np.all(np.isfinite(h["obs/extra"][:]))
        alphas = set(np.round(h["map/alpha"][:], 3))
        source = h["source"][:]
        grip = h["action/gripper"][:]
    # The operator pressed the alpha key both ways and drove the follower itself; it closed the gripper.
    assert {2.0, 0.5} <= alphas
    assert (source == 0).mean() > 0.95
    assert grip.max() > 0.9 and grip[0] < 0.1


def test_demo_is_reproducible_from_its_seed(rigs: dict[str, Rig]) -> None:
    rig = rig_for(rigs, "can")
    a = collect_demo(rig, episode_seed(5, "demo", 1))
    b = collect_demo(rig, episode_seed(5, "demo", 1))
    assert (a.done, a.sim_s) == (b.done, b.sim_s)


def test_relative_state_records_the_way_from_the_fingertips_to_each_object(tmp_path: Path) -> None:
    rig = Rig("can", dataclasses.replace(FAST, relative_state=True))
    r = collect_demo(rig, episode_seed(0, "demo", 0), tmp_path)
    assert r.done
    task = make_task("can")
    k = len(task.extra_names)
    with h5py.File(r.files[0]) as h:
        extra = h["obs/extra"][:]
    assert extra.shape[1] == len(task.observed_names(True)) == k + 6
    # At the start the fingertips are where the rig puts them: can and bin relative to that.
    start = np.array([rig.start_tcp[0], rig.start_tcp[1], rig.start_tcp[2] + task.table_z])
    assert np.allclose(extra[0, k : k + 3], extra[0, 0:3] - start, atol=0.01)
    assert np.allclose(extra[0, k + 3 : k + 5], extra[0, 6:8] - start[:2], atol=0.01)
    # On the way to the grasp the fingertips close in on the can.
    assert np.linalg.norm(extra[:, k : k + 3], axis=1).min() < 0.02


def test_a_layout_seed_gives_every_episode_the_same_layout(tmp_path: Path) -> None:
    rig = Rig("can", dataclasses.replace(FAST, layout_seed=3))
    layout = make_task("can").sample(np.random.default_rng(3))
    starts = []
    for i, root in enumerate((tmp_path / "a", tmp_path / "b")):
        r = collect_demo(rig, episode_seed(0, "demo", i), root)
        assert r.done
        with h5py.File(r.files[0]) as h:
            starts.append(h["obs/extra"][0])
    # Both demos, of different episode seeds, start with the can where seed 3 puts it.
    for extra in starts:
        assert np.allclose(extra[:2], [layout["can"].x, layout["can"].y], atol=1e-3)
    # Without it the episode's own seed places the can.
    own = make_task("can").sample(np.random.default_rng(episode_seed(0, "demo", 0)))
    assert abs(own["can"].x - layout["can"].x) + abs(own["can"].y - layout["can"].y) > 0.01
    with pytest.raises(ConfigError, match="layout_seed"):
        dataclasses.replace(FAST, layout_seed=-1)


def test_seeds_differ_by_stream_and_index() -> None:
    seeds = {episode_seed(s, k, i) for s in (0, 1) for k in ("demo", "copilot", "eval") for i in range(5)}
    assert len(seeds) == 30


# ---------------------------------------------------------------------------- the gating
class HoldPolicy(Policy):
    """Holds the pose and the grip it was handed: a policy that has learnt nothing."""

    name = "hold"

    def __init__(self) -> None:
        self._q: np.ndarray | None = None
        self._grip = 0.0

    def reset(self, obs: Observation) -> None:
        self._q = np.array(obs.q)

    def observe(self, cmd: FollowerCommand) -> None:
        self._grip = cmd.gripper

    def act(self, obs: Observation) -> PolicyOutput:
        return PolicyOutput(self._q if self._q is not None else np.array(obs.q), self._grip)


def _gated_scene() -> tuple[object, MujocoFollower, ScriptedOperator, Gate, list, dict]:
    task = make_task("can")
    f = MujocoFollower(robot("panda"), scene=SceneConfig(extend=task), realtime=False, clock=SimClock(start_ns=0))
    asyncio.run(f.connect())
    task.attach(f.model, f.layout)
    task.reset(f.data, np.random.default_rng(0))
    sent: list = []
    grip = {"cmd": 0.0}
    op = ScriptedOperator(
        task, f.data, lambda a, v: sent.append((a, v)), alignment=np.eye(3), gripper_cmd=lambda: grip["cmd"], alpha=2.0
    )
    gate = Gate(op, lambda a, v: sent.append((a, v)), GateConfig(grace_s=0.0))
    return task, f, op, gate, sent, grip


def _look(gate: Gate, t0: float, t1: float, dt: float = 0.02) -> str | None:
    t = t0
    while t < t1:
        reason = gate.update(t)
        if reason is not None:
            return reason
        t += dt
    return None


def test_gate_takes_over_when_the_policy_strays_from_the_plan() -> None:
    task, f, op, gate, sent, _ = _gated_scene()
    gate.start(0.0)
    assert _look(gate, 0.0, 0.5) is None  # at the start pose: on the path to the can
    from sim.experiment import Rig as _Rig

    far = _Rig("can", RigConfig(start_tcp=(0.3, -0.35, 0.12))).start_q  # far to the other side
    f.set_state(far, 0.0)
    reason = _look(gate, 0.5, 1.5)
    assert reason is not None and reason.startswith("stray")
    assert sent[-1] == (OperatorAction.TAKE_OVER, None) and op.driving
    assert gate.takeovers[0].phase == "grasp:can"


def test_gate_takes_over_when_the_gripper_closes_away_from_the_grasp() -> None:
    task, f, op, gate, sent, grip = _gated_scene()
    gate.start(0.0)
    can = task.pos(f.data, "can")
    from sim.experiment import Rig as _Rig

    # Hovering 2.5 cm beside the can, at the grasp height.
    q = _Rig("can", RigConfig(start_tcp=(can[0] + 0.025, can[1], 0.06))).start_q
    f.set_state(q, 0.0)
    assert _look(gate, 0.0, 0.4) is None
    grip["cmd"] = 1.0  # the policy starts to close the fingers
    reason = _look(gate, 0.4, 0.9)
    assert reason is not None and reason.startswith("about to fail: closing")


def test_gate_takes_over_a_stalled_policy_and_hands_back_after_the_phase(rigs: dict[str, Rig], tmp_path: Path) -> None:
    rig = rig_for(rigs, "can")
    # A policy that only holds still: the operator must do every phase.
    r = run_rollout(rig, HoldPolicy(), episode_seed(0, "copilot", 0), mode="copilot", root=tmp_path)
    assert r.done
    # One takeover per phase: the grasp (handed back once the can is up), then the placement.
    assert [t.phase for t in r.takeovers] == ["grasp:can", "place:can"]
    assert all(t.reason.startswith("stall") for t in r.takeovers)
    assert r.takeovers[0].t_back_s is not None and r.takeovers[1].t_back_s is None
    assert 0 < r.operator_s < r.sim_s
    assert len(r.files) == len(r.takeovers)  # one clip per takeover
    files, problems, _ = verify(tmp_path)
    assert len(files) == len(r.files) and not problems
    with h5py.File(r.files[0]) as h:
        assert h.attrs["kind"] == "clip"
        inter, pre = h["intervention"][:], h["pre_intervention"][:]
        assert inter.any() and pre[: int(h.attrs["pre_steps"])].all() and not inter[pre].any()
        assert h["obs/extra"].shape[0] == len(inter)


def test_a_concise_operator_hands_back_once_on_the_experts_path_not_at_the_phases_end(tmp_path: Path) -> None:
    # Issue 33: the same stalled policy, with hand_back "mended": each takeover ends decide_s after
    # the hand has reached one of the expert's waypoints, inside the grasp phase, so the grasp takes
    # several short takeovers rather than one to the end of the phase.
    gate = dataclasses.replace(FAST.gate, hand_back="mended", mend_steps=1, decide_s=0.4)
    rig = Rig("can", dataclasses.replace(FAST, gate=gate))
    r = run_rollout(rig, HoldPolicy(), episode_seed(0, "copilot", 0), mode="copilot", root=tmp_path)
    first = r.takeovers[0]
    assert first.phase == "grasp:can" and first.t_back_s is not None
    assert r.takeovers[1].phase == "grasp:can"  # handed back before the grasp was done
    assert first.t_back_s - first.t_s >= 0.4
    assert len(r.files) >= 2
    with pytest.raises(ConfigError, match="hand_back"):
        GateConfig(hand_back="never")


def test_operator_gives_up_a_takeover_it_cannot_mend_and_drops_its_clip(tmp_path: Path) -> None:
    # With 1 s to mend the grasp (it takes several), the operator gives up: the rollout ends there
    # and the clip of the failed mend is not kept, but the time spent on it is counted.
    rig = Rig("can", dataclasses.replace(FAST, gate=GateConfig(give_up_s=1.0)))
    r = run_rollout(rig, HoldPolicy(), episode_seed(0, "copilot", 0), mode="copilot", root=tmp_path)
    assert not r.done and "gave up" in r.notes
    (t,) = r.takeovers
    assert t.t_back_s is None and r.sim_s == pytest.approx(t.t_s + 1.0, abs=0.2)
    assert r.operator_s == pytest.approx(1.0, abs=0.2)
    assert r.files == () and not list(tmp_path.rglob("*.hdf5"))


def test_evaluation_resets_a_failed_stage_one_and_still_scores_stage_two(rigs: dict[str, Rig]) -> None:
    rig = rig_for(rigs, "can")
    r = run_rollout(rig, HoldPolicy(), episode_seed(0, "eval", 0), mode="eval")
    assert (r.stage1, r.stage2, r.total) == (False, False, False)
    (reset,) = r.takeovers
    assert reset.reason.startswith("stage 1 failed") and reset.t_back_s is not None
    t1, t2 = FAST.stage_limits_s
    # Stage 2 got its whole time after the reset.
    assert r.sim_s == pytest.approx(reset.t_back_s + t2, abs=0.1)
    assert reset.t_s == pytest.approx(t1, abs=0.1)


def test_path_distance() -> None:
    a, b, c = np.zeros(3), np.array([1.0, 0.0, 0.0]), np.array([1.0, 1.0, 0.0])
    assert path_distance(np.array([0.5, 0.2, 0.0]), [a, b, c]) == pytest.approx(0.2)
    assert path_distance(np.array([2.0, 0.5, 0.0]), [a, b, c]) == pytest.approx(1.0)
    assert path_distance(np.array([0.0, 0.0, 3.0]), [a]) == pytest.approx(3.0)


# --------------------------------------------------------------------------- configuration
def test_configuration_fails_fast() -> None:
    with pytest.raises(ConfigError, match="whole physics steps"):
        RigConfig(control_hz=300.0)
    with pytest.raises(ConfigError, match="known"):
        ExperimentConfig(task="stack")
    with pytest.raises(ConfigError, match="obs"):
        ExperimentConfig(task="can", obs="depth")
    assert ExperimentConfig(task="can", obs="image").rig.cameras == ("agentview", "wrist")
    with pytest.raises(ConfigError, match="epochs"):
        TrainSettings(epochs=-2.0)


def test_train_settings_budget_by_epochs_for_from_scratch_runs_only() -> None:
    s = TrainSettings(epochs=40.0)
    assert s.config(steps=2000, seed=3).epochs == 40.0  # base and base(40): by passes
    assert s.config(steps=1000, seed=3, finetune=True).epochs == 0.0  # the fine-tune keeps its steps
    assert TrainSettings().config(steps=2000, seed=3).epochs == 0.0  # the frozen protocol: by steps


def test_alignment_phase_starts_at_the_first_velocity_zero_crossing() -> None:
    t = np.linspace(0.0, 4.0, 401)
    # A damped approach from 0.15 m that overshoots: the velocity first changes sign at the
    # overshoot's peak, where tan(4 t) = -2.5 / 4.
    y = 0.15 * np.exp(-2.5 * t) * np.cos(4.0 * t)
    peak = (math.pi - math.atan2(2.5, 4.0)) / 4.0
    k = alignment_phase(t, y)
    assert t[k] == pytest.approx(peak, abs=0.03)
    # A 9 Hz tremor of a millimetre does not make a crossing of its own.
    shaky = y + 0.001 * np.sin(2 * math.pi * 9.0 * t)
    assert t[alignment_phase(t, shaky)] == pytest.approx(peak, abs=0.06)
    assert alignment_phase(t, np.zeros_like(t)) == len(t)


def test_tables_have_the_papers_layout() -> None:
    res = {
        "task": "can",
        "rollouts": 50,
        "warmup": 20,
        "added": 20,
        "base_warmup": {"stage1": 60.0, "stage2": 86.0, "total": 52.0},
        "base_full": {"stage1": 86.0, "stage2": 74.0, "total": 64.0},
        "copilot": {"stage1": 84.0, "stage2": 80.0, "total": 72.0},
        "collection_s": {"base_full": 501.7, "copilot": 189.8},
    }
    text = format_tables(res)
    assert "20 (warmup)" in text and "Num of Traj" in text and "Proposed Total" in text
    rows = [ln for ln in text.splitlines() if "│" in ln]
    assert any("60" in r and "86" in r and "52" in r and "--" in r for r in rows)
    assert any(" 40 " in r and "64" in r and "72" in r for r in rows)
    assert any("501.7" in r and "189.8" in r for r in rows)


# ------------------------------------------------------------------------- the commands
def test_tiny_experiment_runs_the_whole_protocol(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    # The tiny file: 2 warm-up demos, 2 added, 2 rollouts, one worker; K = 1 here, the fast operator (the
    # protocol's mechanics; the human operator has its own tests) and the frozen recipe.
    argv = ["experiment", "run", TINY_FILE, "--task", "can", "--seed", "3", "--out", str(out), "--quiet"]
    assert main([*argv, "--set", "protocol.finetune_every=1"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["task"] == "can" and res["rollouts"] == 2
    for key in ("base_warmup", "base_full", "copilot"):
        assert set(res[key]) == {"stage1", "stage2", "total"}
        assert all(0.0 <= v <= 100.0 and (v * 2 / 100) == round(v * 2 / 100) for v in res[key].values())
        assert res[key]["total"] <= min(res[key]["stage1"], res[key]["stage2"])
    cs = res["collection_s"]
    assert set(cs) == {"base_full", "copilot"} and cs["base_full"] > 0 and cs["copilot"] > 0
    d = res["details"]
    # Algorithm 1 with K = 1: a fine-tune after the first trajectory's clips, redeployed for the
    # second, and the last fine-tune after it.
    assert d["copilot_trajectories_with_interventions"] == 2 and d["clips"] >= 2 and d["finetunes"] == 2
    assert (out / "checkpoints" / "copilot_1.safetensors").is_file()
    assert len(d["eval_seeds"]) == 2
    for name in ("base.safetensors", "base_full.safetensors", "copilot.safetensors"):
        assert (out / "checkpoints" / name).stat().st_size > 0
    # Each policy was trained on what the protocol says: D0, D0 + the added demos, D0 + the clips.
    tr = d["train"]
    assert (tr["base"]["demos"], tr["base"]["clips"]) == (2, 0)
    assert (tr["base_full"]["demos"], tr["base_full"]["clips"]) == (4, 0)
    # The frozen recipe (fixed+holdout) fine-tunes on 80 % of D0 + the clips and checks the rest.
    assert res["recipe"] == "fixed+holdout"
    assert tr["copilot"]["recipe"] == "fixed+holdout" and tr["copilot"]["verdict"].startswith("held-out L1")
    assert 1 <= tr["copilot"]["demos"] < 2 or 1 <= tr["copilot"]["clips"] < d["clips"]
    assert tr["copilot"]["demos"] <= 2 and tr["copilot"]["clips"] <= d["clips"]
    demos = sorted((out / "data" / "demos").rglob("*.hdf5"))
    clips = sorted((out / "data" / "clips").rglob("*.hdf5"))
    assert len(demos) == 4 and len(clips) == d["clips"]
    files, problems, incomplete = verify(out / "data")
    assert len(files) == 4 + len(clips) and not problems and not incomplete
    episodes = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    copilot = [e for e in episodes if e["kind"] == "copilot"]
    assert copilot[0]["policy_version"] != copilot[-1]["policy_version"]  # redeployed
    evals = [e for e in episodes if e["kind"] == "eval"]
    assert len(evals) == 6 and {e["policy"] for e in evals} == {"base_warmup", "base_full", "copilot"}
    # Every policy met the same scenes.
    by_policy = {p: sorted(e["seed"] for e in evals if e["policy"] == p) for p in ("base_warmup", "copilot")}
    assert by_policy["base_warmup"] == by_policy["copilot"] == sorted(d["eval_seeds"])
    added = sum(e["operator_s"] for e in episodes if e["kind"] == "demo" and e.get("index", 0) >= 2 and e["done"])
    assert cs["base_full"] == pytest.approx(added, abs=0.1)
    # The run carries the file it ran with (every setting): results.json, OUT/experiment.toml and
    # every checkpoint; the file rebuilt from the results is the run's config.
    import tomllib

    from policy.checkpoint import peek_checkpoint
    from sim.experiment.files import file_from_results, load_experiment_file

    ran = load_experiment_file(TINY_FILE, ["protocol.finetune_every=1"]).config(task="can", seed=3, out=str(out))
    assert file_from_results(out / "results.json")[0].config(out=str(out)) == ran
    assert (out / "experiment.toml").read_text() == d["experiment_file"]
    for name in ("base.safetensors", "base_full.safetensors", "copilot_1.safetensors", "copilot.safetensors"):
        assert tomllib.loads(peek_checkpoint(out / "checkpoints" / name)["run_file"]) == tomllib.loads(d["experiment_file"])
    text = capsys.readouterr().out
    assert "2 (warmup)" in text and "Data collection time" in text
    # Where the episodes' wall time went: parts of each kind's wall time, a state run renders nothing.
    prof = d["profile"]
    assert (prof["demo"]["episodes"], prof["copilot"]["episodes"], prof["eval"]["episodes"]) == (4, d["copilot_rollouts"], 6)
    for kind, p in prof.items():
        parts = [p[k] for k in ("physics_s", "render_s", "record_s", "inference_s", "rest_s")]
        assert sum(parts) == pytest.approx(p["wall_s"], abs=0.3) and p["physics_s"] > 0, kind
        assert p["render_s"] == 0.0, kind
    assert prof["demo"]["inference_s"] == 0.0 and prof["eval"]["inference_s"] > 0 and prof["eval"]["record_s"] == 0.0


def test_tiny_image_experiment_sees_both_cameras_and_no_object_state(tmp_path: Path) -> None:
    """``--obs image``: the paper's setting. The recordings carry both cameras and no object state,
    and every policy is trained on joints and images alone (a narrow backbone keeps it quick)."""
    from policy.checkpoint import load_checkpoint

    out = tmp_path / "run"
    sets = {
        "protocol.added": "1",
        "protocol.rollouts": "1",
        "protocol.obs": "image",
        "train.steps": "2",
        "finetune.steps": "1",
        "rig.record_hz": "10",  # each recorded step renders both cameras: fewer of them keep the test short
        "rig.stage_limits_s": "[1, 1]",
        "rig.image_size": "[48, 32]",
        "model.backbone_width": "8",
        "model.action_frame": "relative",  # the opt-in action frame through the whole protocol, fine-tune included
    }
    argv = ["experiment", "run", TINY_FILE, "--task", "can", "--seed", "3", "--out", str(out), "--quiet"]
    argv += [a for k, v in sets.items() for a in ("--set", f"{k}={v}")]
    assert main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["obs"] == "image" and res["details"]["config"]["rig"]["object_state"] is False
    demos = sorted((out / "data" / "demos").rglob("*.hdf5"))
    assert len(demos) == 3
    with h5py.File(demos[0]) as h:
        assert h["images/agentview"].shape[1:] == (32, 48, 3) and h["images/wrist"].shape[1:] == (32, 48, 3)
        assert "obs/extra" not in h  # what a real robot records: no object poses
    for name in ("base.safetensors", "base_full.safetensors", "copilot.safetensors"):
        cfg = load_checkpoint(out / "checkpoints" / name).config
        assert cfg.cameras == ("agentview", "wrist") and cfg.extra_dim == 0 and cfg.backbone_width == 8
        assert cfg.action_frame == "relative" and cfg.image_hw == (32, 48)  # the images as recorded
    evals = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert sorted(e["policy"] for e in evals if e["kind"] == "eval") == ["base_full", "base_warmup", "copilot"]
    prof = res["details"]["profile"]  # the cameras render in every kind of episode, record in demos
    assert all(p["render_s"] > 0 for p in prof.values()) and prof["demo"]["record_s"] > 0
    assert all(e["profile"]["render"] > 0 for e in evals)


def test_wall_profile_sums_each_kind_and_counts_a_shared_evaluation_once() -> None:
    from sim.experiment.episodes import EpisodeResult
    from sim.experiment.protocol import _distinct, wall_profile

    def ep(kind: str, wall: float, **parts: float) -> EpisodeResult:
        return EpisodeResult(
            kind=kind, seed=0, stage1=True, stage2=True, done=True, sim_s=10.0, operator_s=0.0, wall_s=wall, profile=parts
        )

    base = [ep("eval", 3.0, physics=1.0, inference=1.5, rest=0.5), ep("eval", 2.0, physics=1.0, inference=0.5, rest=0.5)]
    full = [ep("eval", 4.0, physics=2.0, inference=1.0, rest=1.0)]
    evals = _distinct({"base_warmup": base, "base_full": full, "copilot": base})  # copilot kept the base policy
    assert len(evals) == 3
    prof = wall_profile({"demo": [ep("demo", 5.0, physics=2.0, render=1.0, record=0.5, rest=1.5)], "eval": evals})
    assert prof["demo"] == {
        "episodes": 1,
        "sim_s": 10.0,
        "wall_s": 5.0,
        "physics_s": 2.0,
        "render_s": 1.0,
        "record_s": 0.5,
        "rest_s": 1.5,
    }
    assert prof["eval"] == {"episodes": 3, "sim_s": 30.0, "wall_s": 9.0, "physics_s": 4.0, "inference_s": 3.0, "rest_s": 2.0}


def test_alpha_study_command(tmp_path: Path) -> None:
    out = tmp_path / "alpha"
    assert (
        main(
            [
                "experiment",
                "alpha",
                "--out",
                str(out),
                "--trials",
                "1",
                "--set",
                "rig.control_hz=125",
                "--set",
                "operator.profile=fast",
                "--quiet",
            ]
        )
        == 0
    )
    res = json.loads((out / "alpha.json").read_text())
    coarse, fine = res["per_alpha"]["2.0"], res["per_alpha"]["0.5"]
    for s in (coarse, fine):
        assert s["lateral_rms_mm"] is not None and math.isfinite(s["lateral_rms_mm"]) and s["forward_rms_mm"] >= 0
    # The mechanism of the paper's Fig. 5: the same hand is less precise at alpha 2.0 than at 0.5.
    assert coarse["lateral_rms_mm"] > fine["lateral_rms_mm"]
    png = (out / "alpha.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_experiment_without_a_task_is_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["experiment", "run", TINY_FILE, "--quiet"]) == 2
    assert "--task" in capsys.readouterr().err


def test_demo_through_the_emulated_serial_leader_in_real_time(tmp_path: Path) -> None:
    # The same operator on the firmware emulator, through the serial driver, with the follower's
    # physics in its own process: the path of a person's demonstration.
    rig = Rig("can", RigConfig())
    r = collect_demo(rig, episode_seed(0, "demo", 0), tmp_path, leader="emulated")
    assert r.done and r.sim_s < make_task("can").demo_limit_s
    (path,) = r.files
    files, problems, _ = verify(tmp_path)
    assert len(files) == 1 and not problems
    with h5py.File(path) as h:
        assert h["obs/extra"].shape == (int(h.attrs["steps"]), len(make_task("can").extra_names))
        assert {2.0, 0.5} <= set(np.round(h["map/alpha"][:], 3))


_CAMERA_EPISODE = """
import asyncio, sys
from pathlib import Path
import h5py, numpy as np
from copilot.messages import OperatorAction
from sim.experiment import Rig, RigConfig
from sim.experiment.episodes import _Episode

async def main(root):
    rig = Rig("can", RigConfig(control_hz=125.0, policy_hz=25.0, cameras=("agentview", "wrist"), image_size=(64, 48)))
    ep = _Episode(rig, 1, policy=None, root=root)
    await ep.setup()
    assert ep.follower.model.vis.quality.shadowsize == 512  # the rig's map, not the console's 1024
    ep.recorder.start_demo()
    await ep.run(1.0)
    return await ep.finish()

(path,) = asyncio.run(main(Path(sys.argv[1])))
with h5py.File(path) as h:
    for cam in ("agentview", "wrist"):
        im = h["images/" + cam][:]
        assert im.shape == (25, 48, 64, 3), im.shape
        assert im.std() > 5 and im[:, :, :, 0].mean() != im[:, :, :, 2].mean()  # a scene, not a blank
        assert int(h["images/" + cam].attrs["missing_frames"]) == 0
print("ok")
"""


def test_episode_records_both_cameras_for_image_policies(tmp_path: Path) -> None:
    import os
    import subprocess
    import sys

    # MuJoCo picks its GL backend when first imported: a fresh interpreter with EGL.
    env = os.environ | {"MUJOCO_GL": "egl"}
    r = subprocess.run(
        [sys.executable, "-c", _CAMERA_EPISODE, str(tmp_path)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-2000:]


def test_parallel_copilot_rollouts_are_the_sequential_ones(tmp_path: Path) -> None:
    """With K = 0 the workers run the copilot rollouts a few ahead; what the run keeps (which
    rollouts, their figures, their clips, where it stops) is what one-after-the-other gives."""
    from sim.experiment import ExperimentConfig, TrainSettings, collect_demo
    from sim.experiment.jobs import _Jobs, _train_job
    from sim.experiment.protocol import _copilot
    from sim.progress import Progress

    sizes = (
        ("d_model", 16),
        ("ff_dim", 32),
        ("enc_layers", 1),
        ("dec_layers", 1),
        ("cvae_layers", 1),
        ("heads", 2),
        ("latent_dim", 4),
        ("chunk", 5),
    )
    train = TrainSettings(steps=4, finetune_steps=2, batch_size=8, sizes=sizes)
    rig = Rig("can", FAST)
    demos = tmp_path / "demos"
    for i in range(2):
        assert collect_demo(rig, episode_seed(5, "demo", i), demos).done
    base = _train_job([str(demos)], str(tmp_path / "base.safetensors"), 4, train, 5, dict(sizes), None)["path"]

    def rollouts(workers: int) -> tuple[list[tuple], list[str]]:
        root = tmp_path / f"w{workers}"
        cfg = ExperimentConfig(task="can", added=2, seed=5, workers=workers, max_copilot_rollouts=4, rig=FAST, train=train)
        jobs = _Jobs(workers)
        try:
            with Progress(False) as bar:
                for key in ("copilot", "finetune"):
                    bar.add(key, key, 1)
                res, _ = _copilot(rig, cfg, base, root, root / "ckpt", jobs, bar, [], final_finetune=False)
        finally:
            jobs.close()
        figures = [(r.seed, r.stage1, r.stage2, r.takeovers, round(r.operator_s, 6), len(r.files)) for r in res]
        clips = sorted(p.name for p in (root / "clips").rglob("*.hdf5"))
        assert sum(len(r.files) for r in res) == len(clips)  # no clip of a discarded rollout is left
        return figures, clips

    one, clips_one = rollouts(1)
    two, clips_two = rollouts(2)
    assert two == one and len(clips_two) == len(clips_one)
    assert 1 <= len(one) <= 4 and any(f[5] for f in one)  # rollouts that were mended, and clips kept
