"""sim: simulated devices and scenes (see README.md).

The MuJoCo names below are imported lazily, on first use, so that ``import sim`` (and any
simulated device that does not need MuJoCo) works where MuJoCo is not installed.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "MujocoCamera",
    "MujocoFollower",
    "SceneConfig",
    "SceneLayout",
    "build_follower_scene",
    "build_follower_spec",
    "scene_layout",
]

# name -> module that defines it
_LAZY = {
    "MujocoCamera": "sim.mujoco_camera",
    "MujocoFollower": "sim.mujoco_follower",
    "SceneConfig": "sim.mujoco_scene",
    "SceneLayout": "sim.mujoco_scene",
    "build_follower_scene": "sim.mujoco_scene",
    "build_follower_spec": "sim.mujoco_scene",
    "scene_layout": "sim.mujoco_scene",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'sim' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
