"""The scripted operator: a model of a person who solves a task by moving the leader, and decides
when to take over from the policy.

:class:`ScriptedOperator` is an :class:`~sim.leader.OperatorModel`: the simulated leader asks it
where the hand is, so its demonstrations go through the same path as a person's (leader joints ->
leader FK -> workspace map -> follower IK -> follower). It looks at the scene (the task's expert
:class:`~sim.tasks.base.Plan`, the fingertips, the objects) with a reaction delay, and moves its hand
in the *leader* frame with a velocity proportional to the error it sees in the *follower* frame.
The gain is a property of the hand, not of alpha: with alpha 2.0 the loop is fast and overshoots
(the feedback is late), with alpha 0.5 it is slow and smooth, and every millimetre of hand tremor
is 2.0 or 0.5 mm at the follower. That is the paper's Fig. 5 mechanism, modelled rather than
scripted. The operator presses the alpha key (``SET_ALPHA`` through the controller) as each
waypoint asks: 2.0 to transport, 0.5 to align.

Noise (all in the hand's frame, the same at any alpha): physiological tremor (a resonance near
10 Hz), a slow wander (Ornstein-Uhlenbeck), speed-dependent motor noise, and a slowly varying
misjudgement of the error seen (a floor plus a fraction of the distance, as in Weber's law).

:class:`Gate` is the HG-DAgger decision, made on the same delayed view: take over when the policy
stalls (no phase progress for a while, or no motion), strays from the expert's path, or is about
to fail (closing the fingers away from the grasp, opening them away from the goal, losing the
object); hand back once the phase that went wrong is complete.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np
from numpy.typing import NDArray

from copilot.errors import ConfigError
from copilot.messages import OperatorAction
from sim.leader import HandSample, OperatorModel
from sim.tasks.base import Plan, Task, Waypoint, wrap_angle

__all__ = [
    "HandConfig",
    "GateConfig",
    "OperatorProfile",
    "operator_profile",
    "OPERATOR_PROFILES",
    "Percept",
    "ScriptedOperator",
    "Gate",
    "Takeover",
    "path_distance",
]

FloatArray = NDArray[np.float64]
Send = Callable[[OperatorAction, float | None], None]
# How far the hand may press past the handle when the device is at a limit [m].
_HAND_SLACK_M = 0.02


@dataclass(frozen=True, kw_only=True)
class HandConfig:
    """The person: eyes, decisions and hand.

    Attributes:
        reaction_s: delay from what happens to what the hand does about it [s].
        decision_hz: how often the person updates what the hand should do [Hz].
        gain: hand speed per metre of error seen at the follower [1/s]; not rescaled by alpha.
        foresight: how much of its own hand motion since the (late) view the person expects to
            see at the follower, as a fraction of what alpha makes of it [-]. People predict
            their own motion (an efference copy); 1 would cancel the delay, less leaves the
            overshoot that grows with alpha.
        max_speed: fastest hand motion [m/s].
        max_accel: largest hand acceleration [m/s^2]; gives bell-shaped reaches.
        tremor_m: RMS of the tremor of the hand [m] (leader frame).
        tremor_hz: tremor frequency [Hz].
        wander_m: RMS of the slow wander of the hand [m].
        wander_s: correlation time of the wander [s].
        motor_noise: std of the hand velocity noise as a fraction of its speed [-].
        misjudge_m: floor of the error misjudgement (RMS per axis) [m].
        misjudge_rel: its part proportional to the distance [-].
        misjudge_s: correlation time of the misjudgement [s].
        yaw_gain: wrist rotation speed per radian of yaw error seen [1/s].
        max_yaw_rate: fastest wrist rotation [rad/s].
        yaw_tol: a yaw error below this counts as aligned [rad].
        grip_s: time for the trigger to travel fully [s].
        retry_s: a waypoint not reached in this long sends the hand back one step (lift, realign) [s].
        coarse_alpha: the transport scale [-]; a waypoint at a smaller one is fine work.
        fine_range: fine work farther than this from its goal starts the phase over [m].
        resume_range: a takeover starts from the earliest step of the phase within this of where
            the scene is (a local correction), when the scene is at none of them [m].
        dwell_s: after each waypoint reached (and its own dwell), the person checks the step
            while going on to the next one slowly: for this long the hand moves at no more than
            ``check_speed`` of its top speed [s]. Not a dead stop: a hold teaches the policy
            "in this state, stay" for a whole chunk, and the policy then stalls there (measured,
            docs/experiment.md).
        grab_s: after taking hold of the handle (a takeover, the start of a demo) the hand starts
            as slowly, for this long: the time a person spends getting a grip and their
            bearings [s].
        check_speed: the fraction of ``max_speed`` (and ``max_yaw_rate``) the hand keeps to while
            it checks a step or gets its grip [-].
    """

    reaction_s: float = 0.15
    decision_hz: float = 50.0
    gain: float = 3.5
    foresight: float = 0.7
    max_speed: float = 0.15
    max_accel: float = 2.0
    tremor_m: float = 0.0006
    tremor_hz: float = 9.0
    wander_m: float = 0.0015
    wander_s: float = 0.8
    motor_noise: float = 0.06
    misjudge_m: float = 0.0003
    misjudge_rel: float = 0.03
    misjudge_s: float = 0.4
    yaw_gain: float = 3.0
    max_yaw_rate: float = 1.5
    yaw_tol: float = 0.05
    grip_s: float = 0.3
    retry_s: float = 4.0
    coarse_alpha: float = 2.0
    fine_range: float = 0.08
    resume_range: float = 0.04
    dwell_s: float = 0.0
    grab_s: float = 0.0
    check_speed: float = 0.3

    def __post_init__(self) -> None:
        for name in (
            "decision_hz",
            "gain",
            "max_speed",
            "max_accel",
            "tremor_hz",
            "wander_s",
            "misjudge_s",
            "yaw_gain",
            "max_yaw_rate",
            "yaw_tol",
            "grip_s",
            "retry_s",
            "coarse_alpha",
            "fine_range",
            "resume_range",
            "check_speed",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"HandConfig.{name} must be a finite number > 0, got {v!r}")
        for name in (
            "reaction_s",
            "tremor_m",
            "wander_m",
            "motor_noise",
            "misjudge_m",
            "misjudge_rel",
            "foresight",
            "dwell_s",
            "grab_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"HandConfig.{name} must be a finite number >= 0, got {v!r}")
        if self.check_speed > 1:
            raise ConfigError(f"HandConfig.check_speed is a fraction of max_speed in (0, 1], got {self.check_speed!r}")


@dataclass(frozen=True, kw_only=True)
class OperatorProfile:
    """A kind of operator: the hand, the takeover decision and how long a task's steps take.

    Attributes:
        name: what it is called (``copilot experiment --operator NAME``).
        hand: the hand model.
        gate: the takeover decision.
        time_scale: the task's time limits (demonstration, evaluation stages) are multiplied by
            this, since a policy imitating a slower operator is slower too [-].
        source: where its figures come from.
    """

    name: str
    hand: HandConfig
    gate: GateConfig
    time_scale: float = 1.0
    source: str = ""


def _profiles() -> dict[str, OperatorProfile]:
    fast = OperatorProfile(
        name="fast",
        hand=HandConfig(),
        gate=GateConfig(),
        time_scale=1.0,
        source="a deft scripted hand: a can demonstration in about 8 s",
    )
    # A person on the small leader, calibrated to the paper's collection times (can: 501.7 s for
    # 20 demonstrations, 25 s each; square: 713.7 s, 36 s each; docs/experiment.md): reaching at a
    # third of the scripted hand's speed and acceleration, a teleoperation reaction of 0.35 s, 2 s
    # of moving on at a quarter speed while checking each step, 1 s as slow while getting a grip on
    # the handle after taking over, and 0.6 s from seeing that the policy is going wrong to
    # pressing the key.
    human = OperatorProfile(
        name="human",
        hand=HandConfig(
            reaction_s=0.35,
            gain=1.6,
            max_speed=0.05,
            max_accel=0.6,
            yaw_gain=1.5,
            max_yaw_rate=0.6,
            grip_s=0.8,
            retry_s=10.0,
            dwell_s=2.0,
            grab_s=1.0,
            check_speed=0.25,
        ),
        gate=GateConfig(phase_s=24.0, idle_s=4.0, idle_speed=0.003, grace_s=1.5, settle_s=0.5, give_up_s=45.0, notice_s=0.6),
        time_scale=3.0,
        source="the paper's per-demonstration times (can 25.1 s, square 35.7 s) and a 0.35 s teleoperation reaction",
    )
    # The same person correcting concisely, as the paper's do: handing back as soon as the arm is
    # back on the expert's path (one waypoint reached) after the 0.6 s it takes them to decide,
    # instead of finishing the phase that went wrong (issue 33; calibrated on no evaluation seed:
    # the decision time is this person's notice time).
    concise = OperatorProfile(
        name="human-concise",
        hand=human.hand,
        gate=replace(human.gate, hand_back="mended", mend_steps=1, decide_s=human.gate.notice_s),
        time_scale=human.time_scale,
        source=human.source + "; hands back once the correction is back on the expert's path",
    )
    return {p.name: p for p in (fast, human, concise)}


def operator_profile(name: str) -> OperatorProfile:
    """The named operator profile (``OPERATOR_PROFILES``).

    Raises:
        ConfigError: an unknown name (the message lists the known ones).
    """
    profiles = _profiles()
    if name not in profiles:
        raise ConfigError(f"operator: unknown profile {name!r}; known: {', '.join(profiles)}")
    return profiles[name]


OPERATOR_PROFILES = ("fast", "human", "human-concise")


@dataclass(frozen=True, slots=True)
class Percept:
    """What the operator saw at one instant.

    Attributes:
        t_s: when [s].
        plan: the expert's plan from that state.
        tcp: (3,) fingertips [m].
        closing_yaw: yaw of the gripper's closing axis [rad].
        points: position of every body a waypoint of the plan refers to [m].
        stages: the task's stage checks then.
        gripper_cmd: the gripper command forwarded to the follower then, 0 .. 1 [-].
        gripper_state: how closed the fingers were then, 0 open .. 1 closed [-].
    """

    t_s: float
    plan: Plan
    tcp: FloatArray
    closing_yaw: float
    points: dict[str, FloatArray]
    stages: tuple[bool, bool]
    gripper_cmd: float
    gripper_state: float


def look(
    task: Task, data: mujoco.MjData, t_s: float, gripper_cmd: float, planner: Callable[[mujoco.MjData], Plan] | None = None
) -> Percept:
    """A percept of the scene now (``planner`` replaces the task's plan, e.g. for a study)."""
    plan = (planner or task.plan)(data)
    tcp = task.tcp(data)
    points = {"tcp": tcp}
    for w in plan.waypoints:
        if w.point not in points:
            points[w.point] = task.pos(data, w.point)
    return Percept(t_s, plan, tcp, task.closing_yaw(data), points, task.stages(data), gripper_cmd, task.closure(data))


def _resume_at(plan: Plan, p: Percept, near: float = 0.0) -> int:
    """Where a takeover in the middle of ``plan`` starts: the latest waypoint the scene is already
    at (within its tolerance); else the earliest one within ``near`` of where the scene is (a
    local correction: a grasp 1 cm off is realigned from just above, not from the safe height);
    else 0.

    Never a step that changes the grip (closing, opening): the operator took over because that
    step was going wrong, so it comes to it again from the step before.
    """
    wps = plan.waypoints
    candidates = [i for i in range(1, len(wps)) if wps[i].gripper == wps[i - 1].gripper]
    dist = {i: float(np.linalg.norm(wps[i].target - p.points[wps[i].point])) for i in candidates}
    for i in reversed(candidates):
        if dist[i] <= wps[i].tol:
            return i
    for i in candidates:
        if dist[i] <= near:
            return i
    return 0


class _Eyes:
    """A delay line of percepts: the operator acts on what it saw ``reaction_s`` ago."""

    def __init__(self, delay_s: float) -> None:
        self.delay_s = delay_s
        self._q: deque[Percept] = deque()
        self.current: Percept | None = None

    def see(self, p: Percept) -> Percept:
        self._q.append(p)
        while len(self._q) > 1 and self._q[1].t_s <= p.t_s - self.delay_s + 1e-9:
            self._q.popleft()
        self.current = self._q[0]
        return self._q[0]


def _rot(axis: FloatArray, angle: float) -> FloatArray:
    """Rotation matrix of ``angle`` [rad] about the unit ``axis`` (Rodrigues)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


class _HandNoise:
    """Tremor (a lightly damped 2nd-order resonance driven by white noise) plus an OU wander, per axis."""

    def __init__(self, cfg: HandConfig, rng: np.random.Generator) -> None:
        self.cfg, self.rng = cfg, rng
        self.x = np.zeros(3)  # tremor displacement [m]
        self.v = np.zeros(3)  # tremor velocity [m/s]
        self.w = np.zeros(3)  # wander [m]

    def step(self, dt: float) -> FloatArray:
        c = self.cfg
        if dt <= 0:
            return self.x + self.w
        wn, zeta = 2 * math.pi * c.tremor_hz, 0.2
        # White-noise intensity giving a stationary RMS of tremor_m: var = q / (4 zeta wn^3).
        q = c.tremor_m**2 * 4 * zeta * wn**3
        n = int(math.ceil(dt / 0.002))  # sub-steps keep the 9 Hz oscillator stable at any rate
        h = dt / n
        for _ in range(n):
            a = -2 * zeta * wn * self.v - wn * wn * self.x
            self.v = self.v + h * a + math.sqrt(q * h) * self.rng.standard_normal(3)
            self.x = self.x + h * self.v
        theta = 1.0 / c.wander_s
        self.w = self.w * math.exp(-theta * dt) + c.wander_m * math.sqrt(
            1 - math.exp(-2 * theta * dt)
        ) * self.rng.standard_normal(3)
        return self.x + self.w


class ScriptedOperator(OperatorModel):
    """A person who solves the task on the leader.

    Args:
        task: the attached task (its plan and checks).
        data: the live simulation state the person looks at.
        send: sends an operator command through the controller (the alpha key).
        alignment: (3, 3) rotation from the leader base frame to the follower base frame (the
            map's), which the person knows from looking: hand right moves the follower right.
        gripper_cmd: the gripper command forwarded to the follower now, 0 .. 1 (what the person
            sees the gripper do).
        alpha: the scale in use when the operator starts [-].
        config: the hand model.
        rng: the source of all its noise.
        planner: what the person sets out to do; default the task's expert plan.
        refresh: brings ``data`` up to date before each look, where the simulation runs elsewhere
            (a realtime follower's physics process); None when ``data`` is the live state.
    """

    def __init__(
        self,
        task: Task,
        data: mujoco.MjData,
        send: Send,
        *,
        alignment: FloatArray,
        gripper_cmd: Callable[[], float],
        alpha: float,
        config: HandConfig | None = None,
        rng: np.random.Generator | None = None,
        planner: Callable[[mujoco.MjData], Plan] | None = None,
        refresh: Callable[[], object] | None = None,
    ) -> None:
        self.task, self.data, self.send = task, data, send
        self.planner = planner
        self.refresh = refresh
        self.cfg = config or HandConfig()
        self.rng = rng or np.random.default_rng(0)
        self.alignment = np.asarray(alignment, dtype=np.float64)
        self._up_leader = self.alignment.T @ np.array([0.0, 0.0, 1.0])  # the follower's vertical, in the hand's frame
        self.gripper_cmd = gripper_cmd
        self.alpha = float(alpha)
        self.driving = False
        self.trigger = 0.0
        self.rotation = np.eye(3)
        self._intent = np.zeros(3)  # where the hand means to be [m], leader frame
        self._vel = np.zeros(3)  # its velocity [m/s]
        self._omega = 0.0  # wrist yaw rate [rad/s]
        self._noise = _HandNoise(self.cfg, self.rng)
        self._misjudge = np.zeros(3)
        self._eyes = _Eyes(self.cfg.reaction_s)
        self._last_t: float | None = None
        self._next_decision = 0.0
        self._grab: FloatArray | None = None  # handle position to grab at the next sample
        self._careful_until = 0.0  # the hand moves slowly until then (getting a grip, checking a step) [s]
        self._target_vel = np.zeros(3)  # hand velocity the person means [m/s]
        self._motions: deque[tuple[float, FloatArray]] = deque()  # (t, intent): the efference copy
        self._target_omega = 0.0  # wrist yaw rate meant [rad/s]
        self._gripper_goal = 0.0  # trigger position meant [-]
        # Plan following.
        self.key = ""
        self.cursor = 0
        self._reached_at: float | None = None
        self._wp_since = 0.0
        self.waypoint: Waypoint | None = None
        self.trace: list[tuple[float, str, int]] = []  # (t, key, cursor) on every change, for logs
        self.steps_done = 0  # waypoints reached since the hand was last engaged

    # ------------------------------------------------------------------ engagement
    def engage(self) -> None:
        """Grab the handle (where it is) and start driving; the trigger starts where the gripper is."""
        if not self.driving:
            self.driving = True
            self._grab = None  # set from the handle at the next sample
            self.trigger = float(min(1.0, max(0.0, self.gripper_cmd())))
            self._vel[:] = 0.0
            self._omega = 0.0
            self._motions.clear()
            self.key, self.cursor, self._reached_at = "", 0, None
            self.steps_done = 0

    def release(self) -> None:
        """Let go of the handle (the policy drives; the leader mirrors the follower)."""
        self.driving = False

    # ------------------------------------------------------------------ perception
    def perceive(self, t_s: float) -> Percept:
        """Look at the scene now; returns what the person acts on (seen ``reaction_s`` ago)."""
        if self.refresh is not None:
            self.refresh()
        return self._eyes.see(look(self.task, self.data, t_s, self.gripper_cmd(), self.planner))

    @property
    def seen(self) -> Percept | None:
        """The delayed percept of the last decision."""
        return self._eyes.current

    # ------------------------------------------------------------------ OperatorModel
    def sample(self, t_s: float, handle: FloatArray) -> HandSample:
        dt = 0.0 if self._last_t is None else max(0.0, t_s - self._last_t)
        self._last_t = t_s
        noise = self._noise.step(dt)
        if not self.driving:
            return HandSample(np.array(handle, dtype=np.float64), self.rotation, False, self.trigger)
        if self._grab is None:
            self._grab = np.array(handle, dtype=np.float64)
            self._intent = self._grab - noise  # the hand closes on the handle without moving it
            self._careful_until = t_s + self.cfg.grab_s
        if t_s + 1e-12 >= self._next_decision:
            self._decide(t_s)
            self._next_decision = t_s + 1.0 / self.cfg.decision_hz
        self._move(dt)
        # The device stops the hand at the edge of its workspace: the intention cannot run away
        # from the handle (and come back late) when the hand pushes against a joint limit.
        lag = self._intent + noise - np.asarray(handle, dtype=np.float64)
        n = float(np.linalg.norm(lag))
        if n > _HAND_SLACK_M:
            self._intent -= lag * (1.0 - _HAND_SLACK_M / n)
            self._vel[:] = 0.0
        return HandSample(self._intent + noise, self.rotation, True, self.trigger)

    # ------------------------------------------------------------------ the person's loop
    def _decide(self, t_s: float) -> None:
        p = self.perceive(t_s)
        plan = p.plan
        if plan.key != self.key:
            # Taking over in the middle of a phase, a person carries on from where the follower
            # is (the can already over the bin: just open), not from the phase's first step.
            start = _resume_at(plan, p, self.cfg.resume_range) if not self.key else 0
            self.key, self.cursor, self._reached_at, self._wp_since = plan.key, start, None, t_s
            self.trace.append((t_s, plan.key, start))
        if plan.done:
            self.waypoint = None
            self._target_vel = np.zeros(3)
            self._target_omega = 0.0
            return
        n = len(plan.waypoints)
        self.cursor = min(self.cursor, n - 1)
        wp = plan.waypoints[self.cursor]
        if (
            self.cursor > 0
            and wp.alpha < self.cfg.coarse_alpha
            and np.linalg.norm(wp.target - p.points[wp.point]) > self.cfg.fine_range
        ):
            # Fine work only near the goal: the object moved away (pushed, dropped), so the phase
            # starts over at the coarse scale instead of chasing it at 0.5 (twice the hand travel).
            self.cursor = 0
            self._reached_at, self._wp_since = None, t_s
            self.trace.append((t_s, plan.key, 0))
            wp = plan.waypoints[0]
        self.waypoint = wp
        if abs(wp.alpha - self.alpha) > 1e-9:
            self.alpha = wp.alpha
            self.send(OperatorAction.SET_ALPHA, wp.alpha)
        # What the person expects the follower to have done since the view it acts on: its own
        # hand motion since then, scaled by what it makes of alpha.
        self._motions.append((t_s, self._intent.copy()))
        while len(self._motions) > 1 and self._motions[1][0] <= p.t_s + 1e-9:
            self._motions.popleft()
        moved = self._intent - self._motions[0][1]
        gap = wp.target - p.points[wp.point]  # as seen, late
        err = gap - self.cfg.foresight * self.alpha * (self.alignment @ moved)
        c = self.cfg
        # The misjudgement drifts slowly: a person looking at a gap misreads it for a while.
        sd = c.misjudge_m + c.misjudge_rel * float(np.linalg.norm(err))
        h = 1.0 / c.decision_hz
        decay = math.exp(-h / c.misjudge_s)
        self._misjudge = self._misjudge * decay + math.sqrt(1 - decay * decay) * self.rng.standard_normal(3)
        seen_err = err + sd * self._misjudge
        # Arrival is judged on the (late) view itself, not on the prediction: a person waits to
        # see the gripper there, which also waits out the motion.
        dist = float(np.linalg.norm(gap + sd * self._misjudge))
        v = c.gain * (self.alignment.T @ seen_err)
        speed = float(np.linalg.norm(v))
        careful = c.check_speed if t_s < self._careful_until else 1.0
        if speed > careful * c.max_speed:
            v *= careful * c.max_speed / speed
            speed = careful * c.max_speed
        v = v + c.motor_noise * speed * self.rng.standard_normal(3)
        self._target_vel = v
        yaw_err = 0.0 if wp.yaw is None else wrap_angle(wp.yaw - p.closing_yaw, math.pi)
        top_yaw = careful * c.max_yaw_rate
        self._target_omega = float(np.clip(c.yaw_gain * yaw_err, -top_yaw, top_yaw))
        # The trigger goes where the waypoint wants it.
        reached = dist <= wp.tol and abs(yaw_err) <= c.yaw_tol and abs(self.trigger - wp.gripper) < 0.02
        if reached:
            if self._reached_at is None:
                self._reached_at = t_s
            if t_s - self._reached_at >= wp.dwell_s and self.cursor < n - 1:
                self.cursor += 1
                self.steps_done += 1
                self._reached_at, self._wp_since = None, t_s
                self._careful_until = t_s + c.dwell_s  # checking the step just done, moving on slowly
                self.trace.append((t_s, plan.key, self.cursor))
        else:
            self._reached_at = None
            if t_s - self._wp_since > c.retry_s and self.cursor > 0:
                # Stuck (a disk sitting on the pole's rim, a nut on the peg's edge): back off one
                # step and come again.
                self.cursor -= 1
                self._wp_since = t_s
                self.trace.append((t_s, plan.key, self.cursor))
        self._gripper_goal = wp.gripper

    def _move(self, dt: float) -> None:
        if dt <= 0:
            return
        c = self.cfg
        dv = self._target_vel - self._vel
        n = float(np.linalg.norm(dv))
        if n > c.max_accel * dt:
            dv *= c.max_accel * dt / n
        self._vel = self._vel + dv
        self._intent = self._intent + self._vel * dt
        if self._target_omega != 0.0 or self._omega != 0.0:
            # The wrist's rate changes smoothly too (8 rad/s^2: a quarter turn takes about a second).
            self._omega += float(np.clip(self._target_omega - self._omega, -8.0 * dt, 8.0 * dt))
            self.rotation = _rot(self._up_leader, self._omega * dt) @ self.rotation
        step = dt / c.grip_s
        self.trigger += float(np.clip(self._gripper_goal - self.trigger, -step, step))


# ---------------------------------------------------------------------------------- gating
@dataclass(frozen=True, kw_only=True)
class GateConfig:
    """When the operator takes over from the policy (HG-DAgger style).

    Attributes:
        phase_s: a phase (grasp, place) not completed in this long is a stall [s].
        idle_s: the fingertips moving slower than ``idle_speed`` for this long is a stall [s].
        idle_speed: below this the policy counts as not moving [m/s].
        stray_m: fingertips farther than this from the expert's path [m].
        grasp_tol: closing the fingers with the fingertips farther than this (horizontally) from
            the grasp point is about to fail the grasp [m].
        grasp_height_tol: the same, vertically [m].
        release_tol: opening them with the object farther than this from where it must go is
            about to fail the placement [m].
        grace_s: after a hand-back (or the start), no takeover for this long [s].
        settle_s: hand back this long after the phase is complete [s].
        policy_alpha: the scale set before handing back [-].
        give_up_s: a takeover that has not put its phase right in this long is given up (the
            scene is beyond what the operator can mend): a person would reset the scene, and
            the rollout ends [s]. An object the task needs upright lying tipped over is given
            up at once.
        notice_s: from seeing that a takeover is needed to pressing the key [s]: a person
            watching the policy decides, then acts; the policy goes on meanwhile.
        hand_back: when the operator hands back: "phase" (once the phase that went wrong is
            complete, ``settle_s`` after; the frozen protocol's) or "mended" (a concise
            correction, the paper's: also as soon as the hand has reached ``mend_steps`` of the
            expert's waypoints since taking over, i.e. the arm is back on the expert's path past
            where it went wrong, and ``decide_s`` has passed since).
        mend_steps: waypoints reached that count as mended ("mended") [-].
        decide_s: a person's decision time from seeing the arm on track to pressing the key
            ("mended") [s].
    """

    phase_s: float = 8.0
    idle_s: float = 2.0
    idle_speed: float = 0.005
    stray_m: float = 0.10
    grasp_tol: float = 0.012
    grasp_height_tol: float = 0.025
    release_tol: float = 0.03
    grace_s: float = 1.0
    settle_s: float = 0.3
    policy_alpha: float = 2.0
    give_up_s: float = 15.0
    notice_s: float = 0.0
    hand_back: str = "phase"
    mend_steps: int = 1
    decide_s: float = 0.6

    def __post_init__(self) -> None:
        if self.hand_back not in ("phase", "mended"):
            raise ConfigError(f"GateConfig.hand_back must be phase or mended, got {self.hand_back!r}")
        if not (isinstance(self.mend_steps, int) and self.mend_steps >= 1):
            raise ConfigError(f"GateConfig.mend_steps must be an integer >= 1, got {self.mend_steps!r}")
        for name in (
            "phase_s",
            "idle_s",
            "idle_speed",
            "stray_m",
            "grasp_tol",
            "grasp_height_tol",
            "release_tol",
            "policy_alpha",
            "give_up_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"GateConfig.{name} must be a finite number > 0, got {v!r}")
        for name in ("grace_s", "settle_s", "notice_s", "decide_s"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"GateConfig.{name} must be >= 0, got {getattr(self, name)!r}")


def path_distance(p: FloatArray, path: list[FloatArray]) -> float:
    """Distance from ``p`` (3,) to a polyline of (3,) points [m]."""
    if len(path) == 1:
        return float(np.linalg.norm(p - path[0]))
    best = math.inf
    for a, b in zip(path[:-1], path[1:]):
        ab = b - a
        L2 = float(ab @ ab)
        s = 0.0 if L2 <= 0 else min(1.0, max(0.0, float((p - a) @ ab) / L2))
        best = min(best, float(np.linalg.norm(p - (a + s * ab))))
    return best


@dataclass(frozen=True, slots=True)
class Takeover:
    """One intervention.

    Attributes:
        t_s: when the operator took over [s].
        reason: why ("stall: ...", "stray: ...", "about to fail: ...").
        phase: the phase key it happened in.
        t_back_s: when control went back to the policy [s] (None: never, the episode ended).
    """

    t_s: float
    reason: str
    phase: str
    t_back_s: float | None = None


@dataclass
class Gate:
    """Watches the policy through the operator's (delayed) eyes and takes over when it must.

    Call :meth:`update` at the operator's decision rate while the policy drives and while the
    operator does; it sends TAKE_OVER and HAND_BACK through ``send`` and engages or releases the
    operator's hand.
    """

    operator: ScriptedOperator
    send: Send
    config: GateConfig = field(default_factory=GateConfig)
    takeovers: list[Takeover] = field(default_factory=list)
    _since_s: float = 0.0
    _phase_key: str = ""
    _phase_index: int = -1
    _phase_start_s: float = 0.0
    _phase_start_tcp: FloatArray | None = None
    _moving_s: float = 0.0
    _last_tcp: FloatArray | None = None
    _last_t: float | None = None
    _taken_index: int = -1
    _complete_s: float | None = None
    _last_grip: tuple[float, float] | None = None
    gave_up_s: float | None = None  # when the operator gave up a takeover (None: never)
    gave_up_why: str = ""
    gave_up_mid_takeover: bool = False  # the operator was in control then (its clip is no mend)
    _pending: tuple[float, str] | None = None  # (when it was seen, why): a takeover decided, not yet made
    _mended_s: float | None = None  # when a concise correction saw the arm back on track ("mended")

    @property
    def in_control(self) -> bool:
        """Whether the operator drives now."""
        return self.operator.driving

    def start(self, t_s: float) -> None:
        """The policy has just been given control."""
        self._since_s = t_s
        self._last_t = None

    def update(self, t_s: float) -> str | None:
        """One look; returns the reason of a takeover made now, else None."""
        op = self.operator
        if op.driving:
            # The operator's own loop perceives; act on its latest view.
            p = op.seen
            if p is None:
                return None
            if self.gave_up_s is None and self.takeovers:
                # Beyond mending: the object lies tipped over (seen at once), or the mend has
                # gone on too long. The open takeover's clip shows no correction.
                tipped = op.task.tipped(op.data)
                if tipped is not None or t_s - self.takeovers[-1].t_s > self.config.give_up_s:
                    self._give_up(
                        t_s,
                        f"the {tipped} tipped over" if tipped else f"no mend within {self.config.give_up_s:.0f} s",
                        mid_takeover=True,
                    )
                    return None
            if p.plan.index > self._taken_index or p.plan.done:
                if self._complete_s is None:
                    self._complete_s = t_s
                if t_s - self._complete_s >= self.config.settle_s and not p.plan.done:
                    self._hand_back(t_s)
                    return None
            else:
                self._complete_s = None
            if self.config.hand_back == "mended" and not p.plan.done:
                if op.steps_done < self.config.mend_steps:
                    self._mended_s = None
                elif self._mended_s is None:
                    self._mended_s = t_s  # on the expert's path past the failure: decide, then press the key
                elif t_s - self._mended_s >= self.config.decide_s:
                    self._hand_back(t_s)
            return None
        if self.gave_up_s is None:
            tipped = op.task.tipped(op.data)
            if tipped is not None:  # the policy tipped it over: a person resets, no takeover
                self._give_up(t_s, f"the {tipped} tipped over", mid_takeover=False)
                return None
        p = op.perceive(t_s)
        reason = self._judge(t_s, p)
        if self._pending is None and reason is not None and t_s - self._since_s >= self.config.grace_s and not p.plan.done:
            self._pending = (t_s, reason)  # decided: the key is pressed notice_s later, whatever happens
        if self._pending is not None and t_s - self._pending[0] >= self.config.notice_s - 1e-9:
            why = self._pending[1]
            self._pending = None
            if p.plan.done:
                return None  # the policy finished the task meanwhile: nothing left to take over
            self._take_over(t_s, p, why)
            return why
        return None

    def _judge(self, t_s: float, p: Percept) -> str | None:
        c = self.config
        plan = p.plan
        lost = plan.index < self._phase_index
        if plan.key != self._phase_key:
            self._phase_key, self._phase_start_s, self._phase_start_tcp = plan.key, t_s, p.tcp.copy()
            self._phase_index = plan.index
            self._moving_s = t_s
        dt = 0.0 if self._last_t is None else t_s - self._last_t
        if self._last_tcp is not None and dt > 0:
            if float(np.linalg.norm(p.tcp - self._last_tcp)) / dt > c.idle_speed:
                self._moving_s = t_s
        self._last_tcp, self._last_t = p.tcp.copy(), t_s
        # The moment the fingers start to close (or to let go) is when a person sees a grasp (or
        # a release) coming and judges it. Letting go is the command falling below the fingers'
        # closure: above it the fingers still squeeze whatever they hold.
        slack = p.gripper_cmd - p.gripper_state
        prev, self._last_grip = self._last_grip, (p.gripper_cmd, slack)
        closing = prev is not None and prev[0] < 0.3 <= p.gripper_cmd
        opening = prev is not None and prev[1] >= -0.05 > slack
        if plan.done:
            return None
        if lost:
            return f"about to fail: the object was lost in {plan.key}"
        if t_s - self._phase_start_s > c.phase_s:
            return f"stall: no progress in {plan.key} for {t_s - self._phase_start_s:.1f} s"
        if t_s - max(self._moving_s, self._since_s) > c.idle_s:
            return f"stall: not moving for {t_s - max(self._moving_s, self._since_s):.1f} s in {plan.key}"
        path = [self._phase_start_tcp] if self._phase_start_tcp is not None else []
        offset = {k: p.tcp - v for k, v in p.points.items()}
        path += [w.target + offset[w.point] for w in plan.waypoints]
        d = path_distance(p.tcp, path)
        if d > c.stray_m:
            return f"stray: {100 * d:.1f} cm from the expert's path in {plan.key}"
        close = next((w for w in plan.waypoints if w.label == "close"), None)
        if closing and close is not None:
            e = close.target - p.points[close.point]
            off, up = float(np.linalg.norm(e[:2])), float(abs(e[2]))
            if off > c.grasp_tol or up > c.grasp_height_tol:
                return (
                    f"about to fail: closing {1000 * off:.0f} mm off and {1000 * up:.0f} mm from the grasp height in {plan.key}"
                )
        release = next((w for w in plan.waypoints if w.label == "open"), None)
        if opening and release is not None:
            off = float(np.linalg.norm((release.target - p.points[release.point])[:2]))
            if off > c.release_tol:
                return f"about to fail: opening {1000 * off:.0f} mm from the goal in {plan.key}"
        return None

    def _give_up(self, t_s: float, why: str, *, mid_takeover: bool) -> None:
        self.gave_up_s, self.gave_up_why, self.gave_up_mid_takeover = t_s, why, mid_takeover

    def take_over(self, t_s: float, reason: str) -> None:
        """Take over now, whatever the policy does (an evaluation's reset of a failed stage)."""
        p = self.operator.seen or self.operator.perceive(t_s)
        self._take_over(t_s, p, reason)

    def _take_over(self, t_s: float, p: Percept, reason: str) -> None:
        self.send(OperatorAction.TAKE_OVER, None)
        self.operator.engage()
        self._taken_index = p.plan.index
        self._complete_s = self._mended_s = None
        self.takeovers.append(Takeover(t_s, reason, p.plan.key))

    def _hand_back(self, t_s: float) -> None:
        self._pending = None
        op = self.operator
        if op.alpha != self.config.policy_alpha:
            # Back to the coarse scale first: the leader then mirrors the policy over its widest
            # range (at 0.5 every follower centimetre is two at the handle).
            op.alpha = self.config.policy_alpha
            self.send(OperatorAction.SET_ALPHA, op.alpha)
        op.release()
        self.send(OperatorAction.HAND_BACK, None)
        last = self.takeovers[-1]
        self.takeovers[-1] = Takeover(last.t_s, last.reason, last.phase, t_s)
        self.start(t_s)
        self._phase_key = ""  # the policy starts the new phase with a fresh clock
        self._last_grip = None

    def operator_time_s(self, t_end_s: float) -> float:
        """Seconds the operator was in control [s] (an open takeover counts until ``t_end_s``)."""
        return sum((t.t_back_s if t.t_back_s is not None else t_end_s) - t.t_s for t in self.takeovers)
