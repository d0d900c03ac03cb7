"""The controller: teleop and policy channels, the arbiter, the mirror and the safety layer.

Every control tick (1 kHz by default, on a kernel timer's absolute deadlines):

1. pull the latest leader and follower samples and publish them;
2. apply queued operator commands (take over, hand back, alpha, hold, resume);
3. check the watchdog, NaNs and driver faults (any of them puts the follower in HOLD);
4. compute the teleop channel (leader FK -> map -> follower IK) and publish it, always;
5. let the arbiter pick the channel for the mode (TELEOP: teleop, POLICY: the latest policy
   command, HOLD: the held pose), clamp it to the joint limits, the per-tick velocity limit and the
   workspace box, and forward it;
6. compute the leader command: in POLICY and HOLD the mirror (follower FK -> inverse map -> leader
   IK, stiff PD); in TELEOP low gains, friction compensation and force feedback.

Switches are bumpless: entering TELEOP re-anchors the orientation offset and blends the residual
position offset out over ``blend_s``; entering POLICY blends the policy's first joint targets in
likewise; the velocity clamp bounds every step in between.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from copilot.bus import Bus
from copilot.clock import MONOTONIC, Clock, SimClock
from copilot.config import CopilotConfig
from copilot.devices import Follower, Leader
from copilot.errors import CopilotError, DeviceError
from copilot.geometry import Pose, readonly
from copilot.kinematics import RobotModel
from copilot.mapping import LeaderFollowerMap, OrientationMap, WorkspaceBox, WorkspaceMap
from copilot.messages import (
    Fault,
    FollowerCommand,
    FollowerState,
    Hold,
    LeaderCommand,
    LeaderState,
    MapState,
    Mode,
    ModeChange,
    OperatorAction,
    OperatorCommand,
    Source,
    vec,
)
from copilot.pipeline import KinematicPipeline
from copilot.policy import Observation, Policy, PolicyRunner
from copilot.realtime import RealtimeSection, RealtimeStatus, SlackCollector, cpu_plan
from copilot.timing import LoopMeter, PeriodicTimer, Ring

__all__ = ["Controller", "SwitchRecord", "AlphaRecord", "build_mapping"]

FloatArray = NDArray[np.float64]
_SOURCE = {Mode.TELEOP: Source.HUMAN, Mode.POLICY: Source.POLICY, Mode.HOLD: Source.HOLD}


def _finite(a: FloatArray | None) -> bool:
    return a is None or math.isfinite(float(a.sum()))


def _smoothstep(x: float) -> float:
    x = min(1.0, max(0.0, x))
    return x * x * (3.0 - 2.0 * x)


def build_mapping(cfg: CopilotConfig, leader: RobotModel, follower: RobotModel) -> LeaderFollowerMap:
    """The configured map; c_l and c_t default to the FK of the two home poses."""
    m = cfg.map
    c_l = np.asarray(m.c_l) if m.c_l is not None else leader.fk(np.asarray(cfg.leader.home)).position
    home = follower.fk(np.asarray(cfg.follower.home))
    c_t = np.asarray(m.c_t) if m.c_t is not None else home.position
    align = np.asarray(m.alignment, dtype=np.float64)
    box = WorkspaceBox(lo=np.asarray(m.box_lo), hi=np.asarray(m.box_hi))
    position = WorkspaceMap(alpha=m.alpha, c_l=c_l, c_t=c_t, alignment=align, box=box)
    return LeaderFollowerMap(position=position, orientation=OrientationMap(alignment=align))


@dataclass(frozen=True, slots=True)
class SwitchRecord:
    """One mode switch as measured at the forwarded command.

    Attributes:
        previous: mode before; mode: mode after.
        t_s: time since the controller started [s].
        max_joint_step_rad: largest per-tick joint change of the forwarded command from the last
            tick before the switch to the end of the blend window [rad].
        ee_jump_mm: largest per-tick end-effector displacement over the same ticks [mm]; ordinary
            motion counts too, so this bounds any jump the switch itself causes.
        reason: why it switched.
    """

    previous: Mode
    mode: Mode
    t_s: float
    max_joint_step_rad: float
    ee_jump_mm: float
    reason: str


@dataclass(frozen=True, slots=True)
class AlphaRecord:
    """One alpha change: ``target_jump_mm`` is how far the follower target moved because of it."""

    previous: float
    alpha: float
    t_s: float
    target_jump_mm: float


@dataclass
class _Blend:
    """An offset that fades out from ``t0_ns`` over ``duration_ns``."""

    offset: FloatArray
    t0_ns: int
    duration_ns: int

    def weight(self, t_ns: int) -> float:
        if self.duration_ns <= 0:
            return 0.0
        return 1.0 - _smoothstep((t_ns - self.t0_ns) / self.duration_ns)


@dataclass
class Metrics:
    """Rolling figures the run statistics and the console read."""

    mapping_ns: Ring = field(default_factory=lambda: Ring(600_000))
    latency_ns: Ring = field(default_factory=lambda: Ring(600_000))
    tracking_m: Ring = field(default_factory=lambda: Ring(600_000, np.float64))
    switches: list[SwitchRecord] = field(default_factory=list)
    alpha_changes: list[AlphaRecord] = field(default_factory=list)
    holds: list[tuple[str, float]] = field(default_factory=list)
    faults: list[tuple[str, str, float]] = field(default_factory=list)
    tracking_now_m: float = 0.0
    policy_gap_rad: float = 0.0


class Controller:
    """The copilot controller over one leader, one follower and one policy.

    Args:
        cfg: the validated configuration.
        leader, follower: connected or not; ``run`` connects them.
        leader_model, follower_model: kinematic models (the follower's joint order is the command's).
        policy: the policy behind the policy channel.
        bus: the state bus (a new one by default).
        stats_window: ticks kept for the loop statistics' percentiles (a headless run keeps all).
        clock: the time source (a SimClock for lockstep runs, shared with the simulated devices).
    """

    def __init__(
        self,
        cfg: CopilotConfig,
        *,
        leader: Leader,
        follower: Follower,
        leader_model: RobotModel,
        follower_model: RobotModel,
        policy: Policy,
        bus: Bus | None = None,
        stats_window: int = 20_000,
        clock: Clock = MONOTONIC,
    ) -> None:
        self.clock = clock
        self.cfg = cfg
        self.bus = bus or Bus()
        self.leader, self.follower = leader, follower
        self.pipeline = KinematicPipeline(leader_model, follower_model, build_mapping(cfg, leader_model, follower_model))
        self._mirror_model = follower_model.copy()  # FK for metrics without disturbing the IK buffers
        self.runner = PolicyRunner(policy, self.bus.policy_command.publish, clock)
        self.metrics = Metrics()
        self.mode = Mode.HOLD
        self._mode_since_ns = self.clock.now_ns()
        self._start_ns = self.clock.now_ns()
        self._dt = 1.0 / cfg.loops.control_hz
        fl = follower_model.limits
        self._lo, self._hi = fl.lower, fl.upper
        self._dq_max = fl.velocity * cfg.safety.velocity_scale * self._dt
        home = np.asarray(cfg.follower.home, dtype=np.float64)
        self._last_q: FloatArray = readonly(fl.clip(home))
        self._last_gripper = 0.0
        self._q_teleop: FloatArray = self._last_q
        self._held: FloatArray = self._last_q
        self._hold_reason = "start-up"
        self._q_mirror: FloatArray = np.asarray(cfg.leader.home, dtype=np.float64)
        self._teleop_blend: _Blend | None = None
        self._policy_blend: _Blend | None = None
        self._policy_cmd: FollowerCommand | None = None
        self._policy_from: FloatArray = self._last_q
        self._pending_switch: tuple[Mode, Mode, str, FloatArray] | None = None
        self._switch_window: list[Any] | None = None  # [from, to, reason, t0, last q, max step, max ee step]
        self._operator = self.bus.operator.subscribe(maxsize=256)
        self._last_leader: LeaderState | None = None
        self._device_errors: dict[tuple[str, str], str] = {}  # the last failure published per device
        self._lost: str | None = None  # why a device could not be read this tick
        self._last_follower: FollowerState | None = None
        self._teleop_target: Pose | None = None
        self.meters = {
            "control": LoopMeter("control", cfg.loops.control_hz, window=stats_window),
            "policy": LoopMeter("policy", cfg.loops.policy_hz, window=stats_window),
        }
        self.stopping = asyncio.Event()
        self.realtime: RealtimeStatus | None = None  # what the control loop's thread got (run)
        self.gc = SlackCollector()
        kp = np.full(leader_model.dof, 1.0)
        self._gains = {
            Mode.TELEOP: (vec(kp * cfg.gains.teleop_kp), vec(kp * cfg.gains.teleop_kd)),
            Mode.POLICY: (vec(kp * cfg.gains.policy_kp), vec(kp * cfg.gains.policy_kd)),
        }
        self._gains[Mode.HOLD] = self._gains[Mode.POLICY]

    # ------------------------------------------------------------------ public
    @property
    def mapping(self) -> LeaderFollowerMap:
        return self.pipeline.mapping

    def t_s(self, t_ns: int | None = None) -> float:
        """Seconds since the controller was built."""
        return ((t_ns if t_ns is not None else self.clock.now_ns()) - self._start_ns) * 1e-9

    def send(self, action: OperatorAction, value: float | None = None, origin: str = "operator") -> None:
        """Queue an operator command (applied at the start of the next control tick)."""
        self.bus.operator.publish(OperatorCommand(self.clock.now_ns(), action, value, origin))

    async def applied(self, act: Callable[[], None], timeout_s: float = 0.5) -> list[str]:
        """Run ``act`` (operator commands, a move of the hand) and wait until the loop applied it.

        Commands are applied at the start of the next control tick, so two ticks after ``act``
        they have been; the wait ends after ``timeout_s`` [s] at most, or when the controller
        stops. Returns the reasons the controller refused them with (the faults from the
        operator's side raised meanwhile, e.g. a take-over in HOLD); empty when all applied.
        """
        faults = self.bus.faults.subscribe(maxsize=256)
        try:
            meter, loop = self.meters["control"], asyncio.get_running_loop()
            ticks, deadline = meter.ticks, loop.time() + timeout_s
            act()
            while meter.ticks < ticks + 2 and loop.time() < deadline and not self.stopping.is_set():
                await asyncio.sleep(0.001)
            return [f.reason for f in faults.drain() if f.source == "operator"]
        finally:
            faults.close()

    async def apply(
        self, action: OperatorAction, value: float | None = None, origin: str = "operator", timeout_s: float = 0.5
    ) -> list[str]:
        """``send`` one command and wait until it is applied: the refusals, as :meth:`applied`."""
        return await self.applied(lambda: self.send(action, value, origin), timeout_s)

    async def ticking(self) -> None:
        """Wait for the control loop's first tick (connecting the devices can take a while), or a stop."""
        while self.meters["control"].ticks == 0 and not self.stopping.is_set():
            await asyncio.sleep(0.005)

    async def run(self, duration_s: float | None = None) -> None:
        """Connect the devices and run every loop until ``stop()`` or ``duration_s`` elapses.

        While the loops run, the event loop's thread is SCHED_FIFO as ``[loops] realtime`` asks
        (:mod:`copilot.realtime`; restored afterwards) and the collector runs only in the
        control loop's slack.

        Raises:
            RealtimeRefused: ``realtime = "required"`` and the system refused.
        """
        await self.leader.connect()
        await self.follower.connect()
        lc = self.cfg.loops
        section = RealtimeSection(
            lc.realtime, lc.priority, mlock=lc.mlockall, cpus=cpu_plan(lc.affinity).control, what="control loop"
        )
        try:
            self.realtime = section.__enter__()
        except BaseException:
            await self.shutdown()
            raise
        try:
            await self._run_loops(duration_s)
        finally:
            section.__exit__(None, None, None)

    async def _run_loops(self, duration_s: float | None) -> None:
        self._start_ns = self.clock.now_ns()
        self._seed_from_follower(await self.follower.read())
        self._publish_map()
        self._publish_mode(Mode.HOLD, Mode.HOLD, "start-up")
        tasks = [
            asyncio.create_task(self._control_loop(), name="control"),
            asyncio.create_task(self._policy_loop(), name="policy"),
            asyncio.create_task(self._stats_loop(), name="stats"),
        ]
        for k, coro in enumerate(self.runner.policy.background(self.bus, self.cfg)):
            tasks.append(asyncio.create_task(coro, name=f"policy-service-{k}"))
        try:
            if duration_s is not None:
                try:
                    await asyncio.wait_for(self.stopping.wait(), duration_s)
                except TimeoutError:
                    pass
            else:
                await self.stopping.wait()
        finally:
            self.stopping.set()
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            await self.shutdown()

    async def run_lockstep(self, duration_s: float, advance: Callable[[float], Awaitable[None]] | None = None) -> None:
        """Run in simulated time: each tick first advances the simulation by one period.

        The clock must be a :class:`~copilot.clock.SimClock` shared with the simulated devices;
        ``advance(dt)`` steps their physics. No timers: the run is as fast as the machine allows
        and exactly reproducible. The policy is queried every ``control_hz / policy_hz`` ticks.
        """
        clock = self.clock
        if not isinstance(clock, SimClock):
            raise CopilotError("run_lockstep needs the controller built with a SimClock")
        await self.leader.connect()
        await self.follower.connect()
        self._start_ns = clock.now_ns()
        self._seed_from_follower(await self.follower.read())
        self._publish_map()
        self._publish_mode(Mode.HOLD, Mode.HOLD, "start-up")
        every = max(1, int(round(self.cfg.loops.control_hz / self.cfg.loops.policy_hz)))
        try:
            for k in range(int(round(duration_s / self._dt))):
                if self.stopping.is_set():
                    break
                if advance is not None:
                    await advance(self._dt)
                clock.advance(self._dt)
                t = clock.now_ns()
                self.meters["control"].tick(t)
                await self.tick(t)
                if k % every == 0 and self._last_follower is not None:
                    self.meters["policy"].tick(t)
                    # Inline: simulated time stands still while the policy thinks, so a worker
                    # thread would only add a hand-off per query.
                    await self.runner.query(self._last_follower, inline=True)
        finally:
            await self.shutdown()

    def stop(self) -> None:
        """End ``run`` (after putting the follower in HOLD)."""
        self.stopping.set()

    async def shutdown(self) -> None:
        """Safe stop: HOLD, then close both devices."""
        if self.mode is not Mode.HOLD:
            self._enter_hold(self.clock.now_ns(), "shutdown")
        try:
            await self.follower.command(FollowerCommand(self.clock.now_ns(), self._held, self._last_gripper, Source.HOLD))
        except Exception:  # noqa: BLE001 - the device may already be gone; closing still matters
            pass
        await self.leader.close()
        await self.follower.close()

    # ------------------------------------------------------------------ loops
    async def _control_loop(self) -> None:
        meter = self.meters["control"]
        collector = self.gc
        collector.start()
        try:
            with PeriodicTimer(self._dt) as timer:
                start, period = timer.start_ns, timer.period_ns
                while not self.stopping.is_set():
                    elapsed = await timer.tick()
                    t0 = self.clock.now_ns()
                    meter.tick(t0, elapsed)
                    await self.tick(t0)
                    t1 = self.clock.now_ns()
                    meter.work(t1 - t0)
                    # The collector's turn, in the slack before the next deadline.
                    collector.after(t1, start + ((t1 - start) // period + 1) * period)
        finally:
            collector.stop()

    async def _policy_loop(self) -> None:
        meter = self.meters["policy"]
        with PeriodicTimer(1.0 / self.cfg.loops.policy_hz) as timer:
            while not self.stopping.is_set():
                elapsed = await timer.tick()
                meter.tick(self.clock.now_ns(), elapsed)
                state = self._last_follower
                if state is not None and state.fault is None:
                    cmd = await self.runner.query(state)
                    if cmd is not None and self._teleop_target is not None and self.mode is Mode.TELEOP:
                        self.metrics.policy_gap_rad = float(np.max(np.abs(cmd.q - self._last_q)))

    async def _stats_loop(self) -> None:
        period = 1.0 / self.cfg.loops.stats_hz
        while not self.stopping.is_set():
            await asyncio.sleep(period)
            for meter in self.meters.values():
                # About one second of recent ticks: cheap enough to compute between two ticks.
                self.bus.loop_stats.publish(meter.stats(last=int(meter.target_hz) + 1))

    # ------------------------------------------------------------------ the tick
    async def tick(self, t_ns: int | None = None) -> FollowerCommand:
        """One control tick: pull samples, decide, forward. Returns the forwarded command."""
        t = self.clock.now_ns() if t_ns is None else t_ns
        ls, lost_l = await self._read(self.leader, self._last_leader, "leader")
        fs, lost_f = await self._read(self.follower, self._last_follower, "follower")
        self._lost = lost_f or lost_l
        if ls is not self._last_leader:
            self.bus.leader_state.publish(ls)
            self._last_leader = ls
        if fs is not self._last_follower:
            self.bus.follower_state.publish(fs)
            self._last_follower = fs
        for op in self._operator.drain():
            self._apply(op, t, ls, fs)
        problem = self._lost or self._check(t, ls, fs)
        if problem is not None and self.mode is not Mode.HOLD:
            self._enter_hold(t, problem)
        teleop = self._teleop_channel(t, ls) if problem is None or not problem.startswith("leader") else None
        fwd = self._arbitrate(t, ls, teleop)
        await self._send(self.follower, fwd, t, "follower")
        lcmd = self._leader_command(t, ls, fs)
        if lcmd is not None:
            await self._send(self.leader, lcmd, t, "leader")
        self._measure(t, ls, fs)
        return fwd

    async def _read(self, device: Any, last: Any, what: str) -> tuple[Any, str | None]:
        """The device's state, or (after it raised) its last one and why the follower must hold.

        A driver whose link is gone may raise instead of serving a stale state; the loop must
        keep running (HOLD, the faults on the bus, the operator's keys) rather than die with it.
        """
        try:
            state = await device.read()
        except DeviceError as err:
            if last is None:  # nothing to hold on to: the start-up read failed
                raise
            self._device_failed(what, "read", err)
            return last, f"{what} lost: {err}"
        if self._device_errors:  # the device is back: a later failure is news again
            self._device_errors.pop((what, "read"), None)
            self._device_errors.pop((what, "command"), None)
        return state, None

    async def _send(self, device: Any, cmd: Any, t: int, what: str) -> None:
        """Hand ``cmd`` to the device; a device that refuses it puts the follower in HOLD."""
        try:
            await device.command(cmd)
        except DeviceError as err:
            self._device_failed(what, "command", err)
            if self.mode is not Mode.HOLD:
                self._enter_hold(t, f"{what} lost: {err}")

    def _device_failed(self, what: str, op: str, err: Exception) -> None:
        """Publish a device's failure once per distinct message (it repeats every tick)."""
        text = f"{op} failed: {err}"
        if self._device_errors.get((what, op)) != text:
            self._device_errors[(what, op)] = text
            self._fault(self.clock.now_ns(), what, text)

    def _check(self, t: int, ls: LeaderState, fs: FollowerState) -> str | None:
        """The reason the follower must not move, or None."""
        watchdog_ns = int(self.cfg.safety.watchdog_ms * 1e6)
        if fs.fault:
            return f"follower fault: {fs.fault}"
        if t - fs.t_ns > watchdog_ns:
            return f"follower data stale ({(t - fs.t_ns) * 1e-6:.0f} ms)"
        if not (_finite(fs.q) and _finite(fs.dq)):
            return "follower state has NaN or inf"
        if t - ls.t_ns > watchdog_ns:
            return f"leader data stale ({(t - ls.t_ns) * 1e-6:.0f} ms)"
        if not (_finite(ls.q) and _finite(ls.dq) and _finite(ls.orientation)) or not math.isfinite(ls.gripper):
            return "leader state has NaN or inf"
        return None

    def _teleop_channel(self, t: int, ls: LeaderState) -> FollowerCommand | None:
        """Leader -> follower targets, always computed and published."""
        t0 = time.perf_counter_ns()
        pipe = self.pipeline
        target = pipe.follower_target(pipe.handle_pose(ls.q, ls.orientation))
        blend = self._teleop_blend
        if blend is not None:
            w = blend.weight(t)
            if w <= 0.0:
                self._teleop_blend = None
            else:
                pos = pipe.mapping.position.clamp(target.position + w * blend.offset)
                target = Pose(pos, target.rotation)
        res = pipe.solve_follower(target, self._q_teleop)
        self.metrics.mapping_ns.append(time.perf_counter_ns() - t0)
        if not _finite(res.q):
            self._enter_hold(t, "teleop IK produced NaN")
            return None
        self._q_teleop = res.q
        self._teleop_target = target
        cmd = FollowerCommand(t, res.q, float(ls.gripper), Source.HUMAN, target)
        self.bus.teleop_command.publish(cmd)
        return cmd

    def _arbitrate(self, t: int, ls: LeaderState, teleop: FollowerCommand | None) -> FollowerCommand:
        """Forward exactly one channel, chosen by the mode, through the safety clamps."""
        mode = self.mode
        gripper = self._last_gripper
        if mode is Mode.TELEOP and teleop is not None:
            desired, gripper, ee = teleop.q, teleop.gripper, teleop.ee_target
        elif mode is Mode.POLICY:
            desired, gripper, ee = self._policy_target(t), self._policy_gripper(), None
        else:
            desired, ee = self._held, None
        q = self._clamp(desired)
        if mode is Mode.POLICY:
            q = self._box_clamp(q)
        fwd = FollowerCommand(t, readonly(q), gripper, _SOURCE[mode], ee)
        self._record_switch(fwd)
        self._last_q, self._last_gripper = fwd.q, gripper
        self.bus.follower_command.publish(fwd)
        self.runner.policy.observe(fwd)
        return fwd

    def _policy_target(self, t: int) -> FloatArray:
        """The policy channel at control rate: fresh policy commands, interpolated and blended in."""
        cmd = self.bus.policy_command.latest()
        if cmd is None or cmd.t_ns < self._mode_since_ns or cmd.q.shape != self._last_q.shape:
            return self._last_q  # no fresh policy command yet: stay where we are
        if not _finite(cmd.q):
            self._enter_hold(t, "policy output has NaN or inf")
            return self._held
        if self._policy_blend is None:
            # The first fresh policy command: blend from where the follower is towards the policy.
            self._policy_blend = _Blend(self._last_q - cmd.q, t, int(self.cfg.safety.blend_s * 1e9))
            self._policy_from, self._policy_cmd = cmd.q, cmd
        elif cmd is not self._policy_cmd:
            # A new policy sample: interpolate towards it over one policy period, starting from
            # where the interpolation had got to, so a slow policy gives a smooth ramp, not steps.
            self._policy_from, self._policy_cmd = self._policy_now(t), cmd
        q = self._policy_now(t)
        w = self._policy_blend.weight(t)
        return q + w * self._policy_blend.offset if w > 0.0 else q

    def _policy_now(self, t: int) -> FloatArray:
        cmd = self._policy_cmd
        assert cmd is not None
        s = min(1.0, max(0.0, (t - cmd.t_ns) * 1e-9 * self.cfg.loops.policy_hz))
        return self._policy_from + s * (cmd.q - self._policy_from)

    def _policy_gripper(self) -> float:
        cmd = self.bus.policy_command.latest()
        return float(cmd.gripper) if cmd is not None and cmd.t_ns >= self._mode_since_ns else self._last_gripper

    def _clamp(self, desired: FloatArray) -> FloatArray:
        """Joint position limits, then the per-tick velocity limit relative to the last command."""
        q = np.minimum(np.maximum(desired, self._lo), self._hi)
        step = np.clip(q - self._last_q, -self._dq_max, self._dq_max)
        return self._last_q + step

    def _box_clamp(self, q: FloatArray) -> FloatArray:
        """A joint-space command whose end effector leaves the workspace box is pulled back into it."""
        model = self._mirror_model
        pose = model.fk(q)
        box = self.mapping.position.box
        if box is None or box.contains(pose.position):
            return q
        res = model.ik(Pose(box.clamp(pose.position), pose.rotation), q)
        return self._clamp(res.q)

    def _leader_command(self, t: int, ls: LeaderState, fs: FollowerState) -> LeaderCommand | None:
        """The mirror in POLICY and HOLD, low gains with force feedback in TELEOP."""
        pipe = self.pipeline
        kp, kd = self._gains[self.mode]
        tau = pipe.leader.gravity(ls.q) if _finite(ls.q) else np.zeros(pipe.leader.dof)
        if self.mode is Mode.TELEOP:
            force = self._force_feedback(fs)
            if force is not None:
                tau = tau + pipe.leader.jacobian(ls.q)[:3].T @ force
            cmd = LeaderCommand(t, ls.q, kp, kd, vec(tau), True, vec(force if force is not None else np.zeros(3)))
        else:
            if not _finite(fs.q):
                return None
            mirror = pipe.mirror(fs.q, self._q_mirror)
            self._q_mirror = mirror.ik.q
            cmd = LeaderCommand(t, mirror.ik.q, kp, kd, vec(tau), False)
        self.bus.leader_command.publish(cmd)
        return cmd

    def _force_feedback(self, fs: FollowerState) -> FloatArray | None:
        """The follower's external force mapped to the hand: scaled, rotated, clamped."""
        if fs.ee_force is None or not _finite(fs.ee_force):
            return None
        g = self.cfg.gains
        f = g.force_gain * (self.mapping.position.alignment.T @ fs.ee_force)
        n = float(np.linalg.norm(f))
        return f * (g.force_max_n / n) if n > g.force_max_n else f

    # ------------------------------------------------------------------ modes
    def _apply(self, op: OperatorCommand, t: int, ls: LeaderState, fs: FollowerState) -> None:
        a = op.action
        if a is OperatorAction.TOGGLE:
            a = OperatorAction.HAND_BACK if self.mode is Mode.TELEOP else OperatorAction.TAKE_OVER
        if a is OperatorAction.HOLD:
            self._enter_hold(t, f"operator stop ({op.origin})")
        elif a is OperatorAction.RESUME:
            self._resume(t, ls, fs)
        elif a is OperatorAction.TAKE_OVER:
            if self.mode is Mode.POLICY:
                self._enter_teleop(t, ls, f"take over ({op.origin})")
            else:
                self._fault(t, "operator", f"take over ignored in {self.mode.name}")
        elif a is OperatorAction.HAND_BACK:
            if self.mode is Mode.TELEOP:
                self._enter_policy(t, fs, f"hand back ({op.origin})")
            else:
                self._fault(t, "operator", f"hand back ignored in {self.mode.name}")
        elif a is OperatorAction.SET_ALPHA:
            self._set_alpha(t, ls, op.value)
        elif a is OperatorAction.RECENTRE:
            if self.mode is Mode.HOLD:
                pipe = self.pipeline
                self.pipeline = pipe.with_mapping(
                    LeaderFollowerMap(position=pipe.mapping.position.recentred(), orientation=pipe.mapping.orientation)
                )
                self._publish_map()
            else:
                self._fault(t, "operator", "recentre only in HOLD (it moves the target)")

    def _set_mode(self, t: int, mode: Mode, reason: str) -> None:
        previous = self.mode
        self.mode = mode
        self._mode_since_ns = t
        self._pending_switch = (previous, mode, reason, self._last_q)
        self._publish_mode(previous, mode, reason)

    def _enter_hold(self, t: int, reason: str) -> None:
        self._held = self._last_q
        self._hold_reason = reason
        self._teleop_blend = self._policy_blend = None
        if self.mode is not Mode.HOLD:
            self._set_mode(t, Mode.HOLD, reason)
        self.metrics.holds.append((reason, self.t_s(t)))
        self.bus.holds.publish(Hold(t, reason, self._held))

    def _resume(self, t: int, ls: LeaderState, fs: FollowerState) -> None:
        if self.mode is not Mode.HOLD:
            return
        problem = self._lost or self._check(t, ls, fs)
        if problem is not None:
            self._fault(t, "operator", f"cannot resume: {problem}")
            return
        self._enter_teleop(t, ls, "resume")

    def _enter_teleop(self, t: int, ls: LeaderState, reason: str) -> None:
        """Re-anchor the orientation, warm-start IK at the follower, blend the position offset out."""
        pipe = self.pipeline
        here = self._mirror_model.fk(self._last_q)
        handle = pipe.handle_pose(ls.q, ls.orientation)
        self.pipeline = pipe = pipe.with_mapping(pipe.mapping.anchored(handle.rotation, here.rotation))
        mapped = pipe.follower_target(handle)
        self._teleop_blend = _Blend(here.position - mapped.position, t, int(self.cfg.safety.blend_s * 1e9))
        self._q_teleop = self._last_q
        self._policy_blend = None
        self._set_mode(t, Mode.TELEOP, reason)

    def _enter_policy(self, t: int, fs: FollowerState, reason: str) -> None:
        self._policy_blend = None
        self.runner.policy.reset(Observation.of(fs))
        self._set_mode(t, Mode.POLICY, reason)

    def _set_alpha(self, t: int, ls: LeaderState, value: float | None) -> None:
        pipe = self.pipeline
        if value is None or not (math.isfinite(value) and value > 0):
            self._fault(t, "operator", f"alpha must be a finite number > 0, got {value}")
            return
        handle = pipe.handle_pose(ls.q, ls.orientation)
        before = pipe.follower_target(handle).position
        previous = pipe.mapping.position.alpha
        self.pipeline = pipe = pipe.with_mapping(pipe.mapping.with_alpha(value, handle.position))
        jump = float(np.linalg.norm(pipe.follower_target(handle).position - before))
        self.metrics.alpha_changes.append(AlphaRecord(previous, value, self.t_s(t), jump * 1e3))
        self._publish_map()

    def _seed_from_follower(self, fs: FollowerState) -> None:
        """Start holding wherever the follower actually is."""
        if fs.q.shape == self._last_q.shape and _finite(fs.q):
            self._last_q = self._held = self._q_teleop = readonly(np.clip(fs.q, self._lo, self._hi))

    def _record_switch(self, fwd: FollowerCommand) -> None:
        """Measure each switch over its blend window: the largest per-tick joint and ee steps."""
        pending = self._pending_switch
        if pending is not None:
            self._pending_switch = None
            previous, mode, reason, q_before = pending
            if previous is not mode:
                self._switch_window = [previous, mode, reason, fwd.t_ns, q_before, 0.0, 0.0]
        w = self._switch_window
        if w is None:
            return
        model = self._mirror_model
        prev_q = w[4]
        step = float(np.max(np.abs(fwd.q - prev_q)))
        jump = float(np.linalg.norm(model.fk(fwd.q).position - model.fk(prev_q).position))
        w[4], w[5], w[6] = fwd.q, max(w[5], step), max(w[6], jump)
        if fwd.t_ns - w[3] >= int(max(self.cfg.safety.blend_s, 0.05) * 1e9):
            self._switch_window = None
            self.metrics.switches.append(SwitchRecord(w[0], w[1], self.t_s(w[3]), w[5], w[6] * 1e3, w[2]))

    def _fault(self, t: int, source: str, reason: str) -> None:
        self.metrics.faults.append((source, reason, self.t_s(t)))
        self.bus.faults.publish(Fault(t, source, reason))

    def _publish_mode(self, previous: Mode, mode: Mode, reason: str) -> None:
        self.bus.mode.publish(ModeChange(self.clock.now_ns(), previous, mode, reason))

    def _publish_map(self) -> None:
        p = self.mapping.position
        self.bus.map_state.publish(MapState(self.clock.now_ns(), p.alpha, p.c_t, p.drift))

    def _measure(self, t: int, ls: LeaderState, fs: FollowerState) -> None:
        self.metrics.latency_ns.append(self.clock.now_ns() - ls.t_ns)
        target = self._teleop_target
        if target is None or not _finite(fs.q):
            return
        err = float(np.linalg.norm(self._mirror_model.fk(fs.q).position - target.position))
        self.metrics.tracking_now_m = err
        if self.mode is Mode.TELEOP and self._teleop_blend is None:
            self.metrics.tracking_m.append(err)
