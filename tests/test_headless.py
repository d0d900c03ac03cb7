"""``copilot run --sim --headless`` end to end, and lockstep runs in simulated time."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np

from copilot.cli import main
from copilot.clock import SimClock
from copilot.config import CopilotConfig, FollowerConfig
from copilot.controller import Controller
from copilot.kinematics import RobotModel, reference_leader_urdf
from copilot.messages import Mode, OperatorAction
from copilot.policy import make_policy
from sim.factory import kinematic_follower, sim_leader
from sim.leader import ScriptedHand

STATS_KEYS = {
    "loops",
    "mapping_us_p50",
    "mapping_us_p99",
    "tracking_err_mm_p50",
    "tracking_err_mm_p99",
    "switches",
    "alpha_changes",
    "holds",
    "faults",
}


def test_headless_run_writes_documented_stats(tmp_path: Path) -> None:
    out = tmp_path / "stats.json"
    assert main(["run", "--sim", "--headless", "--duration", "4", "--stats-json", str(out)]) == 0
    stats = json.loads(out.read_text())
    assert STATS_KEYS <= set(stats)
    control = stats["loops"]["control"]
    assert {"hz", "period_ms_p50", "period_ms_p99", "overruns"} <= set(control)
    assert control["hz"] > 500  # a loose behavioural bound; the figure itself comes from bench loop
    modes = [(s["from"], s["to"]) for s in stats["switches"]]
    assert modes == [("hold", "teleop"), ("teleop", "policy"), ("policy", "teleop"), ("teleop", "hold"), ("hold", "teleop")]
    for s in stats["switches"]:
        assert set(s) >= {"from", "to", "max_joint_step_rad", "ee_jump_mm"}
    assert [(a["from"], a["to"]) for a in stats["alpha_changes"]] == [(2.0, 0.5)]
    assert all(a["target_jump_mm"] <= 0.1 for a in stats["alpha_changes"])
    assert stats["holds"][0]["reason"].startswith("operator stop")
    assert stats["faults"] == []
    assert stats["tracking_err_mm_p99"] < 50.0  # it tracks at all; the figure comes from bench loop


def test_the_scenario_on_real_devices_is_refused_before_any_device_is_touched(capsys) -> None:
    # A scripted hand cannot move a real leader: the scenario needs the simulated setup.
    assert main(["run", "--leader", "serial", "--scenario"]) == 2
    err = capsys.readouterr().err
    assert "scripted scenario needs the simulated setup" in err and "'serial'" in err


def test_lockstep_run_is_reproducible() -> None:
    def once() -> np.ndarray:
        cfg = CopilotConfig(follower=FollowerConfig(driver="kinematic"))
        clock = SimClock(start_ns=0)
        lm = RobotModel(reference_leader_urdf(), "handle")
        fm = RobotModel(cfg.follower.urdf, cfg.follower.ee_frame)
        leader = sim_leader(cfg, lm, operator=ScriptedHand(), clock=clock)
        follower = kinematic_follower(cfg, fm, clock=clock)
        c = Controller(
            cfg, leader=leader, follower=follower, leader_model=lm, follower_model=fm, policy=make_policy("replay"), clock=clock
        )
        c.send(OperatorAction.RESUME)
        asyncio.run(c.run_lockstep(1.0))
        assert c.mode is Mode.HOLD  # shutdown holds
        assert c.meters["control"].ticks == 1000
        return np.array(c.bus.follower_command.latest().q)

    np.testing.assert_array_equal(once(), once())


def test_a_refused_scenario_step_is_printed_as_refused_with_the_reason(monkeypatch) -> None:
    import sim.scenario as scenario
    from copilot.app.run import run_headless

    def steps(duration_s: float, *, record: bool = False):
        take_over = lambda c, hand: c.send(OperatorAction.TAKE_OVER, origin="scenario")  # noqa: E731
        hold = lambda c, hand: c.send(OperatorAction.HOLD, origin="scenario")  # noqa: E731
        return [(0.05, "take over to TELEOP", take_over), (0.1, "stop (HOLD)", hold)]

    monkeypatch.setattr(scenario, "scenario_steps", steps)
    lines: list[str] = []
    cfg = CopilotConfig(follower=FollowerConfig(driver="kinematic"))
    asyncio.run(run_headless(cfg, 0.5, log=lines.append))
    assert "[  0.05 s] take over to TELEOP: refused: take over ignored in HOLD" in lines, lines
    assert "[  0.10 s] stop (HOLD)" in lines, lines
