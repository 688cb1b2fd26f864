"""``rewind calibrate``: successful held-out rollouts -> TIDE thresholds (`rewind.conformal`).

    rewind calibrate --rollouts runs/pick_place/act/calib --policy models/pick_place/act \
        --alpha 0.001 --out models/pick_place/act/calibration

Reads the records `rewind rollout --out` (or a client's ``--record``) wrote (torch-free), refuses
unlabelled episodes (`rewind label`), keeps the successful episodes,
replays their chunks through TIDE exactly as the online session computes it (normalized by the
policy's action scale, aggregation as recorded) and writes one `Calibration` JSON per mode into
``--out``: ``pooled.json`` (per-step alpha, the paper) and ``episode_max.json`` (per-episode
alpha) by default, plus ``calibration.json``, a copy of the first mode's. Every calibration pins
the policy digest; records from another policy are refused.

``--out <artifacts>/calibrations/<name>`` is then, as it is, the calibration ``<name>`` of a
safeguard whose ``REWIND_SAFEGUARD_ARTIFACTS_DIR`` is ``<artifacts>`` (it reads
``calibration.json``), and what ``rewind push calibration <name> <dir>`` uploads to the admin.

``--placeholder`` (no ``--rollouts``) writes ``placeholder.json`` (and the same as
``calibration.json``, so the directory is an artifact as it is): a calibration over no scores whose
threshold is infinite, for the monitor-mode sessions that record a robot's first episodes
(a session needs a calibration to open; this one never alarms).

With ``--detectors progress,change`` (any of tide, progress, change, grip, hold) and ``--db`` (the
checkpoint DB the session will track, e.g. the recovery DB), it writes ``detectors.json``
instead (and as ``calibration.json``): the product default's detector suite
(`rewind.detectors`), each detector's threshold a split-conformal bound on the successes'
per-episode maxima, ``--alpha-total`` split evenly. A detector that has no score in any success
(e.g. the change score, blinded by the gripper gate on every step) is refused, as an infinite
TIDE threshold is, and nothing is written: leave it out of ``--detectors``.
"""

from __future__ import annotations

import argparse
import json
import math
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.progress import track

if TYPE_CHECKING:
    from rewind.conformal import Calibration
    from rewind.policies.base import PolicySpec
    from rewind.policies.rollout import RolloutRecord
    from rewind.templates import CheckpointDB
    from rewind.tide import TideSettings

MODES = ("pooled", "episode_max", "time_varying")
# The file name the safeguard's artifacts directory and the admin take a calibration version as.
ARTIFACT_FILE = "calibration.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rollouts", type=Path, default=None, help="directory of rollout records")
    parser.add_argument("--policy", required=True, type=Path, help="policy checkpoint the rollouts came from")
    parser.add_argument("--alpha", type=float, default=0.001)
    parser.add_argument("--trim", type=int, default=30, help="frames dropped at both ends of each episode")
    parser.add_argument("--modes", default="pooled,episode_max", help=f"comma-separated, from {MODES}")
    parser.add_argument("--ema", type=float, default=0.0, help="TIDE smoothing (calibrate what you alarm on)")
    parser.add_argument("--step-decay", type=float, default=None)
    parser.add_argument(
        "--out",
        required=True,
        type=Path,
        help="directory for <mode>.json and calibration.json (e.g. artifacts/calibrations/NAME)",
    )
    parser.add_argument(
        "--detectors", default=None, help="write detectors.json for these (tide,progress,change,grip,hold)"
    )
    parser.add_argument(
        "--db", type=Path, default=None, help="--detectors: the checkpoint DB the session tracks"
    )
    parser.add_argument("--alpha-total", type=float, default=0.05, help="--detectors: episode-level budget")
    parser.add_argument(
        "--placeholder",
        action="store_true",
        help="instead of --rollouts: write placeholder.json (and calibration.json), a calibration that never alarms, for "
        "the monitor-mode sessions that record a robot's first episodes",
    )


def run(args: argparse.Namespace) -> int:
    from rewind.conformal import InfiniteThresholdWarning, calibrate
    from rewind.policies.rollout import ExecutionMode, read_rollouts
    from rewind.policies.spec import read_spec
    from rewind.tide import Aggregation, TideSettings, tide_series

    if args.placeholder:
        if args.rollouts is not None:
            raise SystemExit("--placeholder calibrates on nothing: leave out --rollouts")
        return _placeholder(args)
    if args.rollouts is None:
        raise SystemExit("--rollouts DIR is required (or --placeholder)")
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
    unlabelled = [r.meta.episode_index for r in records if not r.meta.labelled]
    if unlabelled:
        raise SystemExit(
            f"{args.rollouts}: episode(s) {unlabelled} are not labelled; label each with "
            f"`rewind label {args.rollouts} --episode N success|failure` first"
        )
    ok = [r for r in records if r.meta.success]
    gaps = [r.meta.episode_index for r in ok if mode is ExecutionMode.ENSEMBLE and not bool(r.queried.all())]
    if gaps:
        # A robot step whose decision missed its deadline has no chunk: its zeros would be scored.
        Console(stderr=True).print(
            f"left out successful episode(s) {gaps}: some steps have no policy prediction (missed deadlines)"
        )
        ok = [r for r in ok if r.meta.episode_index not in gaps]
    if not ok:
        raise SystemExit(f"{args.rollouts}: no successful rollouts to calibrate on")
    if args.detectors is not None:
        from rewind.templates import CheckpointDB

        if args.db is None:
            raise SystemExit("--detectors needs --db (the checkpoint DB the session tracks)")
        try:
            db = CheckpointDB.load(args.db)
        except (OSError, ValueError) as exc:
            raise SystemExit(f"--db {args.db}: {exc}") from None
        if db.policy_digest != spec.digest:
            raise SystemExit(f"--db {args.db} was built for another policy")
        names = [d.strip() for d in args.detectors.split(",") if d.strip()]
        if "scene" in names:
            raise SystemExit(
                "--detectors scene: the scene detector calibrates on each step's object positions, which "
                "these records do not hold; use `rewind eval suite --detectors ...,scene` (sim) or a fleet "
                "calibration job over sessions that sent scenes (docs/recovery.md)"
            )
        ema = args.ema if args.ema > 0 else 0.98
        tide_sm = TideSettings(
            action_scale=tide.action_scale, step_decay=tide.step_decay, ema=ema,
            aggregation=tide.aggregation, n_execute=tide.n_execute, ensemble_m=tide.ensemble_m,
        )  # fmt: skip
        try:
            cal = suite_calibration(
                ok, db, spec, names, alpha_total=args.alpha_total, trim=args.trim, tide=tide_sm
            )
        except ValueError as exc:
            raise SystemExit(str(exc)) from None
        args.out.mkdir(parents=True, exist_ok=True)
        cal.save(args.out / "detectors.json")
        cal.save(args.out / ARTIFACT_FILE)
        assert cal.detectors is not None
        for e in cal.detectors.entries:
            Console().print(
                f"{e.detector.value}: threshold {e.threshold:.6g} over {e.n_scores} episodes "
                f"(alpha {e.alpha:.4g}, effective {e.alpha_effective:.4g})"
            )
        return 0
    series = [tide_series(r.chunks, tide) for r in track(ok, description="TIDE series")]
    console = Console()
    summary: dict[str, object] = {
        "episodes": len(ok),
        "failed_excluded": len(records) - len(ok) - len(gaps),
        "incomplete_excluded": len(gaps),
    }
    cals = {}
    for m in modes:
        with warnings.catch_warnings():
            # An infinite threshold is refused below, with the numbers, in one line.
            warnings.simplefilter("ignore", InfiniteThresholdWarning)
            cals[m] = calibrate(
                series,
                tide=tide,
                chunk_size=spec.chunk_size,
                policy_digest=spec.digest,
                alpha=args.alpha,
                trim=args.trim,
                mode=m,
                source_episodes=[r.meta.episode_index for r in ok],
            )
    infinite = [f"{m} ({c.n_scores} scores)" for m, c in cals.items() if not math.isfinite(c.threshold)]
    if infinite:
        # A threshold of +inf never alarms: such a file would silently disable detection.
        raise SystemExit(
            f"{args.rollouts}: too few calibration scores for alpha {args.alpha:g} in {', '.join(infinite)}: "
            f"no finite threshold (need at least about {math.ceil(1 / args.alpha) - 1} scores per mode; "
            "add successful rollouts or raise --alpha); nothing written"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    for m, cal in cals.items():
        cal.save(args.out / f"{m}.json")
        if m == modes[0]:
            cal.save(args.out / ARTIFACT_FILE)
        console.print(f"{m}: threshold {cal.threshold:.6g} over {cal.n_scores} scores")
        summary[m] = {"threshold": cal.threshold, "n_scores": cal.n_scores}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return 0


def _placeholder(args: argparse.Namespace) -> int:
    """A pooled calibration over no scores: an infinite threshold (a monitor session records and
    reports TIDE but never alarms), pinned to the policy like every calibration."""
    from rewind.conformal import Calibration, CalibrationMode
    from rewind.policies.spec import read_spec
    from rewind.tide import TideSettings

    spec = read_spec(args.policy)
    cal = Calibration(
        mode=CalibrationMode.POOLED, alpha=args.alpha, n_scores=0, threshold=math.inf, trim=args.trim,
        tide=TideSettings(action_scale=spec.action_scale, step_decay=args.step_decay, ema=args.ema),
        chunk_size=spec.chunk_size, policy_digest=spec.digest,
    )  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    cal.save(args.out / "placeholder.json")
    cal.save(args.out / ARTIFACT_FILE)
    Console().print(f"placeholder: no threshold (never alarms), policy {spec.digest[:12]}")
    return 0


def suite_calibration(
    records: Sequence[RolloutRecord],
    db: CheckpointDB,
    spec: PolicySpec,
    detectors: Sequence[str],
    *,
    alpha_total: float,
    trim: int,
    tide: TideSettings,
    per_stage: bool = False,
    gate_position: bool = False,
    grip_gate_steps: int = 4,
    gate_from: int = -1,
    scene: tuple[Sequence[str], str] | None = None,
) -> Calibration:
    """A `Calibration` holding the detector suite, from successful rollout records (every step
    queried) and the checkpoint DB the session will track.

    scene: (the environment state's names, the scene frame) when ``scene`` is a detector: the
    records' environment states become the scenes it calibrates on (`rewind.scene`)."""
    from rewind.conformal import suite_calibration as holding
    from rewind.detectors import calibrate_suite
    from rewind.eval.records import suite_record
    from rewind.safeguard import piper_gripper_dims

    if any(not bool(r.queried.all()) for r in records):
        raise ValueError("the detector suite calibrates on rollouts that queried the policy every step")
    frame = ""
    if "scene" in detectors:
        if scene is None:
            raise ValueError("the scene detector needs the environment state's names and a scene frame")
        names, frame = scene
        if any(r.environment_states is None for r in records):
            raise ValueError("the scene detector calibrates on records that kept the environment state")
    recs = [suite_record(r, tide, (names, frame) if frame else None) for r in records]
    dset, tide_thr = calibrate_suite(
        recs, db.templates, detectors, alpha_total=alpha_total, trim=trim, control_hz=spec.control_hz,
        gripper_dims=piper_gripper_dims(spec.action_size), per_stage=per_stage, gate_position=gate_position,
        grip_gate_steps=grip_gate_steps, gate_from=gate_from, scene_frame=frame,
    )  # fmt: skip
    return holding(
        dset,
        tide_thr,
        trim=trim,
        tide=tide,
        chunk_size=spec.chunk_size,
        policy_digest=spec.digest,
        source_episodes=[r.meta.episode_index for r in records],
    )
