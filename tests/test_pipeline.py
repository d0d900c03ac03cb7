"""The teleop/mirror pipeline: round trips and the re-anchoring of alpha and orientation."""

from __future__ import annotations

import numpy as np

from copilot.bench.mapping import default_pipeline
from copilot.geometry import rotation_angle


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
