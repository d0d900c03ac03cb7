"""ACT behind the policy interface: chunked inference, temporal ensembling and hot swaps.

The controller's policy runner calls :meth:`ActPolicy.act` in a worker thread (``blocking = True``)
at ``policy_hz``. The model predicts a chunk of ``chunk`` actions, one per step of the recording rate
of its training data (``rate_hz`` in the checkpoint); the policy maps each observation's time onto
that grid of steps and runs the model at most once per step, however fast it is queried.

Two ways to turn chunks into one action per step, by config:

- **temporal ensembling** (ACT's default): the model runs at every step; the action for step ``s``
  is the weighted mean of every stored chunk's prediction for ``s``, with ``w_i = exp(-m * i)``
  and ``w_0`` the *oldest* prediction, so older predictions weigh slightly more and the motion is
  smooth (``m = 0.01`` by default);
- **chunk queue**: the model runs once per ``execute`` steps and its actions are played in order.

Where the model runs (``inference``):

- ``"process"`` (default): in an inference process of its own. The worker thread only sends the
  observation down a pipe and waits, with the GIL released. A model run in the controller's own
  interpreter holds the GIL between its hundreds of small torch calls, and the 1 kHz loop then
  waits up to the interpreter's switch interval (5 ms) for it: measured on the 2-core machine, the
  control period p99 doubled with the state-only model in a thread and stayed put with it in a
  process (see ``copilot bench policy --loop-duration``);
- ``"thread"``: in the worker thread itself (tests, or a machine where that cost does not matter).

A hot swap (:meth:`ActPolicy.swap_weights`) loads and checks the new checkpoint beside the one in
use (a new inference process, or in the caller's thread), then hands it over; the model in use
changes at the next chunk boundary (the next inference), so the control loop never waits for a load.
A checkpoint that does not load, run or fit raises :class:`~copilot.errors.CheckpointError` and the
policy in use stays as it is.
"""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray

from copilot.bus import Bus
from copilot.config import PolicyConfig
from copilot.errors import CheckpointError, ConfigError, CopilotError, PolicyError
from copilot.policy import Observation, Policy, PolicyOutput
from policy.act import ActConfig, ActModel
from policy.checkpoint import Checkpoint, load_checkpoint, peek_checkpoint
from policy.normalize import normalize_images

__all__ = ["ActPolicy", "PolicyInfo", "LoadedPolicy", "load_policy", "temporal_ensemble"]

FloatArray = NDArray[np.float64]
READY_TIMEOUT_S = 120.0  # an inference process loads torch and the checkpoint (slow on a busy CPU)
PREDICT_TIMEOUT_S = 10.0  # far beyond any inference; past it the process is taken as hung


def temporal_ensemble(predictions: list[FloatArray], m: float) -> FloatArray:
    """ACT's temporal ensemble: ``sum_i w_i a_i / sum_i w_i`` with ``w_i = exp(-m i)``, i = 0 the oldest.

    Args:
        predictions: the actions predicted for one step, oldest first, each (A,).
        m: the decay [-] (0: a plain mean).
    """
    a = np.asarray(predictions, dtype=np.float64)
    w = np.exp(-m * np.arange(len(a)))
    return (w[:, None] * a).sum(0) / w.sum()


@dataclass(frozen=True, kw_only=True)
class PolicyInfo:
    """What the policy side needs to know about a checkpoint.

    Attributes:
        path: the checkpoint file.
        version: "act-" and the first 12 hex digits of the file's sha256.
        config: the model's sizes (joints, extra state, cameras, chunk).
        joint_names: follower joint order.
        rate_hz: the training data's rate: one chunk step lasts 1 / rate_hz [Hz].
        state_mean: (S,) the state normalisation's mean (a typical state).
    """

    path: str
    version: str
    config: ActConfig
    joint_names: tuple[str, ...]
    rate_hz: float
    state_mean: NDArray[np.float32]

    @staticmethod
    def of(ck: Checkpoint) -> PolicyInfo:
        return PolicyInfo(
            path=ck.path,
            version=f"act-{ck.version}",
            config=ck.config,
            joint_names=ck.joint_names,
            rate_hz=ck.rate_hz,
            state_mean=ck.normalizer.state_mean,
        )


@dataclass(frozen=True, kw_only=True)
class LoadedPolicy:
    """A checkpoint's model in this process, ready to predict.

    Attributes:
        checkpoint: what was loaded.
        model: the network, in eval mode.
    """

    checkpoint: Checkpoint
    model: ActModel

    @property
    def info(self) -> PolicyInfo:
        return PolicyInfo.of(self.checkpoint)

    def predict(self, state: FloatArray, images: list[NDArray[np.uint8]] | None = None) -> NDArray[np.float64]:
        """A chunk (chunk, A) of joint targets [rad] and gripper [-] for one state (S,) and its images."""
        return self.predict_batch([state], [images])[0]

    @torch.inference_mode()
    def predict_batch(
        self, states: list[FloatArray], images: list[list[NDArray[np.uint8]] | None] | None = None
    ) -> NDArray[np.float64]:
        """Chunks (B, chunk, A) for B states (each (S,)) and their images, in one model run: each
        sample's chunk is what :meth:`predict` gives it alone (the model treats samples apart)."""
        cfg, norm = self.checkpoint.config, self.checkpoint.normalizer
        s = norm.state(torch.as_tensor(np.stack(states), dtype=torch.float32))
        im = None
        if cfg.cameras:
            per = images or [None] * len(states)
            # copies: frames are read-only
            frames = [torch.stack([torch.from_numpy(np.array(i, dtype=np.uint8)) for i in sample or []]) for sample in per]
            im = normalize_images(torch.cat(frames))  # (B * C, 3, H, W)
            if tuple(im.shape[-2:]) != cfg.image_hw:
                im = F.interpolate(im, size=cfg.image_hw, mode="bilinear", antialias=True, align_corners=False)
            im = im.reshape(len(states), len(cfg.cameras), *im.shape[1:])
        chunks = norm.unaction(self.model(s, im).actions).double().numpy()
        if n := cfg.relative_joints:  # relative to the joints it was predicted from: back to targets
            chunks[:, :, :n] += np.stack([np.asarray(st[:n], dtype=np.float64) for st in states])[:, None, :]
        return chunks


def load_policy(path: str | Path) -> LoadedPolicy:
    """Load a checkpoint and check that its model runs and gives finite actions of the right shape.

    Raises:
        CheckpointError: it does not load, or the model fails or gives NaN on a typical state.
    """
    ck = load_checkpoint(path)
    loaded = LoadedPolicy(checkpoint=ck, model=ck.build_model())
    cfg = ck.config
    images = [np.zeros((*cfg.image_hw, 3), np.uint8) for _ in cfg.cameras]
    try:
        chunk = loaded.predict(ck.normalizer.state_mean.astype(np.float64), images)
    except Exception as err:  # a model that does not run is a bad checkpoint, whatever the cause
        raise CheckpointError(f"{path}: the model does not run: {type(err).__name__}: {err}") from err
    if chunk.shape != (cfg.chunk, cfg.action_dim):
        raise CheckpointError(f"{path}: the model gives actions of shape {chunk.shape}, not {(cfg.chunk, cfg.action_dim)}")
    if not np.all(np.isfinite(chunk)):
        raise CheckpointError(f"{path}: the model gives NaN or inf actions")
    return loaded


# ----------------------------------------------------------------------------- backends
class _Backend(Protocol):
    info: PolicyInfo

    def predict(self, state: FloatArray, images: list[NDArray[np.uint8]] | None) -> NDArray[np.float64]: ...

    def close(self) -> None: ...


INFERENCE_NICE = 5  # niceness of the inference process: below the loop, above a fine-tune (10)


class _ThreadBackend:
    """The model in this process (runs in the caller's thread)."""

    def __init__(self, path: str | Path, threads: int) -> None:
        torch.set_num_threads(threads)
        self._loaded = load_policy(path)
        self.info = self._loaded.info

    def predict(self, state: FloatArray, images: list[NDArray[np.uint8]] | None) -> NDArray[np.float64]:
        return self._loaded.predict(state, images)

    def close(self) -> None:
        pass


def _serve(conn: Any, path: str, threads: int) -> None:
    """The inference process: load, report, then answer predict requests until told to stop.

    It yields to the control loop (niced by ``INFERENCE_NICE``, never an RT policy) with at
    most one torch thread fewer than the CPUs it may use."""
    from copilot.realtime import background_threads, yield_background

    yield_background(INFERENCE_NICE, policy="other")
    torch.set_num_threads(background_threads(threads))
    try:
        loaded = load_policy(path)
    except CopilotError as err:
        conn.send(("error", str(err)))
        return
    info = loaded.info
    conn.send(("ready", info.version, info.config.to_dict(), list(info.joint_names), info.rate_hz, np.array(info.state_mean)))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return  # the controller is gone
        if msg[0] != "predict":
            return
        try:
            conn.send(("chunk", loaded.predict(msg[1], msg[2])))
        except Exception as err:  # noqa: BLE001 - report, keep serving: the next observation may be fine
            conn.send(("error", f"{type(err).__name__}: {err}"))


class _ProcessBackend:
    """The model in an inference process of its own, talking over a socket pair.

    The process is a fresh interpreter (``python -m policy.runner``), not a multiprocessing child:
    it inherits nothing from the controller and needs no ``__main__`` guard in the caller's script.
    It has its own session, so the terminal's Ctrl-C reaches only the controller, and it exits
    when the controller's end of the socket closes.
    """

    def __init__(self, path: str | Path, threads: int) -> None:
        ours, theirs = socket.socketpair()
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])  # where the policy package lives
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        fd = theirs.fileno()
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "policy.runner", "--serve", str(fd), str(path), str(threads)],
            pass_fds=(fd,),
            env=env,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )
        theirs.close()
        self._conn = Connection(ours.detach())
        reply = self._recv(READY_TIMEOUT_S, "start")
        if reply[0] == "error":
            self.close()
            raise CheckpointError(reply[1])
        _, version, cfg, joints, rate, mean = reply
        self.info = PolicyInfo(
            path=str(path),
            version=version,
            config=ActConfig.from_dict(cfg),
            joint_names=tuple(joints),
            rate_hz=rate,
            state_mean=mean,
        )

    def _recv(self, timeout: float, what: str) -> tuple:
        try:
            if not self._conn.poll(timeout):
                self.close()
                raise PolicyError(f"the inference process did not answer within {timeout:.0f} s ({what})")
            return self._conn.recv()
        except (EOFError, OSError) as err:
            try:
                code = self._proc.wait(1.0)
            except subprocess.TimeoutExpired:
                code = None
            raise PolicyError(f"the inference process died ({what}; exit code {code})") from err

    def predict(self, state: FloatArray, images: list[NDArray[np.uint8]] | None) -> NDArray[np.float64]:
        try:
            self._conn.send(("predict", state, images))
        except (OSError, ValueError) as err:
            raise PolicyError(f"the inference process is gone (exit code {self._proc.poll()})") from err
        reply = self._recv(PREDICT_TIMEOUT_S, "predict")
        if reply[0] == "error":
            raise PolicyError(f"inference failed: {reply[1]}")
        return reply[1]

    def close(self) -> None:
        try:
            self._conn.send(("close",))
        except (OSError, ValueError):
            pass
        self._conn.close()
        # Reap the process off the caller's thread: a swap at a chunk boundary must not wait.
        threading.Thread(target=self._reap, daemon=True).start()

    def _reap(self) -> None:
        try:
            self._proc.wait(10.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()  # a process that ignores the close (hung in a torch call)
            self._proc.wait()


def _backend(path: str | Path, inference: str, threads: int) -> _Backend:
    if inference == "thread":
        return _ThreadBackend(path, threads)
    peek_checkpoint(path)  # a missing, truncated or foreign file fails here, before a process starts
    return _ProcessBackend(path, threads)


def _header(path: str | Path) -> tuple[tuple[str, ...], ActConfig, float]:
    """(joint names, config, rate) from a checkpoint's header alone."""
    meta = peek_checkpoint(path)
    try:
        return tuple(meta["joint_names"]), ActConfig.from_dict(meta["config"]), float(meta["rate_hz"])
    except (KeyError, TypeError, ValueError, ConfigError) as err:
        raise CheckpointError(f"{path}: bad checkpoint metadata: {err}") from err


# ----------------------------------------------------------------------------- the policy
class ActPolicy(Policy):
    """An ACT checkpoint serving the policy channel.

    Args:
        checkpoint: the checkpoint file.
        ensemble: "temporal" (temporal ensembling) or "queue" (a chunk queue).
        m: the temporal ensembling decay [-] (w_i = exp(-m i), w_0 the oldest prediction).
        execute: chunk-queue mode: steps played from a chunk before the next inference (0: all).
        threads: torch threads for inference (the control loop needs the other cores).
        inference: "process" (an inference process) or "thread" (this process; see the module doc).
        images: returns the latest camera images by name, for observations that carry none
            (:meth:`attach` connects it to the bus's camera topic).
        extra: returns the task state (object poses), for observations that carry none.
        batch: a model shared with other rollouts run side by side in one event loop
            (:class:`policy.batch.BatchedModel`, lockstep runs only): :meth:`act_lockstep` gets
            its chunks from their batched forward passes; ``checkpoint`` and ``inference`` are
            then the batch's. No hot swaps.

    Raises:
        CheckpointError: the checkpoint does not load or does not run.
    """

    name = "act"
    blocking = True
    fine_tunable = True

    def __init__(
        self,
        checkpoint: str | Path,
        *,
        ensemble: str = "temporal",
        m: float = 0.01,
        execute: int = 0,
        threads: int = 1,
        inference: str = "process",
        images: Callable[[], dict[str, NDArray[np.uint8]]] | None = None,
        extra: Callable[[], FloatArray] | None = None,
        batch: Any = None,
    ) -> None:
        if ensemble not in ("temporal", "queue"):
            raise ConfigError(f"ensemble: must be temporal or queue, got {ensemble!r}")
        if inference not in ("process", "thread"):
            raise ConfigError(f"inference: must be process or thread, got {inference!r}")
        if not (math.isfinite(m) and m >= 0):
            raise ConfigError(f"m: must be a finite number >= 0, got {m!r}")
        if execute < 0 or threads < 1:
            raise ConfigError(f"execute must be >= 0 and threads >= 1, got {execute} and {threads}")
        self.ensemble, self.m, self.execute = ensemble, float(m), int(execute)
        self.inference, self.threads = inference, threads
        self._images_fn, self._extra_fn = images, extra
        self._batch, self._left = batch, False
        self._backend: _Backend = batch if batch is not None else _backend(checkpoint, inference, threads)
        if batch is not None:
            batch.join()  # its forward passes wait for this rollout's queries until close()
        self._pending: _Backend | None = None
        self._swap_lock = threading.Lock()
        self.version = self._backend.info.version
        self.swaps = 0
        self.inferences = 0
        self.inference_s = 0.0  # wall time in the model's runs, transfers included [s]
        self._reset_at: int | None = None
        self._t0_ns: int | None = None
        self._chunks: deque[tuple[int, NDArray[np.float64]]] = deque()
        self._last: tuple[int, PolicyOutput] | None = None
        self._frames: dict[str, NDArray[np.uint8]] = {}
        self._camera_sub: Any = None

    @classmethod
    def from_config(cls, cfg: PolicyConfig, **kwargs: Any) -> ActPolicy:
        """Build from the ``[policy]`` section (its checkpoint and inference fields)."""
        return cls(
            cfg.checkpoint,
            ensemble=cfg.ensemble,
            m=cfg.ensemble_m,
            execute=cfg.execute_steps,
            threads=cfg.threads,
            inference=cfg.inference,
            **kwargs,
        )

    @property
    def info(self) -> PolicyInfo:
        """The checkpoint in use."""
        return self._backend.info

    @property
    def pending_version(self) -> str | None:
        """The version staged by a swap and not yet in use, or None."""
        p = self._pending
        return p.info.version if p is not None else None

    def attach(self, bus: Bus | None = None, *, extra: Callable[[], FloatArray] | None = None) -> None:
        """Take camera images from ``bus.camera`` (the latest frame of each camera) and the task
        state from ``extra``, for observations that carry none (the controller's carry neither)."""
        if bus is not None:
            self._camera_sub = bus.camera.subscribe(maxsize=64)
            self._images_fn = self._latest_frames
        if extra is not None:
            self._extra_fn = extra

    def close(self) -> None:
        """Stop the inference process(es); a policy sharing a batched model leaves the batch."""
        if self._batch is not None:
            if not self._left:
                self._left = True
                self._batch.leave()
            return
        with self._swap_lock:
            pending, self._pending = self._pending, None
        for b in (pending, self._backend):
            if b is not None:
                b.close()

    # --------------------------------------------------------------- the interface
    def reset(self, obs: Observation) -> None:
        # Called on the event loop while ``act`` may be running in a worker: only leave a note.
        self._reset_at = obs.t_ns

    def act(self, obs: Observation) -> PolicyOutput:
        step = self._step(obs)
        if self._last is not None and self._last[0] == step:
            return self._last[1]  # queried faster than the data rate: the same step's action
        if self._needs_inference(step):
            self._swap_if_pending()
            t0 = time.perf_counter()
            self._chunks.append((step, self._backend.predict(self._state(obs), self._camera_images(obs))))
            self.inference_s += time.perf_counter() - t0
            self.inferences += 1
        return self._output(step)

    async def act_lockstep(self, obs: Observation) -> PolicyOutput:
        """:meth:`act`; with a shared ``batch``, the chunk comes from the batched forward pass
        of every rollout that needs one at this point (the same chunk as alone)."""
        if self._batch is None:
            return self.act(obs)
        step = self._step(obs)
        if self._last is not None and self._last[0] == step:
            return self._last[1]
        if self._needs_inference(step):
            chunk, share_s = await self._batch.predict_shared(self._state(obs), self._camera_images(obs))
            self._chunks.append((step, chunk))
            self.inference_s += share_s  # this rollout's share of the batch's forward pass
            self.inferences += 1
        return self._output(step)

    def _step(self, obs: Observation) -> int:
        """The data step of ``obs`` since the last reset (taking a reset noted meanwhile)."""
        if self._reset_at is not None:
            self._t0_ns, self._reset_at = self._reset_at, None
            self._chunks.clear()
            self._last = None
        if self._t0_ns is None:
            self._t0_ns = obs.t_ns
        return max(0, int((obs.t_ns - self._t0_ns) * 1e-9 * self.info.rate_hz))

    def _output(self, step: int) -> PolicyOutput:
        out = self._action(step)
        self._last = (step, out)
        return out

    # --------------------------------------------------------------- hot swap
    def background(self, bus: Any, cfg: Any) -> list[Any]:
        """The live fine-tuner: watches for the operator's trigger or K new clips (Algorithm 1)."""
        from policy.finetune import Finetuner, FinetuneSettings

        return [Finetuner(bus, self, FinetuneSettings.from_config(cfg)).run()]

    def swap_weights(self, checkpoint: str | Path) -> str:  # type: ignore[override]  # str or Path only: it reaches the policy process as str(path)
        """Load, check and stage ``checkpoint``; it takes over at the next chunk boundary.

        Blocks while the checkpoint loads: call it from a worker thread. Returns the staged version.

        Raises:
            CheckpointError: it does not load, does not run, or does not fit the policy in use
                (other joints, cameras, state size or rate); the policy in use is unchanged.
        """
        if self._batch is not None:
            raise CheckpointError("a policy sharing a batched model takes no hot swap")
        self._check_compatible(*_header(checkpoint), checkpoint)  # cheap: before anything loads
        new = _backend(checkpoint, self.inference, self.threads)
        try:
            self._check_compatible(new.info.joint_names, new.info.config, new.info.rate_hz, checkpoint)
        except CheckpointError:
            new.close()
            raise
        with self._swap_lock:
            old, self._pending = self._pending, new
        if old is not None:
            old.close()  # a second swap before the first took over replaces it
        return new.info.version

    def _check_compatible(self, joints: tuple[str, ...], cfg: ActConfig, rate_hz: float, path: str | Path) -> None:
        old = self.info
        if joints != old.joint_names:
            raise CheckpointError(f"{path}: joints {list(joints)} differ from the running policy's {list(old.joint_names)}")
        if cfg.cameras != old.config.cameras or cfg.state_dim != old.config.state_dim:
            raise CheckpointError(
                f"{path}: takes cameras {list(cfg.cameras)} and a state of {cfg.state_dim}; "
                f"the running policy {list(old.config.cameras)} and {old.config.state_dim}"
            )
        if abs(rate_hz - old.rate_hz) > 1e-6 * old.rate_hz:
            raise CheckpointError(f"{path}: trained at {rate_hz} Hz, the running policy at {old.rate_hz} Hz")

    def _swap_if_pending(self) -> None:
        with self._swap_lock:
            new, self._pending = self._pending, None
        if new is None:
            return
        old, self._backend = self._backend, new
        self.version = new.info.version
        self.swaps += 1
        old.close()
        if self.ensemble == "queue":
            self._chunks.clear()
        # Temporal ensembling keeps the old model's predictions: they fade out within one chunk,
        # which blends the two policies instead of jumping from one to the other.

    # --------------------------------------------------------------- internals
    def _needs_inference(self, step: int) -> bool:
        if self.ensemble == "temporal":
            return not self._chunks or self._chunks[-1][0] != step
        if not self._chunks:
            return True
        start, chunk = self._chunks[-1]
        run = self.execute or len(chunk)
        return step - start >= min(run, len(chunk))

    def _action(self, step: int) -> PolicyOutput:
        while self._chunks and step - self._chunks[0][0] >= len(self._chunks[0][1]):
            self._chunks.popleft()  # chunks that say nothing about this step or any later one
        if self.ensemble == "temporal":
            a = temporal_ensemble([c[step - s] for s, c in self._chunks if 0 <= step - s < len(c)], self.m)
        else:
            s, c = self._chunks[-1]
            a = c[min(step - s, len(c) - 1)]
        return PolicyOutput(a[:-1].copy(), float(np.clip(a[-1], 0.0, 1.0)))

    def _state(self, obs: Observation) -> FloatArray:
        cfg = self.info.config
        if obs.q.shape != (cfg.joints,):
            raise PolicyError(f"the policy takes {cfg.joints} joints, the observation has {obs.q.shape}")
        extra = obs.extra
        if extra.size == 0 and cfg.extra_dim and self._extra_fn is not None:
            extra = np.asarray(self._extra_fn(), dtype=np.float64).ravel()
        if extra.size != cfg.extra_dim:
            raise PolicyError(f"the policy takes {cfg.extra_dim} extra state values (obs/extra), got {extra.size}")
        return np.concatenate([obs.q, [obs.gripper], extra])

    def _latest_frames(self) -> dict[str, NDArray[np.uint8]]:
        sub = self._camera_sub
        while sub is not None and (f := sub.get_nowait()) is not None:  # popleft is thread-safe
            self._frames[f.camera] = f.image
        return self._frames

    def _camera_images(self, obs: Observation) -> list[NDArray[np.uint8]] | None:
        cams = self.info.config.cameras
        if not cams:
            return None
        frames = obs.images or (self._images_fn() if self._images_fn is not None else {})
        missing = [c for c in cams if c not in frames]
        if missing:
            raise PolicyError(f"no image from camera(s) {', '.join(missing)}; have: {', '.join(frames) or 'none'}")
        return [frames[c] for c in cams]


def _serve_main(argv: list[str]) -> None:
    """``python -m policy.runner --serve FD CHECKPOINT THREADS``: the inference process."""
    if len(argv) != 4 or argv[0] != "--serve":
        sys.exit("usage: python -m policy.runner --serve FD CHECKPOINT THREADS (started by ActPolicy)")
    _serve(Connection(int(argv[1])), argv[2], int(argv[3]))


if __name__ == "__main__":
    _serve_main(sys.argv[1:])
