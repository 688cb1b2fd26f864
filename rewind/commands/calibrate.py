"""``rewind calibrate``: successful held-out rollouts -> TIDE thresholds (`rewind.conformal`).

    rewind calibrate --rollouts runs/pick_place/act/calib --policy models/pick_place/act \
        --alpha 0.001 --out models/pick_place/act/calibration

Reads the records `rewind rollout --out` wrote (torch-free), keeps the successful episodes,
replays their chunks through TIDE exactly as the online session computes it (normalized by the
policy's action scale, aggregation as recorded) and writes one `Calibration` JSON per mode into
``--out``: ``pooled.json`` (per-step alpha, the paper) and ``episode_max.json`` (per-episode
alpha) by default. Every calibration pins the policy digest; records from another policy are
refused.
"""

from __future__ import annotations

import argparse
import json
import math
import warnings
from pathlib import Path

from rich.console import Console
from rich.progress import track

MODES = ("pooled", "episode_max", "time_varying")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rollouts", required=True, type=Path, help="directory of rollout records")
    parser.add_argument("--policy", required=True, type=Path, help="policy checkpoint the rollouts came from")
    parser.add_argument("--alpha", type=float, default=0.001)
    parser.add_argument("--trim", type=int, default=30, help="frames dropped at both ends of each episode")
    parser.add_argument("--modes", default="pooled,episode_max", help=f"comma-separated, from {MODES}")
    parser.add_argument("--ema", type=float, default=0.0, help="TIDE smoothing (calibrate what you alarm on)")
    parser.add_argument("--step-decay", type=float, default=None)
    parser.add_argument("--out", required=True, type=Path, help="directory for <mode>.json")


def run(args: argparse.Namespace) -> int:
    from rewind.conformal import InfiniteThresholdWarning, calibrate
    from rewind.policies.rollout import ExecutionMode, read_rollouts
    from rewind.policies.spec import read_spec
    from rewind.tide import Aggregation, TideSettings, tide_series

    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if not modes or any(m not in MODES for m in modes):
        raise SystemExit(f"--modes must be a comma-separated subset of {MODES}")
    spec = read_spec(args.policy)
    records = list(read_rollouts(args.rollouts))
    foreign = {r.meta.policy_digest for r in records} - {spec.digest}
    if foreign:
        raise SystemExit(f"{args.rollouts}: records come from another policy (digests {sorted(foreign)})")
    settings_of = {(r.meta.mode, r.meta.n_execute) for r in records}
    if len(settings_of) != 1:
        raise SystemExit(f"{args.rollouts}: records mix execution modes {sorted(settings_of)}")
    mode, n_execute = settings_of.pop()
    tide = TideSettings(
        action_scale=spec.action_scale,
        step_decay=args.step_decay,
        ema=args.ema,
        aggregation=Aggregation.ENSEMBLE if mode is ExecutionMode.ENSEMBLE else Aggregation.QUEUE,
        n_execute=1 if mode is ExecutionMode.ENSEMBLE else n_execute,
    )
    ok = [r for r in records if r.meta.success]
    if not ok:
        raise SystemExit(f"{args.rollouts}: no successful rollouts to calibrate on")
    series = [tide_series(r.chunks, tide) for r in track(ok, description="TIDE series")]
    args.out.mkdir(parents=True, exist_ok=True)
    console = Console()
    summary: dict[str, object] = {"episodes": len(ok), "failed_excluded": len(records) - len(ok)}
    for m in modes:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", InfiniteThresholdWarning)
            cal = calibrate(
                series,
                tide=tide,
                chunk_size=spec.chunk_size,
                policy_digest=spec.digest,
                alpha=args.alpha,
                trim=args.trim,
                mode=m,
                source_episodes=[r.meta.episode_index for r in ok],
            )
        cal.save(args.out / f"{m}.json")
        note = (
            " (no finite threshold: too few scores for this alpha)"
            if caught or not math.isfinite(cal.threshold)
            else ""
        )
        console.print(f"{m}: threshold {cal.threshold:.6g} over {cal.n_scores} scores{note}")
        summary[m] = {
            "threshold": cal.threshold if math.isfinite(cal.threshold) else "inf",
            "n_scores": cal.n_scores,
        }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return 0
