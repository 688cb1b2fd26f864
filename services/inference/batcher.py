"""Dynamic batching: concurrent requests for one policy are stacked into one forward pass.

One dedicated executor thread runs torch (never the event loop). A batch starts as soon as it
has ``max_batch`` requests or its oldest request has waited ``max_wait_s``; while a batch runs,
new requests queue up and form the next one, so under load batches fill by themselves.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from concurrent.futures import Executor
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from rewind.observation import Observation
from rewind.policies.base import ChunkPolicy

log = logging.getLogger(__name__)
F32 = npt.NDArray[np.float32]


@dataclass(frozen=True, slots=True)
class ChunkResult:
    """chunk (K, D) float32, feature (d,) float32, infer_ms: queueing + the batch's forward pass."""

    chunk: F32
    feature: F32
    infer_ms: float
    batch_size: int


@dataclass(slots=True)
class _Pending:
    obs: Observation
    future: asyncio.Future[ChunkResult]
    enqueued: float


class DynamicBatcher:
    def __init__(self, policy: ChunkPolicy, executor: Executor, *, max_batch: int, max_wait_s: float) -> None:
        if max_batch < 1 or max_wait_s < 0:
            raise ValueError("max_batch must be >= 1 and max_wait_s >= 0")
        self.policy = policy
        self._executor = executor
        self._max_batch = max_batch
        self._max_wait_s = max_wait_s
        self._queue: asyncio.Queue[_Pending] = asyncio.Queue()
        self._task: asyncio.Task[None] | None = None
        self.batches = 0
        self.requests = 0

    def start(self) -> None:
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self._run(), name="dynamic-batcher")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        while not self._queue.empty():
            p = self._queue.get_nowait()
            if not p.future.done():
                p.future.set_exception(RuntimeError("inference service stopping"))

    async def predict(self, obs: Observation) -> ChunkResult:
        """Queue one validated observation and wait for its slice of a batch."""
        if self._task is None:
            raise RuntimeError("batcher not started")
        fut: asyncio.Future[ChunkResult] = asyncio.get_running_loop().create_future()
        self._queue.put_nowait(_Pending(obs, fut, time.perf_counter()))
        return await fut

    async def _collect(self) -> list[_Pending]:
        first = await self._queue.get()
        batch = [first]
        deadline = first.enqueued + self._max_wait_s
        while len(batch) < self._max_batch:
            try:
                batch.append(self._queue.get_nowait())
                continue
            except asyncio.QueueEmpty:
                pass
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                break
            try:
                batch.append(await asyncio.wait_for(self._queue.get(), remaining))
            except TimeoutError:
                break
        # A caller that gave up (deadline, cancel) costs no forward pass.
        return [p for p in batch if not p.future.done()]

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = await self._collect()
            if not batch:
                continue
            try:
                chunks, features = await loop.run_in_executor(
                    self._executor, self.policy.predict_chunks, [p.obs for p in batch]
                )
            except Exception as exc:
                log.exception("policy forward pass failed", extra={"batch": len(batch)})
                for p in batch:
                    if not p.future.done():
                        p.future.set_exception(exc)
                continue
            done = time.perf_counter()
            self.batches += 1
            self.requests += len(batch)
            for i, p in enumerate(batch):
                if not p.future.done():
                    p.future.set_result(
                        ChunkResult(chunks[i], features[i], (done - p.enqueued) * 1000.0, len(batch))
                    )
