"""The Franka follower's factory, referenced by name (``franka``) from ``copilot.registry``."""

from __future__ import annotations

from typing import Any

from copilot.clock import MONOTONIC, Clock
from copilot.config import CopilotConfig
from copilot.kinematics import RobotModel

__all__ = ["franka_follower"]


def franka_follower(cfg: CopilotConfig, model: RobotModel, *, backend: Any = None, clock: Clock = MONOTONIC, **_: Any) -> Any:
    """A Franka arm from ``[follower.franka]``; it holds when a command is older than ``[safety] watchdog_ms``.

    With ``rt_process = true`` (the default) the RT loop runs in a process of its own
    (:class:`drivers.franka.process.FrankaProcessFollower`), which imports its backend by name;
    an injected backend object can only live in this process, so it gets the RT thread
    (:class:`drivers.franka.robot.FrankaFollower`). The Hand gets a process of its own likewise
    (``gripper_process = true``, the default) when its backend is named, in either mode.

    Args:
        backend: None (pylibfranka), a backend spec for the RT process (``"pylibfranka"``,
            ``"package.module:factory"`` or a :class:`drivers.franka.process.BackendSpec`), or the
            pylibfranka module or a stand-in object with its names
            (``sim.emulators.franka.FakeFranka()``), which keeps the RT thread. With
            ``rt_process = false`` a spec string is imported (and a factory called) here, and the
            Hand's process imports it again by name.
    """
    from drivers.franka.process import BackendSpec, FrankaProcessFollower
    from drivers.franka.robot import FrankaFollower

    fr = cfg.follower.franka
    watchdog_s = cfg.safety.watchdog_ms * 1e-3
    named = backend is None or isinstance(backend, (str, BackendSpec))
    if fr.rt_process and named:
        return FrankaProcessFollower(model, fr, backend=backend or "pylibfranka", watchdog_s=watchdog_s, clock=clock)
    spec: BackendSpec | None = None
    if named and backend is not None:
        # The RT thread takes an object: import the named backend here (pylibfranka: in connect).
        spec = backend if isinstance(backend, BackendSpec) else BackendSpec.of(backend)
        backend = None if spec.target == "pylibfranka" else spec.load()
    # The Hand's own process imports the backend by the same spec (None: pylibfranka, or a thread
    # for an injected object).
    return FrankaFollower(model, fr, backend=backend, watchdog_s=watchdog_s, clock=clock, gripper_backend=spec)
