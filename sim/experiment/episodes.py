"""One episode in lockstep simulated time: a demonstration, a copilot rollout or an evaluation rollout."""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import h5py
import mujoco
import numpy as np

from copilot.clock import SimClock
from copilot.config import RecordingConfig
from copilot.controller import Controller
from copilot.errors import ConfigError, CopilotError, DeviceError
from copilot.messages import Mode, OperatorAction
from copilot.policy import Policy
from sim.experiment.config import FloatArray
from sim.experiment.rig import Rig
from sim.leader import SimLeader
from sim.operator import Gate, GateConfig, ScriptedOperator, Takeover
from sim.tasks import make_task
from sim.tasks.base import Plan, Task

__all__ = ["Decided", "EpisodeResult", "collect_demo", "run_rollout", "run_rollouts"]


@dataclass(frozen=True, kw_only=True)
class EpisodeResult:
    """One episode.

    Attributes:
        kind: "demo", "eval" or "copilot".
        seed: its seed.
        stage1: stage 1 achieved (in an evaluation: by the policy, in time).
        stage2: stage 2 achieved (in an evaluation: by the policy, in time, after a reset if stage
            1 failed).
        done: the task was complete at the end (by whoever).
        sim_s: simulated duration [s].
        operator_s: time the operator was in control [s].
        takeovers: the interventions, in order.
        files: recorded files (demos, clips).
        wall_s: wall time of the episode [s]; of rollouts run side by side (:func:`run_rollouts`),
            its share of theirs, by simulated time.
        notes: what else happened (a failed reset, a fault).
        profile: where ``wall_s`` went [s]: "physics" (MuJoCo steps), "render" (the cameras),
            "record" (the recorder's samples), "inference" (the policy's model runs) and "rest"
            (the controller, the operator, set-up); empty where the episode is not in lockstep.
    """

    kind: str
    seed: int
    stage1: bool
    stage2: bool
    done: bool
    sim_s: float
    operator_s: float
    takeovers: tuple[Takeover, ...] = ()
    files: tuple[str, ...] = ()
    wall_s: float = 0.0
    notes: str = ""
    profile: dict[str, float] = field(default_factory=dict)

    @property
    def total(self) -> bool:
        """Both stages by the policy alone."""
        return self.stage1 and self.stage2

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["takeovers"] = [asdict(t) for t in self.takeovers]
        return d


def _operator_for(
    rig: Rig,
    task: Task,
    data: mujoco.MjData,
    controller: Callable[[], Controller | None],
    seed: int,
    *,
    planner: Callable[[mujoco.MjData], Plan] | None = None,
    refresh: Callable[[], object] | None = None,
) -> ScriptedOperator:
    """The scripted operator of an episode: it presses keys through, and watches the gripper
    command of, the controller that ``controller()`` returns (built after the operator)."""
    cfg = rig.copilot

    def send(action: OperatorAction, value: float | None) -> None:
        c = controller()
        assert c is not None, "the operator acts before the controller exists"
        c.send(action, value, origin="operator")

    def gripper_cmd() -> float:
        c = controller()
        cmd = c.bus.follower_command.latest() if c is not None else None
        return float(cmd.gripper) if cmd is not None else 0.0

    return ScriptedOperator(
        task,
        data,
        send,
        alignment=np.asarray(cfg.map.alignment),
        gripper_cmd=gripper_cmd,
        alpha=cfg.map.alpha,
        config=rig.cfg.hand,
        rng=np.random.default_rng([seed, 7]),
        planner=planner,
        refresh=refresh,
    )


class _Episode:
    """One episode's world: scene, devices, operator, controller, recorder and cameras."""

    def __init__(
        self,
        rig: Rig,
        seed: int,
        *,
        policy: Policy | None,
        root: Path | None,
        planner: Callable[[mujoco.MjData], Plan] | None = None,
    ) -> None:
        from sim.mujoco_follower import MujocoFollower

        self.rig, self.seed = rig, seed
        self.clock = SimClock(start_ns=0)
        self.task: Task = make_task(rig.task)
        self.follower = MujocoFollower(
            rig.follower_model, scene=replace(rig.scene, extend=self.task), q0=rig.start_q, realtime=False, clock=self.clock
        )
        self.policy = policy
        self.root = root
        self.planner = planner
        self.extras: dict[int, FloatArray] = {}
        self.t_s = 0.0
        self._tick = 0
        self._record_every = max(1, int(round(rig.cfg.control_hz / rig.cfg.record_hz)))
        self._decide_every = max(1, int(round(rig.cfg.control_hz / rig.cfg.hand.decision_hz)))
        self.logic: Callable[[float], None] = lambda t: None
        self.cameras: list[Any] = []
        self.recorder: Any = None
        self.parts = {"physics": 0.0, "render": 0.0, "record": 0.0}  # wall time [s], see EpisodeResult.profile
        self._inferred_s = _inference_s(policy)

    async def setup(self) -> None:
        rig, cfg = self.rig, self.rig.copilot
        await self.follower.connect()
        data = self.follower.data
        self.task.attach(self.follower.model, self.follower.layout)
        self.layout = self.task.reset(data, np.random.default_rng(rig.cfg.layout_seed_for(self.seed)))
        # The operator is built before the controller it commands: it reaches it through this slot.
        self._controller: Controller | None = None
        self.operator = _operator_for(rig, self.task, data, lambda: self._controller, self.seed, planner=self.planner)
        leader = SimLeader(self.rig.leader_model, self.operator, np.asarray(cfg.leader.home, dtype=np.float64), clock=self.clock)
        policy = self.policy
        if policy is None:
            from policy.replay import ReplayPolicy

            policy = ReplayPolicy()
        controller = Controller(
            cfg,
            leader=leader,
            follower=self.follower,
            leader_model=rig.leader_model,
            follower_model=rig.follower_model,
            policy=policy,
            clock=self.clock,
            stats_window=1000,
        )
        self.controller: Controller = controller
        self._controller = controller
        self.gate = Gate(self.operator, self.operator.send, rig.cfg.gate)
        # The object state only where the run lets the policy see it (never in an image run).
        extra = (lambda: self.task.observed(data, rig.cfg.relative_state)) if rig.cfg.object_state else None
        policy.attach(controller.bus if rig.cfg.cameras else None, extra=extra)
        if rig.cfg.cameras:
            from sim.mujoco_camera import MujocoCamera

            w, h = rig.cfg.image_size
            self.cameras = [MujocoCamera(self.follower, name, width=w, height=h) for name in rig.cfg.cameras]
            for cam in self.cameras:
                await cam.connect()
        if self.root is not None:
            from copilot.recording.episode import CameraSpec
            from copilot.recording.recorder import Recorder

            rec = RecordingConfig(dir=str(self.root), task=rig.task, rate_hz=rig.cfg.record_hz, pre_steps=rig.cfg.pre_steps)
            specs = [CameraSpec(name=c.name, width=c.width, height=c.height) for c in self.cameras]
            self.recorder = Recorder(
                controller.bus,
                rec,
                follower_model=rig.follower_model,
                leader_model=rig.leader_model,
                cameras=specs,
                clock=self.clock,
                root=self.root,
                sim=True,
                session_id=f"{rig.task}-{self.seed}",
            )
            self.recorder.start()

    async def _advance(self, dt: float) -> None:
        t0 = time.perf_counter()
        self.follower.step(self.rig.physics_steps)
        self.parts["physics"] += time.perf_counter() - t0
        self._tick += 1
        self.t_s = self._tick / self.rig.cfg.control_hz
        if self._tick % self._record_every == 0 and (self.cameras or self.recorder is not None):
            await self._sample()
        if self._tick % self._decide_every == 0:
            self.logic(self.t_s)

    async def _sample(self) -> None:
        t_ns = self.clock.now_ns()
        if self.cameras:
            t0 = time.perf_counter()
            for cam in self.cameras:
                self.controller.bus.camera.publish(await cam.read())
            self.parts["render"] += time.perf_counter() - t0
        if self.recorder is not None:
            t1 = time.perf_counter()
            if self.rig.cfg.object_state:
                self.extras[t_ns] = self.task.observed(self.follower.data, self.rig.cfg.relative_state)
            self.recorder.step(t_ns)
            self.parts["record"] += time.perf_counter() - t1

    def profile(self, wall_s: float) -> dict[str, float]:
        """Where the episode's ``wall_s`` went (``EpisodeResult.profile``)."""
        parts = dict(self.parts, inference=_inference_s(self.policy) - self._inferred_s)
        return {k: round(v, 4) for k, v in parts.items()} | {"rest": round(wall_s - sum(parts.values()), 4)}

    async def run(self, horizon_s: float) -> None:
        await self.controller.run_lockstep(horizon_s, self._advance)

    async def finish(self) -> tuple[str, ...]:
        """Close the recorder and cameras; returns the files written, with ``obs/extra`` added
        where the run records the object state."""
        for cam in self.cameras:
            await cam.close()
        if self.recorder is None:
            return ()
        await self.recorder.aclose()
        files = tuple(str(p) for p in self.recorder.counters.files)
        if self.rig.cfg.object_state:
            for f in files:
                _add_extra(Path(f), self.extras, len(self.task.observed_names(self.rig.cfg.relative_state)))
        return files

    def stop(self) -> None:
        self.controller.stop()


def _inference_s(policy: Policy | None) -> float:
    """The policy's model time so far [s] (a learned policy counts it; others take none)."""
    return float(getattr(policy, "inference_s", 0.0))


def _add_extra(path: Path, extras: dict[int, FloatArray], k: int) -> None:
    """Write ``obs/extra`` (N, k) into a closed episode file, matched to its steps by ``time_ns``.

    The recorder samples the bus, where the simulation's object state has no topic; the episode
    logs the state at each recording step and adds it here. The file is marked incomplete while
    it is edited, so a crash in between cannot leave a whole-looking file with half an edit.
    """
    with h5py.File(path, "r+") as h:
        t = np.asarray(h["time_ns"])
        missing = [int(x) for x in t if int(x) not in extras]
        if missing:
            raise CopilotError(f"{path}: no object state logged for {len(missing)} of its steps (first at {missing[0]} ns)")
        rows = np.array([extras[int(x)] for x in t], dtype=np.float64).reshape(len(t), k)
        complete = bool(h.attrs.get("complete", True))
        h.attrs["complete"] = False
        h.flush()
        if "obs/extra" in h:
            del h["obs/extra"]
        h.create_dataset(
            "obs/extra", data=rows, chunks=(max(1, min(256, len(t))), max(1, k)) if len(t) else None, fletcher32=bool(len(t))
        )
        h.attrs["complete"] = complete
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class _Goal:
    """Latches the task's stages and says when the goal has held for ``settle_s``."""

    def __init__(self, task: Task, data: mujoco.MjData, settle_s: float) -> None:
        self.task, self.data, self.settle_s = task, data, settle_s
        self.stage1 = False
        self._since: float | None = None

    def update(self, t_s: float) -> bool:
        s1, s2 = self.task.stages(self.data)
        self.stage1 |= s1
        if not s2:
            self._since = None
            return False
        if self._since is None:
            self._since = t_s
        return t_s - self._since >= self.settle_s


class Decided:
    """Says when an evaluation stage's outcome can no longer change, by a rule that is the same
    for every policy (``RigConfig.end_decided``; written down in docs/experiment.md):

    - a free object lies off the table (:meth:`Task.fallen`): every goal is on the table and
      nothing puts it back; the rest of the episode is decided (a failure);
    - an object the task needs upright lies tipped over (:meth:`Task.tipped`): the gate's own
      rule, the operator gives it up ("a person resets the scene"); the rest of the episode too;
    - the fingertips have moved slower than the gate's ``idle_speed`` for its ``idle_s`` (the
      copilot gate's stall rule): this stage.

    Call :meth:`restart` when the policy is given a stage, :meth:`update` at each decision.
    """

    def __init__(self, task: Task, data: mujoco.MjData, gate: GateConfig) -> None:
        self.task, self.data = task, data
        self.idle_s, self.idle_speed = gate.idle_s, gate.idle_speed
        self._moving_s = 0.0
        self._last: tuple[float, FloatArray] | None = None

    def restart(self, t_s: float) -> None:
        """A stage begins with the policy in control at ``t_s`` [s]."""
        self._moving_s, self._last = t_s, None

    def scene(self) -> str | None:
        """Why the rest of the episode is decided (an object off the table or tipped), or None."""
        name = self.task.fallen(self.data)
        if name is not None:
            return f"the {name} fell off the table"
        name = self.task.tipped(self.data)
        return f"the {name} tipped over" if name is not None else None

    def update(self, t_s: float) -> tuple[str, bool] | None:
        """(why, whether the rest of the episode is decided) once this stage's outcome is, else None."""
        why = self.scene()
        if why is not None:
            return why, True
        tcp = self.task.tcp(self.data)
        if self._last is not None and t_s > self._last[0]:
            if float(np.linalg.norm(tcp - self._last[1])) / (t_s - self._last[0]) > self.idle_speed:
                self._moving_s = t_s
        self._last = (t_s, tcp.copy())
        if t_s - self._moving_s > self.idle_s:
            return f"the fingertips idle for {t_s - self._moving_s:.1f} s", False
        return None


def _remove(files: Iterable[str]) -> None:
    for f in files:
        try:
            Path(f).unlink()
        except OSError:
            pass


async def _demo(rig: Rig, seed: int, root: Path | None) -> EpisodeResult:
    t0 = time.perf_counter()
    ep = _Episode(rig, seed, policy=None, root=root)
    await ep.setup()
    goal = _Goal(ep.task, ep.follower.data, rig.cfg.settle_s)
    out: dict[str, Any] = {"done": False}

    def logic(t: float) -> None:
        if not ep.operator.driving:
            ep.operator.engage()
            ep.controller.send(OperatorAction.RESUME, origin="operator")
            if ep.recorder is not None:
                ep.recorder.start_demo()
        if goal.update(t):
            out["done"] = True
            if ep.recorder is not None:
                ep.recorder.stop_demo("goal reached")
            ep.stop()

    ep.logic = logic
    await ep.run(rig.cfg.demo_limit_s(ep.task))
    files = await ep.finish()
    if not out["done"]:
        _remove(files)  # a failed demonstration is thrown away, as a person would
        files = ()
    wall = time.perf_counter() - t0
    return EpisodeResult(
        kind="demo",
        seed=seed,
        stage1=goal.stage1,
        stage2=out["done"],
        done=out["done"],
        sim_s=ep.t_s,
        operator_s=ep.t_s,
        files=files,
        wall_s=wall,
        profile=ep.profile(wall),
    )


def collect_demo(rig: Rig, seed: int, root: str | Path | None = None, *, leader: str = "sim") -> EpisodeResult:
    """One scripted demonstration through the leader, recorded under ``root`` (kept if it succeeds).

    ``leader`` "sim": the simulated leader in lockstep simulated time; "emulated": the serial
    driver against the firmware emulator on a pseudo-terminal, with the follower's physics in its
    own process, in real time (the path of a person's demonstration, byte for byte).
    """
    out = Path(root) if root is not None else None
    if leader == "sim":
        return asyncio.run(_demo(rig, seed, out))
    if leader == "emulated":
        return asyncio.run(_demo_realtime(rig, seed, out))
    raise ConfigError(f"leader: must be sim or emulated, got {leader!r}")


class _Mirror:
    """A copy of a realtime follower's scene state for the task's checks (one per thread that
    looks: MuJoCo data is not to be shared between threads)."""

    def __init__(self, follower: Any) -> None:
        self.follower = follower
        self.model = follower.model
        self.data = mujoco.MjData(self.model)

    def refresh(self) -> mujoco.MjData:
        """The latest state; the previous one while the physics process is mid-write (a torn
        snapshot on a busy machine), so that a person's look never fails."""
        try:
            _, _, qpos = self.follower.qpos()
        except DeviceError:
            if not self.follower.connected:
                raise
            return self.data
        self.data.qpos[:] = qpos
        mujoco.mj_forward(self.model, self.data)
        return self.data


async def _demo_realtime(rig: Rig, seed: int, root: Path | None) -> EpisodeResult:
    from copilot.clock import MONOTONIC
    from copilot.recording.recorder import Recorder
    from policy.replay import ReplayPolicy
    from sim.emulators.emulated_leader import emulated_leader
    from sim.mujoco_follower import MujocoFollower

    t0 = time.perf_counter()
    cfg = rig.copilot
    task = make_task(rig.task)
    task.preset(task.sample(np.random.default_rng(rig.cfg.layout_seed_for(seed))))  # the scene is built in the physics process
    follower = MujocoFollower(rig.follower_model, scene=replace(rig.scene, extend=task), q0=rig.start_q, realtime=True)
    await follower.connect()
    task.attach(follower.model, follower.layout)
    eyes, ours = _Mirror(follower), _Mirror(follower)  # the operator looks from the emulator's thread
    ref: dict[str, Controller] = {}
    op = _operator_for(rig, task, eyes.data, lambda: ref.get("c"), seed, refresh=eyes.refresh)
    leader = emulated_leader(cfg, rig.leader_model, operator=op, seed=seed)
    controller = ref["c"] = Controller(
        cfg,
        leader=leader,
        follower=follower,
        leader_model=rig.leader_model,
        follower_model=rig.follower_model,
        policy=ReplayPolicy(),
        clock=MONOTONIC,
    )
    recorder = None
    if root is not None:
        rec = RecordingConfig(dir=str(root), task=rig.task, rate_hz=rig.cfg.record_hz, pre_steps=rig.cfg.pre_steps)
        recorder = Recorder(
            controller.bus,
            rec,
            follower_model=rig.follower_model,
            leader_model=rig.leader_model,
            clock=MONOTONIC,
            root=root,
            sim=True,
            session_id=f"{rig.task}-{seed}-emulated",
        )
        recorder.start()
    goal = _Goal(task, ours.data, rig.cfg.settle_s)
    extras: dict[int, FloatArray] = {}
    out: dict[str, Any] = {"done": False, "t_s": 0.0, "resumed": 0.0}

    async def logic() -> None:
        from copilot.timing import PeriodicTimer

        start = time.monotonic()
        with PeriodicTimer(1.0 / rig.cfg.record_hz) as timer:
            while not controller.stopping.is_set():
                await timer.tick()
                if controller.stopping.is_set():
                    break  # the controller is shutting down: the follower may be closed already
                t_ns = MONOTONIC.now_ns()
                t_s = time.monotonic() - start
                data = ours.refresh()
                if not op.driving and controller.bus.leader_state.latest() is not None:
                    op.engage()
                    controller.send(OperatorAction.RESUME, origin="operator")
                    if recorder is not None:
                        recorder.start_demo()
                elif op.driving and controller.mode is Mode.HOLD and t_s - out["resumed"] > 0.5:
                    # A stall of the busy machine tripped the watchdog: the person sees the
                    # follower stop and resumes, as the console's resume key does.
                    controller.send(OperatorAction.RESUME, origin="operator")
                    out["resumed"] = t_s
                if recorder is not None:
                    if rig.cfg.object_state:
                        extras[t_ns] = task.observed(data, rig.cfg.relative_state)
                    recorder.step(t_ns)
                out["t_s"] = t_s
                if goal.update(t_s):
                    out["done"] = True
                    if recorder is not None:
                        recorder.stop_demo("goal reached")
                    controller.stop()

    runner = asyncio.create_task(logic())
    # The episode's logic failing must end the run, not leave the controller going on alone.
    runner.add_done_callback(lambda t: controller.stop() if not t.cancelled() and t.exception() else None)
    try:
        await controller.run(rig.cfg.demo_limit_s(task))
    finally:
        runner.cancel()
        (err,) = await asyncio.gather(runner, return_exceptions=True)
    if isinstance(err, BaseException) and not isinstance(err, asyncio.CancelledError):
        raise err
    files: tuple[str, ...] = ()
    if recorder is not None:
        await recorder.aclose()
        files = tuple(str(p) for p in recorder.counters.files)
        if rig.cfg.object_state:
            for f in files:
                _add_extra(Path(f), extras, len(task.observed_names(rig.cfg.relative_state)))
    if not out["done"]:
        _remove(files)
        files = ()
    holds = [r for r, _ in controller.metrics.holds if r != "shutdown"]
    return EpisodeResult(
        kind="demo",
        seed=seed,
        stage1=goal.stage1,
        stage2=out["done"],
        done=out["done"],
        sim_s=out["t_s"],
        operator_s=out["t_s"],
        files=files,
        wall_s=time.perf_counter() - t0,
        notes="; ".join(holds),
    )


async def _rollout(rig: Rig, policy: Policy, seed: int, mode: str, root: Path | None) -> EpisodeResult:
    t0 = time.perf_counter()
    ep = _Episode(rig, seed, policy=policy, root=root)
    await ep.setup()
    task, gate, op = ep.task, ep.gate, ep.operator
    goal = _Goal(task, ep.follower.data, rig.cfg.settle_s)
    t1, t2 = rig.cfg.stage_limits(task)
    st: dict[str, Any] = {"phase": "start", "s1": False, "s2": False, "t2": 0.0, "done": False, "notes": ""}
    reset_limit = rig.cfg.demo_limit_s(task)
    decided = Decided(task, ep.follower.data, rig.cfg.gate) if rig.cfg.end_decided and mode == "eval" else None

    def note(why: str) -> None:
        st["notes"] = f"{st['notes']}; {why}" if st["notes"] else why

    def end(why: str) -> None:
        note(why)
        ep.stop()

    def logic(t: float) -> None:
        if st["phase"] == "start":
            ep.controller.send(OperatorAction.RESUME, origin="experiment")
            ep.controller.send(OperatorAction.HAND_BACK, origin="experiment")
            gate.start(t)
            st["phase"] = "s1" if mode == "eval" else "copilot"
            if decided is not None:
                decided.restart(t)
            return
        reached = goal.update(t)
        if mode == "copilot":
            gate.update(t)
            if reached:
                st["done"] = True
                ep.stop()
            elif gate.gave_up_s is not None:
                st["notes"] = f"the operator gave up and reset the scene: {gate.gave_up_why}"
                ep.stop()
            return
        if st["phase"] == "s1":
            verdict = decided.update(t) if decided is not None and not (goal.stage1 or reached) else None
            if goal.stage1 or reached:
                st["s1"], st["phase"], st["t2"] = True, "s2", t
                if decided is not None:
                    decided.restart(t)
            elif verdict is not None and verdict[1]:
                return end(f"decided in stage 1: {verdict[0]}")
            elif t >= t1 or verdict is not None:
                # The paper's protocol: a failed stage 1 is put right by the operator, and stage 2
                # is still scored from there.
                op.perceive(t)
                why = "stage 1 failed" if verdict is None else f"stage 1 decided ({verdict[0]})"
                gate.take_over(t, f"{why}: reset to the start of stage 2")
                st["phase"], st["t_reset"] = "reset", t
                if verdict is not None:
                    note(f"decided in stage 1: {verdict[0]}")
        elif st["phase"] == "reset":
            gate.update(t)
            if not op.driving:
                st["phase"], st["t2"] = "s2", t
                if decided is not None:
                    decided.restart(t)
            elif t - st["t_reset"] > reset_limit:
                end("the operator could not reset stage 1")
            elif decided is not None and gate.gave_up_s is not None:
                # The operator gave the reset up (the gate's rule): it ends as it would at the limit.
                return end(f"decided in the reset: the operator gave it up ({gate.gave_up_why})")
        if st["phase"] == "s2":
            verdict = decided.update(t) if decided is not None and not reached else None
            if reached:
                st["s2"], st["done"] = True, True
                ep.stop()
            elif t - st["t2"] >= t2:
                ep.stop()
            elif verdict is not None:
                end(f"decided in stage 2: {verdict[0]}")

    ep.logic = logic
    horizon = t1 + t2 + reset_limit + 1.0 if mode == "eval" else t1 + t2 + 2 * reset_limit
    await ep.run(horizon)
    files = await ep.finish()
    if gate.gave_up_mid_takeover and files and "clips" in Path(files[-1]).parts:
        # The clip of the takeover given up shows a failed mend, not a correction: not training data.
        _remove(files[-1:])
        files = files[:-1]
    done = st["done"] or goal.update(ep.t_s)
    if mode == "copilot":
        st["s1"], st["s2"] = goal.stage1, done
    wall = time.perf_counter() - t0
    return EpisodeResult(
        kind=mode,
        seed=seed,
        stage1=st["s1"],
        stage2=st["s2"],
        done=done,
        sim_s=ep.t_s,
        operator_s=gate.operator_time_s(ep.t_s),
        takeovers=tuple(gate.takeovers),
        files=files,
        wall_s=wall,
        notes=st["notes"],
        profile=ep.profile(wall),
    )


def run_rollout(rig: Rig, policy: Policy, seed: int, *, mode: str = "eval", root: str | Path | None = None) -> EpisodeResult:
    """One policy rollout: ``mode`` "eval" (per-stage scoring with the stage-1 reset) or "copilot"
    (the operator gates and corrects; takeover clips are recorded under ``root``)."""
    if mode not in ("eval", "copilot"):
        raise ConfigError(f"mode: must be eval or copilot, got {mode!r}")
    return asyncio.run(_rollout(rig, policy, seed, mode, Path(root) if root is not None else None))


def run_rollouts(rig: Rig, policies: Sequence[Policy], seeds: Sequence[int], *, mode: str = "eval") -> list[EpisodeResult]:
    """Rollouts side by side in one event loop, rollout ``i`` of ``policies[i]`` on ``seeds[i]``,
    each closed as it ends (evaluation rollouts: ``mode`` "eval", no recording): the episodes of
    :func:`run_rollout` one after the other, since a lockstep rollout depends only on its seed
    and its policy; policies that share a batched model (:class:`policy.batch.BatchedModel`)
    answer their queries in one forward pass.

    Each result's ``wall_s`` is its share of the whole's wall time, by simulated time (its
    physics and model time are its own), so that wall profiles still sum to the wall time.
    """
    if mode != "eval":  # a copilot rollout records its clips: one after the other (run_rollout)
        raise ConfigError(f"run_rollouts: evaluation rollouts only, got mode {mode!r}")
    if len(policies) != len(seeds):
        raise ConfigError(f"run_rollouts: {len(policies)} policies for {len(seeds)} seeds")
    t0 = time.perf_counter()
    results = asyncio.run(_side_by_side(rig, policies, seeds, mode))
    wall, sim = time.perf_counter() - t0, sum(r.sim_s for r in results)
    out = []
    for r in results:
        share = wall * r.sim_s / sim if sim > 0 else wall / len(results)
        parts = {k: v for k, v in r.profile.items() if k != "rest"}
        out.append(replace(r, wall_s=share, profile=parts | {"rest": round(share - sum(parts.values()), 4)}))
    return out


async def _side_by_side(rig: Rig, policies: Sequence[Policy], seeds: Sequence[int], mode: str) -> list[EpisodeResult]:
    async def one(policy: Policy, seed: int) -> EpisodeResult:
        try:
            return await _rollout(rig, policy, seed, mode, None)
        finally:
            policy.close()  # a shared model's batches stop waiting for this rollout

    return list(await asyncio.gather(*(one(p, s) for p, s in zip(policies, seeds, strict=True))))
