"""TIDE: the Temporal Inter-chunk Discrepancy Estimate (paper eq. 4).

``TIDE_t = mean over the T overlapping steps and D dims of ((plan_{t-1} - fresh_t[:T]) / scale)^2``

computed BEFORE the fresh chunk is folded into the plan (folding first shifts the window by one
step: a known off-by-one in a public re-implementation). ``scale`` is the per-dimension std of
the policy's action normalization, so the discrepancy lives in the normalized action space the
policy was trained in, while the plan and the executed actions stay in joint units.

Options (recorded in ``TideSettings`` and therefore in the calibration, so the statistic that is
alarmed on is always the statistic that was calibrated):
- ``step_decay`` gamma: overlap step tau weighs gamma**tau (near-future steps count more);
- ``ema``: causal exponential smoothing ``s_t = ema * s_{t-1} + (1 - ema) * x_t``.
A step without overlap (the first after a reset, and non-query steps in queue mode) has no
TIDE: the value is NaN, which never exceeds a threshold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import numpy.typing as npt

from rewind.ensembler import ENSEMBLE_M, ActionQueue, TemporalEnsembler, _check_chunk

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


class Aggregation(StrEnum):
    """How chunks become executed actions (and hence what TIDE compares against)."""

    ENSEMBLE = "ensemble"  # query every step, ACT temporal ensembling
    QUEUE = "queue"  # execute n_execute steps of a chunk, then query


@dataclass(frozen=True, slots=True, eq=False)
class TideSettings:
    """Everything that defines the TIDE statistic.

    action_scale: (D,) float32 > 0, per-dimension std of the policy's action normalization
        (ones when the chunks are already normalized).
    step_decay: gamma in (0, 1] weighting overlap step tau by gamma**tau; None = uniform (eq. 4).
    ema: causal smoothing coefficient in [0, 1); 0 = off.
    aggregation: ensemble (query every step) or queue (query every n_execute steps).
    n_execute: queue mode only, actions executed per chunk.
    ensemble_m: ACT's weighting constant m.
    """

    action_scale: F32
    step_decay: float | None = None
    ema: float = 0.0
    aggregation: Aggregation = Aggregation.ENSEMBLE
    n_execute: int = 1
    ensemble_m: float = ENSEMBLE_M

    def __post_init__(self) -> None:
        scale = np.array(self.action_scale, dtype=np.float32)
        if scale.ndim != 1 or scale.size == 0:
            raise ValueError(f"action_scale must be a non-empty (D,) vector, got shape {scale.shape}")
        if not (np.isfinite(scale).all() and (scale > 0).all()):
            raise ValueError("action_scale entries must be finite and > 0")
        scale.setflags(write=False)
        object.__setattr__(self, "action_scale", scale)
        object.__setattr__(self, "aggregation", Aggregation(self.aggregation))
        if self.step_decay is not None and not (0.0 < self.step_decay <= 1.0):
            raise ValueError(f"step_decay must be in (0, 1] or None, got {self.step_decay}")
        if not (0.0 <= self.ema < 1.0):
            raise ValueError(f"ema must be in [0, 1), got {self.ema}")
        if self.n_execute < 1:
            raise ValueError(f"n_execute must be >= 1, got {self.n_execute}")
        if self.aggregation is Aggregation.ENSEMBLE and self.n_execute != 1:
            raise ValueError("n_execute applies to queue aggregation only; leave it at 1 for ensemble")
        if not (math.isfinite(self.ensemble_m) and self.ensemble_m >= 0):
            raise ValueError(f"ensemble_m must be finite and >= 0, got {self.ensemble_m}")

    @property
    def action_dim(self) -> int:
        return int(self.action_scale.shape[0])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, TideSettings):
            return NotImplemented
        return (
            np.array_equal(self.action_scale, other.action_scale)
            and self.step_decay == other.step_decay
            and self.ema == other.ema
            and self.aggregation == other.aggregation
            and self.n_execute == other.n_execute
            and self.ensemble_m == other.ensemble_m
        )

    __hash__ = None  # type: ignore[assignment]

    def make_aggregator(self, chunk_size: int) -> TemporalEnsembler | ActionQueue:
        if self.aggregation is Aggregation.ENSEMBLE:
            return TemporalEnsembler(chunk_size, self.action_dim, self.ensemble_m)
        if self.n_execute >= chunk_size:
            raise ValueError(
                f"queue mode needs n_execute < chunk_size ({chunk_size}) for chunks to overlap, "
                f"got {self.n_execute}"
            )
        return ActionQueue(chunk_size, self.action_dim, self.n_execute)


class TideStatistic:
    """Online TIDE with the options of ``TideSettings``; one instance per session.

    Precomputes the (K, D) weight matrix ``gamma**tau / scale_d**2`` once, so a step is one
    subtraction, one square and one dot product into preallocated buffers.
    """

    __slots__ = ("_norm", "_scratch", "_weights", "chunk_size", "settings", "smoothed")

    def __init__(self, settings: TideSettings, chunk_size: int) -> None:
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        self.settings = settings
        self.chunk_size = int(chunk_size)
        d = settings.action_dim
        gamma = 1.0 if settings.step_decay is None else settings.step_decay
        step_w = gamma ** np.arange(chunk_size, dtype=np.float64)
        inv_var = 1.0 / np.square(settings.action_scale.astype(np.float64))
        self._weights: F64 = np.ascontiguousarray((step_w[:, None] * inv_var[None, :]).ravel())
        # _norm[T] = D * sum_{tau < T} gamma**tau, the total weight of a T-step overlap.
        self._norm: F64 = np.concatenate([[np.nan], d * np.cumsum(step_w)])
        self._scratch: F64 = np.empty((chunk_size, d), dtype=np.float64)
        self.smoothed = math.nan  # EMA state; NaN = no value since the last reset

    def raw(self, plan: F64, fresh: npt.NDArray[np.floating]) -> float:
        """Eq. 4 (weighted) between a (T, D) plan and the first T rows of a (K, D) fresh chunk."""
        t = plan.shape[0]
        if t == 0:
            return math.nan
        diff = self._scratch[:t]
        np.subtract(plan, fresh[:t], out=diff)
        np.multiply(diff, diff, out=diff)
        return float(np.dot(diff.ravel(), self._weights[: t * diff.shape[1]])) / float(self._norm[t])

    def raw_from_diff(self, diff: F64) -> float:
        """Eq. 4 from a precomputed (T, D) difference ``fresh[:T] - plan`` (sign is irrelevant)."""
        t = diff.shape[0]
        if t == 0:
            return math.nan
        sq = self._scratch[:t]
        np.multiply(diff, diff, out=sq)
        return float(np.dot(sq.ravel(), self._weights[: t * sq.shape[1]])) / float(self._norm[t])

    def push(self, plan: F64, fresh: npt.NDArray[np.floating]) -> float:
        """The alarmed statistic for this step: raw TIDE, causally smoothed when ``ema`` > 0."""
        x = self.raw(plan, fresh)
        return self.smooth(x)

    def smooth(self, x: float) -> float:
        a = self.settings.ema
        if a == 0.0 or math.isnan(x):
            return x
        if math.isnan(self.smoothed):
            self.smoothed = x
        else:
            self.smoothed = a * self.smoothed + (1.0 - a) * x
        return self.smoothed

    def reset(self) -> None:
        """Forget the smoothing state (the plan it summarized was discarded)."""
        self.smoothed = math.nan


def tide_step(
    agg: TemporalEnsembler | ActionQueue, stat: TideStatistic, chunk: npt.NDArray[np.floating], out: F32
) -> float:
    """One online step with a fresh (already validated) chunk: the alarmed TIDE statistic is
    measured against the plan BEFORE the chunk is folded in, then the chunk is folded in and
    the action for this step written to ``out`` (D,). The session and ``tide_series`` share it,
    so calibration scores are bit-identical to online values."""
    if isinstance(agg, TemporalEnsembler):
        diff = agg.diff(chunk)
        x = stat.raw_from_diff(diff[: agg.overlap])
        agg.fold_diff(out)
    else:
        x = stat.raw(agg.plan(), chunk)
        agg._update_unchecked(chunk, out)
    return stat.smooth(x)


def tide_series(chunks: npt.NDArray[np.floating], settings: TideSettings) -> F64:
    """Replay an episode's recorded chunks exactly as the online session computes TIDE.

    chunks: (T, K, D), the chunk the policy produced at each control step. In queue mode only
        the rows at query steps (every n_execute steps) are read.
    Returns (T,) float64: the alarmed statistic per step (smoothed if configured), NaN where
    there is no overlap (step 0; non-query steps in queue mode).
    """
    chunks = np.asarray(chunks)
    if chunks.ndim != 3 or chunks.shape[2] != settings.action_dim:
        raise ValueError(
            f"chunks must be (T, K, {settings.action_dim}) for these settings, got {chunks.shape}"
        )
    if chunks.dtype != np.float32 and chunks.dtype != np.float64:
        raise TypeError(f"chunks must be float32 or float64, got {chunks.dtype}")
    n_steps, k, d = chunks.shape
    agg = settings.make_aggregator(k)
    stat = TideStatistic(settings, k)
    out = np.full(n_steps, np.nan, dtype=np.float64)
    action = np.empty(d, dtype=np.float32)
    for t in range(n_steps):
        if isinstance(agg, ActionQueue) and not agg.needs_chunk:
            agg.pop(action)
            continue
        chunk = chunks[t]
        _check_chunk(chunk, k, d)
        out[t] = tide_step(agg, stat, chunk, action)
    return out
