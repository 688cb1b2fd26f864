"""``rewind eval``: reproduce the paper's tables in simulation (markdown + JSON + PNG under results/).

    rewind eval detection --task pick_place --policy rewind/artifacts/pick_place/act --episodes 50
    rewind eval success   --task pick_place --policy rewind/artifacts/pick_place/act --episodes 50
    rewind eval ablations --task pick_place --policy rewind/artifacts/pick_place/act --episodes 30
    rewind eval timing
    rewind eval report

Each table command merges its entry ("<task>/<policy>") into ``<out>/<table>.json``, writes a
per-policy markdown next to it and its figures under ``<out>/figures``; ``report`` assembles
``<out>/README.md`` from the JSON files (and ``<out>/discussion.md`` when present). Rollouts
are cached under ``--work`` (see `rewind.eval.records`), so re-runs and sibling tables reuse them.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from rich.console import Console

from rewind.commands.options import sim_task

SUBCOMMANDS = ("detection", "success", "ablations", "timing", "report")

# The paper's Table IV (CUDA), mean and std in microseconds.
PAPER_TIMING_US = {
    "tide": (37, 10),
    "cosine_similarity": (96, 7),
    "slot_bookkeeping": (56, 8),
    "total": (220, 72),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="table", required=True, metavar="TABLE")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--out", type=Path, default=Path("results"), help="results directory")
    common.add_argument("--threads", type=int, default=1)
    pol = argparse.ArgumentParser(add_help=False)
    pol.add_argument("--task", required=True, type=sim_task)
    pol.add_argument("--policy", required=True, type=Path, help="policy checkpoint directory")
    pol.add_argument("--work", type=Path, default=Path("runs/eval"), help="rollout cache")
    pol.add_argument("--episodes", type=int, default=50, help="test episodes (per condition)")

    d = sub.add_parser("detection", parents=[common, pol], help="TPR/TNR/balanced accuracy per method")
    d.add_argument("--calibration-episodes", type=int, default=10)
    d.add_argument("--alpha", type=float, default=0.001)
    d.add_argument("--trim", type=int, default=30, help="Delta: calibration trim and test skip (frames)")
    d.add_argument("--ema", type=float, default=0.98, help="smoothing of tide_smoothed")
    d.add_argument("--fit-source", choices=("demos", "rollouts"), default="demos")
    d.add_argument("--dataset", type=Path, default=None, help="demos: default the policy's training set")
    d.add_argument("--fit-episodes", type=int, default=20, help="rollouts: successes to fit on")
    d.add_argument("--baseline-epochs", type=int, default=100)
    d.add_argument("--clusters", type=int, default=64)
    d.add_argument("--methods", default=None, help="comma-separated subset (default: all)")
    d.add_argument(
        "--timeout-episodes", type=int, default=None,
        help="calibration successes for the timeout baseline (default: as many as the shipped suite used)",
    )  # fmt: skip

    q = sub.add_parser("suite", parents=[common, pol], help="calibrate the product default's detector suite")
    q.add_argument("--calibration-episodes", type=int, default=60, help="successes from CALIBRATION_SEEDS")
    q.add_argument(
        "--detectors", default="progress,change,grip",
        help="of tide, progress, change, grip, hold, scene (scene: the objects' one-step moves)",
    )  # fmt: skip
    q.add_argument(
        "--scene-frame", choices=("world", "fixture", "objects"), default=None,
        help="the scene detector's frame (default: the model's settings' scene_frame, else world)",
    )  # fmt: skip
    q.add_argument("--alpha-total", type=float, default=0.05)
    q.add_argument("--trim", type=int, default=30)
    q.add_argument("--db", type=Path, default=None, help="default: <policy>/recovery_db")
    q.add_argument("--per-stage", action="store_true", help="per-stage scales (a fit/calibrate split)")
    q.add_argument("--save", type=Path, default=None, help="default: <policy>/calibration/detectors.json")
    q.add_argument(
        "--gate-position", action="store_true", help="the change gate also counts measured gripper motion"
    )
    q.add_argument(
        "--gate-from", type=int, default=-1, metavar="STEP",
        help="gripper moves before this step do not close the gates (the first chunks' startup transient; "
        "-1: every move counts)",
    )  # fmt: skip

    s = sub.add_parser("success", parents=[common, pol], help="plain policy vs Rewind-IL success rates")
    _safeguard_args(s)
    s.add_argument("--conditions", default="none,perturb,paper")
    s.add_argument("--arms", default="rewind,paper_mode", help="safeguarded arms beside the plain policy")
    s.add_argument(
        "--settings", default=None, metavar="PATH|none",
        help="the rewind arm's model settings (default: <policy>/safeguard.json when it exists; none: the "
        "plain default)",
    )  # fmt: skip

    a = sub.add_parser("ablations", parents=[common, pol], help="Rewind-IL design choices")
    _safeguard_args(a)
    a.add_argument("--dataset", type=Path, default=None, help="for the mean-template DB")
    a.add_argument("--condition", choices=("none", "perturb"), default="perturb")
    a.add_argument("--only", default=None, help="comma-separated ablation names")
    a.add_argument(
        "--annotations", type=Path, default=None, help="keyframes: manual annotations of the policy's dataset"
    )

    t = sub.add_parser("timing", parents=[common], help="per-stage safeguard timing + gRPC tick")
    t.add_argument("--policy", type=Path, action="append", default=None, help="policies whose sizes to time")
    t.add_argument("--steps", type=int, default=2000)
    t.add_argument("--repeats", type=int, default=10)
    t.add_argument("--services-bench", type=Path, default=Path("results/services_bench.json"))

    sub.add_parser("report", parents=[common], help="assemble results/README.md")


def _safeguard_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--perturbation", default=None, help="default: the task's first perturbation")
    p.add_argument("--calibration", type=Path, default=None, help="default: calibration/smoothed/pooled.json")
    p.add_argument("--db", type=Path, default=None, help="default: <policy>/checkpoint_db")
    p.add_argument("--peak-gap-s", type=float, default=1.0)
    p.add_argument("--no-peak-policy", choices=("act", "respawn_start", "hold"), default="act")
    p.add_argument("--seed-start", type=int, default=None, help="default: rewind.eval.records.TEST_SEEDS")


def run(args: argparse.Namespace) -> int:
    import torch

    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "figures").mkdir(exist_ok=True)
    handler: Callable[[argparse.Namespace], int] = {
        "detection": _detection,
        "success": _success,
        "suite": _suite,
        "ablations": _ablations,
        "timing": _timing,
        "report": _report,
    }[args.table]
    return handler(args)


# --- helpers -----------------------------------------------------------------------------------
def _merge(path: Path, key: str, value: object) -> None:
    doc = json.loads(path.read_text()) if path.exists() else {}
    doc[key] = value
    path.write_text(json.dumps(dict(sorted(doc.items())), indent=2, allow_nan=False) + "\n")


def _keep_other_arms(path: Path, key: str, entry: dict[str, object], arms: Sequence[str]) -> None:
    """A row re-run for some arms (``--arms``) keeps the other arms' results of the earlier run,
    when that run had the same seeds and the same plain-policy outcome (so the arms still compare
    on the same episodes); they are named in ``kept_from_earlier_run``. Otherwise they are dropped."""
    if not path.exists():
        return
    prev = json.loads(path.read_text()).get(key)
    if (
        not isinstance(prev, dict)
        or prev.get("seeds") != entry["seeds"]
        or prev.get("baseline") != entry["baseline"]
    ):
        return
    kept = [a for a in ARMS if a not in arms and a in prev]
    for a in kept:
        entry[a] = prev[a]
    if "rewind" in kept:  # the row's own counts are the product default's
        for k in ("rescued", "lost", "median_alarm_delay_s"):
            if k in prev:
                entry[k] = prev[k]
    if kept:
        entry["kept_from_earlier_run"] = kept


def _clean(x: float | None) -> float | None:
    """JSON has no NaN: an undefined rate (no episodes of that label) is null."""
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else round(float(x), 4)


def _undefined_note(n_success: int, n_failure: int) -> str:
    """The note for a test set on which balanced accuracy is undefined ("" when it is defined)."""
    if n_success and n_failure:
        return ""
    missing = "no failures (TPR" if not n_failure else "no successes (TNR"
    return (
        f"Balanced accuracy is undefined (`-` here, null in detection.json): the test set has "
        f"{missing} is undefined)."
    )


def _slug(key: str) -> str:
    return key.replace("/", "_")


def _fmt(x: float | None, nd: int = 2) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def _policy_dataset(policy_dir: Path) -> Path | None:
    manifest = json.loads((policy_dir / "manifest.json").read_text())
    ds = manifest.get("provenance", {}).get("dataset")
    return Path(ds) if ds else None


def _perturbation(task: str, name: str | None) -> str:
    from rewind.sim.perturbations import perturbations_for

    have = perturbations_for(task)
    if name is None:
        if not have:
            raise SystemExit(f"task {task!r} defines no perturbation")
        return have[0]
    if name not in have:
        raise SystemExit(f"perturbation {name!r} is not defined for {task!r}; have {have}")
    return name


# --- detection -----------------------------------------------------------------------------------
def _detection(args: argparse.Namespace) -> int:
    from rewind.eval.baselines import TrainSettings
    from rewind.eval.detection import METHODS, DetectionSettings, evaluate_detection
    from rewind.eval.records import (
        CALIBRATION_SEEDS,
        FIT_SEEDS,
        TEST_SEEDS,
        RolloutSet,
        demonstration_features,
        rollouts,
        successful_rollouts,
    )
    from rewind.policies import load_policy
    from rewind.policies.rollout import ExecutionMode
    from rewind.tide import Aggregation, TideSettings

    console = Console()
    policy = load_policy(args.policy)
    spec = policy.spec
    key = spec.policy_id
    methods = METHODS if args.methods is None else tuple(m.strip() for m in args.methods.split(","))
    dig = spec.digest
    console.print(f"[bold]{key}[/]: calibration set ({args.calibration_episodes} successes)")
    cal = successful_rollouts(
        policy, args.task, RolloutSet(args.work, dig, None, "calibration"), seed_start=CALIBRATION_SEEDS,
        n_success=args.calibration_episodes, max_tries=20 * args.calibration_episodes,
    )  # fmt: skip
    console.print(f"test set ({args.episodes} unperturbed rollouts)")
    test = rollouts(
        policy,
        args.task,
        RolloutSet(args.work, dig, None, "test"),
        range(TEST_SEEDS, TEST_SEEDS + args.episodes),
        environment=_suite_scene(args.policy, args.task)
        is not None,  # the scene detector scores the objects' moves
    )
    fit_note: str
    needs_fit = any(m not in ("tide", "tide_smoothed", "tide_episode") for m in methods)
    fit: list[np.ndarray] = []
    if needs_fit:
        dataset = args.dataset or _policy_dataset(args.policy)
        if args.fit_source == "demos" and dataset is not None and dataset.exists():
            fit = list(demonstration_features(policy, dataset))
            fit_note = f"all {len(fit)} training demonstrations of `{dataset}` through the policy encoder"
        else:
            fit = [
                r.features
                for r in successful_rollouts(
                    policy,
                    args.task,
                    RolloutSet(args.work, dig, None, "fit"),
                    seed_start=FIT_SEEDS,
                    n_success=args.fit_episodes,
                    max_tries=20 * args.fit_episodes,
                )
            ]
            fit_note = (
                f"{len(fit)} successful rollouts (seeds from {FIT_SEEDS}), disjoint from calibration and test"
            )
    else:
        fit_note = "(no learned baseline run)"
    tide = TideSettings(
        action_scale=spec.action_scale,
        aggregation=Aggregation.ENSEMBLE,
    )
    assert all(r.meta.mode is ExecutionMode.ENSEMBLE for r in test)
    settings = DetectionSettings(
        alpha=args.alpha, trim=args.trim, ema=args.ema,
        baseline=TrainSettings(epochs=args.baseline_epochs), n_clusters=args.clusters,
    )  # fmt: skip
    console.print(f"scoring {len(methods)} methods")
    outcomes = evaluate_detection(
        cal, test, fit, tide=tide, chunk_size=spec.chunk_size, settings=settings, methods=methods
    )
    outcomes.update(_product_detection(args, policy, cal, test, tide, settings, outcomes))
    entry: dict[str, dict[str, object]] = {
        m: {k: _clean(v) if isinstance(v, float) else v for k, v in o.result.to_dict().items()}
        for m, o in outcomes.items()
    }
    suite = None  # the product default's suite, as `_product_detection` scored it
    if "rewind" in entry:
        from rewind.conformal import Calibration

        suite = Calibration.load(args.policy / "calibration" / "detectors.json").detectors
        assert suite is not None
        entry["rewind"]["detectors"] = "+".join(suite.names)  # which detectors it held in this run
    _merge(args.out / "detection.json", key, entry)
    n_fail = sum(not r.meta.success for r in test)
    lines = [
        f"# Detection: {key}",
        "",
        f"Test: {len(test)} unperturbed rollouts (seeds {TEST_SEEDS}..{TEST_SEEDS + len(test) - 1}), "
        f"{len(test) - n_fail} successes, {n_fail} failures (task success predicate). Calibration: "
        f"{len(cal)} successful rollouts (seeds from {CALIBRATION_SEEDS}, first successes in seed order). "
        f"alpha = {args.alpha}, Delta = {args.trim} frames (calibration trim at both ends; test alarms "
        f"only from step {args.trim}). Baselines fitted on {fit_note}.",
        "",
        "| method | threshold | scores | alpha used | TPR | TNR | balanced acc. | mean delay (s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for m, o in outcomes.items():
        r, th = o.result, o.threshold
        thr_text = f"band h={th.value:.4g}" if th.band is not None else f"{th.value:.4g}"
        if m == "rewind":
            assert suite is not None
            thr_text = ", ".join(f"{e.detector.value} {e.threshold:.4g}" for e in suite.entries)
        lines.append(
            f"| `{m}` | {thr_text} ({th.thresholding.value}) | {th.n_scores} | {th.alpha_effective:.3g} | "
            f"{_fmt(r.tpr)} | {_fmt(r.tnr)} | {_fmt(r.balanced_accuracy)} | {_fmt(r.mean_detection_delay_s)} |"
        )
    lines += [
        "",
        "`alpha used` differs from alpha where the calibration set cannot support it (k > n): the "
        "largest calibration score is then the threshold (effective alpha 1/(n+1)).",
        "",
    ]
    undefined = _undefined_note(len(test) - n_fail, n_fail)
    if undefined:
        lines += [undefined, ""]
        console.print(undefined)
    (args.out / f"detection_{_slug(key)}.md").write_text("\n".join(lines))
    _plot_detection(outcomes, test, args.out / "figures" / f"tide_{_slug(key)}.png", key)
    for m, o in outcomes.items():
        console.print(
            f"{m:>14}: TPR {_fmt(o.result.tpr)} TNR {_fmt(o.result.tnr)} BA {_fmt(o.result.balanced_accuracy)}"
        )
    return 0


def _suite_scene(policy_dir: Path, task: str) -> tuple[tuple[str, ...], str] | None:
    """(the environment state's names, the frame) when the shipped suite holds the scene detector."""
    from rewind.conformal import Calibration
    from rewind.detectors import Detector

    path = policy_dir / "calibration" / "detectors.json"
    if not path.exists():
        return None
    dets = Calibration.load(path).detectors
    if dets is None or Detector.SCENE.value not in dets.names:
        return None
    from rewind.sim.tasks import TASK_TYPES

    return TASK_TYPES[task].env_state_names, dets.scene_frame


def _product_detection(args, policy, cal, test, tide, settings, outcomes):  # type: ignore[no-untyped-def]
    """`rewind` (the shipped detector suite), `paper` (raw TIDE, pooled, at the paper's alpha:
    the `tide` row itself when that ran at 0.001) and the `timeout` baseline (a conformal bound on
    the suite's calibration successes' length)."""
    import dataclasses

    from rewind.conformal import Calibration
    from rewind.eval.detection import Thresholding, evaluate_scores, evaluate_suite, evaluate_timeout
    from rewind.eval.records import CALIBRATION_SEEDS, RolloutSet, successful_rollouts
    from rewind.safeguard import piper_gripper_dims
    from rewind.templates import CheckpointDB
    from rewind.tide import tide_series

    out = {}
    spec = policy.spec
    if "tide" in outcomes and settings.alpha == 0.001:
        out["paper"] = dataclasses.replace(outcomes["tide"], method="paper")
    else:
        out["paper"] = evaluate_scores(
            "paper", [tide_series(r.chunks, tide) for r in cal], [tide_series(r.chunks, tide) for r in test], test,
            Thresholding.POOLED, dataclasses.replace(settings, alpha=0.001), tide, spec.chunk_size, spec.control_hz,
        )  # fmt: skip
    suite_path = args.policy / "calibration" / "detectors.json"
    db_path = args.policy / "recovery_db"
    if not (suite_path.exists() and db_path.exists()):
        return out
    suite = Calibration.load(suite_path)
    assert suite.detectors is not None
    db = CheckpointDB.load(db_path)
    n_cal = args.timeout_episodes or suite.detectors.entries[0].n_scores
    cal_set = successful_rollouts(
        policy, args.task, RolloutSet(args.work, spec.digest, None, "calibration"), seed_start=CALIBRATION_SEEDS,
        n_success=n_cal, max_tries=20 * n_cal,
    )  # fmt: skip
    out["rewind"] = evaluate_suite(
        test, suite.detectors, db.templates, tide=suite.tide, gripper_dims=piper_gripper_dims(spec.action_size),
        trim=suite.trim, scene=_suite_scene(args.policy, args.task),
    )  # fmt: skip
    out["timeout"] = evaluate_timeout(
        [r.meta.steps for r in cal_set], test, alpha=suite.detectors.alpha_total
    )
    return out


def _plot_detection(outcomes, test, path: Path, key: str) -> None:  # type: ignore[no-untyped-def]
    """TIDE (raw and smoothed) of a caught failure and of a success, with their thresholds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [m for m in ("tide", "tide_smoothed") if m in outcomes]
    if not names:
        return
    ref = outcomes["tide_smoothed" if "tide_smoothed" in outcomes else "tide"]
    fail = [i for i, r in enumerate(test) if not r.meta.success]
    caught = [i for i in fail if ref.alarms[i] is not None]
    ok = [i for i, r in enumerate(test) if r.meta.success]
    picks = [(i, "caught failure") for i in caught[:1]] or [(i, "failure (missed)") for i in fail[:1]]
    picks += [(i, "success") for i in ok[:1]]
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 2.6 * len(names)), squeeze=False)
    hz = test[0].meta.control_hz
    for ax, m in zip(axes[:, 0], names, strict=True):
        o = outcomes[m]
        for i, label in picks:
            s = o.scores[i]
            ax.plot(np.arange(s.size) / hz, s, label=f"{label} (seed {test[i].meta.seed})")
            if o.alarms[i] is not None:
                ax.axvline(o.alarms[i] / hz, ls=":", c="k")
        ax.axhline(o.threshold.value, c="r", ls="--", label=f"threshold {o.threshold.value:.3g}")
        ax.set_yscale("log")
        ax.set_ylabel(m)
        ax.legend(fontsize=7)
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle(f"{key}: TIDE traces (dotted: first alarm)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- success ---------------------------------------------------------------------------------------
def _load_safeguard(args: argparse.Namespace, policy):  # type: ignore[no-untyped-def]
    from rewind.conformal import Calibration
    from rewind.templates import CheckpointDB

    cal_path = args.calibration
    if cal_path is None:
        smoothed = args.policy / "calibration" / "smoothed" / "pooled.json"
        cal_path = smoothed if smoothed.exists() else args.policy / "calibration" / "pooled.json"
    db_path = args.db or args.policy / "checkpoint_db"
    db = CheckpointDB.load(db_path) if db_path.exists() else None
    return Calibration.load(cal_path), cal_path, db, db_path


def _config(policy, peak_gap_s: float, no_peak_policy: str, *, gates: bool = False):  # type: ignore[no-untyped-def]
    from rewind.safeguard import NoPeakPolicy, SafeguardConfig

    # The ablations vary the paper's Algorithm 1, one knob at a time.
    return SafeguardConfig.paper(
        policy.spec.control_hz,
        peak_gap_s=peak_gap_s,
        no_peak_policy=NoPeakPolicy(no_peak_policy),
        use_similarity_gates=gates,
    )


def _arm_rates(  # type: ignore[no-untyped-def]
    task: str, policy, perturbation: str | None, seeds: Sequence[int], session, scene_frame: str | None = None
):
    """Safeguarded episodes, one per seed, on one condition (perturbation or None); with
    ``scene_frame``, each step passes the environment state's points in that frame as its scene."""
    from rewind.eval.records import make_env_for
    from rewind.eval.success import run_safeguarded
    from rewind.scene import scene_points

    env = make_env_for(task, policy, perturbation)
    scene = None if scene_frame is None else scene_points(env.spec.env_state_names, scene_frame)
    try:
        return [
            run_safeguarded(env, policy, session, seed=s, max_steps=env.spec.max_steps, scene=scene)
            for s in seeds
        ]
    finally:
        env.close()


def _baseline(args: argparse.Namespace, policy, perturbation: str | None, seeds: Sequence[int]) -> list[bool]:  # type: ignore[no-untyped-def]
    """Plain-policy success per seed (cached rollouts: the detection test set is the same seeds)."""
    from rewind.eval.records import RolloutSet, rollouts

    return [
        r.meta.success
        for r in rollouts(
            policy, args.task, RolloutSet(args.work, policy.spec.digest, perturbation, "test"), seeds
        )
    ]


def _suite(args: argparse.Namespace) -> int:
    from rewind.commands.calibrate import suite_calibration
    from rewind.eval.records import CALIBRATION_SEEDS, RolloutSet, successful_rollouts
    from rewind.policies import load_policy
    from rewind.templates import CheckpointDB
    from rewind.tide import Aggregation, TideSettings

    console = Console()
    policy = load_policy(args.policy)
    spec = policy.spec
    db_path = args.db or args.policy / "recovery_db"
    if not db_path.exists():
        raise SystemExit(
            f"no checkpoint DB at {db_path} (rewind build-db --keyframes recovery --out {db_path})"
        )
    db = CheckpointDB.load(db_path)
    if db.policy_digest != spec.digest:
        raise SystemExit(f"{db_path} was built for another policy")
    names = [d.strip() for d in args.detectors.split(",") if d.strip()]
    scene = None
    if "scene" in names:  # in the frame the model's clients send scenes in (its settings' frame)
        from rewind.model_settings import ModelSettings
        from rewind.sim.tasks import TASK_TYPES

        settings = ModelSettings.of_model(args.policy)
        frame = args.scene_frame or (settings.scene_frame if settings is not None else None) or "world"
        if settings is not None and settings.scene_frame and frame != settings.scene_frame:
            raise SystemExit(
                f"--scene-frame {frame}: the model's settings send scenes in the {settings.scene_frame!r} frame"
            )
        scene = (TASK_TYPES[args.task].env_state_names, frame)
    console.print(
        f"{spec.policy_id}: {args.calibration_episodes} calibration successes from seed {CALIBRATION_SEEDS}"
    )
    cal_set = successful_rollouts(
        policy, args.task, RolloutSet(args.work, spec.digest, None, "calibration"), seed_start=CALIBRATION_SEEDS,
        n_success=args.calibration_episodes, max_tries=20 * args.calibration_episodes, environment=scene is not None,
    )  # fmt: skip
    tide = TideSettings(action_scale=spec.action_scale, aggregation=Aggregation.ENSEMBLE, ema=0.98)
    cal = suite_calibration(
        cal_set,
        db,
        spec,
        names,
        alpha_total=args.alpha_total,
        trim=args.trim,
        tide=tide,
        per_stage=args.per_stage,
        gate_position=args.gate_position,
        gate_from=args.gate_from,
        scene=scene,
    )
    out = args.save or args.policy / "calibration" / "detectors.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    cal.save(out)
    assert cal.detectors is not None
    for e in cal.detectors.entries:
        console.print(
            f"  {e.detector.value}: threshold {e.threshold:.5g} ({e.n_scores} episodes, alpha {e.alpha:.3g})"
        )
    console.print(f"-> {out}")
    return 0


ARMS = ("rewind", "paper_mode")


def _arm_safeguard(args: argparse.Namespace, policy, arm: str):  # type: ignore[no-untyped-def]
    """(session, description, scene frame, model-settings overrides) of one safeguarded arm: the product default (with the
    model's settings, `rewind.model_settings`) or the paper's Algorithm 1."""
    from rewind.conformal import Calibration
    from rewind.eval.success import make_session
    from rewind.model_settings import ModelSettings
    from rewind.safeguard import SafeguardConfig
    from rewind.templates import CheckpointDB

    frame = None
    overrides: dict[str, object] = {}
    hz = policy.spec.control_hz
    if arm == "paper_mode":
        cal_path = args.policy / "calibration" / "pooled.json"
        db_path = args.policy / "checkpoint_db"
        config = SafeguardConfig.paper(hz, peak_gap_s=args.peak_gap_s)
        what = (
            "paper mode: raw TIDE (pooled, alpha 0.001) alone, latest peaked slot's snapshot, slot data kept"
        )
    else:
        cal_path = args.calibration or args.policy / "calibration" / "detectors.json"
        db_path = args.db or args.policy / "recovery_db"
        config = SafeguardConfig(control_hz=hz, peak_gap_s=args.peak_gap_s)
        chosen = getattr(args, "settings", None)
        if chosen is None:
            settings = ModelSettings.of_model(args.policy)
        elif chosen.strip().lower() == "none":
            settings = None
        else:
            settings = ModelSettings.load(chosen)
        extra = ""
        if settings is not None:
            settings.check_policy(policy.spec.digest)
            config = settings.apply(config)
            frame, overrides = settings.scene_frame, dict(settings.overrides)
            extra = ", model settings " + ", ".join(f"{k} {v}" for k, v in settings.overrides.items())
            extra += f", scene frame `{frame}`" if frame else ""
        what = (
            f"product default: detectors of `{cal_path.name}`, respawn target `{config.respawn_target.value}`, "
            f"budget {config.max_respawns} respawns{extra}"
        )
    cal = Calibration.load(cal_path)
    dets = cal.detectors
    if dets is not None and dets.scene_frame:  # the scene detector: every step passes its scene
        if frame is not None and frame != dets.scene_frame:
            raise SystemExit(
                f"{cal_path}: the scene detector was calibrated in the {dets.scene_frame!r} frame, "
                f"the model's settings send scenes in {frame!r}"
            )
        frame = dets.scene_frame
    db = CheckpointDB.load(db_path) if db_path.exists() else None
    return make_session(policy, cal, db, config), f"{what} (`{cal_path}`, DB `{db_path}`)", frame, overrides


def _grouped(task: str, policy, perts: Sequence[str | None], seeds: Sequence[int], run):  # type: ignore[no-untyped-def]
    """Run ``run(perturbation, seeds)`` per perturbation and return the results in seed order."""
    out: list[object] = [None] * len(seeds)
    for p in dict.fromkeys(perts):
        idx = [i for i, q in enumerate(perts) if q == p]
        for i, r in zip(idx, run(p, [seeds[i] for i in idx]), strict=True):
            out[i] = r
    return out


def _success(args: argparse.Namespace) -> int:
    from rewind.eval.records import TEST_SEEDS, RolloutSet, rollouts
    from rewind.eval.success import Rate, median_alarm_delay_s
    from rewind.policies import load_policy
    from rewind.sim.perturbations import condition_perturbations

    console = Console()
    policy = load_policy(args.policy)
    key = policy.spec.policy_id
    hz = policy.spec.control_hz
    hard = _perturbation(args.task, args.perturbation)
    start = TEST_SEEDS if args.seed_start is None else args.seed_start
    seeds = list(range(start, start + args.episodes))
    arms = [a.strip() for a in args.arms.split(",") if a.strip()]
    if not arms or any(a not in ARMS for a in arms):
        raise SystemExit(f"--arms: a comma-separated subset of {ARMS}")
    sessions = {a: _arm_safeguard(args, policy, a) for a in arms}
    conds = [c.strip() for c in args.conditions.split(",") if c.strip()]
    if not conds or any(c not in ("none", "perturb", "paper") for c in conds):
        raise SystemExit("--conditions: a comma-separated subset of none, perturb, paper")
    lines = [
        f"# Success: {key}",
        "",
        f"Seeds {start}..{start + args.episodes - 1}, the same seeds in every arm. Conditions: `none`; "
        f"`perturb`, the hard suite (`{hard}`); `paper`, the paper-protocol suite (one of the task's "
        "paper perturbations per seed, alternating). Arms:",
        "",
        *[f"- `{a}`: {sessions[a][1]}" for a in arms],
        "",
        "| condition | arm | success | 95% CI | lift (pp) | rescued | lost | episodes with a respawn | "
        "respawns | fired by | targets | held | median alarm delay (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    example = None
    for cond in conds:
        perts = condition_perturbations(args.task, cond, seeds, hard)

        def plain(p, ss):  # type: ignore[no-untyped-def]
            return [
                r.meta.success
                for r in rollouts(policy, args.task, RolloutSet(args.work, policy.spec.digest, p, "test"), ss)
            ]

        console.print(f"{key} / {cond}: plain policy")
        base = [bool(b) for b in _grouped(args.task, policy, perts, seeds, plain)]
        b = Rate(sum(base), len(base))
        entry: dict[str, object] = {"baseline": b.to_dict(), "seeds": [seeds[0], seeds[-1]]}
        if cond != "none":
            entry["perturbations"] = {str(p): perts.count(p) for p in dict.fromkeys(perts)}
        lb, ub = b.interval
        lines.append(
            f"| {cond} | plain | {b.rate:.1%} ({b.successes}/{b.n}) | [{lb:.1%}, {ub:.1%}] | | | | | | | | | |"
        )
        for arm in arms:
            session, _, frame, overrides = sessions[arm]
            console.print(f"{key} / {cond}: {arm}")

            def guarded(p, ss, session=session, frame=frame):  # type: ignore[no-untyped-def]
                return _arm_rates(args.task, policy, p, ss, session, frame)

            eps = _grouped(args.task, policy, perts, seeds, guarded)
            r = Rate(sum(e.success for e in eps), len(eps))
            rescued = sum(e.success and not bs for e, bs in zip(eps, base, strict=True))
            lost = sum(bs and not e.success for e, bs in zip(eps, base, strict=True))
            median = median_alarm_delay_s(eps, hz) if cond != "none" else None
            delay = None if median is None else round(median, 4)
            fired: dict[str, int] = {}
            targets: dict[str, int] = {}
            for e in eps:
                for dname, tname in zip(e.respawn_detectors, e.respawn_targets, strict=True):
                    fired[dname] = fired.get(dname, 0) + 1
                    targets[tname] = targets.get(tname, 0) + 1
            arm_entry: dict[str, object] = {
                **r.to_dict(), "rescued": rescued, "lost": lost,
                "episodes_with_respawn": sum(1 for e in eps if e.respawns),
                "respawns": sum(e.respawns for e in eps), "held": sum(e.held for e in eps),
                "respawns_by_detector": fired,
            }  # fmt: skip
            if cond != "none":
                arm_entry["median_alarm_delay_s"] = delay
                arm_entry["alarmed_after_perturbation"] = sum(
                    1 for e in eps if e.perturbation_step is not None and e.first_alarm is not None
                    and e.first_alarm >= e.perturbation_step
                )  # fmt: skip
                arm_entry["perturbation_fired"] = sum(1 for e in eps if e.perturbation_step is not None)
            entry[arm] = arm_entry
            if arm == "rewind":
                arm_entry["detectors"] = (
                    "+".join(session.calibration.detectors.names) if session.calibration.detectors else ""
                )
                if overrides:  # the model's own settings (safeguard.json) on top of the default
                    arm_entry["model_settings"] = {**overrides, **({"scene_frame": frame} if frame else {})}
                entry["rescued"], entry["lost"] = rescued, lost
                if cond != "none":
                    entry["median_alarm_delay_s"] = delay
            lr, ur = r.interval
            lines.append(
                f"| {cond} | {arm} | {r.rate:.1%} ({r.successes}/{r.n}) | [{lr:.1%}, {ur:.1%}] | "
                f"{100 * (r.rate - b.rate):+.1f} | {rescued} | {lost} | {arm_entry['episodes_with_respawn']} | "
                f"{arm_entry['respawns']} | {', '.join(f'{k}: {v}' for k, v in sorted(fired.items())) or '-'} | "
                f"{', '.join(f'{k}: {v}' for k, v in sorted(targets.items())) or '-'} | {arm_entry['held']} | "
                f"{_fmt(delay) if cond != 'none' else ''} |"
            )
            console.print(
                f"  baseline {b.successes}/{b.n}  {arm} {r.successes}/{r.n}  rescued {rescued} lost {lost}"
            )
            if arm == "rewind" and (example is None or cond != "none"):
                pick = next((e for e in eps if e.respawns and e.success), None)
                if pick is not None:
                    example = (cond, pick)
        _keep_other_arms(args.out / "success.json", f"{key}/{cond}", entry, arms)
        _merge(args.out / "success.json", f"{key}/{cond}", entry)
    lines += [
        "",
        "rescued: the plain policy failed and the arm succeeded (same seed); lost: the reverse. "
        "Median alarm delay: from the perturbation to the arm's first alarm at or after it, over the "
        "episodes with such an alarm.",
        "",
    ]
    (args.out / f"success_{_slug(key)}.md").write_text("\n".join(lines))
    rewind_db = sessions["rewind"][0].db if "rewind" in sessions else None
    if example is not None and rewind_db is not None:
        _plot_similarity(
            example[1], rewind_db.slot_names, hz,
            args.out / "figures" / f"similarity_{_slug(key)}.png", f"{key} ({example[0]}, product default)",
        )  # fmt: skip
    return 0


def _plot_similarity(ep, slot_names, hz: float, path: Path, title: str) -> None:  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(ep.steps) / hz
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for k, name in enumerate(slot_names):
        a1.plot(t, ep.similarities[:, k], label=name)
    a1.set_ylabel("cosine similarity")
    a2.plot(t, ep.tide, label="TIDE (alarmed statistic)")
    a2.plot(t, ep.threshold, "r--", label="threshold")
    a2.set_yscale("log")
    a2.set_ylabel("TIDE")
    for ax in (a1, a2):
        if ep.perturbation_step is not None:
            ax.axvline(ep.perturbation_step / hz, c="gray", ls=":", label="perturbation")
        for s in ep.respawn_steps:
            ax.axvline(s / hz, c="k", ls="-.", lw=0.8)
        ax.legend(fontsize=7)
    a2.set_xlabel("time (s)")
    fig.suptitle(f"{title}: seed {ep.seed}, {'success' if ep.success else 'failure'}, respawns at dash-dot")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- ablations -------------------------------------------------------------------------------------
def _annotated_db(args: argparse.Namespace, policy, ann, mode: str):  # type: ignore[no-untyped-def]
    """A checkpoint DB from the policy's demonstrations at the annotated frames (None: no dataset)."""
    from rewind.data.lerobot import read_dataset
    from rewind.policies.features import frame_features
    from rewind.templates import build_checkpoint_db

    dataset = args.dataset or _policy_dataset(args.policy)
    if dataset is None or not dataset.exists():
        return None
    ds = read_dataset(dataset)
    feats, ids = [], []
    for ep_index, frames in sorted(ann.frames.items()):
        feats.append(frame_features(policy, ds.episode(ep_index), frames))
        ids.append(ep_index)
    return build_checkpoint_db(
        feats, policy_digest=policy.spec.digest, slot_names=ann.slot_names, episode_ids=ids, mode=mode
    )


def _mean_db(args: argparse.Namespace, policy, db):  # type: ignore[no-untyped-def]
    """The same slot frames as the shipped DB (its annotations.json), templates by the mean rule."""
    from rewind.keyframes import load_annotations

    db_dir = args.db or args.policy / "checkpoint_db"
    if not (db_dir / "annotations.json").exists():
        return None
    return _annotated_db(args, policy, load_annotations(db_dir / "annotations.json"), "mean")


def _ablations(args: argparse.Namespace) -> int:
    from rewind.conformal import Calibration
    from rewind.eval.metrics import wilson_interval
    from rewind.eval.records import CALIBRATION_SEEDS, TEST_SEEDS, RolloutSet, successful_rollouts
    from rewind.eval.success import Rate, make_session
    from rewind.policies import load_policy
    from rewind.slots import calibrate_gates
    from rewind.templates import normalize_rows

    console = Console()
    policy = load_policy(args.policy)
    key = policy.spec.policy_id
    cal, cal_path, db, _ = _load_safeguard(args, policy)
    raw_path = args.policy / "calibration" / "pooled.json"
    raw_cal = Calibration.load(raw_path) if raw_path.exists() else None
    pert = None if args.condition == "none" else _perturbation(args.task, args.perturbation)
    start = TEST_SEEDS if args.seed_start is None else args.seed_start
    seeds = range(start, start + args.episodes)
    base = _baseline(args, policy, pert, seeds)
    gap, npp = args.peak_gap_s, args.no_peak_policy
    # name -> variant -> (calibration, db, config); the default variant is the success table's.
    variants: dict[str, dict[str, tuple]] = {
        "peak_gap_s": {f"{g:g}": (cal, db, _config(policy, g, npp)) for g in (0.5, 1.0, 2.0)},
        "respawn_target": {
            "latest_peaked_slot (paper)": (cal, db, _config(policy, gap, "act")),
            "slot, else start pose": (cal, db, _config(policy, gap, "respawn_start")),
            "start pose always (no DB)": (cal, None, _config(policy, gap, "respawn_start")),
        },
    }
    if raw_cal is not None:
        variants["tide_statistic"] = {
            f"raw, alpha {raw_cal.alpha:g} (threshold {raw_cal.threshold:.3g})": (
                raw_cal,
                db,
                _config(policy, gap, npp),
            ),
            f"EMA {cal.tide.ema}, alpha {cal.alpha:g} (threshold {cal.threshold:.3g})": (
                cal,
                db,
                _config(policy, gap, npp),
            ),
        }
        # A looser raw threshold, where one was calibrated: is the raw statistic's problem its level?
        loose = args.policy / "calibration" / "alpha_0.05" / "pooled.json"
        if loose.exists():
            lc = Calibration.load(loose)
            variants["tide_statistic"][f"raw, alpha {lc.alpha:g} (threshold {lc.threshold:.3g})"] = (
                lc, db, _config(policy, gap, npp),
            )  # fmt: skip
    only = None if args.only is None else {x.strip() for x in args.only.split(",")}
    gated = db
    if db is not None and db.gates is None and (only is None or "similarity_gate" in only):
        # No shipped gates: calibrate them on the detection calibration set (10 successes), at
        # alpha 0.1, the smallest that 10 rollouts support (gate = the lowest slot maximum).
        calset = successful_rollouts(
            policy, args.task, RolloutSet(args.work, policy.spec.digest, None, "calibration"),
            seed_start=CALIBRATION_SEEDS, n_success=10, max_tries=200,
        )  # fmt: skip
        maxes = np.stack([(normalize_rows(r.features) @ db.templates.T).max(axis=0) for r in calset])
        gated = db.with_gates(calibrate_gates(maxes, alpha=0.1))
    if gated is not None and gated.gates is not None:
        gates_text = ", ".join(f"{n} {g:.3f}" for n, g in zip(gated.slot_names, gated.gates, strict=True))
        variants["similarity_gate"] = {
            "off": (cal, db, _config(policy, gap, npp)),
            f"on ({gates_text})": (cal, gated, _config(policy, gap, npp, gates=True)),
        }
    # Start-pose respawns (the variant that recovers knocks) with each statistic: detection is
    # the remaining bottleneck, so does a looser threshold help or hurt?
    start_stats = {f"EMA {cal.tide.ema}, alpha {cal.alpha:g} (threshold {cal.threshold:.3g})": cal}
    loose_path = args.policy / "calibration" / "alpha_0.05" / "pooled.json"
    if loose_path.exists():
        lc = Calibration.load(loose_path)
        start_stats[f"raw, alpha {lc.alpha:g} (threshold {lc.threshold:.3g})"] = lc
    if raw_cal is not None:
        start_stats[f"raw, alpha {raw_cal.alpha:g} (threshold {raw_cal.threshold:.3g})"] = raw_cal
    variants["start_pose_statistic"] = {
        name: (c, None, _config(policy, gap, "respawn_start")) for name, c in start_stats.items()
    }
    if only is None or "template" in only:
        mean_db = _mean_db(args, policy, db) if db is not None else None
        if mean_db is not None:
            variants["template"] = {
                "kde (paper)": (cal, db, _config(policy, gap, npp)),
                "mean": (cal, mean_db, _config(policy, gap, npp)),
            }
    if db is not None and args.annotations is not None and (only is None or "keyframes" in only):
        from rewind.keyframes import load_annotations

        manual = load_annotations(args.annotations)
        manual_db = _annotated_db(args, policy, manual, "kde")
        if manual_db is not None:
            variants["keyframes"] = {
                f"heuristic ({', '.join(db.slot_names)})": (cal, db, _config(policy, gap, npp)),
                f"{manual.source} ({', '.join(manual.slot_names)})": (
                    cal,
                    manual_db,
                    _config(policy, gap, npp),
                ),
            }
    not_run = []
    wanted = (lambda n: True) if only is None else only.__contains__
    if "similarity_gate" not in variants and wanted("similarity_gate"):
        not_run.append("similarity_gate: no checkpoint DB")
    if "template" not in variants and wanted("template"):
        not_run.append("template: no dataset / annotations to rebuild the DB with the mean rule")
    if "keyframes" not in variants and wanted("keyframes"):
        not_run.append("keyframes: needs --annotations (a manual annotation file) and the policy's dataset")
    b = Rate(sum(base), len(base))
    result: dict[str, object] = {"baseline": b.to_dict(), "condition": args.condition}
    lines = [
        f"# Ablations: {key} ({args.condition}{'' if pert is None else ', ' + pert})",
        "",
        f"Seeds {start}..{start + args.episodes - 1}; plain policy {b.rate:.1%} ({b.successes}/{b.n}). "
        f"Default: calibration `{cal_path}`, peak_gap_s {gap}, no_peak_policy `{npp}`.",
        "",
        "| ablation | variant | Rewind-IL success | 95% CI | episodes with a respawn | respawns / episode |",
        "|---|---|---|---|---|---|",
    ]
    cache: dict[tuple[int, int, str], tuple[Rate, int, float]] = {}
    for name, vs in variants.items():
        if only is not None and name not in only:
            continue
        out_v: dict[str, object] = {}
        for vname, (c, d, conf) in vs.items():
            ck = (id(c), id(d), repr(conf))
            if ck not in cache:
                console.print(f"{name} = {vname}")
                eps = _arm_rates(args.task, policy, pert, seeds, make_session(policy, c, d, conf))
                cache[ck] = (
                    Rate(sum(e.success for e in eps), len(eps)),
                    sum(1 for e in eps if e.respawns),
                    float(np.mean([e.respawns for e in eps])),
                )
            r, nresp, per = cache[ck]
            lo, hi = r.interval
            out_v[vname] = {
                **r.to_dict(),
                "episodes_with_respawn": nresp,
                "respawns_per_episode": round(per, 3),
            }
        result[name] = out_v
    if pert is not None and (only is None or "trigger" in only):
        # Recovery alone: start-pose respawns triggered by an oracle that knows when the
        # perturbation fired, next to the same respawns triggered by the detector.
        from rewind.eval.records import make_env_for
        from rewind.eval.success import run_oracle_respawn

        conf = _config(policy, gap, "respawn_start")
        trig: dict[str, object] = {}
        detector = cache.get((id(cal), id(None), repr(conf)))
        if detector is not None:
            trig[f"detector (EMA {cal.tide.ema}, threshold {cal.threshold:.3g})"] = {
                **detector[0].to_dict(), "episodes_with_respawn": detector[1],
                "respawns_per_episode": round(detector[2], 3),
            }  # fmt: skip
        delay = 5
        console.print(f"trigger = oracle ({delay} steps after the perturbation)")
        env = make_env_for(args.task, policy, pert)
        try:
            runs = [
                run_oracle_respawn(
                    env, policy, conf, seed=sd, max_steps=env.spec.max_steps, delay_steps=delay
                )
                for sd in seeds
            ]
        finally:
            env.close()
        r = Rate(sum(ok for ok, _ in runs), len(runs))
        n_resp = sum(1 for _, resp in runs if resp)
        trig[f"oracle ({delay} steps after the perturbation)"] = {
            **r.to_dict(), "episodes_with_respawn": n_resp, "respawns_per_episode": round(n_resp / len(runs), 3),
        }  # fmt: skip
        result["trigger"] = trig
    result["not_run"] = not_run
    # Merge per ablation, so a later ``--only`` run adds to (not replaces) the earlier ones.
    path = args.out / "ablations.json"
    entry = f"{key}/{args.condition}"
    prev = json.loads(path.read_text()).get(entry, {}) if path.exists() else {}
    if prev.get("baseline") == result["baseline"] and prev.get("condition") == result["condition"]:
        merged = {**prev, **result}
        # Notes are "<ablation>: why"; one whose ablation has results by now is stale.
        notes = dict.fromkeys([*prev.get("not_run", []), *not_run])
        not_run = [n for n in notes if n.split(":", 1)[0].split(" (", 1)[0] not in merged]
        result = {**merged, "not_run": not_run}
    _merge(path, entry, result)
    for name, cell in result.items():
        if not isinstance(cell, dict) or name == "baseline":
            continue
        rows: dict[str, dict[str, float]] = cell
        for vname, v in rows.items():
            k = round(v["success_rate"] * v["n"])
            lo, hi = wilson_interval(k, int(v["n"]))
            lines.append(
                f"| {name} | {vname} | {k / v['n']:.1%} ({k}/{v['n']}) | [{lo:.1%}, {hi:.1%}] | "
                f"{v['episodes_with_respawn']} | {v['respawns_per_episode']:.2f} |"
            )
    lines += ["", "Not run:", *[f"- {x}" for x in not_run], ""]
    (args.out / f"ablations_{_slug(entry)}.md").write_text("\n".join(lines))
    return 0


# --- timing ----------------------------------------------------------------------------------------
def _timing(args: argparse.Namespace) -> int:
    from rewind.eval.timing import TimingCase, time_stages
    from rewind.policies.spec import read_spec
    from rewind.templates import CheckpointDB

    cases: dict[str, TimingCase] = {"paper_size (K=100, D=14, d=512, S=4)": TimingCase(100, 14, 512, 4)}
    for p in args.policy or []:
        spec = read_spec(p)
        s = CheckpointDB.load(p / "checkpoint_db").n_slots if (p / "checkpoint_db").exists() else 2
        cases[
            f"{spec.policy_id} (K={spec.chunk_size}, D={spec.action_size}, d={spec.feature_dim}, S={s})"
        ] = TimingCase(spec.chunk_size, spec.action_size, spec.feature_dim, s)
    doc: dict[str, object] = {
        "unit": "microseconds (mean +- std over repeats of the per-step median)",
        "cases": {},
    }
    for name, case in cases.items():
        st = time_stages(case, steps=args.steps, repeats=args.repeats)
        doc["cases"][name] = {k: v.to_dict() for k, v in st.items()}  # type: ignore[index]
    grpc = None
    if args.services_bench.exists():
        sb = json.loads(args.services_bench.read_text())
        grpc = {
            "tick_p50_ms": sb.get("tick_p50_ms"),
            "tick_p99_ms": sb.get("tick_p99_ms"),
            "safeguard_step_rpc_p50_ms": sb.get("step_p50_ms"),
            "safeguard_step_rpc_p99_ms": sb.get("step_p99_ms"),
            "source": f"{args.services_bench} (benchmarks/services_bench.py)",
            "notes": sb.get("notes"),
        }
    doc["grpc_tick_ms"] = grpc
    doc["machine"] = "CPU (no GPU here); paper: CUDA"
    (args.out / "timing.json").write_text(json.dumps(doc, indent=2) + "\n")
    lines = [
        "# Timing",
        "",
        "| case | TIDE (µs) | cos-sim (µs) | slot bookkeeping (µs) | total (µs) | whole session step (µs) |",
        "|---|---|---|---|---|---|",
    ]
    for name, st in doc["cases"].items():  # type: ignore[attr-defined]
        cell = [
            f"{st[k]['mean_us']:.2f} ± {st[k]['std_us']:.2f}"
            for k in ("tide", "cosine_similarity", "slot_bookkeeping", "total", "session_step")
        ]
        lines.append(f"| {name} | " + " | ".join(cell) + " |")
    p = PAPER_TIMING_US
    lines.append(
        f"| paper (CUDA) | {p['tide'][0]} ± {p['tide'][1]} | {p['cosine_similarity'][0]} ± {p['cosine_similarity'][1]} | {p['slot_bookkeeping'][0]} ± {p['slot_bookkeeping'][1]} | {p['total'][0]} ± {p['total'][1]} | - |"
    )
    if grpc is not None:
        lines += [
            "",
            f"Full gRPC tick (client -> policy + safeguard services, separate processes): p50 {grpc['tick_p50_ms']} ms, p99 {grpc['tick_p99_ms']} ms; safeguard Step RPC p50 {grpc['safeguard_step_rpc_p50_ms']} ms ({grpc['source']}).",
        ]
    (args.out / "timing.md").write_text("\n".join(lines) + "\n")
    Console().print("\n".join(lines))
    return 0


# --- report ----------------------------------------------------------------------------------------
def _report(args: argparse.Namespace) -> int:
    from rewind.eval.tables import write_readme

    write_readme(args.out)
    Console().print(f"wrote {args.out / 'README.md'}")
    return 0
