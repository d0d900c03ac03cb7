"""What one recorded episode is made of: its metadata, its steps, the camera specs and the kinematics it is stamped with."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from copilot.errors import RecordingError
from copilot.geometry import quat_from_matrix
from copilot.kinematics import RobotModel
from copilot.messages import CameraFrame, FollowerCommand, FollowerState, LeaderState, MapState, Mode
from copilot.recording.schema import (
    KINDS,
    SCHEMA_VERSION,
)

__all__ = ["CameraSpec", "EpisodeMeta", "Step", "Kinematics", "nan_vector", "NAN3", "NAN4", "FloatArray"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, kw_only=True, slots=True)
class CameraSpec:
    """A recorded camera: ``images/<name>`` is (N, height, width, 3) uint8.

    Attributes:
        name: the camera's name.
        width: image width [px].
        height: image height [px].
    """

    name: str
    width: int
    height: int


@dataclass(frozen=True, kw_only=True)
class EpisodeMeta:
    """What a file's attributes say about it (``docs/dataset.md``, file attributes).

    Attributes:
        kind: "demo" or "clip".
        task: the task's name (a directory under the recording root).
        leader_robot, follower_robot: robot names from the URDFs.
        leader_urdf_sha256, follower_urdf_sha256: hashes of the URDF files.
        follower_joint_names: joint order of every follower array.
        leader_dof: number of leader joints (m).
        alpha: alpha when the file was opened [-].
        session_id: one id per controller run.
        start_time: when the file was opened, ISO 8601 UTC.
        software_version: copilot's version.
        rate_hz: recording rate [Hz].
        pre_steps: steps before the takeover kept at the start of a clip.
        cameras: the recorded cameras, in order.
        sim: recorded in simulation.
    """

    kind: str
    task: str
    leader_robot: str
    follower_robot: str
    leader_urdf_sha256: str
    follower_urdf_sha256: str
    follower_joint_names: tuple[str, ...]
    leader_dof: int
    alpha: float
    session_id: str
    start_time: str
    software_version: str
    rate_hz: float
    pre_steps: int
    cameras: tuple[CameraSpec, ...] = ()
    sim: bool = False

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise RecordingError(f"kind must be one of {', '.join(KINDS)}; got {self.kind!r}")

    def attrs(self) -> dict[str, Any]:
        """The file attributes, as written at open."""
        return {
            "schema_version": SCHEMA_VERSION,
            "kind": self.kind,
            "task": self.task,
            "leader_robot": self.leader_robot,
            "follower_robot": self.follower_robot,
            "leader_urdf_sha256": self.leader_urdf_sha256,
            "follower_urdf_sha256": self.follower_urdf_sha256,
            "follower_joint_names": json.dumps(list(self.follower_joint_names)),
            "alpha": float(self.alpha),
            "session_id": self.session_id,
            "start_time": self.start_time,
            "software_version": self.software_version,
            "rate_hz": float(self.rate_hz),
            "pre_steps": int(self.pre_steps if self.kind == "clip" else 0),
            "cameras": json.dumps([c.name for c in self.cameras]),
            "sim": bool(self.sim),
            "complete": False,
            "steps": 0,
            "dropped_steps": 0,
            "end_reason": "",
        }


@dataclass(frozen=True, kw_only=True, slots=True)
class Step:
    """One recording step: the latest bus values at ``t_ns``, by reference (messages are immutable).

    Attributes:
        t_ns: the step's sample time [ns].
        mode: the controller's mode.
        command: the forwarded follower command (the action), or None before the first.
        follower: the latest follower state.
        leader: the latest leader state.
        map: the latest map parameters.
        policy: the policy's latest proposal when fresh, else None.
        frames: the latest frame of each recorded camera (in the cameras' order), None if none.
    """

    t_ns: int
    mode: Mode
    command: FollowerCommand | None
    follower: FollowerState | None
    leader: LeaderState | None
    map: MapState | None
    policy: FollowerCommand | None
    frames: tuple[CameraFrame | None, ...] = ()


class Kinematics:
    """The poses a step records: follower end effector and leader handle (writer thread only).

    Args:
        follower: the follower's model (copied: Pinocchio buffers are per thread).
        leader: the leader's model (copied).
    """

    def __init__(self, follower: RobotModel, leader: RobotModel) -> None:
        self.follower = follower.copy()
        self.leader = leader.copy()
        # As the pipeline does: a leader with a full wrist measures orientation by FK, else the IMU.
        self._leader_has_wrist = leader.dof >= 6
        self.n = follower.dof
        self.m = leader.dof

    def ee(self, q: FloatArray | None) -> tuple[FloatArray, FloatArray]:
        """(position (3,) [m], quaternion (4,) w, x, y, z) of the follower's end effector; NaN if unknown."""
        if q is None or q.shape != (self.n,) or not math.isfinite(float(q.sum())):
            return NAN3, NAN4
        pose = self.follower.fk(q)
        return pose.position, quat_from_matrix(pose.rotation)

    def handle(self, ls: LeaderState | None) -> tuple[FloatArray, FloatArray]:
        """(position (3,) [m], quaternion (4,)) of the leader's handle; NaN if unknown."""
        if ls is None or ls.q.shape != (self.m,) or not math.isfinite(float(ls.q.sum())):
            return NAN3, NAN4
        pose = self.leader.fk(ls.q)
        rot = pose.rotation if ls.orientation is None or self._leader_has_wrist else ls.orientation
        if not math.isfinite(float(np.sum(rot))):
            return pose.position, NAN4
        return pose.position, quat_from_matrix(rot)


NAN3 = np.full(3, np.nan)


NAN4 = np.full(4, np.nan)


def nan_vector(n: int) -> FloatArray:
    return np.full(n, np.nan)
