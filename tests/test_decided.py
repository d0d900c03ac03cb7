"""An evaluation stage ended once its outcome is decided (``RigConfig.end_decided``, #34)."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from copilot.clock import SimClock
from copilot.errors import ConfigError
from sim.experiment import Rig, RigConfig, episode_seed, run_rollout
from sim.experiment.episodes import Decided, EpisodeResult
from sim.experiment.protocol import decided_counts
from sim.mujoco_follower import MujocoFollower
from sim.mujoco_scene import SceneConfig
from sim.operator import GateConfig
from sim.tasks import make_task
from tests.conftest import robot
from tests.test_experiment import HoldPolicy

# The tests' coarse control rate (the physics still steps at 1 kHz), stages longer than the
# gate's 2 s idle allowance so that ending early shows.
RIG = RigConfig(control_hz=125.0, policy_hz=25.0, record_hz=25.0, stage_limits_s=(5.0, 5.0))


def _scene(task_name: str) -> tuple[object, MujocoFollower]:
    task = make_task(task_name)
    f = MujocoFollower(robot("panda"), scene=SceneConfig(extend=task), realtime=False, clock=SimClock(start_ns=0))
    asyncio.run(f.connect())
    task.attach(f.model, f.layout)
    task.reset(f.data, np.random.default_rng(0))
    mujoco.mj_forward(f.model, f.data)
    return task, f


def test_an_idle_policy_s_stages_end_after_the_gates_idle_allowance() -> None:
    rig = Rig("can", dataclasses.replace(RIG, end_decided=True))
    idle_s = rig.cfg.gate.idle_s
    r = run_rollout(rig, HoldPolicy(), episode_seed(0, "eval", 0), mode="eval")
    assert (r.stage1, r.stage2) == (False, False)
    (reset,) = r.takeovers
    # Stage 1 is put right once the arm has idled idle_s, not at its 5 s limit; the reset is the same.
    assert reset.reason.startswith("stage 1 decided (the fingertips idle")
    assert reset.t_s == pytest.approx(idle_s, abs=0.2) and reset.t_back_s is not None
    # Stage 2 (the can handed back in the gripper, held still) ends idle_s after the arm settles
    # from the hand-back, well before its 5 s limit.
    assert reset.t_back_s + idle_s <= r.sim_s <= reset.t_back_s + idle_s + 0.5
    assert "decided in stage 1: the fingertips idle" in r.notes and "decided in stage 2: the fingertips idle" in r.notes
    assert decided_counts([r]) == {"stage 1: idle": 1, "stage 2: idle": 1}


def test_without_the_option_the_stages_run_to_their_limits() -> None:
    rig = Rig("can", RIG)
    r = run_rollout(rig, HoldPolicy(), episode_seed(0, "eval", 0), mode="eval")
    (reset,) = r.takeovers
    assert reset.reason.startswith("stage 1 failed") and reset.t_s == pytest.approx(5.0, abs=0.1)
    assert reset.t_back_s is not None and r.sim_s == pytest.approx(reset.t_back_s + 5.0, abs=0.1)
    assert "decided" not in r.notes and decided_counts([r]) == {}


def test_an_object_off_the_table_decides_the_rest_of_the_episode() -> None:
    task, f = _scene("can")
    d = Decided(task, f.data, GateConfig())  # type: ignore[arg-type]
    d.restart(0.0)
    assert d.update(0.02) is None  # on the table, the arm just started
    adr = f.model.jnt_qposadr[f.model.joint("can_free").id]
    f.data.qpos[adr + 2] = task.table_z - 0.3  # type: ignore[attr-defined]
    mujoco.mj_forward(f.model, f.data)
    assert d.update(0.04) == ("the can fell off the table", True)


def test_an_object_tipped_over_at_rest_decides_the_rest_of_the_episode() -> None:
    task, f = _scene("square")
    d = Decided(task, f.data, GateConfig())  # type: ignore[arg-type]
    assert d.scene() is None
    adr = f.model.jnt_qposadr[f.model.joint("nut_free").id]
    f.data.qpos[adr + 3 : adr + 7] = [math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0]  # on its edge
    f.data.qvel[:] = 0.0
    mujoco.mj_forward(f.model, f.data)
    assert d.scene() == "the nut tipped over"


def test_moving_fingertips_are_not_idle() -> None:
    task, f = _scene("can")
    d = Decided(task, f.data, GateConfig(idle_s=1.0, idle_speed=0.005))  # type: ignore[arg-type]
    d.restart(0.0)
    base = f.data.qpos[:7].copy()
    for k in range(1, 150):  # 3 s of looks at 50 Hz, the first joint turning at 0.05 rad/s
        f.data.qpos[0] = base[0] + 0.05 * 0.02 * k
        mujoco.mj_forward(f.model, f.data)
        assert d.update(0.02 * k) is None
    f.data.qpos[:7] = base  # then it stops: idle after 1 s
    mujoco.mj_forward(f.model, f.data)
    verdicts = [d.update(3.0 + 0.02 * k) for k in range(1, 60)]
    first = next(i for i, v in enumerate(verdicts) if v is not None)
    assert 0.9 <= 0.02 * (first + 1) <= 1.1 and verdicts[first] is not None and verdicts[first][1] is False


def test_decided_counts_groups_by_stage_and_kind() -> None:
    def ep(notes: str) -> EpisodeResult:
        return EpisodeResult(kind="eval", seed=1, stage1=False, stage2=False, done=False, sim_s=1.0, operator_s=0.0, notes=notes)

    rs = [
        ep("decided in stage 1: the fingertips idle for 2.1 s; decided in stage 2: the can fell off the table"),
        ep("decided in stage 2: the nut tipped over"),
        ep("decided in the reset: the operator gave it up (no mend within 45 s)"),
        ep("the operator could not reset stage 1"),
    ]
    assert decided_counts(rs) == {"stage 1: idle": 1, "stage 2: fell off": 1, "stage 2: tipped": 1, "the reset: gave up": 1}


def test_the_option_is_off_by_default_and_typed() -> None:
    assert RigConfig().end_decided is False
    with pytest.raises(ConfigError):
        RigConfig(end_decided="yes")  # type: ignore[arg-type]


def test_a_tiny_run_with_both_options_records_them(tmp_path: Path) -> None:
    # The protocol end to end with decided stages ended and the evaluation side by side: what was
    # used is in results.json, and the decided stages are counted there.
    from copilot.cli import main
    from tests.test_experiment import TINY_FILE

    out = tmp_path / "run"
    sets = ["--set", "rig.end_decided=true", "--set", "protocol.side_by_side=true"]
    assert main(["experiment", "run", TINY_FILE, "--task", "can", "--seed", "3", "--out", str(out), "--quiet", *sets]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["end_decided"] is True and res["side_by_side"] is True
    decided = res["details"]["decided"]
    episodes = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    evals = [e for e in episodes if e["kind"] == "eval"]
    assert sum(decided.values()) == sum(e["notes"].count("decided in ") for e in evals)
    assert all(k.split(": ")[1] in ("idle", "tipped", "fell off", "gave up") for k in decided)
