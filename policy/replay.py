"""A replay policy: plays back the last teleoperated segment, back and forth.

It records every command the human sends; when it takes control it plays the segment that just
ended *backwards* from its end, which is where the follower is at that instant, then forwards, and
so on. The hand-over is therefore seamless without any planning, and the policy channel has real,
continuous motion to serve until a learned policy replaces it.
"""

from __future__ import annotations

import numpy as np

from copilot.messages import FollowerCommand, Source
from copilot.policy import Observation, Policy, PolicyOutput

__all__ = ["ReplayPolicy"]


class ReplayPolicy(Policy):
    """Ping-pong playback of the last human segment.

    Args:
        max_seconds: longest segment kept [s]; older samples of a long segment are dropped.
        min_samples: a segment shorter than this is ignored (a stray tick is not a demonstration).
    """

    name = "replay"
    version = "replay-1"

    def __init__(self, max_seconds: float = 60.0, min_samples: int = 50) -> None:
        self.max_ns = int(max_seconds * 1e9)
        self.min_samples = min_samples
        self._rec_t: list[int] = []
        self._rec_q: list[np.ndarray] = []
        self._rec_g: list[float] = []
        self._last_source: Source | None = None
        self._seg_t: np.ndarray | None = None
        self._seg_q: np.ndarray | None = None
        self._seg_g: np.ndarray | None = None
        self._t0_ns = 0

    def observe(self, cmd: FollowerCommand) -> None:
        if cmd.source is Source.HUMAN:
            if self._last_source is not Source.HUMAN:
                self._rec_t, self._rec_q, self._rec_g = [], [], []
            self._rec_t.append(cmd.t_ns)
            self._rec_q.append(cmd.q)
            self._rec_g.append(cmd.gripper)
            while self._rec_t and self._rec_t[-1] - self._rec_t[0] > self.max_ns:
                del self._rec_t[0], self._rec_q[0], self._rec_g[0]
        self._last_source = cmd.source

    @property
    def segment_seconds(self) -> float:
        """Duration of the segment being played [s] (0 when none)."""
        if self._seg_t is None:
            return 0.0
        return float(self._seg_t[-1] - self._seg_t[0]) * 1e-9

    def reset(self, obs: Observation) -> None:
        if len(self._rec_t) >= self.min_samples:
            t = np.asarray(self._rec_t, dtype=np.int64)
            self._seg_t = (t - t[0]).astype(np.float64) * 1e-9
            self._seg_q = np.asarray(self._rec_q)
            self._seg_g = np.asarray(self._rec_g)
        self._t0_ns = obs.t_ns

    def act(self, obs: Observation) -> PolicyOutput:
        if self._seg_t is None or self._seg_q is None or self._seg_g is None:
            return PolicyOutput(np.array(obs.q), obs.gripper)  # nothing to replay: stay put
        duration = self._seg_t[-1]
        if duration <= 0.0:
            return PolicyOutput(self._seg_q[-1].copy(), float(self._seg_g[-1]))
        # Phase runs 0 -> 2 * duration: first backwards from the end, then forwards.
        phase = ((obs.t_ns - self._t0_ns) * 1e-9) % (2.0 * duration)
        s = duration - phase if phase < duration else phase - duration
        q = np.array([np.interp(s, self._seg_t, self._seg_q[:, j]) for j in range(self._seg_q.shape[1])])
        return PolicyOutput(q, float(np.interp(s, self._seg_t, self._seg_g)))
