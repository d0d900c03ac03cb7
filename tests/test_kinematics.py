"""Kinematics on real URDFs: FK, Jacobians, gravity, limits, IK round trips and bad inputs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from copilot.errors import CopilotError, FrameNotFoundError, KinematicsError, URDFError
from copilot.geometry import Pose, rotation_angle
from copilot.kinematics import IKOptions, RobotModel, example_robot_data_dir, reference_leader_urdf
from tests.conftest import ARMS, EXTRA_ARMS, robot

ALL = [*ARMS, "leader"]


# ----------------------------------------------------------------------------- model structure
def test_panda_chain_and_gripper_joints() -> None:
    panda = robot("panda")
    assert panda.dof == 7
    assert panda.joint_names == tuple(f"panda_joint{i}" for i in range(1, 8))
    assert panda.gripper_joints == ("panda_finger_joint1", "panda_finger_joint2")


def test_so101_gripper_is_locked_out() -> None:
    so = robot("so101")
    assert so.dof == 5
    assert so.gripper_joints == ("gripper",)


def test_limits_read_from_urdf() -> None:
    panda = robot("panda")
    # Values from panda.urdf's <limit> tags (joint 4 has an upper limit of -0.0698 rad).
    assert panda.limits.upper[3] == pytest.approx(-0.0698)
    assert panda.limits.lower[0] == pytest.approx(-2.8973)
    assert panda.limits.velocity[0] == pytest.approx(2.175)
    assert panda.limits.effort[4] == pytest.approx(12.0)
    assert not panda.limits.lower.flags.writeable


def test_reference_leader_shape() -> None:
    leader = robot("leader")
    assert leader.dof == 3
    assert leader.joint_names == ("base_yaw", "shoulder_pitch", "elbow_pitch")
    # q = 0: upper arm up (0.15 m), forearm forward (0.15 m); shoulder axis 0.10 m above the base.
    np.testing.assert_allclose(leader.fk(np.zeros(3)).position, [0.15, 0.0, 0.25], atol=1e-12)
    stretched = leader.fk(np.array([0.0, np.pi / 2, -np.pi / 2 + 1e-9]))
    # Both links forward: reach about 0.30 m from the shoulder axis.
    assert np.linalg.norm(stretched.position - [0.0, 0.0, 0.10]) == pytest.approx(0.30, abs=1e-6)


# ----------------------------------------------------------------------------- FK and derivatives
def test_fk_known_value_panda() -> None:
    """At q = 0 the Panda's hand frame is 0.088 m forward and 1.033 - 0.107 m up, pointing down."""
    pose = robot("panda").fk(np.zeros(7))
    np.testing.assert_allclose(pose.position, [0.088, 0.0, 0.926], atol=1e-9)
    np.testing.assert_allclose(pose.rotation[:, 2], [0.0, 0.0, -1.0], atol=1e-9)


def test_fk_known_value_ur5() -> None:
    """UR5 at q = 0 (URDF frame convention): tool0 at (-0.81725, -0.19145, -0.005491)... check by links."""
    ur5 = robot("ur5")
    pose = ur5.fk(np.zeros(6))
    # Shoulder offset 0.13585 - 0.1197 + 0.093 in y, arm 0.425 + 0.39225 in x, base 0.089159 - 0.09465 in z,
    # plus tool0's 0.0823 along y: read from ur5_robot.urdf.
    np.testing.assert_allclose(pose.position, [0.81725, 0.10915 + 0.0823, 0.089159 - 0.09465], atol=1e-6)


@pytest.mark.parametrize("name", ALL + list(EXTRA_ARMS))
def test_jacobian_matches_finite_differences(name: str, rng: np.random.Generator) -> None:
    model = robot(name)
    for _ in range(5):
        q = model.random_q(rng)
        lo, hi = model.limits.sampling_bounds()
        q = np.clip(q, lo + 1e-4, hi - 1e-4)
        jac = model.jacobian(q)
        base = model.fk(q)
        h = 1e-7
        num = np.zeros((6, model.dof))
        for j in range(model.dof):
            dq = np.zeros(model.dof)
            dq[j] = h
            moved = model.fk(q + dq)
            num[:3, j] = (moved.position - base.position) / h
            num[3:, j] = pin.log3(moved.rotation @ base.rotation.T) / h
        np.testing.assert_allclose(jac, num, atol=2e-6)


@pytest.mark.parametrize("name", ["panda", "leader", "so101"])
def test_local_jacobian_is_rotated_world_jacobian(name: str, rng: np.random.Generator) -> None:
    model = robot(name)
    q = model.random_q(rng)
    r = model.fk(q).rotation
    world, local = model.jacobian(q), model.jacobian(q, local=True)
    np.testing.assert_allclose(local[:3], r.T @ world[:3], atol=1e-12)
    np.testing.assert_allclose(local[3:], r.T @ world[3:], atol=1e-12)


@pytest.mark.parametrize("name", ["panda", "leader", "ur5"])
def test_gravity_is_gradient_of_potential_energy(name: str, rng: np.random.Generator) -> None:
    model = robot(name)
    pm = model.pin_model
    data = pm.createData()
    q = model.random_q(rng)

    def potential(qq: np.ndarray) -> float:
        return float(pin.computePotentialEnergy(pm, data, qq))

    h = 1e-6
    num = np.array([(potential(q + h * e) - potential(q - h * e)) / (2 * h) for e in np.eye(model.dof)])
    np.testing.assert_allclose(model.gravity(q), num, atol=1e-6)


def test_leader_gravity_vanishes_about_yaw_axis() -> None:
    leader = robot("leader")
    g = leader.gravity(np.array([0.7, 0.3, -0.4]))
    assert g[0] == pytest.approx(0.0, abs=1e-12)  # a vertical axis carries no gravity torque
    assert abs(g[1]) > 0.01 and abs(g[2]) > 0.01


# ----------------------------------------------------------------------------- IK
def _errs(model: RobotModel, q: np.ndarray, target: Pose) -> tuple[float, float]:
    pose = model.fk(q)
    return float(np.linalg.norm(pose.position - target.position)), rotation_angle(pose.rotation, target.rotation)


@pytest.mark.parametrize("name", list(ARMS) + list(EXTRA_ARMS))
def test_ik_tracking_round_trip(name: str, rng: np.random.Generator) -> None:
    model = robot(name)
    n, ok = 200, 0
    for _ in range(n):
        q = model.random_q(rng)
        target = model.fk(q)
        res = model.ik(target, q + rng.uniform(-0.05, 0.05, model.dof))
        pe, re = _errs(model, res.q, target)
        assert model.limits.contains(res.q)
        assert res.converged == (res.pos_err < 2e-5 and res.rot_err < 2e-4)
        if res.converged:
            assert pe < 1e-4 and re < np.deg2rad(0.1)
            ok += 1
    assert ok / n >= 0.99


@pytest.mark.parametrize("name", list(ARMS))
def test_ik_cold_with_restarts(name: str, rng: np.random.Generator) -> None:
    model = robot(name)
    n, ok = 60, 0
    for i in range(n):
        target = model.fk(model.random_q(rng))
        res = model.ik(target, model.limits.middle(), restarts=300, iter_budget=300, seed=i)
        assert res.iterations <= 300
        assert model.limits.contains(res.q)
        ok += res.converged
    assert ok / n >= 0.9


def test_ik_position_only_on_leader(rng: np.random.Generator) -> None:
    leader = robot("leader")
    for _ in range(200):
        q = leader.random_q(rng)
        p = leader.fk(q).position
        res = leader.ik_position(p, q + rng.uniform(-0.1, 0.1, 3))
        assert res.converged
        assert res.rot_err == 0.0
        assert np.linalg.norm(leader.fk(res.q).position - p) < 2e-5
        assert leader.limits.contains(res.q)


def test_ik_position_only_on_panda_ignores_orientation(rng: np.random.Generator) -> None:
    panda = robot("panda")
    q = panda.random_q(rng)
    p = panda.fk(q).position
    res = panda.ik_position(p, panda.limits.middle(), restarts=20, seed=3)
    assert res.converged and np.linalg.norm(panda.fk(res.q).position - p) < 2e-5


@pytest.mark.parametrize("name", ["panda", "ur5", "so101", "leader"])
def test_unreachable_target_gives_nearest_within_limits(name: str, rng: np.random.Generator) -> None:
    model = robot(name)
    far = Pose.of([5.0, -4.0, 3.0])
    for _ in range(5):
        q0 = model.random_q(rng)
        res = model.ik(far, q0) if name != "leader" else model.ik_position(far.position, q0)
        assert not res.converged
        assert np.all(np.isfinite(res.q)) and model.limits.contains(res.q)
        start = np.linalg.norm(model.fk(q0).position - far.position)
        got = np.linalg.norm(model.fk(res.q).position - far.position)
        assert got <= start + 1e-9  # best over the iterations: never worse than the start
        assert res.pos_err == pytest.approx(got, rel=1e-9, abs=1e-12)


def test_unreachable_target_reaches_towards_it() -> None:
    leader = robot("leader")
    far = np.array([2.0, 0.0, 0.10])  # straight ahead at shoulder height, far out of reach
    res = leader.ik_position(far, np.zeros(3))
    p = leader.fk(res.q).position
    # The nearest reachable point is the arm stretched towards the target as far as the elbow limit
    # (1.3 rad) allows: 0.15 * sqrt(2 + 2 cos(pi/2 - 1.3)) = 0.2986 m from the shoulder axis.
    assert np.linalg.norm(p - [0.0, 0.0, 0.10]) == pytest.approx(0.2986, abs=2e-3)
    assert p[0] > 0.29 and abs(p[1]) < 1e-6


def test_warm_start_outside_limits_is_clamped() -> None:
    panda = robot("panda")
    q = panda.limits.middle()
    q[0] = panda.limits.upper[0] - 0.02
    q0 = q + 0.03
    q0[0] = panda.limits.upper[0] + 0.5  # far outside: clamped to the limit, then solved
    res = panda.ik(panda.fk(q), q0)
    assert panda.limits.contains(res.q) and res.converged


def test_target_needing_joint_at_limit(rng: np.random.Generator) -> None:
    """A reachable target whose solution has joints on their limits still converges."""
    panda = robot("panda")
    q = panda.random_q(rng)
    q[3] = panda.limits.upper[3]
    q[5] = panda.limits.lower[5]
    res = panda.ik(panda.fk(q), np.clip(q + 0.05, panda.limits.lower, panda.limits.upper))
    assert res.converged and panda.limits.contains(res.q)


def test_posture_is_kept_in_null_space() -> None:
    """Tracking a moving target, a redundant arm's self-motion drifts towards the posture."""
    panda = robot("panda")
    mid = panda.limits.middle()
    # Joints 1 and 3 are coaxial at the middle pose: +0.6 / -0.6 is pure self-motion.
    q = mid + np.array([0.6, 0.0, -0.6, 0.0, 0.0, 0.0, 0.0])
    home = panda.fk(mid)
    before = np.linalg.norm(q - panda.posture)
    for k in range(400):  # a 1 cm circle, one IK solve per "tick"
        a = 2 * np.pi * k / 100
        target = Pose.of(home.position + 0.01 * np.array([np.cos(a) - 1, np.sin(a), 0.0]), home.rotation)
        res = panda.ik(target, q)
        assert res.converged
        q = res.q
    assert np.linalg.norm(q - panda.posture) < 0.5 * before


def test_singular_configuration_does_not_blow_up() -> None:
    """The UR5 at q = 0 is singular (stretched, wrist aligned); a nearby target stays finite and close."""
    ur5 = robot("ur5")
    q0 = np.zeros(6)
    target = ur5.fk(q0 + np.array([0.0, -0.05, 0.05, 0.0, 0.0, 0.0]))
    res = ur5.ik(target, q0)
    assert np.all(np.isfinite(res.q))
    assert res.pos_err < 1e-3


def test_ik_result_is_read_only(rng: np.random.Generator) -> None:
    panda = robot("panda")
    q = panda.random_q(rng)
    res = panda.ik(panda.fk(q), q)
    with pytest.raises(ValueError):
        res.q[0] = 1.0


# ----------------------------------------------------------------------------- continuous joints
def test_kinova_continuous_joints_round_trip(rng: np.random.Generator) -> None:
    kinova = robot("kinova")
    assert kinova.pin_model.nq != kinova.pin_model.nv  # Pinocchio stores (cos, sin)
    assert not np.all(np.isfinite(kinova.limits.upper))
    q = kinova.random_q(rng)
    res = kinova.ik(kinova.fk(q), q + 0.03)
    assert res.converged


# ----------------------------------------------------------------------------- bad inputs
def test_unknown_frame_lists_frames() -> None:
    with pytest.raises(FrameNotFoundError) as info:
        RobotModel(ARMS["panda"][0], "panda_hnd")
    msg = str(info.value)
    assert "panda_hnd" in msg and "panda_hand" in msg and "panda_link7" in msg
    assert isinstance(info.value, CopilotError) and isinstance(info.value, LookupError)


def test_missing_urdf_names_file(tmp_path: Path) -> None:
    with pytest.raises(URDFError, match="nope.urdf"):
        RobotModel(tmp_path / "nope.urdf", "x")


def test_malformed_xml_names_file_and_reason(tmp_path: Path) -> None:
    bad = tmp_path / "broken.urdf"
    bad.write_text("<robot name='x'><link name='a'></robot>")
    with pytest.raises(URDFError, match=r"broken\.urdf.*not well-formed"):
        RobotModel(bad, "a")


def test_invalid_urdf_gives_parser_reason(tmp_path: Path) -> None:
    bad = tmp_path / "nolimits.urdf"
    bad.write_text(
        '<robot name="x"><link name="a"/><link name="b"/>'
        '<joint name="j" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/></joint></robot>'
    )
    with pytest.raises(URDFError) as info:
        RobotModel(bad, "b")
    assert "nolimits.urdf" in str(info.value) and "limits" in str(info.value)
    assert isinstance(info.value, ValueError)


def test_frame_on_base_is_rejected() -> None:
    with pytest.raises(KinematicsError, match="not moved by any joint"):
        RobotModel(ARMS["panda"][0], "panda_link0")


def test_nan_target_and_warm_start_raise() -> None:
    panda = robot("panda")
    with pytest.raises(KinematicsError, match="finite"):
        panda.ik(Pose.of([np.nan, 0, 0]), panda.limits.middle())
    with pytest.raises(KinematicsError, match="finite"):
        panda.ik(Pose.of([0.4, 0, 0.4]), np.full(7, np.inf))
    with pytest.raises(KinematicsError, match="7 joint values"):
        panda.fk(np.zeros(6))


def test_bad_ik_options_rejected() -> None:
    with pytest.raises(KinematicsError, match="pos_tol"):
        IKOptions(pos_tol=0.0)
    with pytest.raises(KinematicsError, match="max_iters"):
        IKOptions(max_iters=0)


def test_relative_path_resolves_under_example_robot_data() -> None:
    model = RobotModel("panda_description/urdf/panda.urdf", "panda_hand")
    assert model.urdf_path == example_robot_data_dir() / "panda_description/urdf/panda.urdf"
    assert reference_leader_urdf().is_file()


def test_copy_is_independent(rng: np.random.Generator) -> None:
    panda = robot("panda")
    twin = panda.copy()
    q1, q2 = panda.random_q(rng), panda.random_q(rng)
    p1 = panda.fk(q1)
    twin.fk(q2)
    np.testing.assert_array_equal(panda.fk(q1).position, p1.position)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-9, 1e-6, 1e-3, 0.5, 2.0, math.pi - 1e-6, math.pi])
def test_rotation_angle_is_accurate_from_zero_to_pi(angle: float, rng: np.random.Generator) -> None:
    """Near zero too, where arccos of the trace would round an angle of 1e-12 rad to 0 or to 1e-8."""
    for _ in range(5):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        a = pin.exp3(rng.normal(size=3))
        b = a @ pin.exp3(axis * angle)
        assert rotation_angle(a, b) == pytest.approx(angle, rel=1e-6, abs=1e-14)
        assert rotation_angle(b, a) == pytest.approx(angle, rel=1e-6, abs=1e-14)
