"""Per-step cost of the Rewind-IL core on one CPU core.

Run: ``.venv/bin/python -m benchmarks.core_bench`` -> ``results/core_bench.json``.
Each case times, over >= 10k control steps, the stages the paper's Table (timing) reports:
TIDE (eq. 4 incl. the ensembler update), cosine similarities (eq. 8), slot bookkeeping (eq. 9),
and a full ``SafeguardSession.step``; plus the session state serialization the Redis store does
every step. Medians in microseconds. Chunks are a consistent synthetic stream (no alarms), so the
step measured is the common path; the threshold is finite and checked every step.
"""

from __future__ import annotations

import os

# One core, as specified: pin BLAS/OpenMP pools before numpy loads.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from rewind.conformal import Calibration, CalibrationMode  # noqa: E402
from rewind.safeguard import SafeguardConfig, SafeguardSession  # noqa: E402
from rewind.slots import SlotTracker  # noqa: E402
from rewind.templates import CheckpointDB, normalize_rows  # noqa: E402
from rewind.tide import TideSettings, TideStatistic, tide_step  # noqa: E402

CASES = [(k, 14, d, s) for k in (50, 100) for d in (128, 512) for s in (4, 16)]
POOL = 64  # distinct precomputed inputs, cycled (generation is not what we time)


def _median_us(ns: list[int]) -> float:
    return round(float(np.median(ns)) / 1000.0, 3)


def run_case(
    k: int, d_act: int, d_feat: int, n_slots: int, steps: int, seed: int = 0
) -> dict[str, float | int]:
    rng = np.random.default_rng(seed)
    ref = np.cumsum(rng.normal(scale=0.01, size=(steps + k + POOL, d_act)), axis=0).astype(np.float32)
    chunks = np.stack([ref[i : i + k] + 0.001 * rng.standard_normal((k, d_act)) for i in range(POOL)]).astype(
        np.float32
    )
    feats = rng.normal(size=(POOL, d_feat)).astype(np.float32)
    positions = ref[:POOL].copy()
    tide = TideSettings(np.full(d_act, 0.5, np.float32))
    cal = Calibration(CalibrationMode.POOLED, 0.001, 10_000, 1e6, 30, tide, k, "bench")
    db = CheckpointDB(
        tuple(f"slot_{i}" for i in range(n_slots)),
        normalize_rows(rng.normal(size=(n_slots, d_feat))),
        "bench",
    )

    # Stage timings on the library pieces the session composes.
    agg = tide.make_aggregator(k)
    stat = TideStatistic(tide, k)
    tracker = SlotTracker(db.templates, 30, d_act)
    action = np.empty(d_act, np.float32)
    t_tide, t_cos, t_slots = [], [], []
    clock = time.perf_counter_ns
    for t in range(steps):
        c, f = chunks[t % POOL], feats[t % POOL]
        t0 = clock()
        tide_step(agg, stat, c, action)
        t1 = clock()
        sims = tracker.similarities(f)
        t2 = clock()
        tracker.record(sims, action, t)
        t3 = clock()
        t_tide.append(t1 - t0)
        t_cos.append(t2 - t1)
        t_slots.append(t3 - t2)

    session = SafeguardSession(SafeguardConfig(), cal, db)
    t_step = []
    for t in range(steps):
        i = t % POOL
        t0 = clock()
        session.step(chunks[i], feats[i], positions[i])
        t_step.append(clock() - t0)
    half = steps // 2

    t_to, t_from = [], []
    for _ in range(min(steps, 10_000)):
        t0 = clock()
        blob = session.to_bytes()
        t1 = clock()
        session.load_bytes(blob)
        t_to.append(t1 - t0)
        t_from.append(clock() - t1)
    return {
        "chunk": k,
        "action_dim": d_act,
        "feature_dim": d_feat,
        "slots": n_slots,
        "steps": steps,
        "tide_us": _median_us(t_tide),
        "cosine_us": _median_us(t_cos),
        "slots_us": _median_us(t_slots),
        "step_us": _median_us(t_step),
        "step_p99_us": round(float(np.percentile(t_step, 99)) / 1000.0, 3),
        "step_us_first_half": _median_us(t_step[:half]),
        "step_us_second_half": _median_us(t_step[half:]),
        "to_bytes_us": _median_us(t_to),
        "load_bytes_us": _median_us(t_from),
        "state_bytes": len(blob),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument(
        "--steps", type=int, default=20_000, help="control steps per case (>= 10000 for the report)"
    )
    parser.add_argument("--out", type=Path, default=Path("results/core_bench.json"))
    args = parser.parse_args()
    cases = [run_case(*c, steps=args.steps) for c in CASES]
    doc = {
        "cases": cases,
        "target": {"chunk": 50, "action_dim": 14, "feature_dim": 512, "step_us_max": 20.0},
        "machine": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "cpu": platform.processor() or platform.machine(),
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    for c in cases:
        print(  # noqa: T201
            f"K={c['chunk']:3d} d={c['feature_dim']:3d} S={c['slots']:2d}  tide {c['tide_us']:6.2f}  cos {c['cosine_us']:6.2f}"
            f"  slots {c['slots_us']:6.2f}  step {c['step_us']:6.2f} us (p99 {c['step_p99_us']:.1f})"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
