"""The rig: one task's MuJoCo scene, the leader and follower models and the controller settings of every episode."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from copilot.config import CopilotConfig, LoopConfig
from copilot.errors import ConfigError
from copilot.geometry import Pose
from copilot.kinematics import RobotModel, reference_leader_urdf
from sim.experiment.config import FloatArray, RigConfig
from sim.mujoco_scene import SceneConfig
from sim.tasks import TASKS, make_task

__all__ = ["Rig"]


def _rotation_between(a: FloatArray, b: FloatArray) -> FloatArray:
    """The smallest rotation taking unit vector ``a`` onto unit vector ``b``."""
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-9:  # opposite: half a turn about any axis normal to a
        n = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        n /= np.linalg.norm(n)
        return 2 * np.outer(n, n) - np.eye(3)
    k = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + k + k @ k / (1 + c)


class Rig:
    """What every episode of one task shares: the robot models, the start pose, the configuration.

    Args:
        task: the task's name.
        cfg: the rig configuration.
        base: the controller configuration to start from (the follower's URDF and frames; the
            leader's home, the follower's home and the loop rates are the rig's).
    """

    def __init__(self, task: str, cfg: RigConfig | None = None, base: CopilotConfig | None = None) -> None:
        if task not in TASKS:
            raise ConfigError(f"unknown task {task!r}; known: {', '.join(TASKS)}")
        self.task = task
        self.cfg = cfg or RigConfig()
        base = base or CopilotConfig()
        self.follower_model = RobotModel(base.follower.urdf, base.follower.ee_frame)
        self.leader_model = RobotModel(base.leader.urdf or reference_leader_urdf(), base.leader.ee_frame)
        self.scene = SceneConfig(shadow_size=self.cfg.shadow_size)
        if abs(1.0 / self.cfg.control_hz - round(1.0 / self.cfg.control_hz / self.scene.timestep) * self.scene.timestep) > 1e-12:
            raise ConfigError(
                f"control_hz {self.cfg.control_hz}: its period must be whole physics steps of {self.scene.timestep} s"
            )
        self.start_q = self._start_pose(base)
        yaw = self.cfg.alignment_yaw if self.cfg.alignment_yaw is not None else self._alignment_yaw()
        c, s_ = math.cos(yaw), math.sin(yaw)
        alignment = ((c, -s_, 0.0), (s_, c, 0.0), (0.0, 0.0, 1.0))
        self.copilot = replace(
            base,
            map=replace(base.map, alignment=alignment),
            leader=replace(base.leader, home=tuple(self.cfg.leader_home)),
            follower=replace(base.follower, home=tuple(float(v) for v in self.start_q)),
            loops=LoopConfig(
                control_hz=self.cfg.control_hz,
                policy_hz=self.cfg.policy_hz,
                stats_hz=min(base.loops.stats_hz, self.cfg.control_hz),
            ),
        )

    def _alignment_yaw(self) -> float:
        """0, or a quarter turn when the task is longer forward than sideways and the leader
        reaches farther sideways than forward (around its home)."""
        ws = make_task(self.task).workspace
        if ws.x[1] - ws.x[0] <= ws.y[1] - ws.y[0]:
            return 0.0
        lm = self.leader_model
        home = np.asarray(self.cfg.leader_home, dtype=np.float64)
        c = lm.fk(home).position

        def reach(d: FloatArray) -> float:
            out = 0.0
            for k in range(1, 31):
                if not lm.ik_position(c + 0.01 * k * d, home).converged:
                    break
                out = 0.01 * k
            return out

        ex, ey = np.eye(3)[0], np.eye(3)[1]
        forward = min(reach(ex), reach(-ex))
        sideways = min(reach(ey), reach(-ey))
        # Leader +y onto follower +x: the hand's wider range runs along the task's longer side.
        return -math.pi / 2 if sideways > forward else 0.0

    def _start_pose(self, base: CopilotConfig) -> FloatArray:
        """Joints with the fingertips at ``start_tcp`` and the gripper pointing straight down."""
        from sim.mujoco_scene import build_follower_scene, scene_layout

        task = make_task(self.task)
        model = build_follower_scene(self.follower_model, replace(self.scene, extend=task))
        task.attach(model, scene_layout(model, self.follower_model))
        if self.cfg.start_tcp is None:
            ws = task.workspace
            self.start_tcp = (0.5 * (ws.x[0] + ws.x[1]), 0.5 * (ws.y[0] + ws.y[1]), self.cfg.start_height)
        else:
            x, y, z = self.cfg.start_tcp  # (x, y, height): a list from JSON becomes a tuple
            self.start_tcp = (x, y, z)
        g = task.gripper
        assert g is not None
        home = np.asarray(base.follower.home, dtype=np.float64)
        r0 = self.follower_model.fk(home).rotation
        approach = r0 @ (g.tcp / np.linalg.norm(g.tcp))
        r = _rotation_between(approach, np.array([0.0, 0.0, -1.0])) @ r0
        x, y, h = self.start_tcp
        ee = np.array([x, y, task.table_z + h]) - r @ g.tcp
        res = self.follower_model.ik(Pose.of(ee, r), home, restarts=8)
        if not res.converged:
            raise ConfigError(
                f"start_tcp {self.start_tcp}: the follower cannot reach it pointing down ({1000 * res.pos_err:.1f} mm off)"
            )
        return res.q

    @property
    def physics_steps(self) -> int:
        """Physics steps per control tick."""
        return int(round(1.0 / self.cfg.control_hz / self.scene.timestep))
