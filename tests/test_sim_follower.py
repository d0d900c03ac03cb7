"""The MuJoCo follower on real URDFs: scene, joint addresses vs Pinocchio, servos, contract, faults."""

from __future__ import annotations

import asyncio
import shutil
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from copilot.errors import ConfigError, DeviceError, URDFError  # noqa: E402
from copilot.geometry import rotation_angle  # noqa: E402
from copilot.kinematics import example_robot_data_dir  # noqa: E402
from copilot.messages import FollowerCommand, Source  # noqa: E402
from sim.mujoco_follower import MujocoFollower  # noqa: E402
from sim.mujoco_scene import SceneConfig, build_follower_scene, scene_layout, urdf_for_mujoco  # noqa: E402
from tests.conftest import ARMS, EXTRA_ARMS, robot  # noqa: E402

# The servo tests lower the table 0.5 m below the base so that they measure the servos, not contacts.
SERVO_SCENE = SceneConfig(table_top_z=-0.5)


@pytest.fixture(autouse=True)
def mujoco_warnings() -> Iterator[list[str]]:
    """Collect MuJoCo's warning messages (its default handler prints and writes MUJOCO_LOG.TXT)."""
    seen: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(seen.append)
    yield seen
    mujoco.set_mju_user_warning(previous)


@pytest.fixture(scope="module", params=list(ARMS))
def sim(request: pytest.FixtureRequest) -> Iterator[MujocoFollower]:
    """A connected non-realtime follower per arm, shared by the servo tests (each resets it)."""
    follower = MujocoFollower(robot(request.param), scene=SERVO_SCENE, realtime=False)
    asyncio.run(follower.connect())
    yield follower
    asyncio.run(follower.close())


def _cmd(q: np.ndarray, t: float, gripper: float = 0.0) -> FollowerCommand:
    q = np.asarray(q, dtype=np.float64)
    return FollowerCommand(t_ns=int(round(t * 1e9)), q=q, gripper=gripper, source=Source.HUMAN)


def _run(coro_fn: Callable[[], object]) -> object:
    return asyncio.run(coro_fn())  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------ scene
@pytest.mark.parametrize("arm", list(ARMS))
def test_scene_compiles_and_steps_without_warnings(arm: str) -> None:
    bot = robot(arm)
    model = build_follower_scene(bot, SceneConfig())
    layout = scene_layout(model, bot)
    data = mujoco.MjData(model)
    data.qpos[layout.qpos_adr] = bot.posture
    data.ctrl[layout.actuator_id] = bot.posture
    data.qpos[layout.gripper_qpos_adr] = layout.gripper_open
    data.ctrl[layout.gripper_actuator_id] = layout.gripper_open
    for _ in range(500):
        mujoco.mj_step(model, data)
    assert not data.warning.number.any(), data.warning.number
    assert np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel))
    assert model.opt.timestep == pytest.approx(0.001)
    assert (model.vis.quality.shadowsize, model.vis.quality.offsamples) == (1024, 0)  # affordable on a CPU
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert np.all(model.body_gravcomp[1:] == 1.0)
    assert model.nu == bot.dof + len(bot.gripper_joints)
    for cam in ("agentview", "wrist"):
        assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam) >= 0
    table = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table")
    assert model.geom_pos[table][2] + model.geom_size[table][2] == pytest.approx(0.0)  # top at the base
    assert model.cam_bodyid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "wrist")] == layout.ee_body_id
    # Default gains follow the effort rule and are force-limited by the URDF's effort.
    np.testing.assert_allclose(layout.servo_kp, np.clip(bot.limits.effort * 20.0, 50.0, 4000.0))
    assert np.all(layout.servo_kv > 0.0)
    np.testing.assert_allclose(model.actuator_forcerange[layout.actuator_id, 1], bot.limits.effort)


def test_mesh_paths_resolve_and_dae_visuals_are_dropped(tmp_path: Path) -> None:
    src = example_robot_data_dir() / "ur_description/meshes/ur5/collision/base.stl"
    pkg = tmp_path / "my_arm_description"
    (pkg / "meshes").mkdir(parents=True)
    (pkg / "urdf").mkdir()
    shutil.copy(src, pkg / "meshes" / "base.stl")
    urdf = pkg / "urdf" / "arm.urdf"
    urdf.write_text(
        """<robot name="a">
  <link name="base"><visual><geometry><mesh filename="package://my_arm_description/meshes/base.dae"/></geometry></visual>
    <collision><geometry><mesh filename="package://my_arm_description/meshes/base.stl"/></geometry></collision></link>
  <link name="l1"><inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>
    <collision><geometry><mesh filename="../meshes/base.stl"/></geometry></collision></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" effort="10" velocity="1"/></joint>
</robot>"""
    )
    root = ET.fromstring(urdf_for_mujoco(urdf))
    assert root.find("link/visual") is None
    files = [Path(m.get("filename", "")) for m in root.iter("mesh")]
    assert [f.resolve() for f in files] == [(pkg / "meshes" / "base.stl").resolve()] * 2
    mujoco.MjSpec.from_string(ET.tostring(root, encoding="unicode")).compile()
    (pkg / "meshes" / "base.stl").unlink()
    with pytest.raises(URDFError, match="base.stl"):
        urdf_for_mujoco(urdf)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("timestep", 0.0),
        ("kp", -1.0),
        ("kv", float("nan")),
        ("table_height", 0.0),
        ("table_size", (1.0,)),
        ("damping_ratio", -0.5),
        ("image_size", (0, 480)),
        ("shadow_size", -1),
        ("offscreen_samples", 1.5),
    ],
)
def test_scene_config_rejects_bad_values(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=field):
        SceneConfig(**{field: value})  # type: ignore[arg-type]


def test_scene_config_rejects_wrong_gain_count() -> None:
    with pytest.raises(ConfigError, match="kp"):
        build_follower_scene(robot("ur5"), SceneConfig(kp=(100.0, 200.0)))


@pytest.mark.parametrize("arm", list(EXTRA_ARMS))
def test_other_arms_build_step_and_match_fk(arm: str, rng: np.random.Generator) -> None:
    """Nothing depends on a robot's name: more arms (continuous joints, other grippers) just work."""
    bot = robot(arm)
    follower = MujocoFollower(bot, realtime=False)
    _run(follower.connect)
    state = follower.step(200)
    assert state.fault is None and not follower.data.warning.number.any()
    q = bot.random_q(rng)
    follower.set_state(q)
    np.testing.assert_allclose(follower.ee_pose().position, bot.fk(q).position, atol=1e-6)
    _run(follower.close)


# ------------------------------------------------------------------------- addresses and FK
def test_joint_order_matches_pinocchio_fk(sim: MujocoFollower, rng: np.random.Generator) -> None:
    bot = sim.robot
    for _ in range(5):
        q = bot.random_q(rng)
        state = sim.set_state(q)
        np.testing.assert_allclose(state.q, q, atol=1e-12)
        pose, ref = sim.ee_pose(), bot.fk(q)
        np.testing.assert_allclose(pose.position, ref.position, atol=1e-6)
        assert rotation_angle(pose.rotation, ref.rotation) < 1e-6


# -------------------------------------------------------------------------------- servos
def test_holds_pose_under_gravity(sim: MujocoFollower) -> None:
    q0 = sim.robot.posture
    sim.set_state(q0, gripper=0.0)
    target = sim.robot.fk(q0).position
    worst = 0.0
    for _ in range(10):  # 1 s of simulated time
        state = sim.step(100)
        worst = max(worst, float(np.linalg.norm(sim.robot.fk(state.q).position - target)))
    assert state.fault is None
    # Gravity does act: without the compensation the servos alone let the arm sag.
    saved = sim.model.body_gravcomp.copy()
    try:
        sim.model.body_gravcomp[:] = 0.0
        sim.set_state(q0, gripper=0.0)
        sag = float(np.linalg.norm(sim.robot.fk(sim.step(1000).q).position - target))
    finally:
        sim.model.body_gravcomp[:] = saved
    print(f"{sim.robot.name}: hold error over 1 s {worst:.2e} m (without gravity compensation {sag:.2e} m)")
    assert worst < 1e-3
    assert sag > 5e-4


def test_tracks_a_sinusoid(sim: MujocoFollower) -> None:
    """0.2 rad, 0.5 Hz on every joint, commanded at 500 Hz; the error is judged after 0.25 s, once
    the start (a velocity step of 0.63 rad/s) has settled."""
    q0 = np.asarray(sim.robot.posture)
    sim.set_state(q0)
    dt, omega = sim.scene.timestep, 2.0 * np.pi * 0.5
    worst, settled = 0.0, 0.0

    async def drive() -> None:
        nonlocal worst, settled
        for i in range(1, 2001):  # 2 s
            t = i * dt
            ref = q0 + 0.2 * np.sin(omega * t)
            if i % 2 == 0:
                await sim.command(_cmd(ref, t))
            err = float(np.abs(sim.step(1).q - ref).max())
            worst = max(worst, err)
            if t >= 0.25:
                settled = max(settled, err)

    _run(drive)
    print(f"{sim.robot.name}: tracking error max {settled:.4f} rad after 0.25 s, {worst:.4f} rad overall")
    assert settled < 0.02
    assert worst < 0.05


def test_gripper_closes_and_opens(sim: MujocoFollower) -> None:
    if not sim.robot.gripper_joints:
        pytest.skip(f"{sim.robot.name} has no gripper joints")
    q0 = sim.robot.posture
    sim.set_state(q0, gripper=0.0)
    layout = sim.layout
    tol = 0.05 * float(np.abs(layout.gripper_open - layout.gripper_closed).min())

    async def to(g: float) -> float:
        await sim.command(_cmd(q0, sim.sim_time, gripper=g))
        return sim.step(500).gripper

    assert _run(lambda: to(1.0)) > 0.95
    np.testing.assert_allclose(sim.data.qpos[layout.gripper_qpos_adr], layout.gripper_closed, atol=tol)
    assert _run(lambda: to(0.0)) < 0.05
    np.testing.assert_allclose(sim.data.qpos[layout.gripper_qpos_adr], layout.gripper_open, atol=tol)


def test_panda_fingers_map_open_to_far_end() -> None:
    layout = scene_layout(build_follower_scene(robot("panda")), robot("panda"))
    np.testing.assert_allclose(layout.gripper_open, [0.04, 0.04])
    np.testing.assert_allclose(layout.gripper_closed, [0.0, 0.0])


# ----------------------------------------------------------------------------- the contract
def test_read_and_command_before_connect_raise() -> None:
    bot = robot("panda")
    follower = MujocoFollower(bot)
    with pytest.raises(DeviceError):
        _run(follower.read)
    with pytest.raises(DeviceError):
        _run(lambda: follower.command(_cmd(bot.posture, 0.0)))
    with pytest.raises(DeviceError):
        follower.step()
    with pytest.raises(DeviceError):
        follower.model  # noqa: B018  (constructing builds nothing)


def test_bad_q0_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="q0"):
        MujocoFollower(robot("ur5"), q0=np.zeros(5))


def test_advance_steps_off_the_event_loop(sim: MujocoFollower) -> None:
    sim.set_state(sim.robot.posture)
    t0, steps = sim.sim_time, sim.counters["steps"]
    state = _run(lambda: sim.advance(0.05))
    assert sim.sim_time - t0 == pytest.approx(0.05)
    assert sim.counters["steps"] - steps == 50
    assert state.fault is None  # type: ignore[union-attr]


def test_realtime_contract() -> None:
    bot = robot("panda")
    follower = MujocoFollower(bot, realtime=True)

    async def scenario() -> None:
        async with follower:
            assert follower.connected
            process = follower.process
            assert process is not None and process.is_alive()
            first = await follower.read()
            t0, loop = follower.sim_time, asyncio.get_running_loop()
            w0 = loop.time()
            stamps = [first.t_ns]
            while loop.time() - w0 < 0.2:
                await asyncio.sleep(0.02)
                stamps.append((await follower.read()).t_ns)
            sim_dt, wall_dt = follower.sim_time - t0, loop.time() - w0
            assert sim_dt == pytest.approx(wall_dt, rel=0.3), (sim_dt, wall_dt, follower.counters)
            # Never backwards, and advancing: two reads 20 ms apart may see the same state when
            # the physics process is starved on a loaded machine (seen with two suites at once).
            assert all(b >= a for a, b in zip(stamps, stamps[1:])) and stamps[-1] > stamps[0], stamps
            with pytest.raises(DeviceError, match=f"expected {bot.dof}"):
                await follower.command(_cmd(np.zeros(bot.dof - 1), 0.0))
            with pytest.raises(DeviceError):
                follower.step()  # the physics process owns the stepping
            with pytest.raises(DeviceError, match="physics process"):
                follower.data  # noqa: B018  (the state lives in the other process)
            target = np.asarray(bot.posture) + 0.1
            await follower.command(_cmd(target, 0.0))
            await asyncio.sleep(0.4)
            state = await follower.read()
            assert state.fault is None
            np.testing.assert_allclose(state.q, target, atol=5e-3)
            assert follower.counters["steps"] > 0
        assert not follower.connected
        assert not process.is_alive() and process.exitcode == 0
        with pytest.raises(DeviceError):
            await follower.read()

    _run(scenario)


@pytest.fixture(scope="module", params=[False, True], ids=["in-process", "realtime"])
def panda(request: pytest.FixtureRequest) -> Iterator[MujocoFollower]:
    """A connected panda follower in each mode, for the contract tests that hold in both."""
    follower = MujocoFollower(robot("panda"), scene=SERVO_SCENE, realtime=request.param)
    _run(follower.connect)
    yield follower
    _run(follower.close)


def test_set_state_and_ee_pose_match_fk_in_both_modes(panda: MujocoFollower, rng: np.random.Generator) -> None:
    bot = panda.robot
    for _ in range(3):
        q = bot.random_q(rng)
        state = _run(lambda q=q: panda.set_state_async(q))  # type: ignore[misc]
        # Realtime, the arm has held at q for a step or two before the state is read.
        np.testing.assert_allclose(state.q, q, atol=1e-12 if not panda.realtime else 1e-4)  # type: ignore[union-attr]
        pose, ref = _run(panda.ee_pose_async), bot.fk(q)
        np.testing.assert_allclose(pose.position, ref.position, atol=1e-6 if not panda.realtime else 1e-4)  # type: ignore[union-attr]
    with pytest.raises(DeviceError, match=f"expected {bot.dof}"):
        panda.set_state(np.zeros(bot.dof + 1))
    with pytest.raises(DeviceError, match="not finite"):
        _run(lambda: panda.command(_cmd(np.full(bot.dof, np.nan), 0.0)))
    assert panda.layout.qpos_adr.shape == (bot.dof,)
    assert panda.model.nu == bot.dof + len(bot.gripper_joints)


def test_state_is_immutable_snapshot(panda: MujocoFollower) -> None:
    state = panda.set_state(np.asarray(panda.robot.posture) + 0.05)
    then = state.q.copy()
    with pytest.raises(ValueError):
        state.q[0] = 1.0
    with pytest.raises(ValueError):
        state.dq[0] = 1.0
    _run(lambda: panda.command(_cmd(panda.robot.posture, 0.0)))  # moves the arm
    if panda.realtime:
        _run(lambda: asyncio.sleep(0.05))
    else:
        panda.step(50)
    later = _run(panda.read)
    assert float(np.abs(later.q - then).max()) > 1e-3  # type: ignore[union-attr]
    np.testing.assert_array_equal(state.q, then)  # the snapshot did not move with the arm


# ----------------------------------------------------------------------------------- faults
def test_nan_state_gives_fault_and_stops_the_stepping() -> None:
    bot = robot("panda")
    follower = MujocoFollower(bot, realtime=True)

    async def scenario() -> None:
        async with follower:
            await asyncio.sleep(0.02)
            state = await follower.set_state_async(np.full(bot.dof, np.nan))
            assert state.fault is not None and "diverged" in state.fault
            steps = follower.counters["steps"]
            await asyncio.sleep(0.05)
            assert follower.counters["steps"] == steps  # stopped stepping
            assert follower.counters["faults"] == 1
            state = await follower.read()
            assert state.fault is not None and "diverged" in state.fault
            process = follower.process
            assert process is not None and process.is_alive()  # it stopped stepping, did not die
        assert process.exitcode == 0

    _run(scenario)


def test_absurd_gains_diverge_into_a_fault(mujoco_warnings: list[str]) -> None:
    bot = robot("panda")
    follower = MujocoFollower(bot, realtime=False)
    _run(follower.connect)
    model, act = follower.model, follower.layout.actuator_id
    # Remove every force limit and make the servos a billion times too stiff.
    model.actuator_forcelimited[act] = 0
    model.jnt_actfrclimited[:] = 0
    model.actuator_gainprm[act, 0] = 1e12
    model.actuator_biasprm[act, 1] = -1e12
    follower.set_state(np.asarray(bot.posture) + 0.3)
    _run(lambda: follower.command(_cmd(bot.posture, 0.0)))
    state = follower.step(200)
    assert state.fault is not None and "mjWARN_" in state.fault
    steps = follower.counters["steps"]
    follower.step(10)
    assert follower.counters["steps"] == steps  # no stepping after a fault
    assert mujoco_warnings  # MuJoCo reported it, through our handler
    _run(follower.close)
