"""One model run for the rollouts of one policy side by side (lockstep evaluation, #34).

In a lockstep run simulated time stands still while the policy thinks, so the rollouts of one
policy can run side by side as tasks of one event loop, each with its own scene, controller and
:class:`~policy.runner.ActPolicy` (its own chunks and temporal ensemble), and share one model:
a rollout that needs a chunk waits until every other rollout still running waits for one too,
then one batched forward pass answers them all. A state model of 22 tokens spends most of a
batch-1 forward pass in the kernels' overheads, so B samples cost little more than one.

Each sample's chunk is what the model gives it alone (the model treats the samples of a batch
apart: z = 0 at inference, no batch statistics); ``tests/test_batch.py`` checks the actions.
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from copilot.errors import CopilotError
from policy.runner import FloatArray, LoadedPolicy, PolicyInfo, load_policy

__all__ = ["BatchedModel"]


class BatchedModel:
    """A checkpoint's model shared by the rollouts that :meth:`join` it, in one event loop.

    Args:
        checkpoint: the checkpoint file (loaded and checked in this process).

    Attributes:
        runs: batched forward passes made.
        samples: chunks predicted by them.
        model_s: wall time in the forward passes [s].
    """

    def __init__(self, checkpoint: str | Path) -> None:
        self.loaded: LoadedPolicy = load_policy(checkpoint)
        self.info: PolicyInfo = self.loaded.info
        self.members = 0
        self.runs = 0
        self.samples = 0
        self.model_s = 0.0
        self._waiting: list[
            tuple[FloatArray, list[NDArray[np.uint8]] | None, asyncio.Future[tuple[NDArray[np.float64], float]]]
        ] = []

    def join(self) -> None:
        """One more rollout shares the model: batches wait for it too."""
        self.members += 1

    def leave(self) -> None:
        """A rollout has ended: the others no longer wait for it."""
        if self.members <= 0:
            raise CopilotError("BatchedModel.leave: no rollout has joined")
        self.members -= 1
        self._flush_if_all_wait()

    def predict(self, state: FloatArray, images: list[NDArray[np.uint8]] | None) -> NDArray[np.float64]:
        """One chunk now, alone (a caller outside the batched path)."""
        return self.loaded.predict(state, images)

    def close(self) -> None:
        """Nothing to stop: the model lives in this process, shared (a rollout's policy closing
        must not end it for the others)."""

    async def predict_shared(
        self, state: FloatArray, images: list[NDArray[np.uint8]] | None
    ) -> tuple[NDArray[np.float64], float]:
        """(the chunk for ``state``, this sample's share of the forward pass's wall time [s]),
        once every rollout still running asks for one."""
        if self.members <= 0:
            raise CopilotError("BatchedModel.predict_shared: join() first")
        fut: asyncio.Future[tuple[NDArray[np.float64], float]] = asyncio.get_running_loop().create_future()
        self._waiting.append((state, images, fut))
        self._flush_if_all_wait()
        return await fut

    def _flush_if_all_wait(self) -> None:
        if not self._waiting or len(self._waiting) < self.members:
            return
        batch, self._waiting = self._waiting, []
        t0 = time.perf_counter()
        try:
            chunks = self.loaded.predict_batch([b[0] for b in batch], [b[1] for b in batch])
        except Exception as err:  # noqa: BLE001 - every waiting rollout gets the failure
            for *_, fut in batch:
                fut.set_exception(err)
            return
        dt = time.perf_counter() - t0
        self.runs += 1
        self.samples += len(batch)
        self.model_s += dt
        for (_, _, fut), chunk in zip(batch, chunks, strict=True):
            fut.set_result((chunk, dt / len(batch)))
