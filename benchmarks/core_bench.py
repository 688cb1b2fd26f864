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
import numpy.typing as npt  # noqa: E402

from rewind.eval.timing import TimingCase, stage_samples  # noqa: E402

CASES = [(k, 14, d, s) for k in (50, 100) for d in (128, 512) for s in (4, 16)]


def _median_us(ns: npt.ArrayLike) -> float:
    return round(float(np.median(np.asarray(ns))) / 1000.0, 3)


def run_case(
    k: int, d_act: int, d_feat: int, n_slots: int, steps: int, seed: int = 0
) -> dict[str, float | int]:
    r = stage_samples(TimingCase(k, d_act, d_feat, n_slots), steps, seed)
    session = r.session
    half = steps // 2
    clock = time.perf_counter_ns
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
        "tide_us": _median_us(r.tide_ns),
        "cosine_us": _median_us(r.cosine_ns),
        "slots_us": _median_us(r.slots_ns),
        "step_us": _median_us(r.step_ns),
        "step_p99_us": round(float(np.percentile(r.step_ns, 99)) / 1000.0, 3),
        "step_us_first_half": _median_us(r.step_ns[:half]),
        "step_us_second_half": _median_us(r.step_ns[half:]),
        "to_bytes_us": _median_us(t_to),
        "load_bytes_us": _median_us(t_from),
        "state_bytes": len(blob),
    }


def respawn_plan_case(repeats: int = 500) -> dict[str, float | int]:
    """The step that respawns plans its trajectory once: a straight joint line against a lifted
    one (``respawn_lift_m``: the grippers opened, each tool raised 6 cm by the Piper's kinematics,
    then the line), for two arms (D = 14) reaching down, at the default speed limits. Medians in
    microseconds; the rows planned beside them."""
    from rewind.safeguard import (
        SafeguardConfig,
        lift_waypoints,
        line_trajectory,
        respawn_step_limits,
        trajectory_steps,
        via_trajectory,
    )

    arm = np.array([0.2, 1.6, -1.3, 0.0, 0.9, 0.0, 0.01], np.float32)
    start = np.array([0.0, 1.0, -0.8, 0.0, 0.5, 0.0, 0.05], np.float32)
    origin, target = np.concatenate([arm, arm * [-1, 1, 1, 1, 1, 1, 1]]), np.concatenate([start, start])
    origin = origin.astype(np.float32)
    max_step = respawn_step_limits(SafeguardConfig(), 14)
    clock = time.perf_counter_ns
    line_ns, lift_ns = [], []
    rows = {}
    for _ in range(repeats):
        t0 = clock()
        n = trajectory_steps(origin, target, max_step)
        traj = line_trajectory(origin, target, int(n))
        t1 = clock()
        released, lifted = lift_waypoints(origin, target, 0.06)
        ends = ((origin, released), (released, lifted), (lifted, target))
        legs = [0 if np.array_equal(a, b) else int(trajectory_steps(a, b, max_step)) for a, b in ends]
        lifted_traj = via_trajectory((origin, released, lifted, target), legs)
        t2 = clock()
        line_ns.append(t1 - t0)
        lift_ns.append(t2 - t1)
        rows = {"line_rows": int(traj.shape[0]), "lift_rows": int(lifted_traj.shape[0])}
    return {
        "action_dim": 14,
        "repeats": repeats,
        "line_us": _median_us(line_ns),
        "lift_us": _median_us(lift_ns),
        **rows,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument(
        "--steps", type=int, default=20_000, help="control steps per case (>= 10000 for the report)"
    )
    parser.add_argument("--out", type=Path, default=Path("results/core_bench.json"))
    args = parser.parse_args()
    cases = [run_case(*c, steps=args.steps) for c in CASES]
    plan = respawn_plan_case()
    doc = {
        "cases": cases,
        "respawn_plan": plan,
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
    print(  # noqa: T201
        f"respawn plan (D=14): line {plan['line_us']:.1f} us ({plan['line_rows']} rows), "
        f"lifted {plan['lift_us']:.1f} us ({plan['lift_rows']} rows)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
