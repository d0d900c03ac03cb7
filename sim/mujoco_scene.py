"""A MuJoCo scene for any follower arm, built from its URDF alone.

The URDF is read with ``xml.etree``: mesh filenames are resolved to absolute paths, visual elements
are dropped (MuJoCo cannot load the ``.dae`` files most URDFs use for visuals; the collision meshes
render instead), and MuJoCo's URDF importer is told to keep every link as a body (so the
end-effector link and the fixed-joint frames exist in the model). The spec is then edited with the
MjSpec API: floor, table, lights, cameras, gravity compensation, armature and one position servo per
joint.

Nothing here depends on a robot's name: gains, armature, table size and camera placement come from
the URDF's effort limits and the arm's reach (sampled with Pinocchio FK).

Frames: the MuJoCo world frame is the robot's base frame (the URDF root link sits at the origin).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from copilot.errors import ConfigError, URDFError
from copilot.kinematics import RobotModel, example_robot_data_dir

__all__ = [
    "SceneConfig",
    "SceneLayout",
    "build_follower_spec",
    "build_follower_scene",
    "default_arm_gains",
    "scene_layout",
    "urdf_for_mujoco",
    "ROBOT_COLLISION_BIT",
    "ENV_COLLISION_BIT",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

# Mesh formats MuJoCo's compiler reads; anything else (.dae, .glb) is dropped from the URDF.
_LOADABLE_MESHES = frozenset({".stl", ".obj", ".msh"})
_ERD_PREFIX = "package://example-robot-data/robots/"
# Contact bits. Robot geoms collide with the environment (table, floor, objects); robot-robot
# contacts are off unless SceneConfig.self_collision, because MuJoCo collides the convex hulls of
# meshes and the hulls of non-adjacent links overlap in ordinary poses of most arms.
ROBOT_COLLISION_BIT = 1
ENV_COLLISION_BIT = 2

GainSpec = float | tuple[float, ...] | None


def _check_gain(name: str, value: GainSpec, *, zero_ok: bool = False) -> None:
    if value is None:
        return
    values = value if isinstance(value, tuple) else (value,)
    ok = all(isinstance(v, (int, float)) and math.isfinite(v) and (v >= 0.0 if zero_ok else v > 0.0) for v in values)
    if not values or not ok:
        bound = ">= 0" if zero_ok else "> 0"
        raise ConfigError(f"SceneConfig.{name} must be a finite number {bound} or a tuple of them, got {value!r}")


@dataclass(frozen=True, kw_only=True, slots=True)
class SceneConfig:
    """How the simulated follower's world and servos are built.

    Attributes:
        timestep: physics step [s].
        kp: arm servo stiffness [N m/rad or N/m], one value for all joints or one per arm joint;
            None: ``clip(effort * kp_per_effort, kp_min, kp_max)`` from the URDF effort limit.
        kv: arm servo damping [N m s/rad or N s/m], like ``kp``; None: ``damping_ratio`` times
            critical damping for the joint's inertia (plus armature) at the middle of its range.
        kp_per_effort: default stiffness per unit of effort limit [1/rad].
        kp_min: lower bound of the default stiffness [N m/rad].
        kp_max: upper bound of the default stiffness [N m/rad].
        damping_ratio: damping ratio of the default servo damping [-].
        armature: reflected rotor inertia added to every joint [kg m^2 or kg]; None:
            ``clip(effort * armature_per_effort, armature_min, armature_max)``.
        armature_per_effort: default armature per unit of effort limit [kg m^2 / (N m)]; stronger
            joints have higher gear ratios and so more reflected inertia.
        armature_min: lower bound of the default armature [kg m^2].
        armature_max: upper bound of the default armature [kg m^2].
        joint_damping: minimum viscous joint damping [N m s/rad]; the URDF's value wins when larger.
        gripper_kp: gripper servo stiffness [N/m or N m/rad]; None: the arm's default rule.
        gripper_damping_ratio: damping ratio of the gripper servo [-].
        velocity_feedforward: feed the velocity of the command stream (finite differences of
            successive commands' ``t_ns``) forward to the servos, as a joint position interface
            of a real arm does; without it the damping lags a moving target.
        feedforward_timeout: a feedforward velocity expires after this long without a new
            command [s], so a held target is held without drift.
        table_top_z: height of the table top in the robot base frame [m] (0: base on the table).
        table_height: height of the table top above the floor [m].
        table_size: (x, y) extent of the table [m]; None: sized from the arm's reach.
        self_collision: let robot links collide with each other (see ROBOT_COLLISION_BIT).
        camera_fovy: vertical field of view of both cameras [deg].
        wrist_camera_pos: (3,) wrist camera position in the end-effector frame [m]; it looks along
            the frame's +z axis.
        image_size: (width, height) of the offscreen buffer for rendering [px].
        shadow_size: side of the shadow map [px] (MuJoCo's default is 4096). Rendered on a CPU
            (Mesa llvmpipe) a 4096 map costs ~60 ms per frame, a 1024 one ~10 ms; 0: no shadows.
        offscreen_samples: multisampling of offscreen images (MuJoCo's default is 4); each
            sample is paid in full on a CPU, and policies learn from unsmoothed images anyway.
        extend: called with the finished spec before it is compiled, to add a task's objects
            around the follower (``sim.tasks``); None: the bare scene. It must be picklable
            (a module-level object) where the scene is built in another process.
    """

    timestep: float = 0.001
    kp: GainSpec = None
    kv: GainSpec = None
    kp_per_effort: float = 20.0
    kp_min: float = 50.0
    kp_max: float = 4000.0
    damping_ratio: float = 1.0
    armature: GainSpec = None
    armature_per_effort: float = 1e-3
    armature_min: float = 0.005
    armature_max: float = 0.1
    joint_damping: float = 0.05
    gripper_kp: float | None = None
    gripper_damping_ratio: float = 1.0
    velocity_feedforward: bool = True
    feedforward_timeout: float = 0.05
    table_top_z: float = 0.0
    table_height: float = 0.75
    table_size: tuple[float, float] | None = None
    self_collision: bool = False
    camera_fovy: float = 60.0
    wrist_camera_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    image_size: tuple[int, int] = (640, 480)
    shadow_size: int = 1024
    offscreen_samples: int = 0
    extend: Callable[[mujoco.MjSpec], None] | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.timestep) and 0.0 < self.timestep <= 0.01):
            raise ConfigError(f"SceneConfig.timestep must be in (0, 0.01] s, got {self.timestep}")
        _check_gain("kp", self.kp)
        _check_gain("kv", self.kv, zero_ok=True)
        _check_gain("armature", self.armature, zero_ok=True)
        _check_gain("gripper_kp", self.gripper_kp)
        for name in (
            "kp_per_effort",
            "kp_min",
            "damping_ratio",
            "gripper_damping_ratio",
            "table_height",
            "camera_fovy",
            "feedforward_timeout",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ConfigError(f"SceneConfig.{name} must be a finite number > 0, got {v}")
        for name in ("armature_per_effort", "armature_min", "joint_damping"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError(f"SceneConfig.{name} must be a finite number >= 0, got {v}")
        if not self.kp_max >= self.kp_min:
            raise ConfigError(f"SceneConfig.kp_max ({self.kp_max}) must be >= kp_min ({self.kp_min})")
        if not self.armature_max >= self.armature_min:
            raise ConfigError(f"SceneConfig.armature_max must be >= armature_min, got {self.armature_max}")
        if not math.isfinite(self.table_top_z):
            raise ConfigError(f"SceneConfig.table_top_z must be finite, got {self.table_top_z}")
        if self.table_size is not None and (
            len(self.table_size) != 2 or not all(math.isfinite(v) and v > 0.0 for v in self.table_size)
        ):
            raise ConfigError(f"SceneConfig.table_size must be two lengths > 0 [m], got {self.table_size}")
        if len(self.wrist_camera_pos) != 3 or not all(math.isfinite(v) for v in self.wrist_camera_pos):
            raise ConfigError(f"SceneConfig.wrist_camera_pos must be 3 finite numbers [m], got {self.wrist_camera_pos}")
        if len(self.image_size) != 2 or not all(isinstance(v, int) and v > 0 for v in self.image_size):
            raise ConfigError(f"SceneConfig.image_size must be (width, height) > 0 [px], got {self.image_size}")
        for name in ("shadow_size", "offscreen_samples"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 0):
                raise ConfigError(f"SceneConfig.{name} must be an integer >= 0, got {v!r}")
        if self.extend is not None and not callable(self.extend):
            raise ConfigError(f"SceneConfig.extend must be callable (it edits the MjSpec), got {self.extend!r}")


# --------------------------------------------------------------------------- URDF preparation
def _resolve_mesh(filename: str, urdf_dir: Path) -> Path:
    """Absolute path of a URDF mesh reference (package://, file:// or relative)."""
    if filename.startswith(_ERD_PREFIX):
        return example_robot_data_dir() / filename[len(_ERD_PREFIX) :]
    if filename.startswith("file://"):
        return Path(filename[len("file://") :])
    if filename.startswith("package://"):
        package, _, rest = filename[len("package://") :].partition("/")
        # A ROS package is a folder of that name somewhere above the URDF (or beside an ancestor).
        for folder in (urdf_dir, *urdf_dir.parents):
            if folder.name == package:
                return folder / rest
            if (folder / package).is_dir():
                return folder / package / rest
        return urdf_dir / rest
    path = Path(filename)
    return path if path.is_absolute() else urdf_dir / path


def urdf_for_mujoco(urdf_path: Path) -> str:
    """The URDF's text, prepared for MuJoCo's importer.

    Mesh paths become absolute; visual elements are removed (the collision geometry renders);
    collision elements whose mesh MuJoCo cannot read are removed; a ``<mujoco>`` block keeps every
    link as a body and keeps the mesh paths.

    Raises:
        URDFError: the file is not XML, or a collision mesh MuJoCo could read does not exist.
    """
    try:
        root = ET.parse(urdf_path).getroot()
    except ET.ParseError as err:
        raise URDFError(f"{urdf_path}: not well-formed XML: {err}") from err
    urdf_dir = urdf_path.resolve().parent
    for link in root.findall("link"):
        for visual in link.findall("visual"):
            link.remove(visual)
        for collision in link.findall("collision"):
            mesh = collision.find("geometry/mesh")
            if mesh is None:
                continue
            path = _resolve_mesh(mesh.get("filename", ""), urdf_dir)
            if path.suffix.lower() not in _LOADABLE_MESHES:
                link.remove(collision)
            elif not path.is_file():
                raise URDFError(f"{urdf_path}: link {link.get('name')!r}: collision mesh {path} not found")
            else:
                mesh.set("filename", str(path))
    for old in root.findall("mujoco"):
        root.remove(old)
    ext = ET.SubElement(root, "mujoco")
    # fusestatic=false keeps fixed-joint links (the ee frame, tool flanges) as bodies;
    # balanceinertia repairs URDF inertias that violate the triangle inequality.
    ET.SubElement(
        ext, "compiler", fusestatic="false", strippath="false", discardvisual="true", balanceinertia="true", angle="radian"
    )
    return ET.tostring(root, encoding="unicode")


# --------------------------------------------------------------------------------- gains
def _per_joint(value: float | tuple[float, ...], n: int, name: str) -> FloatArray:
    a = np.asarray(value, dtype=np.float64).ravel()
    if a.size == 1:
        return np.full(n, a[0])
    if a.size != n:
        raise ConfigError(f"SceneConfig.{name}: expected 1 or {n} values (one per arm joint), got {a.size}")
    return a


def _effort_rule(effort: FloatArray, per: float, lo: float, hi: float) -> FloatArray:
    # A URDF without an effort limit gives 0 or inf: take the lower bound for those.
    e = np.where(np.isfinite(effort) & (effort > 0.0), effort, 0.0)
    return np.clip(e * per, lo, hi)


def _joint_inertia(robot: RobotModel, angles: FloatArray) -> FloatArray:
    """(n,) diagonal of the arm's joint-space inertia matrix at ``angles`` [kg m^2] (Pinocchio CRBA)."""
    model = robot.pin_model
    q = pin.neutral(model)
    for j in range(1, model.njoints):
        jm = model.joints[j]
        a = float(angles[jm.idx_v])
        if jm.nq == 2:  # a continuous joint is stored as (cos, sin)
            q[jm.idx_q], q[jm.idx_q + 1] = math.cos(a), math.sin(a)
        else:
            q[jm.idx_q] = a
    return np.array(pin.crba(model, model.createData(), q)).diagonal().copy()


def default_arm_gains(robot: RobotModel, cfg: SceneConfig) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(kp [N m/rad], kv [N m s/rad], armature [kg m^2]) of each arm joint's servo.

    The default damping is ``damping_ratio`` times critical for each joint's own inertia (plus
    armature) at the middle of the joint range; MuJoCo's ``dampratio`` would take the inertia at
    qpos0 instead, which for many arms is a stretched pose outside the working range.
    """
    n, effort = robot.dof, robot.limits.effort
    kp = _per_joint(cfg.kp, n, "kp") if cfg.kp is not None else _effort_rule(effort, cfg.kp_per_effort, cfg.kp_min, cfg.kp_max)
    arm = (
        _per_joint(cfg.armature, n, "armature")
        if cfg.armature is not None
        else _effort_rule(effort, cfg.armature_per_effort, cfg.armature_min, cfg.armature_max)
    )
    if cfg.kv is not None:
        kv = _per_joint(cfg.kv, n, "kv")
    else:
        inertia = _joint_inertia(robot, np.asarray(robot.limits.middle())) + arm
        kv = 2.0 * cfg.damping_ratio * np.sqrt(kp * inertia)
    return kp, kv, arm


def _urdf_limits(urdf_text: str) -> dict[str, tuple[float, float, float]]:
    """(lower, upper, effort) of every joint with a <limit>, by name."""
    out: dict[str, tuple[float, float, float]] = {}
    for joint in ET.fromstring(urdf_text).findall("joint"):
        lim = joint.find("limit")
        if lim is not None:
            out[joint.get("name", "")] = (
                float(lim.get("lower", "0")),
                float(lim.get("upper", "0")),
                float(lim.get("effort", "0")),
            )
    return out


# ------------------------------------------------------------------------------- the scene
def _reach(robot: RobotModel) -> float:
    """Horizontal reach of the end effector over random joint samples [m] (at least 0.2 m)."""
    model = robot.copy()  # own Pinocchio buffer: this may run on a worker thread
    rng = np.random.default_rng(0)
    r = max(float(np.hypot(*model.fk(model.random_q(rng)).position[:2])) for _ in range(256))
    return max(r, 0.2)


def _look_at(eye: FloatArray, target: FloatArray) -> FloatArray:
    """Quaternion (w, x, y, z) of a camera at ``eye`` looking at ``target`` with world z up."""
    forward = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(forward, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, forward)
    mat = np.column_stack([x, y, -forward])  # a MuJoCo camera looks along its -z
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, mat.ravel())
    return quat


def _add_environment(spec: mujoco.MjSpec, cfg: SceneConfig, reach: float) -> None:
    world = spec.worldbody
    floor_z = cfg.table_top_z - cfg.table_height
    env = {"contype": ENV_COLLISION_BIT, "conaffinity": ENV_COLLISION_BIT | ROBOT_COLLISION_BIT}
    world.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[0.0, 0.0, 0.05],
        pos=[0.0, 0.0, floor_z],
        rgba=[0.35, 0.37, 0.4, 1.0],
        **env,
    )
    # The table runs from just behind the base to beyond the reach, so the base stands on it.
    sx, sy = cfg.table_size or (1.35 * reach, 2.0 * reach)
    x_min = -0.25 * reach if cfg.table_size is None else -0.2 * sx
    world.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.5 * sx, 0.5 * sy, 0.5 * cfg.table_height],
        pos=[x_min + 0.5 * sx, 0.0, cfg.table_top_z - 0.5 * cfg.table_height],
        rgba=[0.62, 0.5, 0.38, 1.0],
        **env,
    )
    top = cfg.table_top_z + 2.5 * reach
    world.add_light(
        name="key",
        pos=[0.5 * reach, -0.5 * reach, top],
        dir=[0.0, 0.2, -1.0],
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
        diffuse=[0.7, 0.7, 0.7],
        castshadow=True,
    )
    world.add_light(
        name="fill",
        pos=[-reach, reach, top],
        dir=[0.3, -0.3, -1.0],
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
        diffuse=[0.3, 0.3, 0.3],
        castshadow=False,
    )
    # In front of the robot and to its side, above the table, looking at the middle of the reach.
    eye = np.array([1.9 * reach, 1.0 * reach, cfg.table_top_z + 1.2 * reach])
    target = np.array([0.35 * reach, 0.0, cfg.table_top_z + 0.25 * reach])
    world.add_camera(name="agentview", pos=eye, quat=_look_at(eye, target), fovy=cfg.camera_fovy)


def _ee_body_name(root: ET.Element, ee_frame: str) -> str:
    """The link that carries ``ee_frame``: the link itself, or a fixed joint's child link.

    MuJoCo's importer keeps every link as a body (fusestatic is off) with the link's frame, and a
    fixed joint's frame is its child link's frame, so the pose of that body is the frame's pose.
    """
    if any(link.get("name") == ee_frame for link in root.findall("link")):
        return ee_frame
    for joint in root.findall("joint"):
        child = joint.find("child")
        if joint.get("name") == ee_frame and child is not None:
            return child.get("link", "")
    raise URDFError(f"end-effector frame {ee_frame!r} is neither a link nor a joint of the URDF")


def _add_arm_servos(spec: mujoco.MjSpec, robot: RobotModel, cfg: SceneConfig) -> None:
    """Armature, a damping floor and a force-limited position servo on every arm joint."""
    kp, kv, armature = default_arm_gains(robot, cfg)
    for i, name in enumerate(robot.joint_names):
        joint = spec.joint(name)
        joint.armature = float(armature[i])
        _floor_damping(joint, cfg.joint_damping)
        act = spec.add_actuator(name=f"{name}_servo", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=float(kp[i]), kv=float(kv[i]))
        _limit_force(act, float(robot.limits.effort[i]))


def _add_gripper_servos(spec: mujoco.MjSpec, robot: RobotModel, cfg: SceneConfig, urdf_text: str) -> None:
    """The same for every gripper joint; MuJoCo's dampratio suffices (a finger's inertia is constant)."""
    limits = _urdf_limits(urdf_text)
    for name in robot.gripper_joints:
        joint = spec.joint(name)
        lo, hi, effort = limits.get(name, (0.0, 0.0, 0.0))
        e = np.array([effort])
        joint.armature = float(_effort_rule(e, cfg.armature_per_effort, cfg.armature_min, cfg.armature_max)[0])
        _floor_damping(joint, cfg.joint_damping)
        gkp = cfg.gripper_kp or float(_effort_rule(e, cfg.kp_per_effort, cfg.kp_min, cfg.kp_max)[0])
        act = spec.add_actuator(name=f"{name}_servo", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=gkp, dampratio=cfg.gripper_damping_ratio)
        if hi > lo:
            act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.ctrlrange = [lo, hi]
        _limit_force(act, effort)


def _floor_damping(joint: mujoco.MjsJoint, minimum: float) -> None:
    # MuJoCo 4 stores damping as polynomial coefficients; the first is the linear (viscous) term.
    coeffs = np.array(joint.damping, dtype=np.float64, ndmin=1)
    coeffs[0] = max(coeffs[0], minimum)
    joint.damping = coeffs if coeffs.size > 1 else float(coeffs[0])


def _limit_force(act: mujoco.MjsActuator, effort: float) -> None:
    if math.isfinite(effort) and effort > 0.0:
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-effort, effort]


def build_follower_spec(robot: RobotModel, cfg: SceneConfig | None = None) -> mujoco.MjSpec:
    """The follower's scene as an editable MjSpec (compile it with ``spec.compile()``).

    Raises:
        URDFError: the URDF cannot be prepared or MuJoCo's importer rejects it.
    """
    cfg = cfg or SceneConfig()
    text = urdf_for_mujoco(robot.urdf_path)
    try:
        spec = mujoco.MjSpec.from_string(text)
    except ValueError as err:
        raise URDFError(f"{robot.urdf_path}: MuJoCo rejects the URDF: {err}") from err
    spec.modelname = f"{robot.name}_follower"
    spec.option.timestep = cfg.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.visual.global_.offwidth, spec.visual.global_.offheight = cfg.image_size
    spec.visual.quality.shadowsize = cfg.shadow_size
    spec.visual.quality.offsamples = cfg.offscreen_samples
    robot_aff = ENV_COLLISION_BIT | (ROBOT_COLLISION_BIT if cfg.self_collision else 0)
    for body in spec.bodies:
        if body.name != "world":
            # A real arm's controller compensates gravity; the servos then only track.
            body.gravcomp = 1.0
    for geom in spec.geoms:
        geom.contype, geom.conaffinity = ROBOT_COLLISION_BIT, robot_aff
    _add_arm_servos(spec, robot, cfg)
    _add_gripper_servos(spec, robot, cfg, text)
    reach = _reach(robot)
    _add_environment(spec, cfg, reach)
    ee = spec.body(_ee_body_name(ET.fromstring(text), robot.ee_frame))
    # Rotated half a turn about x: the camera's viewing axis (-z) is the ee frame's +z.
    ee.add_camera(name="wrist", pos=list(cfg.wrist_camera_pos), quat=[0.0, 1.0, 0.0, 0.0], fovy=cfg.camera_fovy)
    if cfg.extend is not None:
        cfg.extend(spec)
    return spec


def build_follower_scene(robot: RobotModel, cfg: SceneConfig | None = None) -> mujoco.MjModel:
    """The follower's scene, compiled.

    Raises:
        URDFError: the URDF cannot be prepared, or MuJoCo rejects it or fails to compile it.
    """
    spec = build_follower_spec(robot, cfg)
    try:
        return spec.compile()
    except ValueError as err:
        raise URDFError(f"{robot.urdf_path}: MuJoCo cannot compile the follower scene: {err}") from err


# ------------------------------------------------------------------------------ addresses
@dataclass(frozen=True, slots=True)
class SceneLayout:
    """Where the follower's joints live in a compiled scene; arm arrays are in ``robot.joint_names`` order.

    Attributes:
        qpos_adr: (n,) qpos address of each arm joint.
        dof_adr: (n,) qvel address of each arm joint.
        actuator_id: (n,) actuator id of each arm joint's servo.
        gripper_qpos_adr: (g,) qpos address of each gripper joint.
        gripper_actuator_id: (g,) actuator id of each gripper servo.
        gripper_open: (g,) joint value of an open gripper [rad or m] (range end farther from 0).
        gripper_closed: (g,) joint value of a closed gripper [rad or m] (range end nearer to 0).
        ee_body_id: id of the body that carries the end-effector frame.
        servo_kp: (n,) stiffness of each arm servo [N m/rad].
        servo_kv: (n,) damping of each arm servo [N m s/rad].
    """

    qpos_adr: IntArray
    dof_adr: IntArray
    actuator_id: IntArray
    gripper_qpos_adr: IntArray
    gripper_actuator_id: IntArray
    gripper_open: FloatArray
    gripper_closed: FloatArray
    ee_body_id: int
    servo_kp: FloatArray
    servo_kv: FloatArray


def _ids(model: mujoco.MjModel, kind: mujoco.mjtObj, names: list[str]) -> IntArray:
    ids = np.array([mujoco.mj_name2id(model, kind, n) for n in names], dtype=np.intp)
    missing = [n for n, i in zip(names, ids) if i < 0]
    if missing:
        raise URDFError(f"the MuJoCo scene lacks {', '.join(missing)}")
    return ids


def scene_layout(model: mujoco.MjModel, robot: RobotModel) -> SceneLayout:
    """The map from the robot's joints to the model's addresses and servos (looked up by name)."""
    arm = list(robot.joint_names)
    grip = list(robot.gripper_joints)
    jid = _ids(model, mujoco.mjtObj.mjOBJ_JOINT, arm)
    gid = _ids(model, mujoco.mjtObj.mjOBJ_JOINT, grip)
    act = _ids(model, mujoco.mjtObj.mjOBJ_ACTUATOR, [f"{n}_servo" for n in arm])
    gact = _ids(model, mujoco.mjtObj.mjOBJ_ACTUATOR, [f"{n}_servo" for n in grip])
    rng = model.jnt_range[gid] if grip else np.zeros((0, 2))
    far_lo = np.abs(rng[:, 0]) > np.abs(rng[:, 1])
    ee_name = _ee_body_name(ET.parse(robot.urdf_path).getroot(), robot.ee_frame)
    return SceneLayout(
        qpos_adr=model.jnt_qposadr[jid].astype(np.intp),
        dof_adr=model.jnt_dofadr[jid].astype(np.intp),
        actuator_id=act,
        gripper_qpos_adr=model.jnt_qposadr[gid].astype(np.intp),
        gripper_actuator_id=gact,
        gripper_open=np.where(far_lo, rng[:, 0], rng[:, 1]).astype(np.float64),
        gripper_closed=np.where(far_lo, rng[:, 1], rng[:, 0]).astype(np.float64),
        ee_body_id=int(_ids(model, mujoco.mjtObj.mjOBJ_BODY, [ee_name])[0]),
        servo_kp=model.actuator_gainprm[act, 0].copy(),
        servo_kv=-model.actuator_biasprm[act, 2].copy(),
    )
