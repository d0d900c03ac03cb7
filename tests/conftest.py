"""Shared fixtures: real robot models from example-robot-data and the shipped reference leader."""

from __future__ import annotations

import os

import numpy as np
import pytest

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


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(int(os.environ.get("COPILOT_TEST_SEED", "1234")))


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--hardware", action="store_true", help="run tests marked 'hardware'")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--hardware") or "hardware" in (config.getoption("-m") or ""):
        return
    skip = pytest.mark.skip(reason="needs real hardware: run with --hardware or -m hardware")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)
