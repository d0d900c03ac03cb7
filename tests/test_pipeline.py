"""The teleop/mirror pipeline: round trips and the re-anchoring of alpha and orientation."""

from __future__ import annotations

import numpy as np

from copilot.bench.mapping import default_pipeline
from copilot.geometry import rotation_angle
from copilot.kinematics import RobotModel
from copilot.mapping import LeaderFollowerMap, OrientationMap, WorkspaceMap
from copilot.pipeline import KinematicPipeline


def test_teleop_then_mirror_returns_the_handle(rng: np.random.Generator) -> None:
    pipe, q_l, q_f = default_pipeline()
    for _ in range(50):
        q = q_l + rng.uniform(-0.15, 0.15, 3)
        target, res = pipe.teleop(q, np.eye(3), q_f)
        assert res.converged
        q_f = res.q
        mirror = pipe.mirror(q_f, q)
        back = pipe.leader.fk(mirror.ik.q).position
        np.testing.assert_allclose(back, pipe.leader.fk(q).position, atol=1e-5)
        # A 3-joint leader is sent a handle position only: nothing commands its orientation.
        np.testing.assert_allclose(mirror.handle_position, pipe.mapping.to_leader(pipe.follower.fk(q_f)).position, atol=1e-12)
        assert mirror.handle_rotation is None and not mirror.handle_position.flags.writeable


def test_a_leader_with_a_wrist_is_mirrored_in_position_and_orientation(rng: np.random.Generator) -> None:
    leader = RobotModel("ur_description/urdf/ur5_robot.urdf", "tool0")  # 6 joints: FK gives the orientation
    base, _, q_f = default_pipeline()
    panda = base.follower
    q_l = np.array([0.0, -1.2, 1.4, -1.8, -1.57, 0.0])
    handle, home = leader.fk(q_l), panda.fk(q_f)
    mapping = LeaderFollowerMap(
        position=WorkspaceMap(alpha=1.0, c_l=handle.position, c_t=home.position),
        orientation=OrientationMap().anchored(handle.rotation, home.rotation),
    )
    pipe = KinematicPipeline(leader, panda, mapping)
    assert pipe.leader_has_wrist
    for _ in range(20):
        q = q_l + rng.uniform(-0.05, 0.05, 6)
        _, res = pipe.teleop(q, None, q_f)
        assert res.converged
        mirror = pipe.mirror(res.q, q)
        expected = pipe.mapping.to_leader(panda.fk(res.q))
        np.testing.assert_allclose(mirror.handle_position, expected.position, atol=1e-12)
        assert mirror.handle_rotation is not None
        assert rotation_angle(mirror.handle_rotation, expected.rotation) < 1e-12
        back = leader.fk(mirror.ik.q)
        np.testing.assert_allclose(back.position, leader.fk(q).position, atol=1e-4)
        assert rotation_angle(back.rotation, leader.fk(q).rotation) < 1e-3
        q_f = res.q


def test_alpha_change_keeps_follower_target(rng: np.random.Generator) -> None:
    pipe, q_l, q_f = default_pipeline(alpha=2.0)
    q = q_l + np.array([0.1, -0.05, 0.08])
    handle = pipe.handle_pose(q, np.eye(3))
    before = pipe.follower_target(handle)
    pipe2 = pipe.with_mapping(pipe.mapping.with_alpha(0.5, handle.position))
    after = pipe2.follower_target(handle)
    assert np.linalg.norm(after.position - before.position) < 1e-9
    assert pipe2.mapping.position.drift > 0.0


def test_orientation_anchor_keeps_follower_orientation() -> None:
    pipe, q_l, q_f = default_pipeline()
    r_imu = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # hand turned 90 deg
    r_f = pipe.follower.fk(q_f).rotation
    pipe2 = pipe.with_mapping(pipe.mapping.anchored(r_imu, r_f))
    target = pipe2.follower_target(pipe2.handle_pose(q_l, r_imu))
    assert rotation_angle(target.rotation, r_f) < 1e-12
