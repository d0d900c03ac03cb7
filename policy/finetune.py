"""Live fine-tuning (Algorithm 1): fine-tune on D0 plus the clips while the policy keeps serving.

A :class:`Finetuner` watches the bus. The operator's ``OperatorAction.FINETUNE`` command, or the
recorder reporting ``clips_since_finetune >= K``, starts a fine-tune of the policy in use on the
base demos plus the clips, in a separate process (multiprocessing ``spawn``: a fresh interpreter,
one torch thread, lowered priority, so the control loop and the inference keep their cores). Its
progress (step, loss, ETA) is published as :class:`~copilot.messages.FinetuneStatus` on
``bus.finetune``. When it finishes, the new checkpoint must pass a validation check: its validation
loss on the held-out episodes may be at most ``1 + max_regression`` times the running policy's on
the same episodes, and it must load, run and fit the running policy (``ActPolicy.swap_weights``).
It then takes over at the next chunk boundary. Nothing here runs on the event loop but polling: the
control loop never waits. A failed fine-tune (no data, a crash, a regression, a bad checkpoint)
leaves the running policy as it is and says why in a ``failed`` status.

The recorder resets its ``clips_since_finetune`` when a fine-tune starts running, so after a failed
fine-tune the automatic trigger waits for K new clips rather than retrying on the same data.
"""

from __future__ import annotations

import asyncio
import math
import multiprocessing as mp
import os
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from queue import Empty
from typing import Any

from copilot.bus import Bus
from copilot.clock import MONOTONIC, Clock
from copilot.config import CopilotConfig
from copilot.errors import ConfigError, CopilotError
from copilot.messages import FinetuneStatus, OperatorAction, OperatorCommand, RecorderStatus

__all__ = ["FinetuneSettings", "Finetuner", "BackgroundFinetune", "finetune_data"]

POLL_S = 0.2  # how often the supervisor looks at the worker's queue [s]
TAKEOVER_WAIT_S = 5.0  # how long "done" waits for the policy to start using the new weights [s]


@dataclass(frozen=True, kw_only=True)
class FinetuneSettings:
    """What a live fine-tune does.

    Attributes:
        data: directories of the base demos and the clips (searched recursively): the session's
            recording directory (``--record DIR``) and ``[policy] finetune_data``; empty: the
            session names none, and a trigger says so. Where they hold clips but no demos, the
            policy's own training data (its checkpoint's ``data``) is added as D0
            (:func:`finetune_data`).
        out_dir: where fine-tuned checkpoints are written.
        k: clips since the last fine-tune that start the next one (0: only the operator's command).
        steps: optimiser steps.
        batch_size: samples per step.
        intervention_weighting: clip samples get ``intervention_share`` of every batch.
        intervention_share: that share (0, 1) [-].
        max_regression: largest allowed rise of the validation loss over the running policy's [-].
        threads: torch threads of the fine-tune process (at most the CPUs it may use minus one:
            a core stays free for the control loop; ``copilot.realtime.background_threads``).
        nice: niceness added to the fine-tune process (the control loop comes first); it also
            runs SCHED_BATCH (``copilot.realtime.yield_background``).
        seed: training seed.
        cpus: CPUs the fine-tune process may use (CPU ids; empty: not pinned; from
            ``[loops] affinity``).
    """

    data: tuple[str, ...]
    out_dir: str
    k: int = 10
    steps: int = 2000
    batch_size: int = 64
    intervention_weighting: bool = True
    intervention_share: float = 0.5
    max_regression: float = 0.1
    threads: int = 1
    nice: int = 10
    seed: int = 0
    cpus: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if not (isinstance(self.data, tuple) and all(isinstance(d, str) and d for d in self.data)):
            raise ConfigError(f"data: must be a tuple of directory paths, got {self.data!r}")
        if not self.out_dir:
            raise ConfigError("out_dir: must not be empty")
        for name, lo in (("k", 0), ("steps", 1), ("batch_size", 1), ("threads", 1), ("nice", 0), ("seed", 0)):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= lo):
                raise ConfigError(f"{name}: must be an integer >= {lo}, got {v!r}")
        if not (math.isfinite(self.max_regression) and self.max_regression >= 0):
            raise ConfigError(f"max_regression: must be a finite number >= 0, got {self.max_regression!r}")
        if not 0.0 < self.intervention_share < 1.0:
            raise ConfigError(f"intervention_share: must be in (0, 1), got {self.intervention_share!r}")

    @staticmethod
    def from_config(cfg: CopilotConfig) -> FinetuneSettings:
        """From ``[policy]``: its ``finetune_data``, which a recording session begins with the
        directory it records into (``copilot.app.session.session_config``); never a directory
        the session did not name."""
        from copilot.realtime import cpu_plan

        p = cfg.policy
        data = tuple(dict.fromkeys(p.finetune_data))
        out = p.finetune_dir or str(Path(p.checkpoint).parent if p.checkpoint else Path(cfg.recording.dir) / "policies")
        return FinetuneSettings(
            data=data,
            out_dir=out,
            k=p.finetune_k,
            steps=p.finetune_steps,
            intervention_weighting=p.intervention_weighting,
            intervention_share=p.intervention_share,
            max_regression=p.finetune_max_regression,
            cpus=cpu_plan(cfg.loops.affinity).background,
        )


def _count_episodes(root: Path) -> tuple[int, int]:
    """(demos, clips) under ``root``, by the recorder's file names (``demo_NNNNNN.hdf5``, ...)."""
    from copilot.recording.lerobot import is_lerobot_dataset

    if is_lerobot_dataset(root):
        return 1, 0  # a LeRobot dataset is demonstrations
    demos = clips = 0
    for f in root.rglob("*.hdf5"):
        if f.name.startswith("clip_") or f.parent.name == "clips":
            clips += 1
        else:
            demos += 1
    return demos, clips


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def finetune_data(dirs: tuple[str, ...], checkpoint: str | os.PathLike[str]) -> tuple[str, ...]:
    """What a fine-tune of ``checkpoint`` trains on: ``dirs`` (the session's recordings and
    ``finetune_data``), plus the policy's own training data as D0 where ``dirs`` hold clips but
    no demos (Algorithm 1 fine-tunes on D0 and the clips).

    Raises:
        PolicyError: one line saying what is missing (no directory named, none holds an
            episode, a named one does not exist, or clips without any base demos to go with them).
    """
    from copilot.errors import PolicyError

    if not dirs:
        raise PolicyError(
            "nothing to fine-tune on: this session records nowhere (start it with --record DIR, or set [policy] finetune_data)"
        )
    gone = [d for d in dirs if not Path(d).exists()]
    if gone:
        raise PolicyError(f"{gone[0]}: no such directory (named by [policy] finetune_data)")
    demos = clips = 0
    for d in dirs:
        n_demo, n_clip = _count_episodes(Path(d))
        demos, clips = demos + n_demo, clips + n_clip
    where = ", ".join(dirs)
    if not demos and not clips:
        raise PolicyError(f"nothing to fine-tune on yet: no demos or clips under {where} (record a demo, or take over)")
    if demos:
        return dirs
    return dirs + _base_demos(checkpoint, _plural(clips, "clip"), where)


def _base_demos(checkpoint: str | os.PathLike[str], clips: str, where: str) -> tuple[str, ...]:
    """The policy's training data (D0) that still holds demos, or a PolicyError saying what is missing."""
    from copilot.errors import PolicyError
    from policy.checkpoint import peek_checkpoint

    base = [str(d) for d in peek_checkpoint(Path(checkpoint)).get("data") or () if isinstance(d, str)]
    ask = "set [policy] finetune_data to the base demos"
    if not base:
        raise PolicyError(f"{clips} under {where} but no demos, and the checkpoint does not say what it was trained on: {ask}")
    present = tuple(d for d in base if Path(d).exists() and _count_episodes(Path(d))[0] > 0)
    if not present:
        raise PolicyError(
            f"{clips} under {where} but no demos, and the policy's training data ({', '.join(base)}) is gone: {ask}"
        )
    return present


def _yield(job: dict[str, Any]) -> None:
    """Make this process yield to the control loop: SCHED_BATCH, niced, pinned to the
    background CPUs, and at most one torch thread fewer than the CPUs it may use."""
    from copilot.realtime import background_threads, yield_background

    yield_background(job["nice"], policy="batch", cpus=tuple(job.get("cpus", ())))
    train = job.get("train")
    if train is not None:
        train["threads"] = background_threads(train.get("threads") or None)


def _worker(job: dict[str, Any], queue: Any) -> None:
    """The fine-tune process: train, reporting progress and the result through ``queue``."""
    _yield(job)
    os.environ.pop("WORLD_SIZE", None)  # never join a process group the controller might be in
    from policy.train import TrainConfig, finetune

    def progress(p: Any) -> None:
        queue.put(("progress", p.step, p.total, p.loss, p.eta_s))

    try:
        r = finetune(job["policy"], job["data"], job["out"], cfg=TrainConfig(**job["train"]), on_progress=progress)
        queue.put(("done", str(r.path), r.val_loss, r.val_loss_before, r.train_loss, r.seconds))
    except CopilotError as err:
        queue.put(("failed", str(err)))
    except Exception as err:  # noqa: BLE001 - a crash of the trainer must reach the operator, not vanish
        queue.put(("failed", f"{type(err).__name__}: {err}"))


class Finetuner:
    """Starts, watches and deploys live fine-tunes of an ``ActPolicy``.

    Args:
        bus: the controller's bus (operator commands and recorder status in, progress out).
        policy: the policy serving the policy channel (anything with ``swap_weights``, ``info``
            and ``version``: an ``ActPolicy``).
        settings: what to train on, how long, and the validation check.
        clock: the time source for the status stamps.
    """

    def __init__(self, bus: Bus, policy: Any, settings: FinetuneSettings, clock: Clock = MONOTONIC) -> None:
        self.bus, self.policy, self.settings, self.clock = bus, policy, settings, clock
        self.running = False
        self.count = 0  # fine-tunes started
        self.history: deque[FinetuneStatus] = deque(maxlen=1000)  # the statuses published, latest last
        self._task: asyncio.Task[None] | None = None
        self._refused_at: int | None = None  # clips_since_finetune when the data was found wanting

    # ------------------------------------------------------------------ watching the bus
    async def run(self) -> None:
        """Watch the operator and recorder topics until cancelled."""
        ops = self.bus.operator.subscribe(maxsize=256)
        rec = self.bus.recorder.subscribe(maxsize=256)
        self._publish("idle", message="waiting for a trigger")
        try:
            await asyncio.gather(self._watch_operator(ops), self._watch_recorder(rec))
        finally:
            ops.close()
            rec.close()
            if self._task is not None:
                self._task.cancel()

    async def _watch_operator(self, sub: Any) -> None:
        async for cmd in sub:
            if isinstance(cmd, OperatorCommand) and cmd.action is OperatorAction.FINETUNE:
                self.trigger(f"operator ({cmd.origin})")

    async def _watch_recorder(self, sub: Any) -> None:
        async for st in sub:
            k = self.settings.k
            if (
                isinstance(st, RecorderStatus)
                and k
                and st.clips_since_finetune >= k
                and st.clips_since_finetune != self._refused_at
                and not self.running
            ):
                self.trigger(f"{st.clips_since_finetune} clips since the last fine-tune (K = {k})")

    # ------------------------------------------------------------------ one fine-tune
    def trigger(self, reason: str) -> bool:
        """Start a fine-tune now (on the event loop's thread); False when one is already running."""
        if self.running:
            self._publish("running", message=f"already fine-tuning; ignored: {reason}")
            return False
        if not self.policy.fine_tunable:
            self._publish("failed", message=f"the policy {self.policy.name!r} cannot be fine-tuned (needs act)")
            return False
        self.running = True
        self.count += 1
        self._task = asyncio.get_running_loop().create_task(self._finetune(reason))
        return True

    async def wait(self) -> FinetuneStatus:
        """Wait for the fine-tune in progress (if any) and return the last status."""
        if self._task is not None:
            await asyncio.shield(self._task)
        return self.history[-1]

    async def _finetune(self, reason: str) -> None:
        s = self.settings
        base = self.policy.info.path
        try:
            data = await asyncio.to_thread(finetune_data, s.data, base)  # a walk of the directories: off the loop
        except CopilotError as err:
            # Nothing started, so the recorder keeps counting: the automatic trigger waits for
            # the next clip rather than asking again on every recorder status.
            st = self.bus.recorder.latest()
            self._refused_at = st.clips_since_finetune if isinstance(st, RecorderStatus) else None
            self._publish("failed", message=str(err))
            self.running = False
            return
        out = Path(s.out_dir) / f"finetune_{time.strftime('%Y%m%d-%H%M%S')}_{self.count}.safetensors"
        train = {
            "steps": s.steps,
            "batch_size": s.batch_size,
            "intervention_weighting": s.intervention_weighting,
            "intervention_share": s.intervention_share,
            "threads": s.threads,
            "seed": s.seed,
            "val_every": max(1, s.steps // 8),
            "keep_best": True,
            "log_every": max(1, min(50, s.steps // 20)),
            "device": "cpu",
        }
        job = {"policy": base, "data": list(data), "out": str(out), "train": train, "nice": s.nice, "cpus": list(s.cpus)}
        self._publish("running", total=s.steps, message=f"started: {reason}")
        try:
            result = await self._supervise(job)
            if result is not None:
                await self._deploy(result)
        except asyncio.CancelledError:
            self._publish("failed", message="cancelled")
            raise
        except Exception as err:  # noqa: BLE001 - whatever went wrong, the old policy keeps running
            self._publish("failed", message=f"{type(err).__name__}: {err}")
        finally:
            self.running = False

    async def _supervise(self, job: dict[str, Any]) -> tuple | None:
        """Run the worker process, relaying its progress; its final message, or None on failure."""
        ctx = mp.get_context("spawn")
        queue = ctx.Queue()
        proc = ctx.Process(target=_worker, args=(job, queue), name="copilot-finetune", daemon=True)
        await asyncio.to_thread(proc.start)  # spawning writes the job to a pipe: keep it off the loop
        last: FinetuneStatus | None = None
        try:
            while True:
                msg = self._poll(queue)
                if msg is None:
                    if proc.exitcode is not None:
                        msg = self._poll(queue) or ("failed", f"the fine-tune process exited with code {proc.exitcode}")
                    else:
                        await asyncio.sleep(POLL_S)
                        continue
                if msg[0] == "progress":
                    _, step, total, loss, eta = msg
                    last = self._publish("running", step=step, total=total, loss=loss, eta_s=eta, message="training")
                    continue
                if msg[0] == "failed":
                    step = last.step if last else 0
                    self._publish("failed", step=step, total=job["train"]["steps"], message=str(msg[1]))
                    return None
                return msg
        finally:
            if proc.is_alive():
                proc.terminate()
            await asyncio.to_thread(proc.join, 5.0)

    @staticmethod
    def _poll(queue: Any) -> tuple | None:
        try:
            return queue.get_nowait()
        except Empty:
            return None

    async def _deploy(self, result: tuple) -> None:
        """The validation check, then the hot swap (in a worker thread: loading takes a while)."""
        _, path, val, before, train_loss, seconds = result
        s = self.settings
        total = s.steps
        if math.isfinite(val) and math.isfinite(before) and val > (1.0 + s.max_regression) * before:
            self._publish(
                "failed",
                step=total,
                total=total,
                loss=train_loss,
                message=f"validation loss {val:.4f} is worse than the running policy's {before:.4f} (limit +{s.max_regression:.0%}); kept the old policy",
            )
            return
        try:
            version = await asyncio.to_thread(self.policy.swap_weights, path)
        except CopilotError as err:
            self._publish("failed", step=total, total=total, loss=train_loss, message=f"new checkpoint rejected: {err}")
            return
        deadline = time.monotonic() + TAKEOVER_WAIT_S
        while self.policy.version != version and time.monotonic() < deadline:
            await asyncio.sleep(0.02)  # the policy takes it at its next chunk boundary
        took = "in use" if self.policy.version == version else "staged (takes over at the next chunk boundary)"
        val_txt = f"val {val:.4f} (was {before:.4f})" if math.isfinite(val) else "no held-out episodes"
        self._publish(
            "done",
            step=total,
            total=total,
            loss=train_loss,
            eta_s=0.0,
            message=f"{Path(path).name} {took}; {val_txt}; {seconds:.0f} s",
        )

    def _publish(self, state: str, **fields: Any) -> FinetuneStatus:
        st = FinetuneStatus(self.clock.now_ns(), state, policy_version=str(getattr(self.policy, "version", "")), **fields)
        self.history.append(st)
        self.bus.finetune.publish(st)
        return st


def _bench_worker(job: dict[str, Any], queue: Any) -> None:
    """A fine-tune to run beside a benchmark: a small base policy trained on synthetic demos, then
    fine-tuned on them and their clips for ``job["train"]["steps"]`` steps, in this process
    yielding as a live fine-tune does. Reports ("started",) when the fine-tune begins, then
    ("progress", step, ...) and ("done", ...) or ("failed", reason).

    The preparation (imports, data, the base policy) runs at the normal priority so that it ends
    on a busy machine; the fine-tune proper, the part measured, yields as a live one does."""
    os.environ.pop("WORLD_SIZE", None)
    try:
        from copilot.config import PANDA_READY
        from policy.data import write_synthetic_dataset
        from policy.train import TrainConfig, finetune, train

        root = Path(job["dir"])
        write_synthetic_dataset(root / "data", demos=4, clips=2, steps=80, home=PANDA_READY)
        base = root / "base.safetensors"
        train(
            [root / "data"],
            base,
            cfg=TrainConfig(steps=5, batch_size=16, val_fraction=0.0, threads=job["train"]["threads"], log_every=5, device="cpu"),
        )
        _yield(job)
        queue.put(("started",))

        def progress(p: Any) -> None:
            queue.put(("progress", p.step, p.total, p.loss, p.eta_s))

        r = finetune(base, [root / "data"], root / "ft.safetensors", cfg=TrainConfig(**job["train"]), on_progress=progress)
        queue.put(("done", str(r.path), r.val_loss, r.val_loss_before, r.train_loss, r.seconds))
    except Exception as err:  # noqa: BLE001 - the benchmark reports it rather than measuring an idle machine
        queue.put(("failed", f"{type(err).__name__}: {err}"))


class BackgroundFinetune:
    """A real fine-tune in a process beside the caller, for ``copilot bench loop --during-finetune``.

    ``start()`` spawns it and blocks until the fine-tune proper has made its first steps (the base
    policy it starts from is trained first, a few seconds); ``steps_done()`` says how far it got;
    ``close()`` ends the process. It yields exactly as a live :class:`Finetuner`'s does.

    Args:
        workdir: a directory for its synthetic data and checkpoints.
        steps: fine-tune steps (more than the benchmark can finish, so it trains throughout).
        threads: torch threads requested (clamped as the live fine-tune clamps them).
        nice: niceness added.
        cpus: CPUs it may use (CPU ids; empty: not pinned).
    """

    def __init__(
        self, workdir: str | Path, *, steps: int = 100_000, threads: int = 1, nice: int = 10, cpus: tuple[int, ...] = ()
    ) -> None:
        train = {
            "steps": steps,
            "batch_size": 64,
            "threads": threads,
            "val_fraction": 0.0,
            "log_every": 2,
            "device": "cpu",
            "seed": 0,
        }
        self._job = {"dir": str(workdir), "train": train, "nice": nice, "cpus": list(cpus)}
        self._proc: Any = None
        self._queue: Any = None
        self._last_step = 0
        self.error: str | None = None

    def start(self, timeout: float = 300.0) -> None:
        """Spawn and wait for the fine-tune's first reported steps.

        Raises:
            PolicyError: it failed or did not begin within ``timeout`` [s].
        """
        from copilot.errors import PolicyError

        ctx = mp.get_context("spawn")
        self._queue = ctx.Queue()
        self._proc = ctx.Process(target=_bench_worker, args=(self._job, self._queue), name="copilot-bench-finetune", daemon=True)
        self._proc.start()
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not self._proc.is_alive():
                self.close()
                raise PolicyError(
                    f"the benchmark's fine-tune did not start within {timeout:.0f} s"
                    if left <= 0
                    else "the benchmark's fine-tune process exited during start-up"
                )
            try:
                msg = self._queue.get(timeout=min(left, 0.5))
            except Empty:
                continue
            if msg[0] == "progress":
                self._last_step = int(msg[1])
                return
            if msg[0] == "failed":
                self.close()
                raise PolicyError(f"the benchmark's fine-tune failed: {msg[1]}")

    def steps_done(self) -> int:
        """The last fine-tune step it reported (drains its queue)."""
        while self._queue is not None:
            try:
                msg = self._queue.get_nowait()
            except (Empty, OSError, ValueError):
                break
            if msg[0] == "progress":
                self._last_step = int(msg[1])
            elif msg[0] == "failed":
                self.error = str(msg[1])
        return self._last_step

    @property
    def pid(self) -> int | None:
        """The fine-tune process's id while it runs."""
        return None if self._proc is None else self._proc.pid

    def close(self) -> None:
        proc, self._proc = self._proc, None
        if proc is not None:
            if proc.is_alive():
                proc.terminate()
            proc.join(10.0)
            if proc.is_alive():
                proc.kill()
                proc.join(5.0)
        if self._queue is not None:
            self._queue.close()
            self._queue.join_thread()
            self._queue = None

    def __enter__(self) -> BackgroundFinetune:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
