"""Simulation tasks around the follower, by name.

``TASKS`` maps a name to ``(module, class)``; a task's module is imported only when it is made, as
the device and policy registries do. Adding a task is one module and one entry here.

    task = make_task("can")
    follower = MujocoFollower(robot, scene=SceneConfig(extend=task), realtime=False, clock=clock)
    await follower.connect()
    task.attach(follower.model, follower.layout)
    task.reset(follower.data, np.random.default_rng(seed))
"""

from __future__ import annotations

import importlib
from typing import Any

from copilot.errors import ConfigError
from sim.tasks.base import Placement, Plan, Task, Waypoint

__all__ = ["TASKS", "make_task", "task_class", "Task", "Plan", "Placement", "Waypoint"]

TASKS: dict[str, tuple[str, str]] = {
    "can": ("sim.tasks.can", "CanTask"),
    "square": ("sim.tasks.square", "SquareTask"),
    "cubes": ("sim.tasks.cubes", "CubesTask"),
    "hanoi": ("sim.tasks.hanoi", "HanoiTask"),
}


def task_class(name: str) -> type[Task]:
    """The class registered as ``name``."""
    if name not in TASKS:
        raise ConfigError(f"unknown task {name!r}; known: {', '.join(TASKS)}")
    module, cls = TASKS[name]
    return getattr(importlib.import_module(module), cls)


def make_task(name: str, **kwargs: Any) -> Task:
    """A new, unbuilt task by registry name (one per scene: it holds the scene's ids once attached)."""
    return task_class(name)(**kwargs)
