"""The simulated follower: any arm from its URDF, in MuJoCo, behind the :class:`Follower` interface.

In realtime mode the physics runs in a process of its own (:mod:`sim.physics_server`), stepping at
``1 / timestep`` on absolute deadlines with bounded catch-up, so that its Python bookkeeping never
competes with the control loop for the GIL. ``read`` copies the latest state snapshot out of
shared memory and ``command`` writes the latest command into it: a few microseconds each, without
locks or system calls, so the event loop never waits on the physics. Requests that need an answer
(``set_state``, ``ee_pose``, ``physics_stats``) are pipe round trips with timeouts; call their
``*_async`` forms from async code. If the physics process dies, ``read`` returns a state whose
``fault`` says so and the controller holds.

With ``realtime=False`` there is no process and no thread: :meth:`MujocoFollower.step` advances the
physics on the caller's thread (lockstep runs, fast experiments, tests), and :attr:`data` is the
live ``MjData``.

Both modes run the same :class:`sim.mujoco_physics.FollowerPhysics`: position servos, gravity
compensation, velocity feed-forward of the command stream, and a fault (NaN, any MuJoCo warning)
that stops the stepping until reconnect.

Cameras on this follower's scene: :class:`sim.mujoco_camera.MujocoCamera`.
"""

from __future__ import annotations

import asyncio
import math
import threading
from multiprocessing.process import BaseProcess
from typing import TYPE_CHECKING

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from copilot.child import start_off_loop
from copilot.clock import MONOTONIC, Clock
from copilot.devices import Follower
from copilot.errors import ConfigError, DeviceError
from copilot.geometry import Pose
from copilot.kinematics import RobotModel
from copilot.messages import FollowerCommand, FollowerState, vec
from copilot.realtime import RealtimeStatus, warn_refused
from sim.mujoco_physics import MAX_CATCHUP, FollowerPhysics
from sim.mujoco_scene import SceneConfig, SceneLayout
from sim.physics_server import PhysicsClient, ServerSpec
from sim.render_process import RenderProcess

if TYPE_CHECKING:
    from copilot.seqlock import BlockLayout

__all__ = ["MujocoFollower", "MAX_CATCHUP"]

FloatArray = NDArray[np.float64]


class MujocoFollower(Follower):
    """A follower arm simulated in MuJoCo.

    Args:
        robot: the follower's kinematic model (URDF, joints, limits, end-effector frame).
        scene: how the world and servos are built; default :class:`SceneConfig()`. In realtime
            mode it is pickled into the physics process (``extend`` must be a module-level object).
        q0: (n,) initial joint positions [rad]; default: the middle of the joint limits, moved to
            the nearest sampled configuration that does not touch the table if it does.
        realtime: step in a physics process at wall-clock rate; False: advance with :meth:`step`.
        clock: the time source of state stamps in non-realtime mode (a SimClock in lockstep
            runs). Realtime states are stamped by the physics process with ``time.monotonic_ns``.
        scheduling: the physics process's SCHED_FIFO request ("auto", "off", "required"; as
            ``[loops] realtime``, :mod:`copilot.realtime`); a refusal prints one warning line here.
        priority: its SCHED_FIFO priority [1-99].
        cpus: CPUs to pin the physics process's stepping thread to (CPU ids; empty: not pinned).

    Raises:
        ConfigError: ``q0`` does not hold ``robot.dof`` finite values, or a simulated clock was
            given with ``realtime=True``.

    Constructing builds nothing; :meth:`connect` builds the model (on a worker thread, or in the
    physics process). A script that uses ``realtime=True`` must guard its entry point with
    ``if __name__ == "__main__":`` (the physics process is started with "spawn").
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
        scheduling: str = "auto",
        priority: int = 50,
        cpus: tuple[int, ...] = (),
    ) -> None:
        super().__init__()
        if realtime and getattr(clock, "simulated", False):
            raise ConfigError(
                f"{self.name}: realtime=True steps at wall-clock rate and stamps states with the monotonic "
                "clock; a simulated clock needs realtime=False"
            )
        self.clock = clock
        self.robot = robot
        self.scene = scene or SceneConfig()
        self.dof = robot.dof
        self.joint_names = robot.joint_names
        self.realtime = realtime
        self._sched = (scheduling, priority, tuple(cpus))
        self._q0 = None if q0 is None else self._check_q(q0, "q0")
        self._physics: FollowerPhysics | None = None  # realtime=False
        self._client: PhysicsClient | None = None  # realtime=True
        self._state: FollowerState | None = None  # realtime=False: the latest published state
        self._render: RenderProcess | None = None
        self._render_lock = threading.Lock()

    # ------------------------------------------------------------------ public properties
    @property
    def model(self) -> mujoco.MjModel:
        """The compiled scene (read only; in realtime mode a copy of the physics process's)."""
        if self._physics is not None:
            return self._physics.model
        if self._client is not None and self._client.model is not None:
            return self._client.model
        raise DeviceError(f"{self.name}: no model before connect()")

    @property
    def data(self) -> mujoco.MjData:
        """The simulation state (``realtime=False`` only; read it between steps)."""
        if self.realtime:
            raise DeviceError(
                f"{self.name}: with realtime=True the simulation state lives in the physics process; "
                "use read(), ee_pose(), set_state() or qpos()"
            )
        if self._physics is None:
            raise DeviceError(f"{self.name}: no data before connect()")
        return self._physics.data

    @property
    def layout(self) -> SceneLayout:
        """Where the arm's joints and servos live in :attr:`model`."""
        if self._physics is not None:
            return self._physics.layout
        if self._client is not None and self._client.layout is not None:
            return self._client.layout
        raise DeviceError(f"{self.name}: no layout before connect()")

    @property
    def sim_time(self) -> float:
        """Simulated time since connect [s], as of the latest published state."""
        if self._physics is not None:
            return self._physics.sim_time
        if self._client is not None:
            return self._client.sim_time
        return 0.0

    @property
    def counters(self) -> dict[str, int]:
        """steps: physics steps run; overruns: timer periods missed; dropped_steps: missed steps
        not caught up (beyond ``MAX_CATCHUP`` per wake); faults: 1 once the simulation diverged
        or the physics process died. The last known values once closed."""
        if self._physics is not None:
            return self._physics.counters()
        if self._client is not None:
            return self._client.counters
        return {"steps": 0, "overruns": 0, "dropped_steps": 0, "faults": 0}

    @property
    def realtime_status(self) -> RealtimeStatus | None:
        """How the physics process's stepping thread is scheduled (realtime mode, once connected)."""
        return None if self._client is None else self._client.realtime

    @property
    def process(self) -> BaseProcess | None:
        """The physics process (a ``multiprocessing`` process; realtime mode, once connected)."""
        return None if self._client is None else self._client.process

    # ------------------------------------------------------------------------ Follower API
    async def _connect(self) -> None:
        if self.realtime:
            spec = ServerSpec(
                name=self.name,
                urdf=str(self.robot.urdf_path),
                ee_frame=self.robot.ee_frame,
                joint_names=tuple(self.joint_names),
                posture=tuple(float(v) for v in self.robot.posture),
                scene=self.scene,
                q0=None if self._q0 is None else tuple(float(v) for v in self._q0),
                realtime=self._sched[0],
                priority=self._sched[1],
                cpus=self._sched[2],
            )
            client = PhysicsClient(spec)
            await start_off_loop(client.start, client.shutdown_quietly)
            self._client = client
            if client.realtime is not None:
                warn_refused(client.realtime, f"{self.name}: physics process")
        else:
            self._physics = await asyncio.to_thread(
                FollowerPhysics, self.robot, self.scene, self._q0, self.clock.now_ns(), self.name
            )
            self._publish()

    async def _close(self) -> None:
        render, self._render = self._render, None
        errors: list[BaseException] = []
        if render is not None:
            try:
                await asyncio.to_thread(render.close)
            except DeviceError as err:
                errors.append(err)
        if self._client is not None:
            try:
                await asyncio.to_thread(self._client.close)
            except DeviceError as err:
                errors.append(err)
        if errors:
            raise errors[0]

    async def _read(self) -> FollowerState:
        if self._client is not None:
            return self._client.read()
        state = self._state
        assert state is not None  # published by _connect
        return state

    async def _command(self, cmd: FollowerCommand) -> None:
        q = np.asarray(cmd.q, dtype=np.float64)
        if q.shape != (self.dof,):
            raise DeviceError(
                f"{self.name}: command has {q.size} joint values, expected {self.dof} ({', '.join(self.joint_names)})"
            )
        if not (math.isfinite(float(q.sum())) and math.isfinite(cmd.gripper)):
            raise DeviceError(f"{self.name}: command is not finite: q={q}, gripper={cmd.gripper}")
        if self._client is not None:
            self._client.command(q, float(cmd.gripper), int(cmd.t_ns))
        else:
            physics = self._physics
            assert physics is not None
            physics.command(q, cmd.gripper, cmd.t_ns)

    # ------------------------------------------------------------------ non-realtime stepping
    def step(self, n: int = 1) -> FollowerState:
        """Advance the physics ``n`` steps with the latest command (``realtime=False`` only).

        Returns:
            the state published after the last step (it carries ``fault`` if the run diverged).
        """
        physics = self._require_stepping()
        with physics.lock:
            physics.step(int(n))
            self._publish()
        state = self._state
        assert state is not None
        return state

    async def advance(self, seconds: float) -> FollowerState:
        """Advance the physics by ``seconds`` of simulated time [s] on a worker thread."""
        self._require_stepping()
        return await asyncio.to_thread(self.step, max(0, round(seconds / self.scene.timestep)))

    def _require_stepping(self) -> FollowerPhysics:
        if self.realtime:
            raise DeviceError(f"{self.name}: step() is for realtime=False; the physics process steps this one")
        if not self._connected or self._physics is None:
            raise DeviceError(f"{self.name}: step() before connect()")
        return self._physics

    # ------------------------------------------------------------------- inspection, resets
    def ee_pose(self) -> Pose:
        """End-effector pose in the robot base frame from MuJoCo's kinematics at the current state.

        Realtime mode: a blocking round trip to the physics process (use :meth:`ee_pose_async`
        from async code).
        """
        if self._client is not None and self._connected:
            return self._client.ee_pose()
        physics = self._physics
        if physics is None or not self._connected:
            raise DeviceError(f"{self.name}: ee_pose() before connect()")
        with physics.lock:
            return physics.ee_pose()

    async def ee_pose_async(self) -> Pose:
        """:meth:`ee_pose`, off the event loop where it would block."""
        if self.realtime:
            return await asyncio.to_thread(self.ee_pose)
        return self.ee_pose()

    def set_state(self, q: ArrayLike, gripper: float | None = None) -> FollowerState:
        """Teleport the arm to ``q`` [rad] at rest and hold it there (for tests and resets).

        The servo targets become ``q`` (and ``gripper``, 0 open .. 1 closed, when given). Values are
        not checked for finiteness, so a test can inject a divergence. Realtime mode: a blocking
        round trip to the physics process (use :meth:`set_state_async` from async code).
        """
        if not self._connected:
            raise DeviceError(f"{self.name}: set_state() before connect()")
        qa = np.asarray(q, dtype=np.float64)
        if qa.shape != (self.dof,):
            raise DeviceError(f"{self.name}: set_state() got {qa.size} joint values, expected {self.dof}")
        if self._client is not None:
            return self._client.set_state(qa, gripper)
        physics = self._physics
        assert physics is not None
        with physics.lock:
            physics.set_state(qa, gripper, self.clock.now_ns())
            self._publish()
        state = self._state
        assert state is not None
        return state

    def set_objects(self, qpos: ArrayLike) -> None:
        """Put the scene's objects (a task's) where the whole-model ``qpos`` (nq,) says, at rest;
        the arm and gripper stay. Realtime mode: a blocking round trip to the physics process."""
        if not self._connected:
            raise DeviceError(f"{self.name}: set_objects() before connect()")
        if self._client is not None:
            self._client.set_objects(np.asarray(qpos, dtype=np.float64))
            return
        physics = self._physics
        assert physics is not None
        with physics.lock:
            physics.set_objects(qpos)
            self._publish()

    async def set_state_async(self, q: ArrayLike, gripper: float | None = None) -> FollowerState:
        """:meth:`set_state`, off the event loop where it would block."""
        if self.realtime:
            return await asyncio.to_thread(self.set_state, q, gripper)
        return self.set_state(q, gripper)

    def physics_stats(self) -> dict[str, float]:
        """The physics process's own loop figures (realtime mode; blocking round trip): rate
        since start [Hz], period p50/p99/max [ms], overruns, ticks, work p99 [ms], counters."""
        if self._client is None or not self._connected:
            raise DeviceError(f"{self.name}: physics_stats() needs a connected realtime follower")
        return self._client.stats()

    def qpos(self) -> tuple[int, float, FloatArray]:
        """(t_ns [ns], sim time [s], (nq,) qpos of the whole model) as of the latest step.

        The whole model's configuration, objects included, for renderers and task checks; realtime
        mode reads it from the state block (no round trip).
        """
        if not self._connected:
            raise DeviceError(f"{self.name}: qpos() before connect()")
        if self._client is not None:
            return self._client.qpos()
        physics, state = self._physics, self._state
        assert physics is not None and state is not None
        with physics.lock:
            return state.t_ns, physics.sim_time, physics.data.qpos.copy()

    # --------------------------------------------------------------------------- cameras
    def state_source(self) -> tuple[str, BlockLayout]:
        """The physics process's state block (name, layout), for another process that follows the
        simulation (the MuJoCo viewer of ``copilot tui --viewer``). Realtime mode, once connected.

        Raises:
            DeviceError: not a connected realtime follower.
        """
        client = self._client
        if client is None or not self._connected:
            raise DeviceError(f"{self.name}: the state block exists only for a connected realtime follower")
        return client.state_source()

    def render_process(self) -> RenderProcess:
        """The process that renders this follower's cameras (realtime mode), started on first use
        and closed with the follower. Blocking (a process start): call it off the event loop.

        Raises:
            DeviceError: not a connected realtime follower, or no OpenGL backend works.
        """

        with self._render_lock:
            client = self._client
            if client is None or not self._connected or client.model is None:
                raise DeviceError(f"{self.name}: cameras render in a process only for a connected realtime follower")
            if self._render is None or not self._render.alive:
                if self._render is not None:
                    self._render.close()
                rt = client.realtime
                render = RenderProcess(self.name, client.model, *client.state_source(), physics_realtime=bool(rt and rt.realtime))
                render.start()
                self._render = render
            return self._render

    # ----------------------------------------------------------------------------- internals
    def _check_q(self, q: ArrayLike, what: str) -> FloatArray:
        a = np.asarray(q, dtype=np.float64)
        if a.shape != (self.dof,) or not np.all(np.isfinite(a)):
            raise ConfigError(f"{self.name}: {what} must be {self.dof} finite joint values [rad], got {a}")
        return a

    def _publish(self) -> None:
        """Swap in a new immutable state snapshot (non-realtime; lock held or single-threaded)."""
        physics = self._physics
        assert physics is not None
        physics.check_finite()
        self._state = FollowerState(
            t_ns=self.clock.now_ns(),
            q=vec(physics.q),
            dq=vec(physics.dq),
            gripper=physics.gripper_state(),
            ee_force=None,
            fault=physics.fault,
        )
