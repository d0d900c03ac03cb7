"""The per-tick kinematic pipeline between the leader and the follower, in both directions.

Teleop: leader joints -> leader FK (position; orientation from the IMU, or from FK for a leader of
6 or more joints) -> workspace map -> follower IK, warm-started from the last solution.
Mirror: follower joints -> follower FK -> inverse map -> leader IK, warm-started likewise.

The controller and ``copilot bench mapping`` both run exactly this code. Not thread-safe: it owns the
two models' Pinocchio buffers; give each thread its own pipeline.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from copilot.geometry import Pose
from copilot.kinematics import IKOptions, IKResult, RobotModel
from copilot.mapping import LeaderFollowerMap

__all__ = ["KinematicPipeline", "MirrorResult"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class MirrorResult:
    """The leader joint targets that put the handle where the follower is.

    Attributes:
        ik: the leader IK solution (``ik.q`` are the joint targets [rad]).
        handle_position: (3,) where the handle should be, leader base frame [m].
        handle_rotation: (3, 3) the handle orientation solved for, for a leader with a wrist; None
            for a position-only leader, whose orientation nothing commands (its IMU measures it).
    """

    ik: IKResult
    handle_position: FloatArray
    handle_rotation: FloatArray | None


class KinematicPipeline:
    """Leader <-> follower kinematics for one tick.

    Args:
        leader: the leader's model (its end-effector frame is the handle).
        follower: the follower's model.
        mapping: the leader-to-follower map (position and orientation).
        follower_ik: IK settings for the follower (tracking).
        leader_ik: IK settings for the leader (mirror).
    """

    def __init__(
        self,
        leader: RobotModel,
        follower: RobotModel,
        mapping: LeaderFollowerMap,
        *,
        follower_ik: IKOptions | None = None,
        leader_ik: IKOptions | None = None,
    ) -> None:
        self.leader = leader
        self.follower = follower
        self.mapping = mapping
        self.follower_ik = follower_ik or IKOptions()
        self.leader_ik = leader_ik or IKOptions()
        # A leader with a full wrist measures orientation by FK; a 3-DoF one needs its IMU.
        self.leader_has_wrist = leader.dof >= 6

    def handle_pose(self, q_l: ArrayLike, imu_rotation: ArrayLike | None) -> Pose:
        """The handle's pose in the leader base frame: FK position, IMU (or FK) orientation."""
        if imu_rotation is None or self.leader_has_wrist:
            return self.leader.fk(q_l)
        return Pose(self.leader.fk_position(q_l), np.asarray(imu_rotation, dtype=np.float64))

    def follower_target(self, handle: Pose) -> Pose:
        """The follower end-effector target for a handle pose (clamped to the workspace box)."""
        return self.mapping.to_follower(handle)

    def solve_follower(self, target: Pose, q_warm: ArrayLike) -> IKResult:
        """Follower joints for a target, warm-started from ``q_warm``."""
        return self.follower.ik(target, q_warm, self.follower_ik)

    def teleop(self, q_l: ArrayLike, imu_rotation: ArrayLike | None, q_f_warm: ArrayLike) -> tuple[Pose, IKResult]:
        """One teleop tick: the follower target and its IK solution."""
        target = self.mapping.to_follower(self.handle_pose(q_l, imu_rotation))
        return target, self.follower.ik(target, q_f_warm, self.follower_ik)

    def mirror(self, q_f: ArrayLike, q_l_warm: ArrayLike) -> MirrorResult:
        """One mirror tick: leader joint targets that put the handle where the follower is."""
        if self.leader_has_wrist:
            handle = self.mapping.to_leader(self.follower.fk(q_f))
            return MirrorResult(self.leader.ik(handle, q_l_warm, self.leader_ik), handle.position, handle.rotation)
        # Position only: the follower's orientation is not mapped back (about a third of the tick).
        x_l = self.mapping.position.to_leader(self.follower.fk_position(q_f))
        x_l.setflags(write=False)
        return MirrorResult(self.leader.ik_position(x_l, q_l_warm, self.leader_ik), x_l, None)

    def with_mapping(self, mapping: LeaderFollowerMap) -> KinematicPipeline:
        """The same pipeline with a new map (after an alpha change or a re-anchor)."""
        twin = object.__new__(KinematicPipeline)
        twin.__dict__.update(self.__dict__)
        twin.mapping = mapping
        return twin
