"""Chunk aggregation: ACT's temporal ensembler and the plain action queue.

Both keep a *plan*: the actions they intend to execute at the current step ``t`` and after it.
TIDE (``rewind.tide``) compares a fresh chunk with the plan **before** the chunk is folded in,
so both classes expose ``plan()`` (a read-only view, no copy) separately from ``update()``.

Memory is fixed: the ensembler keeps a running weighted mean per future step (not every past
chunk), so nothing grows with the episode's length.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import numpy.typing as npt

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

ENSEMBLE_M = 0.01  # ACT's exponential weighting constant


def _check_chunk(chunk: npt.NDArray[np.floating], chunk_size: int, action_dim: int) -> None:
    if not isinstance(chunk, np.ndarray):
        raise TypeError(f"chunk must be a numpy array, got {type(chunk).__name__}")
    if chunk.shape != (chunk_size, action_dim):
        raise ValueError(f"chunk must have shape ({chunk_size}, {action_dim}), got {chunk.shape}")
    if chunk.dtype != np.float32 and chunk.dtype != np.float64:
        raise TypeError(f"chunk must be float32 or float64, got {chunk.dtype}")
    # A sum is one pass without a temporary; it is non-finite iff some entry is (or the values
    # are so large that they overflow, which is just as unusable as a joint target).
    if not math.isfinite(float(np.add.reduce(chunk, axis=None))):
        raise ValueError("chunk contains non-finite values")


@lru_cache(maxsize=32)
def _coefficients(k: int, m: float) -> F64:
    """(K, K, 1) read-only: row s, column j is w_c / W_{c+1} with c = min(s, K-1-j) predictions.

    Cached because sessions are rebuilt from bytes every control step by stateless services.
    """
    counts_before = np.minimum(np.arange(k)[:, None], (k - 1 - np.arange(k))[None, :])  # (s, j)
    w = np.exp(-m * counts_before)
    big_w = np.cumsum(np.exp(-m * np.arange(k + 1)))  # W_{c+1} = big_w[c]
    table = np.ascontiguousarray((w / big_w[counts_before])[:, :, None])
    table.setflags(write=False)
    return table


class TemporalEnsembler:
    """ACT's temporal ensembling, kept incrementally.

    The action executed at step t is ``sum_i w_i a_i / sum_i w_i`` over every stored prediction
    for step t, with ``w_i = exp(-m i)`` and ``i = 0`` the OLDEST prediction (ACT's convention:
    older predictions weigh more). Instead of keeping past chunks, each future step holds the
    running weighted mean of its predictions; a new prediction with ``c`` predecessors has weight
    ``w_c`` and moves the mean by ``w_c / W_{c+1}`` of its distance (``W_n = sum_{i<n} w_i``).

    When the policy is queried every step, the count of future step ``t + j`` is
    ``min(s, K - 1 - j)`` after ``s`` chunks since the last reset, so the per-step coefficients
    are one precomputed row of a (K, K) table and the counts are derived, not stored.

    Shapes: chunk (K, D); plan() (T, D) float64 with T = 0 before the first chunk, else K - 1.
    """

    __slots__ = ("_buf", "_coef", "_head", "_scratch", "action_dim", "chunk_size", "m", "steps")

    def __init__(self, chunk_size: int, action_dim: int, m: float = ENSEMBLE_M) -> None:
        if chunk_size < 1 or action_dim < 1:
            raise ValueError(f"chunk_size and action_dim must be >= 1, got {chunk_size}, {action_dim}")
        if not (math.isfinite(m) and m >= 0.0):
            raise ValueError(f"m must be finite and >= 0, got {m}")
        self.chunk_size = int(chunk_size)
        self.action_dim = int(action_dim)
        self.m = float(m)
        k = self.chunk_size
        self._coef: F64 = _coefficients(k, self.m)
        # Plan rows live in _buf[_head : _head + K]; the second half lets the window slide without
        # an overlapping copy, and is folded back once every K steps.
        self._buf: F64 = np.zeros((2 * k, self.action_dim), dtype=np.float64)
        self._scratch: F64 = np.empty((k, self.action_dim), dtype=np.float64)
        self._head = 0
        self.steps = 0  # chunks folded in since the last reset

    @property
    def overlap(self) -> int:
        """T: how many steps of the plan are backed by at least one prediction."""
        return 0 if self.steps == 0 else self.chunk_size - 1

    def plan(self) -> F64:
        """(T, D) float64 view of the aggregated plan for steps t .. t+T-1 (do not write to it)."""
        return self._buf[self._head : self._head + self.overlap]

    def counts(self) -> npt.NDArray[np.int64]:
        """(K,) number of predictions held for steps t .. t+K-1."""
        k = self.chunk_size
        return np.minimum(self.steps, k - 1 - np.arange(k)).astype(np.int64)

    def update(self, chunk: npt.NDArray[np.floating], out: F32 | None = None) -> F32:
        """Fold a fresh (K, D) chunk predicted at step t in; return the action for t and advance.

        ``out``: optional (D,) float32 buffer to write the action into (no allocation).
        """
        _check_chunk(chunk, self.chunk_size, self.action_dim)
        return self._update_unchecked(chunk, out)

    def _update_unchecked(self, chunk: npt.NDArray[np.floating], out: F32 | None) -> F32:
        self.diff(chunk)
        return self.fold_diff(out)

    def diff(self, chunk: npt.NDArray[np.floating]) -> F64:
        """(K, D) view of ``chunk - plan`` (unchecked chunk); its first ``overlap`` rows are what
        TIDE measures, so the online step computes the difference once for both. Must be
        followed by ``fold_diff`` before anything else touches the ensembler."""
        h = self._head
        return np.subtract(chunk, self._buf[h : h + self.chunk_size], out=self._scratch)

    def fold_diff(self, out: F32 | None) -> F32:
        """Complete the update started by ``diff``; return the action for step t and advance."""
        k = self.chunk_size
        h = self._head
        plan = self._buf[h : h + k]
        np.multiply(self._scratch, self._coef[min(self.steps, k - 1)], out=self._scratch)
        np.add(plan, self._scratch, out=plan)
        if out is None:
            out = np.empty(self.action_dim, dtype=np.float32)
        out[...] = plan[0]
        self.steps += 1
        # Slide: the row entering the window has no prediction yet and must be exactly zero,
        # so that the first prediction (coefficient 1) lands on it bit-exactly.
        h += 1
        self._buf[h + k - 1] = 0.0
        if h == k:
            self._buf[:k] = self._buf[k:]
            h = 0
        self._head = h
        return out

    def reset(self) -> None:
        """Forget every prediction (after a respawn or at a new episode)."""
        self._buf[:] = 0.0
        self._head = 0
        self.steps = 0

    # --- state for SafeguardSession serialization -------------------------------------------
    def state_plan(self) -> F64:
        """(K, D) float64 view of every plan row (rows without predictions are zero)."""
        return self._buf[self._head : self._head + self.chunk_size]

    def load_state(self, plan_rows: F64, steps: int) -> None:
        if plan_rows.shape != (self.chunk_size, self.action_dim) or steps < 0:
            raise ValueError("ensembler state does not match this ensembler's shape")
        self._buf[:] = 0.0
        self._buf[: self.chunk_size] = plan_rows
        self._head = 0
        self.steps = int(steps)


class ActionQueue:
    """ACT without ensembling: execute ``n_execute`` actions of a chunk, then query a new one.

    The plan is what remains of the current chunk; a fresh chunk replaces it entirely (the
    remainder is discarded) and TIDE compares the two over the remaining ``K - n_execute`` steps.

    Shapes: chunk (K, D); plan() (T, D) float64 with T = 0 before the first chunk.
    """

    __slots__ = ("_pos", "_queue", "action_dim", "chunk_size", "has_chunk", "n_execute")

    def __init__(self, chunk_size: int, action_dim: int, n_execute: int) -> None:
        if chunk_size < 1 or action_dim < 1:
            raise ValueError(f"chunk_size and action_dim must be >= 1, got {chunk_size}, {action_dim}")
        if not 1 <= n_execute <= chunk_size:
            raise ValueError(f"n_execute must be in [1, {chunk_size}], got {n_execute}")
        self.chunk_size = int(chunk_size)
        self.action_dim = int(action_dim)
        self.n_execute = int(n_execute)
        self._queue: F64 = np.zeros((chunk_size, action_dim), dtype=np.float64)
        self._pos = 0
        self.has_chunk = False

    @property
    def needs_chunk(self) -> bool:
        """True when the next step must fold in a fresh chunk."""
        return not self.has_chunk or self._pos >= self.n_execute

    @property
    def overlap(self) -> int:
        return self.chunk_size - self._pos if self.has_chunk else 0

    def plan(self) -> F64:
        """(T, D) float64 view of the queued actions not yet executed (do not write to it)."""
        return self._queue[self._pos :] if self.has_chunk else self._queue[:0]

    def update(self, chunk: npt.NDArray[np.floating], out: F32 | None = None) -> F32:
        """Replace the queue with a fresh chunk and pop the action for this step."""
        if not self.needs_chunk:
            raise ValueError(
                f"the queue still holds {self.n_execute - self._pos} actions to execute; call pop()"
            )
        _check_chunk(chunk, self.chunk_size, self.action_dim)
        return self._update_unchecked(chunk, out)

    def _update_unchecked(self, chunk: npt.NDArray[np.floating], out: F32 | None) -> F32:
        self._queue[...] = chunk
        self._pos = 0
        self.has_chunk = True
        return self.pop(out)

    def pop(self, out: F32 | None = None) -> F32:
        """The next queued action (no fresh chunk this step)."""
        if not self.has_chunk or self._pos >= self.chunk_size:
            raise ValueError("the action queue is empty; call update(chunk)")
        if out is None:
            out = np.empty(self.action_dim, dtype=np.float32)
        out[...] = self._queue[self._pos]
        self._pos += 1
        return out

    def reset(self) -> None:
        self._queue[:] = 0.0
        self._pos = 0
        self.has_chunk = False

    # --- state for SafeguardSession serialization -------------------------------------------
    @property
    def position(self) -> int:
        return self._pos

    def state_plan(self) -> F64:
        return self._queue

    def load_state(self, queue: F64, position: int, has_chunk: bool) -> None:
        if queue.shape != (self.chunk_size, self.action_dim) or not 0 <= position <= self.chunk_size:
            raise ValueError("action queue state does not match this queue's shape")
        self._queue[...] = queue
        self._pos = int(position)
        self.has_chunk = bool(has_chunk)
