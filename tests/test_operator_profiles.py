"""Operator profiles: the human-speed operator's calibration, its reaction delay before a takeover,
and its careful moves (getting a grip, checking a step) that slow the hand but never hold it still."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from copilot.clock import SimClock
from copilot.errors import ConfigError
from copilot.messages import OperatorAction
from sim.experiment import Rig, RigConfig, collect_demo, episode_seed
from sim.mujoco_follower import MujocoFollower
from sim.mujoco_scene import SceneConfig
from sim.operator import Gate, GateConfig, HandConfig, ScriptedOperator, operator_profile
from sim.tasks import make_task
from sim.tasks.base import Plan, Task, Waypoint
from tests.conftest import robot

PAPER_CAN_DEMO_S = 501.7 / 20  # the paper's people: 20 can demonstrations in 501.7 s


def test_profiles_are_known_by_name_and_scale_the_task_limits() -> None:
    fast, human = operator_profile("fast"), operator_profile("human")
    assert fast.hand == HandConfig() and fast.gate == GateConfig() and fast.time_scale == 1.0
    assert human.hand.max_speed < fast.hand.max_speed and human.hand.reaction_s > fast.hand.reaction_s
    assert human.gate.notice_s > 0 and human.hand.grab_s > 0
    rig = RigConfig().with_operator("human")
    task = make_task("can")
    assert rig.operator == "human" and rig.hand == human.hand and rig.gate == human.gate
    assert rig.demo_limit_s(task) == pytest.approx(task.demo_limit_s * human.time_scale)
    assert rig.stage_limits(task) == pytest.approx(tuple(v * human.time_scale for v in task.stage_limits_s))
    assert RigConfig(stage_limits_s=(2.0, 3.0)).with_operator("human").stage_limits(task) == (2.0, 3.0)
    with pytest.raises(ConfigError, match="known: fast, human"):
        operator_profile("robot")


def test_the_human_operator_demonstrates_a_can_at_the_papers_pace() -> None:
    rig = Rig("can", RigConfig(control_hz=125.0, policy_hz=25.0, record_hz=25.0).with_operator("human"))
    r = collect_demo(rig, episode_seed(0, "demo", 0), None)
    assert r.done
    # Calibrated on can (docs/experiment.md); the fast operator takes about 8 s.
    assert 0.75 * PAPER_CAN_DEMO_S < r.sim_s < 1.25 * PAPER_CAN_DEMO_S


@pytest.mark.parametrize("task", ["square", "cubes", "hanoi"])
def test_the_human_operator_solves_every_task(task: str) -> None:
    # Hanoi's 0.6 mm alignment over the pole once kept this hand hunting until the time limit: the
    # person's check pause had to hold within the tolerance throughout; now a check slows the next
    # step instead.
    rig = Rig(task, RigConfig(control_hz=125.0, policy_hz=25.0, record_hz=25.0).with_operator("human"))
    fast = collect_demo(Rig(task, RigConfig(control_hz=125.0, policy_hz=25.0, record_hz=25.0)), episode_seed(0, "demo", 0))
    r = collect_demo(rig, episode_seed(0, "demo", 0), None)
    assert r.done and fast.done
    assert r.sim_s > 2.0 * fast.sim_s  # a person's pace, not the scripted hand's
    assert r.sim_s < rig.cfg.demo_limit_s(make_task(task))


def _scene(gate_cfg: GateConfig, hand: HandConfig | None = None) -> tuple[Task, MujocoFollower, ScriptedOperator, Gate, list]:
    task = make_task("can")
    f = MujocoFollower(robot("panda"), scene=SceneConfig(extend=task), realtime=False, clock=SimClock(start_ns=0))
    asyncio.run(f.connect())
    task.attach(f.model, f.layout)
    task.reset(f.data, np.random.default_rng(0))
    sent: list = []
    op = ScriptedOperator(
        task, f.data, lambda a, v: sent.append((a, v)), alignment=np.eye(3), gripper_cmd=lambda: 0.0, alpha=2.0, config=hand
    )
    return task, f, op, Gate(op, lambda a, v: sent.append((a, v)), gate_cfg), sent


def _stray(f: MujocoFollower) -> None:
    far = Rig("can", RigConfig(start_tcp=(0.3, -0.35, 0.12))).start_q  # far to the other side of the can
    f.set_state(far, 0.0)


def _takeover_time(notice_s: float) -> tuple[float, str]:
    _, f, op, gate, sent = _scene(GateConfig(grace_s=0.0, notice_s=notice_s))
    try:
        gate.start(0.0)
        t = 0.0
        while t < 0.5:  # at the start pose: on the path to the can
            assert gate.update(t) is None
            t = round(t + 0.02, 6)
        _stray(f)
        while t < 3.0:
            reason = gate.update(t)
            if reason is not None:
                assert sent[-1] == (OperatorAction.TAKE_OVER, None) and op.driving
                return t, reason
            t = round(t + 0.02, 6)
        raise AssertionError("no takeover")
    finally:
        asyncio.run(f.close())


def test_the_takeover_key_is_pressed_notice_s_after_the_person_sees_the_need() -> None:
    t0, why0 = _takeover_time(0.0)
    t1, why1 = _takeover_time(0.6)
    assert why0.startswith("stray") and why1 == why0  # the reason seen, not a later one
    assert t1 - t0 == pytest.approx(0.6, abs=0.021)


def _travel(hand: HandConfig, *, check: bool) -> float:
    """How far the hand moves from 0.1 s to 0.7 s after taking hold of the handle [m].

    The handle follows the hand, as a free device does. ``check``: the plan's first step is
    reached at once (a waypoint at the fingertips), so the hand goes on to the next, 10 cm
    away, checking the first; else the task's own plan from a scene far from the can.
    """
    task, f, _, _, _ = _scene(GateConfig(grace_s=0.0))
    try:
        planner = None
        if check:
            tcp = task.tcp(f.data)
            steps = (Waypoint(target=tcp, tol=0.01), Waypoint(target=tcp + np.array([0.1, 0.0, 0.0]), tol=0.005))
            planner = lambda data: Plan(key="grasp:test", index=0, stage=0, waypoints=steps)  # noqa: E731
        else:
            _stray(f)  # the operator will want to move at once
        op = ScriptedOperator(
            task, f.data, lambda a, v: None, alignment=np.eye(3), gripper_cmd=lambda: 0.0, alpha=2.0, config=hand, planner=planner
        )
        op.engage()
        handle = np.array([0.2, 0.0, 0.2])
        positions = {}
        t = 0.0
        while t < 0.7 + 1e-9:
            handle = op.sample(t, handle).position.copy()
            positions[round(t, 3)] = handle
            t = round(t + 0.004, 6)
        return float(np.linalg.norm(positions[0.7] - positions[0.1]))
    finally:
        asyncio.run(f.close())


def test_after_taking_hold_of_the_handle_the_hand_starts_slowly_not_still() -> None:
    # The same hand and noise: without a grip time it is well on its way; with 0.8 s at 0.3 of its
    # top speed it moves a third as far. It moves: a hand held still would teach the policy to stay.
    free = _travel(HandConfig(grab_s=0.0), check=False)
    careful = _travel(HandConfig(grab_s=0.8, check_speed=0.3), check=False)
    assert free > 0.05
    assert 0.2 * free < careful < 0.45 * free


def test_a_step_is_checked_while_going_on_to_the_next_slowly() -> None:
    free = _travel(HandConfig(dwell_s=0.0), check=True)
    checking = _travel(HandConfig(dwell_s=0.8, check_speed=0.3), check=True)
    assert free > 0.05
    assert 0.2 * free < checking < 0.45 * free


def test_check_speed_is_a_fraction_of_the_top_speed() -> None:
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ConfigError, match="check_speed"):
            HandConfig(check_speed=bad)
