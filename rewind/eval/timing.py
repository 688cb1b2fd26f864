"""Per-stage timing of the safeguard step (paper Table IV) on the library pieces the session composes.

Stages, per control step: TIDE (``tide_step``: statistic before the update, then the ensembler
fold-in), cosine similarity (``SlotTracker.similarities``: one mat-vec), slot bookkeeping
(``SlotTracker.record``), and the whole ``SafeguardSession.step``. Each repeat times ``steps``
steps on a pool of realistic inputs (a slowly drifting plan with small chunk noise) and keeps
the median per stage; the table reports mean +- std of those medians over repeats (the paper:
10 runs).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from rewind.conformal import Calibration, CalibrationMode
from rewind.safeguard import SafeguardConfig, SafeguardSession
from rewind.slots import SlotTracker
from rewind.templates import CheckpointDB, normalize_rows
from rewind.tide import TideSettings, TideStatistic, tide_step

POOL = 64  # distinct precomputed inputs, cycled: input generation is not what is timed


@dataclass(frozen=True, slots=True)
class StageTiming:
    """mean and std (over repeats) of the per-repeat median, in microseconds."""

    mean_us: float
    std_us: float

    def to_dict(self) -> dict[str, float]:
        return {"mean_us": round(self.mean_us, 3), "std_us": round(self.std_us, 3)}


@dataclass(frozen=True, slots=True)
class TimingCase:
    chunk: int
    action_dim: int
    feature_dim: int
    slots: int

    def __post_init__(self) -> None:
        if min(self.chunk, self.action_dim, self.feature_dim, self.slots) < 1:
            raise ValueError("all sizes must be >= 1")


@dataclass(frozen=True, slots=True)
class StageSamples:
    """Raw per-step times in ns, (steps,) int64 each, and the session after its timed steps."""

    tide_ns: npt.NDArray[np.int64]
    cosine_ns: npt.NDArray[np.int64]
    slots_ns: npt.NDArray[np.int64]
    step_ns: npt.NDArray[np.int64]
    session: SafeguardSession


def stage_samples(case: TimingCase, steps: int, seed: int = 0) -> StageSamples:
    """Time each stage, then the whole session step, over ``steps`` steps of realistic inputs.

    Inputs: a slowly drifting plan with small chunk noise (no alarm fires: the threshold is above
    any score, so the common ACT path is what is timed; a respawn is a rare branch).
    """
    k, d, f, s = case.chunk, case.action_dim, case.feature_dim, case.slots
    rng = np.random.default_rng(seed)
    ref = np.cumsum(rng.normal(scale=0.01, size=(k + POOL, d)), axis=0).astype(np.float32)
    chunks = np.stack([ref[i : i + k] + 0.001 * rng.standard_normal((k, d)) for i in range(POOL)]).astype(
        np.float32
    )
    feats = rng.normal(size=(POOL, f)).astype(np.float32)
    tide = TideSettings(np.full(d, 0.5, np.float32))
    templates = normalize_rows(rng.normal(size=(s, f)))
    agg = tide.make_aggregator(k)
    stat = TideStatistic(tide, k)
    tracker = SlotTracker(templates, 30, d)
    action = np.empty(d, np.float32)
    clock = time.perf_counter_ns
    t_tide, t_cos, t_slot = (np.empty(steps, np.int64) for _ in range(3))
    for t in range(steps):
        c, ft = chunks[t % POOL], feats[t % POOL]
        t0 = clock()
        tide_step(agg, stat, c, action)
        t1 = clock()
        sims = tracker.similarities(ft)
        t2 = clock()
        tracker.record(sims, action, t)
        t3 = clock()
        t_tide[t], t_cos[t], t_slot[t] = t1 - t0, t2 - t1, t3 - t2
    cal = Calibration(CalibrationMode.POOLED, 0.001, 10_000, 1e9, 30, tide, k, "timing")
    db = CheckpointDB(tuple(f"slot_{i}" for i in range(s)), templates, "timing")
    session = SafeguardSession(SafeguardConfig(gripper_dims=()), cal, db)
    t_step = np.empty(steps, np.int64)
    for t in range(steps):
        i = t % POOL
        t0 = clock()
        session.step(chunks[i], feats[i], ref[i])
        t_step[t] = clock() - t0
    return StageSamples(t_tide, t_cos, t_slot, t_step, session)


def _one_repeat(case: TimingCase, steps: int, seed: int) -> dict[str, float]:
    r = stage_samples(case, steps, seed)
    med = {
        "tide": np.median(r.tide_ns),
        "cosine_similarity": np.median(r.cosine_ns),
        "slot_bookkeeping": np.median(r.slots_ns),
        "session_step": np.median(r.step_ns),
    }
    return {key: float(v) / 1000.0 for key, v in med.items()}


def time_stages(case: TimingCase, *, steps: int = 2000, repeats: int = 10) -> dict[str, StageTiming]:
    """Stages tide, cosine_similarity, slot_bookkeeping, total (their sum) and session_step."""
    if steps < 1 or repeats < 1:
        raise ValueError("steps and repeats must be >= 1")
    runs = [_one_repeat(case, steps, seed) for seed in range(repeats)]
    out: dict[str, StageTiming] = {}
    for key in ("tide", "cosine_similarity", "slot_bookkeeping", "session_step"):
        v = np.array([r[key] for r in runs])
        out[key] = StageTiming(float(v.mean()), float(v.std()))
    total = np.array([r["tide"] + r["cosine_similarity"] + r["slot_bookkeeping"] for r in runs])
    out["total"] = StageTiming(float(total.mean()), float(total.std()))
    return out
