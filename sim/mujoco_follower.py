"""The simulated follower: any arm from its URDF, in MuJoCo, behind the :class:`Follower` interface.

In realtime mode a physics thread steps the simulation at ``1 / timestep`` on absolute deadlines
(:class:`copilot.timing.PeriodicTimer`), catches up missed steps (at most ``MAX_CATCHUP`` per wake)
so that simulated time tracks wall time, and publishes an immutable :class:`FollowerState` after
every wake. ``read`` and ``command`` only swap references, so the event loop never waits on the
physics. With ``realtime=False`` there is no thread: :meth:`MujocoFollower.step` advances the
physics on the caller's thread, for fast experiments and tests.

The servos are MuJoCo position actuators (stiffness and damping from :class:`SceneConfig`); gravity
is compensated, as a real arm's controller does. The velocity of the command stream (successive
commands' ``t_ns``) is fed forward, as a joint position interface does: with pure damping a moving
target lags by ``kv / kp`` times its velocity.

A diverging simulation (NaN in the state, or any MuJoCo warning) is reported in the state's
``fault`` and stops the stepping; the controller then holds. The fault stays until reconnect.

Thread safety: the physics thread (or, without it, ``step``) is the only writer of ``data`` while
stepping; every other method that touches ``data`` takes the same lock.
"""

from __future__ import annotations

import asyncio
import math
import threading
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from copilot.devices import Follower
from copilot.errors import ConfigError, DeviceError
from copilot.geometry import Pose
from copilot.kinematics import RobotModel
from copilot.clock import MONOTONIC, Clock
from copilot.messages import FollowerCommand, FollowerState, vec
from copilot.timing import PeriodicTimer
from sim.mujoco_scene import SceneConfig, SceneLayout, build_follower_scene, scene_layout

__all__ = ["MujocoFollower", "MAX_CATCHUP"]

FloatArray = NDArray[np.float64]

MAX_CATCHUP = 10  # most physics steps run in one wake of the realtime thread
_JOIN_TIMEOUT_S = 2.0


@dataclass(frozen=True, slots=True)
class _Target:
    """What the servos are driven to, prepared once per command (swapped in atomically).

    Attributes:
        ctrl: (n,) arm servo targets with the velocity lead [rad].
        ctrl_hold: (n,) arm servo targets without it [rad].
        lead_until: simulated time after which the lead expires [s].
        gripper_ctrl: (g,) gripper servo targets [rad or m].
        gripper: the gripper command, 0 open .. 1 closed [-].
        q: (n,) the commanded joint positions [rad].
        t_ns: the command's time stamp [ns].
    """

    ctrl: FloatArray
    ctrl_hold: FloatArray
    lead_until: float
    gripper_ctrl: FloatArray
    gripper: float
    q: FloatArray
    t_ns: int


class MujocoFollower(Follower):
    """A follower arm simulated in MuJoCo.

    Args:
        robot: the follower's kinematic model (URDF, joints, limits, end-effector frame).
        scene: how the world and servos are built; default :class:`SceneConfig()`.
        q0: (n,) initial joint positions [rad]; default: the middle of the joint limits, moved to
            the nearest sampled configuration that does not touch the table if it does.
        realtime: run a physics thread at wall-clock rate; False: advance with :meth:`step`.

    Raises:
        ConfigError: ``q0`` does not hold ``robot.dof`` finite values.

    Constructing builds nothing; :meth:`connect` builds the model on a worker thread.
    """

    name = "mujoco_follower"

    def __init__(
        self,
        robot: RobotModel,
        *,
        scene: SceneConfig | None = None,
        q0: ArrayLike | None = None,
        realtime: bool = True,
        clock: Clock = MONOTONIC,
    ) -> None:
        super().__init__()
        self.clock = clock
        self.robot = robot
        self.scene = scene or SceneConfig()
        self.dof = robot.dof
        self.joint_names = robot.joint_names
        self.realtime = realtime
        self._q0 = None if q0 is None else self._check_q(q0, "q0")
        self._lock = threading.Lock()
        self._model: mujoco.MjModel | None = None
        self._data: mujoco.MjData | None = None
        self._scratch: mujoco.MjData | None = None
        self._layout: SceneLayout | None = None
        self._state: FollowerState | None = None
        self._target: _Target | None = None
        self._fault: str | None = None
        self._sim_time = 0.0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._steps = 0
        self._overruns = 0
        self._dropped = 0
        self._warnings_seen = 0
        self._warning_counts = np.zeros(0, dtype=np.int64)

    # ------------------------------------------------------------------ public properties
    @property
    def model(self) -> mujoco.MjModel:
        """The compiled scene (read only)."""
        if self._model is None:
            raise DeviceError(f"{self.name}: no model before connect()")
        return self._model

    @property
    def data(self) -> mujoco.MjData:
        """The simulation state (read only; take care, the physics thread writes it)."""
        if self._data is None:
            raise DeviceError(f"{self.name}: no data before connect()")
        return self._data

    @property
    def layout(self) -> SceneLayout:
        """Where the arm's joints and servos live in :attr:`model`."""
        if self._layout is None:
            raise DeviceError(f"{self.name}: no layout before connect()")
        return self._layout

    @property
    def sim_time(self) -> float:
        """Simulated time since connect [s], as of the latest published state."""
        return self._sim_time

    @property
    def counters(self) -> dict[str, int]:
        """steps: physics steps run; overruns: timer periods missed; dropped_steps: missed steps
        not caught up (beyond ``MAX_CATCHUP`` per wake); faults: 1 once the simulation diverged."""
        return {
            "steps": self._steps,
            "overruns": self._overruns,
            "dropped_steps": self._dropped,
            "faults": int(self._fault is not None),
        }

    @property
    def thread(self) -> threading.Thread | None:
        """The physics thread (realtime mode, while connected)."""
        return self._thread

    # ------------------------------------------------------------------------ Follower API
    async def _connect(self) -> None:
        await asyncio.to_thread(self._build)
        if self.realtime:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name=f"{self.name}-physics", daemon=True)
            self._thread.start()

    async def _close(self) -> None:
        thread, self._thread = self._thread, None
        self._stop.set()
        if thread is not None:
            await asyncio.to_thread(thread.join, _JOIN_TIMEOUT_S)
            if thread.is_alive():
                raise DeviceError(f"{self.name}: physics thread did not stop within {_JOIN_TIMEOUT_S} s")

    async def _read(self) -> FollowerState:
        state = self._state
        assert state is not None  # published by _build before connect returns
        return state

    async def _command(self, cmd: FollowerCommand) -> None:
        q = np.asarray(cmd.q, dtype=np.float64)
        if q.shape != (self.dof,):
            raise DeviceError(
                f"{self.name}: command has {q.size} joint values, expected {self.dof} ({', '.join(self.joint_names)})"
            )
        if not (math.isfinite(float(q.sum())) and math.isfinite(cmd.gripper)):
            raise DeviceError(f"{self.name}: command is not finite: q={q}, gripper={cmd.gripper}")
        self._target = self._make_target(q, cmd.gripper, cmd.t_ns, self._target)

    # ------------------------------------------------------------------ non-realtime stepping
    def step(self, n: int = 1) -> FollowerState:
        """Advance the physics ``n`` steps with the latest command (``realtime=False`` only).

        Returns:
            the state published after the last step (it carries ``fault`` if the run diverged).
        """
        self._require_stepping()
        with self._lock:
            self._step_locked(int(n))
        state = self._state
        assert state is not None
        return state

    async def advance(self, seconds: float) -> FollowerState:
        """Advance the physics by ``seconds`` of simulated time [s] on a worker thread."""
        self._require_stepping()
        return await asyncio.to_thread(self.step, max(0, round(seconds / self.scene.timestep)))

    def _require_stepping(self) -> None:
        if not self._connected or self._data is None:
            raise DeviceError(f"{self.name}: step() before connect()")
        if self.realtime:
            raise DeviceError(f"{self.name}: step() is for realtime=False; the physics thread steps this one")

    # ------------------------------------------------------------------- inspection, resets
    def ee_pose(self) -> Pose:
        """End-effector pose in the robot base frame from MuJoCo's kinematics at the current state."""
        model, scratch, layout = self.model, self._scratch, self.layout
        assert scratch is not None
        b = layout.ee_body_id
        with self._lock:
            # On a private MjData: the kinematics must not write into the physics thread's data
            # (whose xpos lags its qpos by one step after mj_step anyway).
            scratch.qpos[:] = self.data.qpos
            mujoco.mj_kinematics(model, scratch)
            return Pose.of(scratch.xpos[b].copy(), scratch.xmat[b].reshape(3, 3).copy())

    def set_state(self, q: ArrayLike, gripper: float | None = None) -> FollowerState:
        """Teleport the arm to ``q`` [rad] at rest and hold it there (for tests and resets).

        The servo targets become ``q`` (and ``gripper``, 0 open .. 1 closed, when given). Values are
        not checked for finiteness, so a test can inject a divergence.
        """
        if not self._connected or self._data is None:
            raise DeviceError(f"{self.name}: set_state() before connect()")
        qa = np.asarray(q, dtype=np.float64)
        if qa.shape != (self.dof,):
            raise DeviceError(f"{self.name}: set_state() got {qa.size} joint values, expected {self.dof}")
        model, data, layout = self.model, self._data, self.layout
        with self._lock:
            data.qpos[layout.qpos_adr] = qa
            data.qvel[:] = 0.0
            if gripper is not None:
                data.qpos[layout.gripper_qpos_adr] = self._gripper_ctrl(gripper)
            mujoco.mj_forward(model, data)
            if math.isfinite(float(qa.sum())):
                prev = self._target
                g = prev.gripper if gripper is None and prev is not None else float(gripper or 0.0)
                self._target = self._make_target(qa, g, self.clock.now_ns(), None)
            self._publish()
        state = self._state
        assert state is not None
        return state

    # ----------------------------------------------------------------------------- internals
    def _check_q(self, q: ArrayLike, what: str) -> FloatArray:
        a = np.asarray(q, dtype=np.float64)
        if a.shape != (self.dof,) or not np.all(np.isfinite(a)):
            raise ConfigError(f"{self.name}: {what} must be {self.dof} finite joint values [rad], got {a}")
        return a

    def _gripper_ctrl(self, g: float) -> FloatArray:
        layout = self.layout
        g = min(1.0, max(0.0, float(g)))
        return layout.gripper_open + g * (layout.gripper_closed - layout.gripper_open)

    def _make_target(self, q: FloatArray, gripper: float, t_ns: int, prev: _Target | None) -> _Target:
        layout, cfg = self.layout, self.scene
        q = self.robot.limits.clip(q)
        lead = np.zeros(self.dof)
        lead_until = -math.inf
        if cfg.velocity_feedforward and prev is not None:
            dt = (t_ns - prev.t_ns) * 1e-9
            # Only a live stream is differentiated: a gap (a HOLD, a restart) gives no velocity.
            if 0.0 < dt <= cfg.feedforward_timeout:
                vmax = np.where(np.isfinite(self.robot.limits.velocity), self.robot.limits.velocity, np.inf)
                dq = np.clip((q - prev.q) / dt, -vmax, vmax)
                lead = dq * (layout.servo_kv / layout.servo_kp)
                lead_until = self._sim_time + cfg.feedforward_timeout
        g = min(1.0, max(0.0, float(gripper)))
        return _Target(
            ctrl=q + lead, ctrl_hold=q, lead_until=lead_until, gripper_ctrl=self._gripper_ctrl(g),
            gripper=g, q=q, t_ns=int(t_ns),
        )

    def _build(self) -> None:
        """Build the scene and set the initial state (runs on a worker thread)."""
        model = build_follower_scene(self.robot, self.scene)
        layout = scene_layout(model, self.robot)
        data = mujoco.MjData(model)
        self._model, self._data, self._scratch, self._layout = model, data, mujoco.MjData(model), layout
        self._fault, self._steps, self._overruns, self._dropped = None, 0, 0, 0
        self._warnings_seen = 0
        self._warning_counts = np.zeros(len(data.warning), dtype=np.int64)
        q0 = self._q0 if self._q0 is not None else self._default_q0()
        q0 = self.robot.limits.clip(q0)
        with self._lock:
            data.qpos[layout.qpos_adr] = q0
            data.qpos[layout.gripper_qpos_adr] = layout.gripper_open
            self._target = self._make_target(q0, 0.0, self.clock.now_ns(), None)
            self._apply_target(self._target)
            mujoco.mj_forward(model, data)
            self._publish()

    def _default_q0(self) -> FloatArray:
        """The middle of the limits, or the nearest of some samples around it that touches nothing.

        An arm's mid-range pose can reach into the table (a UR5 at zero lies flat on it); starting
        in penetration would throw the arm. Samples are drawn with a fixed seed.
        """
        model, probe, layout = self.model, self._scratch, self.layout
        assert probe is not None
        posture = np.asarray(self.robot.posture, dtype=np.float64)
        rng = np.random.default_rng(0)
        candidates = [posture] + [
            self.robot.limits.clip(posture + rng.uniform(-r, r, self.dof))
            for r in (0.1, 0.2, 0.4, 0.8) for _ in range(25)
        ]
        for q in candidates:
            probe.qpos[:] = model.qpos0
            probe.qpos[layout.qpos_adr] = q
            probe.qpos[layout.gripper_qpos_adr] = layout.gripper_open
            mujoco.mj_forward(model, probe)
            if not any(probe.contact.dist[: probe.ncon] < 0.0):
                return q
        return posture

    def _apply_target(self, tgt: _Target) -> None:
        data, layout = self._data, self._layout
        assert data is not None and layout is not None
        data.ctrl[layout.actuator_id] = tgt.ctrl if data.time < tgt.lead_until else tgt.ctrl_hold
        data.ctrl[layout.gripper_actuator_id] = tgt.gripper_ctrl

    def _step_locked(self, n: int) -> None:
        """Run up to ``n`` steps (lock held); stop at the first sign of divergence."""
        model, data = self._model, self._data
        assert model is not None and data is not None
        if self._fault is not None:
            return
        for _ in range(n):
            tgt = self._target
            assert tgt is not None
            self._apply_target(tgt)
            mujoco.mj_step(model, data)
            self._steps += 1
            if self._check_warnings():
                break
        self._publish()

    def _check_warnings(self) -> bool:
        """Record a fault when MuJoCo raised a new warning (it resets a diverged state itself)."""
        data = self._data
        assert data is not None
        counts = data.warning.number
        if int(counts.sum()) == self._warnings_seen:
            return False
        self._warnings_seen = int(counts.sum())
        kind = int(np.argmax(counts > self._warning_counts))
        self._warning_counts = counts.copy()
        text = mujoco.mju_warningText(kind, int(data.warning.lastinfo[kind]))
        self._fault = f"{self.name}: simulation diverged: {mujoco.mjtWarning(kind).name}: {text}"
        return True

    def _publish(self) -> None:
        """Swap in a new immutable state snapshot (lock held)."""
        data, layout, tgt = self._data, self._layout, self._target
        assert data is not None and layout is not None and tgt is not None
        q = data.qpos[layout.qpos_adr]
        dq = data.qvel[layout.dof_adr]
        if self._fault is None and not math.isfinite(float(q.sum() + dq.sum())):
            self._fault = f"{self.name}: simulation diverged: non-finite joint state"
        self._sim_time = float(data.time)
        self._state = FollowerState(
            t_ns=self.clock.now_ns(), q=vec(q), dq=vec(dq), gripper=self._gripper_state(tgt.gripper),
            ee_force=None, fault=self._fault,
        )

    def _gripper_state(self, command: float) -> float:
        """Mean normalised opening of the gripper joints (0 open .. 1 closed); the command echo
        for an arm without gripper joints."""
        data, layout = self._data, self._layout
        assert data is not None and layout is not None
        if layout.gripper_qpos_adr.size == 0:
            return command
        span = layout.gripper_closed - layout.gripper_open
        frac = (data.qpos[layout.gripper_qpos_adr] - layout.gripper_open) / np.where(span != 0.0, span, 1.0)
        g = float(np.mean(frac))
        return min(1.0, max(0.0, g)) if math.isfinite(g) else command

    def _run(self) -> None:
        """The physics thread: step on absolute deadlines, catch up missed steps (bounded)."""
        # Half a period off the control loop's grid: the two threads then never wake together
        # and queue for the GIL behind each other.
        timer = PeriodicTimer(self.scene.timestep, phase=0.5)
        try:
            while not self._stop.is_set():
                elapsed = timer.wait()
                if self._stop.is_set():
                    break
                self._overruns += elapsed - 1
                n = min(elapsed, MAX_CATCHUP)
                self._dropped += elapsed - n
                with self._lock:
                    self._step_locked(n)
                if self._fault is not None:
                    break  # the state carries the fault; the controller will HOLD
        except Exception as err:  # noqa: BLE001 - a dying thread must leave a fault, not silence
            self._fault = f"{self.name}: physics thread failed: {err!r}"
            with self._lock:
                self._publish()
        finally:
            timer.close()
