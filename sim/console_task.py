"""A task on the console's table: ``copilot tui --task NAME`` and ``copilot run --sim --task NAME``.

The task's objects (:mod:`sim.tasks`) are built into the realtime MuJoCo follower's scene, in its
physics process, at a layout drawn from a development seed (:meth:`~sim.tasks.base.Task.preset`);
the render cameras and the console's camera panel show them. The experiment's rig
(:class:`sim.experiment.rig.Rig`) gives the start pose, the map's alignment and the loop and
recording rates, so a policy that ``copilot experiment`` (or ``copilot train`` on its demos) made
sees the world it was trained in, and the clips recorded here train with its demos.

The stand-in for the person in TELEOP is the experiment's scripted operator
(:class:`sim.operator.ScriptedOperator`, built as the experiment builds it): it looks at the scene
through a mirror of the physics process's state and, each time it grabs the handle, plans from
wherever the arm is, as in the experiment's copilot rollouts; outside TELEOP it lets go and the
leader mirrors the arm. A state policy sees the task's object state (:meth:`TaskScene.extra`),
world positions or, for a checkpoint that takes them, positions relative to the fingertips too.
:meth:`TaskScene.reset` puts the objects at the next layout (the arm stays where it is).
"""

from __future__ import annotations

import asyncio
import functools
import threading
import time
from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from copilot.config import CopilotConfig
from copilot.errors import ConfigError
from copilot.messages import OperatorAction
from sim.experiment.rig import Rig
from sim.leader import HandSample, OperatorModel
from sim.tasks import TASKS, make_task

__all__ = ["LAYOUT_SEED", "task_rig", "task_config", "TaskScene", "TaskStandIn"]

FloatArray = NDArray[np.float64]
LAYOUT_SEED = 100  # the first layout's seed (a development seed); each reset draws the next layout
STATE_KEEP = 100_000  # object states kept for the files not yet closed, at most (about an hour at 25 Hz)


@functools.lru_cache(maxsize=4)
def task_rig(task: str, follower_urdf: str, follower_ee: str, leader_urdf: str, leader_ee: str) -> Rig:
    """The experiment's rig of ``task`` for these robots (built once: it solves the start pose)."""
    if task not in TASKS:
        raise ConfigError(f"unknown task {task!r}; known: {', '.join(TASKS)}")
    base = CopilotConfig()
    base = replace(
        base,
        follower=replace(base.follower, urdf=follower_urdf, ee_frame=follower_ee),
        leader=replace(base.leader, urdf=leader_urdf, ee_frame=leader_ee),
    )
    return Rig(task, base=base)


def _rig_of(cfg: CopilotConfig, task: str) -> Rig:
    return task_rig(task, cfg.follower.urdf, cfg.follower.ee_frame, cfg.leader.urdf, cfg.leader.ee_frame)


def task_config(cfg: CopilotConfig, task: str) -> CopilotConfig:
    """``cfg`` as the task's rig runs it: the MuJoCo follower at the rig's start pose, the rig's
    map alignment, leader home and loop rates, and the recording's task, rate and pre-steps (the
    experiment's, so clips recorded here train with its demos). The rest of ``cfg`` stays."""
    rig = _rig_of(cfg, task)
    r = rig.copilot
    return replace(
        cfg,
        map=replace(cfg.map, alignment=r.map.alignment),
        leader=replace(cfg.leader, home=r.leader.home),
        follower=replace(cfg.follower, driver="mujoco", home=r.follower.home),
        loops=replace(cfg.loops, control_hz=r.loops.control_hz, policy_hz=r.loops.policy_hz, stats_hz=r.loops.stats_hz),
        recording=replace(cfg.recording, task=task, rate_hz=rig.cfg.record_hz, pre_steps=rig.cfg.pre_steps),
    )


class TaskStandIn(OperatorModel):
    """The person at the leader in a task session: the experiment's scripted operator, built once
    the follower's scene exists (the leader samples it from the start; until then, and whenever
    it is not engaged, the hand rests on the handle).

    ``engage(True)`` grabs the handle and plans from where the arm is; ``engage(False)`` lets go
    (the console and the scenario call it on every mode change, as they do a scripted hand's).
    """

    def __init__(self, scene: TaskScene) -> None:
        self.scene = scene
        self.engaged = False
        self._op: Any = None
        self._lock = threading.Lock()

    def engage(self, engaged: bool) -> None:
        self.engaged = engaged
        op = self._op
        if op is not None:
            op.engage() if engaged else op.release()

    def _operator(self) -> Any:
        with self._lock:
            if self._op is None and self.scene.ready():
                self._op = self.scene.make_operator()
                if self.engaged:
                    self._op.engage()
            return self._op

    def sample(self, t_s: float, handle: FloatArray) -> HandSample:
        op = self._operator() if self.engaged or self._op is not None else None
        if op is None:
            return HandSample(np.array(handle, dtype=np.float64), np.eye(3), False, 0.0)
        return op.sample(t_s, handle)


class TaskScene:
    """One task on the console's table: its follower, its stand-in operator, its object state.

    Args:
        cfg: the session's configuration (already through :func:`task_config`).
        task: the task's name.
        relative: the object state carries the positions relative to the fingertips too.
    """

    def __init__(self, cfg: CopilotConfig, task: str, *, relative: bool = False) -> None:
        from sim.mujoco_follower import MujocoFollower

        self.cfg, self.name, self.relative = cfg, task, relative
        self.rig = _rig_of(cfg, task)
        self.task = make_task(task)
        self.rng = np.random.default_rng(LAYOUT_SEED)
        self.layouts = 1
        # The scene is built in the physics process: the first layout goes into the model itself.
        self.task.preset(self.task.sample(self.rng))
        lc = cfg.loops
        from copilot.realtime import cpu_plan

        self.follower = MujocoFollower(
            self.rig.follower_model,
            scene=replace(self.rig.scene, extend=self.task),
            q0=np.asarray(cfg.follower.home, dtype=np.float64),
            realtime=True,
            scheduling=lc.realtime,
            priority=lc.priority,
            cpus=cpu_plan(lc.affinity).physics,
        )
        self.controller: Any = None  # set once the session's controller exists
        self.stand_in = TaskStandIn(self)
        self._attached = False
        self._attach_lock = threading.Lock()
        self._policy_mirror: Any = None
        self.state_errors: list[str] = []  # files the object state could not be written into

    @property
    def extra_dim(self) -> int:
        """Object state values the policy gets."""
        return len(self.task.observed_names(self.relative))

    @staticmethod
    def state_sizes(task: str) -> tuple[int, int]:
        """(object state values, with the relative positions too) of ``task``."""
        t = make_task(task)
        return len(t.observed_names(False)), len(t.observed_names(True))

    def ready(self) -> bool:
        """The follower's scene exists (its physics process runs) and the task knows its ids."""
        if not self.follower.connected:
            return False
        with self._attach_lock:
            if not self._attached:
                self.task.attach(self.follower.model, self.follower.layout)
                self._attached = True
        return True

    def _mirror(self) -> Any:
        from sim.experiment.episodes import _Mirror  # the experiment's own look at a realtime scene

        return _Mirror(self.follower)

    def make_operator(self) -> Any:
        """The experiment's scripted operator on a mirror of its own (it looks from the leader's thread)."""
        from sim.experiment.episodes import _operator_for

        eyes = self._mirror()
        return _operator_for(self.rig, self.task, eyes.data, lambda: self.controller, LAYOUT_SEED, refresh=eyes.refresh)

    def extra(self) -> FloatArray:
        """The object state a state policy sees now (from the policy's thread)."""
        if not self.ready():
            return np.zeros(self.extra_dim)
        if self._policy_mirror is None:
            self._policy_mirror = self._mirror()
        return np.asarray(self.task.observed(self._policy_mirror.refresh(), self.relative), dtype=np.float64)

    def reset(self) -> str:
        """HOLD, then the objects at the next layout, at rest (blocking: call it off the event loop).

        Returns what was done, in words."""
        if not self.ready():
            raise ConfigError(f"task {self.name}: the scene is not running yet")
        if self.controller is not None:
            self.controller.send(OperatorAction.HOLD, origin="task reset")
        mirror = self._mirror()
        data = mirror.refresh()
        self.task.place(data, self.task.sample(self.rng))
        self.follower.set_objects(np.array(data.qpos))
        self.layouts += 1
        return f"task {self.name}: objects at layout {self.layouts} (HOLD; resume to go on)"

    # ------------------------------------------------------------------ recording
    async def record(self, recorder: Any) -> None:
        """Run ``recorder`` as its own ``run`` does, logging the object state at every step and
        writing it into each file once it closes (``obs/extra``, as the experiment's episodes do),
        so that the clips recorded here train with the task's demos and a state policy."""
        from copilot.timing import PeriodicTimer
        from sim.experiment.episodes import _add_extra

        mirror: Any = None
        states: dict[int, FloatArray] = {}
        done = 0
        recorder.start()
        try:
            with PeriodicTimer(1.0 / recorder.cfg.rate_hz, phase=0.43) as timer:
                while True:
                    late = await timer.tick() - 1
                    if recorder.recording:
                        recorder.counters.missed += late
                    t = recorder.clock.now_ns()
                    if self.ready():
                        mirror = mirror or self._mirror()
                        states[t] = np.asarray(self.task.observed(mirror.refresh(), self.relative), dtype=np.float64)
                    recorder.step(t)
                    files = recorder.counters.files
                    for f in files[done:]:
                        await asyncio.to_thread(self._add_state, _add_extra, f, states)
                    done = len(files)
                    if not recorder.recording and len(states) > STATE_KEEP:
                        # Nothing open needs the old ones; the newest stay for a clip's pre-steps.
                        for k in sorted(states)[: -recorder.cfg.pre_steps - 100]:
                            del states[k]
        finally:
            await recorder.aclose()
            for f in recorder.counters.files[done:]:
                await asyncio.to_thread(self._add_state, _add_extra, f, states)

    def _add_state(self, add: Any, path: Any, states: dict[int, FloatArray]) -> None:
        try:
            add(path, states, self.extra_dim)
        except Exception as err:  # noqa: BLE001 - a file without its object state must say so, not stop the recorder
            self.state_errors.append(f"{path}: {type(err).__name__}: {err}")

    # ------------------------------------------------------------------ demonstrations
    async def play_demos(self, controller: Any, n: int, log: Any, recorder: Any = None) -> int:
        """The stand-in records ``n`` demonstrations (``copilot run --task NAME --demos N``): each
        from a new layout (the first: the scene's), resumed into TELEOP and recorded until the
        task is done and settled, or the task's time limit; a demo that did not finish is
        deleted. Stops the controller at the end; returns the demos kept."""
        from sim.experiment.episodes import _Goal

        c = controller
        await c.ticking()
        kept = 0
        for k in range(n):
            if k:
                await asyncio.to_thread(self.reset)
            await self._resume(c)
            mirror = self._mirror()
            goal = _Goal(self.task, mirror.data, self.rig.cfg.settle_s)
            before = len(recorder.counters.files) if recorder is not None else 0
            c.send(OperatorAction.RECORD_START, origin="demos")
            t0, limit = time.monotonic(), self.rig.cfg.demo_limit_s(self.task)
            done = False
            while not c.stopping.is_set() and time.monotonic() - t0 < limit:
                await asyncio.sleep(0.05)
                mirror.refresh()
                if goal.update(time.monotonic() - t0):
                    done = True
                    break
            c.send(OperatorAction.RECORD_STOP, origin="demos")
            took = time.monotonic() - t0
            if recorder is not None:
                await self._closed(recorder, before)
                if not done:
                    for f in recorder.counters.files[before:]:
                        await asyncio.to_thread(_unlink, f)
            kept += done
            log(f"demo {k + 1}/{n}: " + (f"done in {took:.1f} s" if done else f"not done in {limit:.0f} s: deleted"))
            if c.stopping.is_set():
                break
        log(f"demos: {kept} of {n} kept" + (f" under {recorder.root}" if recorder is not None else ""))
        c.stop()
        return kept

    @staticmethod
    async def _resume(c: Any, timeout_s: float = 10.0) -> None:
        """RESUME until TELEOP (a resume is refused while the start-up data is stale)."""
        from copilot.messages import Mode

        deadline = time.monotonic() + timeout_s
        while c.mode is not Mode.TELEOP:
            if time.monotonic() > deadline:
                raise ConfigError(f"task demos: the controller did not resume into TELEOP within {timeout_s:.0f} s")
            c.send(OperatorAction.RESUME, origin="demos")
            await asyncio.sleep(0.2)

    @staticmethod
    async def _closed(recorder: Any, before: int, timeout_s: float = 30.0) -> None:
        """Wait for the demo's file to close (the writer finishes it)."""
        deadline = time.monotonic() + timeout_s
        while len(recorder.counters.files) <= before and time.monotonic() < deadline and recorder.recording:
            await asyncio.sleep(0.05)
        while len(recorder.counters.files) <= before and time.monotonic() < deadline:
            await asyncio.sleep(0.05)


def _unlink(path: Any) -> None:
    from pathlib import Path

    Path(path).unlink(missing_ok=True)
