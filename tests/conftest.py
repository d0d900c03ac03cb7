"""Shared fixtures: real robot models from example-robot-data and the shipped reference leader."""

from __future__ import annotations

import multiprocessing
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

from copilot.kinematics import RobotModel, reference_leader_urdf

# (URDF relative to example-robot-data's robots/, end-effector frame)
ARMS = {
    "panda": ("panda_description/urdf/panda.urdf", "panda_hand"),
    "ur5": ("ur_description/urdf/ur5_robot.urdf", "tool0"),
    "so101": ("so_arm_description/urdf/so101.urdf", "gripper_frame_link"),
}
# Arms used only to check that nothing depends on a robot's name (6 and 7 joints, continuous joints).
EXTRA_ARMS = {
    "xarm7": ("xarm_description/urdf/xarm7.urdf", "link_eef"),
    "kinova": ("kinova_description/robots/kinova.urdf", "j2s6s200_end_effector"),
    "ur10": ("ur_description/urdf/ur10_robot.urdf", "tool0"),
    "z1": ("z1_description/urdf/z1.urdf", "gripperStator"),
}

# Property tests check behaviour, not speed: Hypothesis's 200 ms deadline per example fails them on a
# loaded 2-core machine (a mapping round trip did, beside an experiment run). In CI the examples are
# drawn from a fixed seed, so a red run can be replayed and no run differs from the last by chance.
settings.register_profile("copilot", deadline=None, derandomize=bool(os.environ.get("CI")))
settings.load_profile("copilot")

_CACHE: dict[str, RobotModel] = {}


def robot(name: str) -> RobotModel:
    """A cached model by short name; ``leader`` is the reference leader's handle."""
    if name not in _CACHE:
        if name == "leader":
            _CACHE[name] = RobotModel(reference_leader_urdf(), "handle")
        else:
            urdf, ee = {**ARMS, **EXTRA_ARMS}[name]
            _CACHE[name] = RobotModel(urdf, ee)
    return _CACHE[name].copy()


def serial_config(**settings: object) -> object:
    """A ``[leader.serial]`` section as a configuration file would give it (the reference pose
    defaults to the leader's home): the serial leader's settings with ``settings`` changed."""
    from copilot.config import LeaderConfig
    from drivers.leader.config import SerialLeaderConfig

    return LeaderConfig(driver="emulated", serial=SerialLeaderConfig(**settings)).serial  # type: ignore[arg-type]


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(int(os.environ.get("COPILOT_TEST_SEED", "1234")))


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--hardware", action="store_true", help="run tests marked 'hardware'")
    parser.addoption("--stress", action="store_true", help="run the long stress tests marked 'stress' (before a release)")


# Opt-in markers: (marker, option, why it is skipped by default). Long stress runs stay out of CI's
# 15-minute budget; each has a short version that CI runs (see README, "Development").
OPT_IN = (
    ("hardware", "--hardware", "needs real hardware: run with --hardware or -m hardware"),
    ("stress", "--stress", "long stress run (minutes): run before a release with --stress or -m stress"),
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for marker, option, reason in OPT_IN:
        if config.getoption(option) or marker in (config.getoption("-m") or ""):
            continue
        skip = pytest.mark.skip(reason=reason)
        for item in items:
            if marker in item.keywords:
                item.add_marker(skip)


# ------------------------------------------------------------------- leaked child processes
LEAK_GRACE_S = 10.0  # a child that was told to stop may still be tearing down its interpreter
# multiprocessing's own helpers: started once on first use and kept for the life of the session
SESSION_HELPERS = ("multiprocessing.resource_tracker", "multiprocessing.forkserver")


def _live_children() -> dict[int, str]:
    """pid -> command line of this process's children that still run (zombies excluded)."""
    multiprocessing.active_children()  # reaps finished multiprocessing children
    out: dict[int, str] = {}
    for task in Path(f"/proc/{os.getpid()}/task").iterdir():
        try:
            pids = (task / "children").read_text().split()
        except OSError:
            continue
        for pid in map(int, pids):
            try:
                stat = Path(f"/proc/{pid}/stat").read_text()
                if stat.rsplit(")", 1)[1].split()[0] == "Z":
                    continue
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if not any(h in cmd for h in SESSION_HELPERS):
                out[pid] = cmd.strip()[:120]
    return out


@pytest.fixture(autouse=True)
def no_leaked_children():
    """Fail the test that leaves a child process running, and end that child, so that the
    following tests start clean (children alive before the test are not its business)."""
    before = set(_live_children())
    yield
    deadline = time.monotonic() + LEAK_GRACE_S
    while (leaked := {p: c for p, c in _live_children().items() if p not in before}) and time.monotonic() < deadline:
        time.sleep(0.05)
    if not leaked:
        return
    for pid in leaked:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    multiprocessing.active_children()
    pytest.fail(
        "the test left child processes running (killed now): " + "; ".join(f"{pid}: {cmd}" for pid, cmd in leaked.items()),
        pytrace=False,
    )


# ------------------------------------------------------------------ leaked real-time scheduling
def _rt_threads() -> dict[int, tuple[int, int]]:
    """tid -> (policy, priority) of this process's threads that are not SCHED_OTHER."""
    out: dict[int, tuple[int, int]] = {}
    for task in Path(f"/proc/{os.getpid()}/task").iterdir():
        tid = int(task.name)
        try:
            pol = os.sched_getscheduler(tid) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
            prio = os.sched_getparam(tid).sched_priority
        except OSError:
            continue  # the thread ended meanwhile
        if pol in (getattr(os, "SCHED_FIFO", -1), getattr(os, "SCHED_RR", -1)):
            out[tid] = (pol, prio)
    return out


@pytest.fixture(autouse=True)
def no_leaked_realtime():
    """Fail the test that leaves a thread of the test process on a real-time policy, and put it
    back on SCHED_OTHER: a leaked SCHED_FIFO thread (and every process it forks without
    SCHED_RESET_ON_FORK) would starve the tests after it on a 2-core machine."""
    before = set(_rt_threads())
    yield
    leaked = {t: v for t, v in _rt_threads().items() if t not in before}
    if not leaked:
        return
    for tid in leaked:
        try:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass
    pytest.fail(
        "the test left threads on a real-time policy (reset now): "
        + ", ".join(f"{tid}: policy {p} priority {q}" for tid, (p, q) in leaked.items()),
        pytrace=False,
    )
