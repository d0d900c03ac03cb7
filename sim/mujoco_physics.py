"""One MuJoCo simulation of a follower arm: scene, servo targets, stepping and fault detection.

:class:`FollowerPhysics` is the part of the simulated follower that owns ``MjModel`` and
``MjData``. :class:`sim.mujoco_follower.MujocoFollower` runs it on the caller's thread when
``realtime=False``, and the physics server process (:mod:`sim.physics_server`) runs the very same
code at wall-clock rate when ``realtime=True``, so both modes simulate identically.

The servos are MuJoCo position actuators (stiffness and damping from :class:`SceneConfig`); gravity
is compensated, as a real arm's controller does. The velocity of the command stream (successive
commands' ``t_ns``) is fed forward, as a joint position interface does: with pure damping a moving
target lags by ``kv / kp`` times its velocity.

A diverging simulation (NaN in the state, or any MuJoCo warning) sets :attr:`FollowerPhysics.fault`
and stops the stepping for good; the fault stays until the physics is rebuilt.

Thread safety: none of its own. Whoever steps takes :attr:`FollowerPhysics.lock`, and so does every
other method that touches ``data`` from another thread.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from copilot.errors import DeviceError
from copilot.geometry import Pose
from copilot.kinematics import RobotModel
from sim.mujoco_scene import SceneConfig, SceneLayout, build_follower_scene, scene_layout

__all__ = ["FollowerPhysics", "MAX_CATCHUP"]

FloatArray = NDArray[np.float64]

MAX_CATCHUP = 10  # most physics steps run in one wake of a realtime stepping loop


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


class FollowerPhysics:
    """The scene of one follower arm, built and set to its initial state.

    Args:
        robot: the follower's kinematic model (URDF, joints, limits, end-effector frame).
        scene: how the world and servos are built.
        q0: (n,) initial joint positions [rad], or None for a collision-free pose near the
            middle of the limits (see :meth:`default_q0`).
        t_ns: time stamp of the initial servo target [ns].
        name: the device name that prefixes fault messages.

    Raises:
        URDFError: the scene cannot be built from the URDF.
    """

    def __init__(
        self, robot: RobotModel, scene: SceneConfig, q0: FloatArray | None, t_ns: int, name: str = "mujoco_follower"
    ) -> None:
        self.robot, self.scene, self.name = robot, scene, name
        self.dof = robot.dof
        self.lock = threading.Lock()
        self.model: mujoco.MjModel = build_follower_scene(robot, scene)
        self.layout: SceneLayout = scene_layout(self.model, robot)
        self.data = mujoco.MjData(self.model)
        self._scratch = mujoco.MjData(self.model)  # kinematics off the stepping data
        self.fault: str | None = None
        self.steps = 0
        self.overruns = 0
        self.dropped = 0
        self._warnings_seen = 0
        self._warning_counts = np.zeros(len(self.data.warning), dtype=np.int64)
        self._warning_number = self.data.warning.number  # a view: read after every step
        vmax = robot.limits.velocity
        self._vmax = np.where(np.isfinite(vmax), vmax, np.inf)
        self._lead_gain = self.layout.servo_kv / self.layout.servo_kp
        # Gripper opening = (qpos - open) . inv_span / g, precomputed: it runs after every wake.
        span = self.layout.gripper_closed - self.layout.gripper_open
        self._inv_span = 1.0 / np.where(span != 0.0, span, 1.0)
        start = robot.limits.clip(q0 if q0 is not None else self.default_q0())
        data, layout = self.data, self.layout
        data.qpos[layout.qpos_adr] = start
        data.qpos[layout.gripper_qpos_adr] = layout.gripper_open
        self.target = self.make_target(start, 0.0, t_ns, None)
        self._apply_target(self.target)
        mujoco.mj_forward(self.model, data)
        self.check_finite()

    # ----------------------------------------------------------------------------- queries
    @property
    def sim_time(self) -> float:
        """Simulated time since the build [s]."""
        return float(self.data.time)

    @property
    def q(self) -> FloatArray:
        """(n,) arm joint positions [rad] (a copy)."""
        return self.data.qpos[self.layout.qpos_adr]

    @property
    def dq(self) -> FloatArray:
        """(n,) arm joint velocities [rad/s] (a copy)."""
        return self.data.qvel[self.layout.dof_adr]

    def counters(self) -> dict[str, int]:
        """steps: physics steps run; overruns: timer periods missed; dropped_steps: missed steps
        not caught up (beyond ``MAX_CATCHUP`` per wake); faults: 1 once the simulation diverged."""
        return {
            "steps": self.steps,
            "overruns": self.overruns,
            "dropped_steps": self.dropped,
            "faults": int(self.fault is not None),
        }

    def gripper_state(self) -> float:
        """Mean normalised opening of the gripper joints (0 open .. 1 closed); the command echo
        for an arm without gripper joints."""
        layout, command = self.layout, self.target.gripper
        n = layout.gripper_qpos_adr.size
        if n == 0:
            return command
        frac = self.data.qpos[layout.gripper_qpos_adr] - layout.gripper_open
        g = float(frac.dot(self._inv_span)) / n
        return min(1.0, max(0.0, g)) if math.isfinite(g) else command

    def ee_pose(self) -> Pose:
        """End-effector pose in the robot base frame from MuJoCo's kinematics (take the lock)."""
        scratch, b = self._scratch, self.layout.ee_body_id
        # On a private MjData: the kinematics must not write into the stepping data (whose xpos
        # lags its qpos by one step after mj_step anyway).
        scratch.qpos[:] = self.data.qpos
        mujoco.mj_kinematics(self.model, scratch)
        return Pose.of(scratch.xpos[b].copy(), scratch.xmat[b].reshape(3, 3).copy())

    def default_q0(self) -> FloatArray:
        """The posture, or the nearest of some samples around it that touches nothing.

        An arm's mid-range pose can reach into the table (a UR5 at zero lies flat on it); starting
        in penetration would throw the arm. Samples are drawn with a fixed seed.
        """
        model, probe, layout, robot = self.model, self._scratch, self.layout, self.robot
        posture = np.asarray(robot.posture, dtype=np.float64)
        rng = np.random.default_rng(0)
        candidates = [posture] + [
            robot.limits.clip(posture + rng.uniform(-r, r, self.dof)) for r in (0.1, 0.2, 0.4, 0.8) for _ in range(25)
        ]
        for q in candidates:
            probe.qpos[:] = model.qpos0
            probe.qpos[layout.qpos_adr] = q
            probe.qpos[layout.gripper_qpos_adr] = layout.gripper_open
            mujoco.mj_forward(model, probe)
            if not any(probe.contact.dist[: probe.ncon] < 0.0):
                return q
        return posture

    # ---------------------------------------------------------------------------- commands
    def gripper_ctrl(self, g: float) -> FloatArray:
        """Gripper servo targets for a command 0 open .. 1 closed."""
        layout = self.layout
        g = min(1.0, max(0.0, float(g)))
        return layout.gripper_open + g * (layout.gripper_closed - layout.gripper_open)

    def make_target(self, q: FloatArray, gripper: float, t_ns: int, prev: _Target | None) -> _Target:
        """The servo targets for a command: joint limits, then the velocity lead of the stream."""
        cfg = self.scene
        q = self.robot.limits.clip(q)
        lead = np.zeros(self.dof)
        lead_until = -math.inf
        if cfg.velocity_feedforward and prev is not None:
            dt = (t_ns - prev.t_ns) * 1e-9
            # Only a live stream is differentiated: a gap (a HOLD, a restart) gives no velocity.
            if 0.0 < dt <= cfg.feedforward_timeout:
                dq = np.clip((q - prev.q) / dt, -self._vmax, self._vmax)
                lead = dq * self._lead_gain
                lead_until = self.sim_time + cfg.feedforward_timeout
        g = min(1.0, max(0.0, float(gripper)))
        return _Target(
            ctrl=q + lead,
            ctrl_hold=q,
            lead_until=lead_until,
            gripper_ctrl=self.gripper_ctrl(g),
            gripper=g,
            q=q,
            t_ns=int(t_ns),
        )

    def command(self, q: FloatArray, gripper: float, t_ns: int) -> None:
        """Take a new command (already checked for shape and finiteness)."""
        self.target = self.make_target(q, gripper, t_ns, self.target)

    def _apply_target(self, tgt: _Target) -> None:
        data, layout = self.data, self.layout
        data.ctrl[layout.actuator_id] = tgt.ctrl if data.time < tgt.lead_until else tgt.ctrl_hold
        data.ctrl[layout.gripper_actuator_id] = tgt.gripper_ctrl

    # ---------------------------------------------------------------------------- stepping
    def step(self, n: int) -> None:
        """Run up to ``n`` steps with the latest target (lock held); stop at the first sign of
        divergence, and run none once diverged."""
        if self.fault is not None:
            return
        model, data = self.model, self.data
        for _ in range(n):
            self._apply_target(self.target)
            mujoco.mj_step(model, data)
            self.steps += 1
            if self._check_warnings():
                break
        self.check_finite()

    def set_state(self, q: ArrayLike, gripper: float | None, t_ns: int) -> None:
        """Teleport the arm to ``q`` [rad] at rest with servo targets ``q`` (lock held).

        Values are not checked for finiteness, so a test can inject a divergence.
        """
        qa = np.asarray(q, dtype=np.float64)
        model, data, layout = self.model, self.data, self.layout
        data.qpos[layout.qpos_adr] = qa
        data.qvel[:] = 0.0
        if gripper is not None:
            data.qpos[layout.gripper_qpos_adr] = self.gripper_ctrl(gripper)
        mujoco.mj_forward(model, data)
        if math.isfinite(float(qa.sum())):
            prev = self.target
            g = prev.gripper if gripper is None else float(gripper)
            self.target = self.make_target(qa, g, t_ns, None)
        self.check_finite()

    def set_objects(self, qpos: ArrayLike) -> None:
        """Put the scene's other bodies (a task's objects) where ``qpos`` (nq,) says, at rest;
        the arm and the gripper stay where they are (lock held)."""
        model, data, layout = self.model, self.data, self.layout
        qa = np.asarray(qpos, dtype=np.float64)
        if qa.shape != (model.nq,):
            raise DeviceError(f"{self.name}: set_objects() got {qa.size} qpos values, the model has {model.nq}")
        keep = np.zeros(model.nq, dtype=bool)
        keep[layout.qpos_adr] = True
        keep[layout.gripper_qpos_adr] = True
        data.qpos[~keep] = qa[~keep]
        data.qvel[:] = 0.0
        mujoco.mj_forward(model, data)
        self.check_finite()

    def check_finite(self) -> None:
        """Record a fault when the joint state (arm, gripper, objects) is not finite."""
        if self.fault is None:
            data = self.data
            if not math.isfinite(float(data.qpos.sum()) + float(data.qvel.sum())):
                self.fault = f"{self.name}: simulation diverged: non-finite joint state"

    def _check_warnings(self) -> bool:
        """Record a fault when MuJoCo raised a new warning (it resets a diverged state itself)."""
        counts = self._warning_number
        total = int(counts.sum())
        if total == self._warnings_seen:
            return False
        self._warnings_seen = total
        kind = int(np.argmax(counts > self._warning_counts))
        self._warning_counts = counts.copy()
        text = mujoco.mju_warningText(kind, int(self.data.warning.lastinfo[kind]))
        self.fault = f"{self.name}: simulation diverged: {mujoco.mjtWarning(kind).name}: {text}"
        return True
