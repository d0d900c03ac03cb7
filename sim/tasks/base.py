"""The task interface: objects around the follower, seeded resets, stage checks and an expert plan.

A :class:`Task` is handed to the scene builder as ``SceneConfig(extend=task)``: the builder calls it
with the follower's finished ``MjSpec`` and the task adds its objects (free bodies that can be
grasped) and fixtures (mocap bodies: bins, pegs, towers, which reset places without physics). Once
the scene is compiled, :meth:`Task.attach` resolves every name to an id and finds the gripper from
the scene layout (the bodies moved by the gripper joints), so nothing here knows a robot's name.

Then, on the live ``MjData``:

- :meth:`Task.reset` draws a :class:`Placement` per object and fixture from a seeded generator and
  puts them there (:meth:`Task.sample` alone gives the draw, for tests and logs);
- :meth:`Task.stages` says which of the two stages is achieved *now* (stage 1: the object is in
  the gripper and lifted; stage 2: the task's goal); an episode latches them;
- :meth:`Task.extra` is the object state vector a state-only policy sees (``obs/extra``);
- :meth:`Task.plan` is the expert's plan from the current state: the phase it is in and the
  waypoints that finish it. The scripted operator follows it, and its gating compares the policy
  with it.

Frames: the MuJoCo world frame is the follower's base frame; the table top is at
:attr:`Task.table_z`. The *TCP* (tool centre point) is the middle of the fingertips; the gripper's
*closing axis* is the line between them, and its *yaw* is that line's angle about the base z axis.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import ClassVar

import mujoco
import numpy as np
from numpy.typing import NDArray

from copilot.errors import ConfigError
from sim.mujoco_scene import ENV_COLLISION_BIT, ROBOT_COLLISION_BIT, SceneLayout

__all__ = [
    "FIXTURE_BIT",
    "Placement",
    "Waypoint",
    "Plan",
    "Gripper",
    "Region",
    "Task",
    "wrap_angle",
    "yaw_of",
    "quat_yaw",
    "add_open_box",
    "inside_box",
]

FloatArray = NDArray[np.float64]

# Fixtures (mocap bodies) collide with the robot and with objects but not with the table or each
# other: two immovable bodies in contact only cost the solver time.
FIXTURE_BIT = 4
_OBJECT = {"contype": ENV_COLLISION_BIT, "conaffinity": ENV_COLLISION_BIT | ROBOT_COLLISION_BIT | FIXTURE_BIT}
_FIXTURE = {"contype": FIXTURE_BIT, "conaffinity": ROBOT_COLLISION_BIT}


def wrap_angle(a: float, period: float = 2 * math.pi) -> float:
    """``a`` wrapped into [-period/2, period/2) [rad]."""
    return (a + 0.5 * period) % period - 0.5 * period


def quat_yaw(yaw: float) -> list[float]:
    """Quaternion (w, x, y, z) of a rotation by ``yaw`` about z [rad]."""
    return [math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)]


def yaw_of(xmat: FloatArray) -> float:
    """Yaw of a body's x axis about the world z axis [rad], from its (9,) or (3, 3) xmat."""
    m = np.asarray(xmat).reshape(3, 3)
    return math.atan2(m[1, 0], m[0, 0])


@dataclass(frozen=True, kw_only=True, slots=True)
class Placement:
    """Where a reset puts one object or fixture.

    Attributes:
        x, y: position on the table, follower base frame [m].
        yaw: rotation about the vertical [rad].
    """

    x: float
    y: float
    yaw: float = 0.0


@dataclass(frozen=True, kw_only=True, slots=True)
class Waypoint:
    """One step of the expert's plan.

    Attributes:
        target: (3,) where the controlled point must go, follower base frame [m].
        point: the controlled point: ``"tcp"`` (the fingertips) or the name of the body held in
            the gripper (placing is judged on the object, not on the fingers).
        yaw: target yaw of the gripper's closing axis [rad]; None keeps the current one.
        gripper: trigger while moving to and dwelling at this waypoint, 0 open .. 1 closed [-].
        alpha: the scale the operator uses for it [-] (2.0 transport, 0.5 alignment).
        tol: the waypoint is reached within this distance [m].
        dwell_s: time to stay once reached (a grip closing, an object settling) [s].
        label: what the step is ("above", "align", "close", "open", ...); gating uses "close"
            and "open" to see a grasp or a release coming.
    """

    target: FloatArray
    point: str = "tcp"
    yaw: float | None = None
    gripper: float = 0.0
    alpha: float = 2.0
    tol: float = 0.01
    dwell_s: float = 0.0
    label: str = ""

    def __post_init__(self) -> None:
        t = np.asarray(self.target, dtype=np.float64)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ConfigError(f"Waypoint.target must be 3 finite numbers [m], got {self.target!r}")
        if not (self.tol > 0 and self.alpha > 0 and self.dwell_s >= 0 and 0.0 <= self.gripper <= 1.0):
            raise ConfigError(f"Waypoint {self.label!r}: tol and alpha must be > 0, dwell_s >= 0, gripper in [0, 1]")
        object.__setattr__(self, "target", t)


@dataclass(frozen=True, kw_only=True, slots=True)
class Plan:
    """The expert's plan from the current state.

    Attributes:
        key: identifies the phase ("grasp:can", "place:can", "done"); the operator keeps its place
            in the waypoint list while the key stays the same.
        index: how many phases are complete (grasp 0, place 1, done 2; a task of several objects
            counts on); a rise means progress, a fall means something was lost.
        stage: the stage the phase belongs to (0: the grasp, 1: the rest).
        waypoints: what finishes the phase, in order (empty when done).
    """

    key: str
    index: int
    stage: int
    waypoints: tuple[Waypoint, ...] = ()

    @property
    def done(self) -> bool:
        return not self.waypoints


@dataclass(frozen=True, slots=True)
class Gripper:
    """The follower's gripper as the scene sees it.

    Attributes:
        ee_body: id of the end-effector body.
        fingers: ids of the bodies moved by the gripper joints (at least two).
        tcp: (3,) the fingertips' middle in the end-effector frame [m].
        closing_axis: (3,) unit vector between the fingertips in the end-effector frame.
        reach: how far the fingers reach beyond the TCP, away from the end effector [m]; the TCP
            must stay this high above the table.
        palm: how far the end effector's own geometry (the palm) stays behind the TCP [m]; an
            object grasped with its top more than this above the TCP hits the palm.
    """

    ee_body: int
    fingers: tuple[int, ...]
    tcp: FloatArray
    closing_axis: FloatArray
    reach: float
    palm: float


def _gripper_of(model: mujoco.MjModel, layout: SceneLayout) -> Gripper:
    """The fingers are the bodies of the gripper joints; their most distal geoms are the tips."""
    fingers = []
    for adr in layout.gripper_qpos_adr:
        jid = int(np.flatnonzero(model.jnt_qposadr == adr)[0])
        fingers.append(int(model.jnt_bodyid[jid]))
    fingers = sorted(set(fingers))
    if len(fingers) < 2:
        raise ConfigError(f"the tasks need a gripper with two moving fingers; this follower has {len(fingers)} gripper bodies")
    data = mujoco.MjData(model)
    data.qpos[layout.gripper_qpos_adr] = layout.gripper_open
    mujoco.mj_kinematics(model, data)
    b = layout.ee_body_id
    r_ee, p_ee = data.xmat[b].reshape(3, 3), data.xpos[b]
    tips = []
    for f in fingers:
        geoms = np.flatnonzero(model.geom_bodyid == f)
        if geoms.size == 0:
            raise ConfigError(f"gripper body {model.body(f).name!r} has no collision geometry")
        local = (data.geom_xpos[geoms] - p_ee) @ r_ee  # rows: geom centres in the ee frame
        tips.append(local[int(np.argmax(np.linalg.norm(local, axis=1)))])
    tips_a = np.array(tips)
    axis = tips_a[1] - tips_a[0]
    tcp = tips_a.mean(axis=0)
    approach = tcp / np.linalg.norm(tcp)  # from the end effector towards the fingertips
    reach = 0.0
    for f in fingers:
        for g in np.flatnonzero(model.geom_bodyid == f):
            centre = (data.geom_xpos[g] - p_ee) @ r_ee
            if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
                rot = r_ee.T @ data.geom_xmat[g].reshape(3, 3)
                extent = float(np.abs(rot.T @ approach) @ model.geom_size[g])
            else:
                extent = float(model.geom_rbound[g])  # conservative for any other shape
            reach = max(reach, float((centre - tcp) @ approach) + extent)
    palm = math.inf
    for g in np.flatnonzero(model.geom_bodyid == b):
        for v in _geom_points(model, data, g):
            palm = min(palm, float((tcp - (v - p_ee) @ r_ee) @ approach))
    if not math.isfinite(palm):
        palm = float(np.linalg.norm(tcp))  # no palm geometry: only the fingers can touch
    return Gripper(b, tuple(fingers), tcp, axis / np.linalg.norm(axis), reach, palm)


def _geom_points(model: mujoco.MjModel, data: mujoco.MjData, g: int | np.integer) -> FloatArray:
    """World points that bound geom ``g``: a mesh's vertices, a box's corners, else its centre
    pushed out by its bounding radius along each axis."""
    pos, rot = data.geom_xpos[g], data.geom_xmat[g].reshape(3, 3)
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
        mid = model.geom_dataid[g]
        a, n = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
        return pos + model.mesh_vert[a : a + n] @ rot.T
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
        return pos + (signs * model.geom_size[g]) @ rot.T
    r = float(model.geom_rbound[g])
    return pos + np.vstack([np.eye(3), -np.eye(3)]) * r


class Task(abc.ABC):
    """A manipulation task built around the follower.

    Subclasses set the class attributes, build their bodies in :meth:`build_objects` (declaring
    each free object with :meth:`add_object` and each fixture with :meth:`add_fixture`) and
    implement :meth:`sample`, :meth:`stages`, :meth:`extra` and :meth:`plan`.

    Attributes:
        name: registry name.
        stage_names: what stage 1 and stage 2 are.
        extra_names: one label per entry of :meth:`extra`.
        tracked: the bodies whose positions :meth:`extra` carries, in its order; with
            ``relative`` :meth:`observed` adds each one's position relative to the fingertips.
        stage_limits_s: (stage 1, stage 2) time a policy gets for each stage in an evaluation [s].
        demo_limit_s: longest a scripted demonstration may take before it counts as failed [s].
        workspace: the part of the table the task uses (property).
    """

    name: ClassVar[str] = "task"
    stage_names: ClassVar[tuple[str, str]] = ("grasp", "place")
    extra_names: ClassVar[tuple[str, ...]] = ()
    tracked: ClassVar[tuple[str, ...]] = ()
    stage_limits_s: ClassVar[tuple[float, float]] = (10.0, 10.0)
    demo_limit_s: ClassVar[float] = 30.0
    # Objects the expert can only pick up standing upright: one lying tipped over is beyond a
    # correction (a person resets the scene).
    upright: ClassVar[tuple[str, ...]] = ()

    @property
    def workspace(self) -> Region:
        """The part of the table where the task happens (objects, fixtures, goals) [m]: the rig
        centres the task workspace on it."""
        return Region(x=(0.4, 0.6), y=(-0.2, 0.2))

    def __init__(self) -> None:
        self.table_z = 0.0
        self._objects: dict[str, float] = {}  # free body -> height of its origin above the table [m]
        self._fixtures: dict[str, float] = {}  # mocap body -> the same
        self._model: mujoco.MjModel | None = None
        self._bodies: dict[str, int] = {}
        self._qpos_adr: dict[str, int] = {}
        self._qvel_adr: dict[str, int] = {}
        self._mocap: dict[str, int] = {}
        self._geom_body: NDArray[np.intp] = np.zeros(0, dtype=np.intp)
        self._preset: dict[str, Placement] | None = None
        self.gripper: Gripper | None = None
        self._finger_adr = np.zeros(0, dtype=np.intp)  # finger joints' qpos addresses, once attached
        self._finger_open = np.zeros(0)
        self._finger_span = np.zeros(0)

    def preset(self, layout: dict[str, Placement]) -> Task:
        """Build the scene with everything already at ``layout`` (the model's initial state).

        For a scene built where this process cannot reach its state (a follower's physics
        process): there :meth:`reset` cannot move the objects, so the layout goes into the model.
        """
        self._preset = dict(layout)
        return self

    # ------------------------------------------------------------------ building
    def __call__(self, spec: mujoco.MjSpec) -> None:
        """The ``SceneConfig.extend`` hook."""
        self.build(spec)

    def build(self, spec: mujoco.MjSpec) -> None:
        """Add the task's bodies to the follower's spec (on the table found in it)."""
        table = spec.geom("table")
        if table is None:
            raise ConfigError("the follower scene has no geom named 'table' to build the task on")
        self.table_z = float(table.pos[2] + table.size[2])
        self._objects.clear()
        self._fixtures.clear()
        # Torsional and rolling friction: a grasped cylinder or disk must not spin out of the
        # fingers about the contact normal, as it would with sliding friction alone.
        spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        spec.option.impratio = 10.0
        self.build_objects(spec)
        self._aim_agentview(spec)
        if self._preset is not None:
            for n, h in {**self._objects, **self._fixtures}.items():
                p = self._preset.get(n)
                if p is None:
                    raise ConfigError(f"task {self.name!r}: the preset layout lacks {n!r}")
                body = spec.body(n)
                body.pos = [p.x, p.y, self.table_z + h]
                body.quat = quat_yaw(p.yaw)

    def _aim_agentview(self, spec: mujoco.MjSpec) -> None:
        """Point the scene's agent-view camera at the task: the base scene frames the whole reach
        of the arm, where a tabletop task is a few pixels across."""
        cam = spec.camera("agentview")
        if cam is None:
            return
        ws = self.workspace
        cx, cy = 0.5 * (ws.x[0] + ws.x[1]), 0.5 * (ws.y[0] + ws.y[1])
        span = max(ws.x[1] - ws.x[0], ws.y[1] - ws.y[0])
        # In front of the table, to one side and above, like robomimic's agent view.
        eye = np.array([ws.x[1] + 0.45 * span + 0.15, cy + 0.25 * span, self.table_z + 0.55 * span + 0.2])
        target = np.array([cx, cy, self.table_z + 0.02])
        forward = (target - eye) / np.linalg.norm(target - eye)
        x = np.cross(forward, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.column_stack([x, np.cross(x, forward), -forward]).ravel())
        cam.pos, cam.quat = eye, quat

    @abc.abstractmethod
    def build_objects(self, spec: mujoco.MjSpec) -> None:
        """Add the bodies; use :meth:`add_object` and :meth:`add_fixture`."""

    def add_object(self, spec: mujoco.MjSpec, name: str, rest_height: float) -> mujoco.MjsBody:
        """A free body whose origin rests ``rest_height`` [m] above the table; add geoms to it
        with :meth:`object_geom`."""
        body = spec.worldbody.add_body(name=name, pos=[0.5, 0.0, self.table_z + rest_height])
        body.add_freejoint(name=f"{name}_free")
        self._objects[name] = rest_height
        return body

    def add_fixture(self, spec: mujoco.MjSpec, name: str, rest_height: float = 0.0) -> mujoco.MjsBody:
        """A mocap body (placed by reset, immovable by contact) at ``rest_height`` [m] above the table."""
        body = spec.worldbody.add_body(name=name, mocap=True, pos=[0.5, 0.0, self.table_z + rest_height])
        self._fixtures[name] = rest_height
        return body

    @staticmethod
    def object_geom(body: mujoco.MjsBody, **kw: object) -> mujoco.MjsGeom:
        """A geom of a graspable object (collides with the robot, the table, objects and fixtures)."""
        kw.setdefault("condim", 6)
        kw.setdefault("friction", [1.2, 0.02, 0.002])
        return body.add_geom(**_OBJECT, **kw)

    @staticmethod
    def fixture_geom(body: mujoco.MjsBody, **kw: object) -> mujoco.MjsGeom:
        """A geom of a fixture (collides with the robot and with objects)."""
        kw.setdefault("condim", 3)
        return body.add_geom(**_FIXTURE, **kw)

    @staticmethod
    def static_geom(spec: mujoco.MjSpec, **kw: object) -> mujoco.MjsGeom:
        """A geom fixed to the world that never moves (a peg): the fixture contact rules."""
        kw.setdefault("condim", 3)
        return spec.worldbody.add_geom(**_FIXTURE, **kw)

    # ------------------------------------------------------------------ binding
    def attach(self, model: mujoco.MjModel, layout: SceneLayout) -> Task:
        """Resolve the task's names in the compiled ``model``; returns self.

        Raises:
            ConfigError: the model was not built with this task, or the follower has no
                two-finger gripper.
        """
        names = list(self._objects) + list(self._fixtures)
        if not names:
            self._register_from(model)
            names = list(self._objects) + list(self._fixtures)
        bodies = {}
        for n in names:
            bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n)
            if bid < 0:
                raise ConfigError(f"task {self.name!r}: the model has no body {n!r}; was it built with this task?")
            bodies[n] = bid
        self._bodies = bodies
        for n in self._objects:
            jid = int(model.body_jntadr[bodies[n]])
            self._qpos_adr[n] = int(model.jnt_qposadr[jid])
            self._qvel_adr[n] = int(model.jnt_dofadr[jid])
        for n in self._fixtures:
            self._mocap[n] = int(model.body_mocapid[bodies[n]])
        self._geom_body = model.geom_bodyid.astype(np.intp).copy()
        self.gripper = _gripper_of(model, layout)
        self._finger_adr = np.asarray(layout.gripper_qpos_adr, dtype=np.intp)
        self._finger_open = np.asarray(layout.gripper_open, dtype=np.float64)
        self._finger_span = np.asarray(layout.gripper_closed, dtype=np.float64) - self._finger_open
        self._model = model
        self.on_attach(model)
        return self

    def _register_from(self, model: mujoco.MjModel) -> None:
        """Learn the task's bodies when the scene was built elsewhere (a copy of this task was
        pickled into the physics process): build them into a scratch spec on the model's table."""
        tid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table")
        if tid < 0:
            raise ConfigError(f"task {self.name!r}: the model has no table; was it built with SceneConfig(extend=task)?")
        top = float(model.geom_pos[tid][2] + model.geom_size[tid][2])
        scratch = mujoco.MjSpec()
        scratch.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[1.0, 1.0, 0.1], pos=[0.0, 0.0, top - 0.1])
        preset, self._preset = self._preset, None
        try:
            self.build(scratch)
        finally:
            self._preset = preset

    def on_attach(self, model: mujoco.MjModel) -> None:
        """Look up anything else the subclass needs (geom ids, sizes)."""

    def body(self, name: str) -> int:
        """Id of one of the task's bodies."""
        try:
            return self._bodies[name]
        except KeyError as err:
            raise ConfigError(f"task {self.name!r}: no body {name!r}; bodies: {', '.join(self._bodies)}") from err

    @property
    def objects(self) -> tuple[str, ...]:
        """Names of the free objects."""
        return tuple(self._objects)

    @property
    def fixtures(self) -> tuple[str, ...]:
        """Names of the fixtures."""
        return tuple(self._fixtures)

    # ------------------------------------------------------------------ resets
    @abc.abstractmethod
    def sample(self, rng: np.random.Generator) -> dict[str, Placement]:
        """A placement for every object and fixture, drawn from ``rng``."""

    def place(self, data: mujoco.MjData, layout: dict[str, Placement]) -> None:
        """Put every object and fixture where ``layout`` says, at rest, and recompute kinematics."""
        model = self._require()
        missing = (set(self._objects) | set(self._fixtures)) - set(layout)
        if missing:
            raise ConfigError(f"task {self.name!r}: placement lacks {', '.join(sorted(missing))}")
        for n, h in self._objects.items():
            p, a = layout[n], self._qpos_adr[n]
            data.qpos[a : a + 3] = [p.x, p.y, self.table_z + h]
            data.qpos[a + 3 : a + 7] = quat_yaw(p.yaw)
            v = self._qvel_adr[n]
            data.qvel[v : v + 6] = 0.0
        for n, h in self._fixtures.items():
            p, i = layout[n], self._mocap[n]
            data.mocap_pos[i] = [p.x, p.y, self.table_z + h]
            data.mocap_quat[i] = quat_yaw(p.yaw)
        mujoco.mj_forward(model, data)

    def reset(self, data: mujoco.MjData, rng: np.random.Generator) -> dict[str, Placement]:
        """Draw a placement and put everything there; returns the placement."""
        layout = self.sample(rng)
        self.place(data, layout)
        return layout

    # ------------------------------------------------------------------ what the task is
    @abc.abstractmethod
    def stages(self, data: mujoco.MjData) -> tuple[bool, bool]:
        """Whether stage 1 (the grasp) and stage 2 (the goal) hold in the current state."""

    @abc.abstractmethod
    def extra(self, data: mujoco.MjData) -> FloatArray:
        """The object state vector, ``len(extra_names)`` values (positions [m], angles as sin/cos)."""

    def observed_names(self, relative: bool) -> tuple[str, ...]:
        """One label per entry of :meth:`observed`."""
        rel = tuple(f"{b}_to_tcp_{k}" for b in self.tracked for k in "xyz") if relative else ()
        return self.extra_names + rel

    def observed(self, data: mujoco.MjData, relative: bool) -> FloatArray:
        """The object state a state policy sees: :meth:`extra`, then with ``relative`` each
        tracked body's position minus the fingertips' (world axes) [m].

        The relative part is what robomimic's low-dimensional observations add beside an
        object's pose (``<object>_to_robot0_eef_pos``): the way to the object, which a policy fed
        world positions alone must work out through the arm's kinematics from a few demos.
        """
        e = self.extra(data)
        if not relative:
            return e
        tcp = self.tcp(data)
        return np.concatenate([e, *(self.pos(data, b) - tcp for b in self.tracked)])

    @abc.abstractmethod
    def plan(self, data: mujoco.MjData) -> Plan:
        """The expert's phase and its remaining waypoints from the current state."""

    # ------------------------------------------------------------------ helpers on state
    def _require(self) -> mujoco.MjModel:
        if self._model is None or self.gripper is None:
            raise ConfigError(f"task {self.name!r}: attach(model, layout) first")
        return self._model

    def pos(self, data: mujoco.MjData, name: str) -> FloatArray:
        """World position of a task body [m] (a copy)."""
        return data.xpos[self.body(name)].copy()

    def yaw(self, data: mujoco.MjData, name: str) -> float:
        """Yaw of a task body about the vertical [rad]."""
        return yaw_of(data.xmat[self.body(name)])

    def tilt(self, data: mujoco.MjData, name: str) -> float:
        """Angle between a body's z axis and the vertical [rad] (a can that fell over: ~pi/2)."""
        return math.acos(min(1.0, max(-1.0, float(data.xmat[self.body(name)][8]))))

    def tcp(self, data: mujoco.MjData) -> FloatArray:
        """World position of the fingertips' middle [m]."""
        g = self.gripper
        assert g is not None, "attach() first"
        return data.xpos[g.ee_body] + data.xmat[g.ee_body].reshape(3, 3) @ g.tcp

    def lowest_tcp(self, margin: float = 0.003) -> float:
        """The lowest height of the TCP [m] at which the fingertips stay ``margin`` [m] above the table."""
        g = self.gripper
        assert g is not None, "attach() first"
        return self.table_z + g.reach + margin

    def grounded(self, data: mujoco.MjData, name: str) -> FloatArray:
        """A free object's position, with its height no more than where it rests on the table [m].

        Grasp targets are planned from it: once the fingers lift the object, the grasp (and the
        lift above it) must stay where they were, not rise with the object out of reach.
        """
        p = self.pos(data, name)
        p[2] = min(p[2], self.table_z + self._objects[name])
        return p

    def grasp_height(self, centre_z: float, top_z: float, margin: float = 0.004) -> float:
        """TCP height [m] for a grasp of an object whose centre and top are at these heights: at
        the centre, unless the palm would touch the top, and never with the fingertips on the table."""
        g = self.gripper
        assert g is not None, "attach() first"
        return max(centre_z, top_z - g.palm + margin, self.lowest_tcp())

    # ------------------------------------------------------------------ plan building blocks
    #: TCP height above the table for carrying things around [m].
    transit_height: ClassVar[float] = 0.15

    #: The expert's grasp: coarse approach to this far above the grasp [m] ...
    pick_above: ClassVar[float] = 0.045
    #: ... fine alignment this far above it [m] ...
    pick_align: ClassVar[float] = 0.02
    #: ... and the grasp phase is over once the object is carried this high [m].
    pick_rise: ClassVar[float] = 0.04

    def pick(self, x: float, y: float, z: float, *, yaw: float | None = None) -> tuple[Waypoint, ...]:
        """The expert's grasp at TCP position (x, y, z) [m]: over it at the transit height, above
        it coarsely (alpha 2.0), then align, descend, close and lift at alpha 0.5.

        Every centimetre moved at alpha 0.5 is two at the hand, and each alpha change re-anchors
        the map where the hand is: a fine descent that is not climbed back at the same alpha
        leaves the hand 1.5 times as far off, and a few of those walk it out of the leader's
        workspace. So the fine lift retraces the fine descent, and the phase ends there (see
        :meth:`carried`).
        """
        safe = max(self.table_z + self.transit_height, z + 0.06)
        up = self.pick_above
        return (
            Waypoint(target=np.array([x, y, safe]), yaw=yaw, alpha=2.0, tol=0.03, label="over"),
            Waypoint(target=np.array([x, y, z + up]), yaw=yaw, alpha=2.0, tol=0.012, label="above"),
            Waypoint(target=np.array([x, y, z + self.pick_align]), yaw=yaw, alpha=0.5, tol=0.004, label="align"),
            Waypoint(target=np.array([x, y, z]), yaw=yaw, alpha=0.5, tol=0.005, label="descend"),
            Waypoint(target=np.array([x, y, z]), gripper=1.0, alpha=0.5, tol=0.01, dwell_s=0.5, label="close"),
            Waypoint(target=np.array([x, y, z + up + 0.01]), gripper=1.0, alpha=0.5, tol=0.006, label="lift"),
        )

    def tipped(self, data: mujoco.MjData, max_tilt_rad: float = 0.8, rest_speed: float = 0.02) -> str | None:
        """The first of :attr:`upright` that lies tipped over: tilted more than ``max_tilt_rad``
        from upright, touched by no part of the arm and at rest (slower than ``rest_speed`` [m/s];
        a can leaning on the hand, or still falling back upright, is not yet), or None."""
        for name in self.upright:
            z = data.xmat[self.body(name)].reshape(3, 3)[2, 2]  # the body's z axis, vertical part
            if z >= math.cos(max_tilt_rad):
                continue
            v = self._qvel_adr[name]
            if float(np.linalg.norm(data.qvel[v : v + 3])) < rest_speed and not self.touching_robot(data, name):
                return name
        return None

    def fallen(self, data: mujoco.MjData, below_m: float = 0.05) -> str | None:
        """The first free object whose origin lies more than ``below_m`` [m] under the table's
        top (off the table: every task's goals are on it, so nothing brings it back), or None."""
        for name in self._objects:
            if data.xpos[self.body(name)][2] < self.table_z - below_m:
                return name
        return None

    def carried(self, data: mujoco.MjData, name: str) -> bool:
        """The object is in the gripper and as high as the expert's fine lift takes it."""
        return self.in_gripper(data, name) and self.height(data, name) >= self.pick_rise

    def put(
        self,
        obj: str,
        x: float,
        y: float,
        z: float,
        *,
        yaw: float | None = None,
        fine: float | None = None,
        clearance: float = 0.03,
        align: float | None = None,
    ) -> tuple[Waypoint, ...]:
        """The expert's placement of the held ``obj`` with its origin at (x, y, z) [m], then release.

        Args:
            obj: the body in the gripper (its position is what is steered).
            yaw: closing-axis yaw to turn to on the way [rad].
            fine: tolerance of an alignment at alpha 0.5 just above the goal [m]; None places
                coarsely, at alpha 2.0 throughout.
            clearance: how far above the goal the object arrives before going down [m].
            align: how far above the goal the fine alignment is made [m] (clear of the peg or
                pole the object goes onto); default half the clearance.
        """
        safe = max(self.table_z + self.transit_height, z + clearance + 0.04)
        alpha = 0.5 if fine is not None else 2.0
        wps = [
            Waypoint(target=np.array([x, y, safe]), point=obj, yaw=yaw, gripper=1.0, alpha=2.0, tol=0.03, label="over"),
            Waypoint(
                target=np.array([x, y, z + clearance]), point=obj, yaw=yaw, gripper=1.0, alpha=2.0, tol=0.012, label="above"
            ),
        ]
        if fine is not None:
            up = 0.5 * clearance if align is None else align
            wps.append(
                Waypoint(target=np.array([x, y, z + up]), point=obj, yaw=yaw, gripper=1.0, alpha=0.5, tol=fine, label="align")
            )
        wps += [
            Waypoint(target=np.array([x, y, z]), point=obj, yaw=yaw, gripper=1.0, alpha=alpha, tol=0.006, label="lower"),
            Waypoint(target=np.array([x, y, z]), point=obj, gripper=0.0, alpha=alpha, tol=0.03, dwell_s=0.4, label="open"),
            Waypoint(
                target=np.array([x, y, z + 0.03 + 0.05 * (fine is None)]), gripper=0.0, alpha=alpha, tol=0.01, label="retreat"
            ),
        ]
        return tuple(wps)

    def closing_yaw(self, data: mujoco.MjData) -> float:
        """Yaw of the gripper's closing axis about the vertical [rad]."""
        g = self.gripper
        assert g is not None, "attach() first"
        a = data.xmat[g.ee_body].reshape(3, 3) @ g.closing_axis
        return math.atan2(a[1], a[0])

    def closure(self, data: mujoco.MjData) -> float:
        """How closed the fingers are, 0 open .. 1 closed [-] (the mean over the finger joints)."""
        span = np.where(self._finger_span != 0.0, self._finger_span, 1.0)
        return float(np.clip(np.mean((data.qpos[self._finger_adr] - self._finger_open) / span), 0.0, 1.0))

    def touching_robot(self, data: mujoco.MjData, name: str) -> bool:
        """Whether any body of the arm (the tree the hand hangs from) touches the body ``name``."""
        g = self.gripper
        assert g is not None and self._model is not None, "attach() first"
        roots = self._model.body_rootid[self._touching(data, name)]
        return bool(np.any(roots == self._model.body_rootid[g.ee_body]))

    def touching_fingers(self, data: mujoco.MjData, name: str) -> int:
        """How many distinct fingers touch the body ``name`` now."""
        g = self.gripper
        assert g is not None, "attach() first"
        return len(set(self._touching(data, name).tolist()) & set(g.fingers))

    def _touching(self, data: mujoco.MjData, name: str) -> NDArray[np.intp]:
        """The bodies in contact with the body ``name`` now (one entry per contact)."""
        n = data.ncon
        if n == 0:
            return np.zeros(0, dtype=np.intp)
        pairs = self._geom_body[np.asarray(data.contact.geom[:n])]  # (n, 2) body ids
        b = self.body(name)
        other = np.where(pairs[:, 0] == b, pairs[:, 1], np.where(pairs[:, 1] == b, pairs[:, 0], -1))
        return other[other >= 0]

    def in_gripper(self, data: mujoco.MjData, name: str) -> bool:
        """The body is pinched between the fingers."""
        return self.touching_fingers(data, name) >= 2

    def height(self, data: mujoco.MjData, name: str) -> float:
        """How far a free object's origin is above where it rests on the table [m]."""
        return float(data.xpos[self.body(name)][2] - self.table_z - self._objects[name])

    def grasped_and_lifted(self, data: mujoco.MjData, name: str, lift: float) -> bool:
        """Stage 1 of every task: in the gripper and at least ``lift`` [m] above its rest height."""
        return self.in_gripper(data, name) and self.height(data, name) >= lift


@dataclass(frozen=True, kw_only=True)
class Region:
    """An axis-aligned rectangle on the table [m], for sampling placements."""

    x: tuple[float, float]
    y: tuple[float, float]

    def __post_init__(self) -> None:
        if not (self.x[1] >= self.x[0] and self.y[1] >= self.y[0]):
            raise ConfigError(f"Region: empty rectangle x={self.x} y={self.y}")

    def draw(self, rng: np.random.Generator) -> tuple[float, float]:
        return float(rng.uniform(*self.x)), float(rng.uniform(*self.y))

    def contains(self, x: float, y: float, tol: float = 1e-9) -> bool:
        return self.x[0] - tol <= x <= self.x[1] + tol and self.y[0] - tol <= y <= self.y[1] + tol


def add_open_box(
    task: Task, body: mujoco.MjsBody, *, inner: float, wall: float, height: float, floor: float, rgba: list[float]
) -> None:
    """A square container on ``body`` (a fixture): a floor and four walls.

    Args:
        inner: half-width of the inside [m].
        wall: wall thickness [m].
        height: wall height above the table [m].
        floor: floor thickness [m].
        rgba: colour.
    """
    task.fixture_geom(
        body,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[inner + wall, inner + wall, 0.5 * floor],
        pos=[0.0, 0.0, 0.5 * floor],
        rgba=rgba,
    )
    c = inner + 0.5 * wall
    for dx, dy, sx, sy in (
        (c, 0.0, 0.5 * wall, inner + wall),
        (-c, 0.0, 0.5 * wall, inner + wall),
        (0.0, c, inner, 0.5 * wall),
        (0.0, -c, inner, 0.5 * wall),
    ):
        task.fixture_geom(
            body, type=mujoco.mjtGeom.mjGEOM_BOX, size=[sx, sy, 0.5 * height], pos=[dx, dy, 0.5 * height], rgba=rgba
        )


def inside_box(p: FloatArray, centre: FloatArray, inner: float, margin: float, top: float) -> bool:
    """``p`` is within a container's inside (shrunk by ``margin``) horizontally and below ``top``."""
    return bool(abs(p[0] - centre[0]) <= inner - margin and abs(p[1] - centre[1]) <= inner - margin and p[2] <= top)
