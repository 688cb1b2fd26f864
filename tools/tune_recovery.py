"""Design comparisons for the product default, on tuning seeds only (500000 and up).

Two parts: which detectors (balanced accuracy of every subset on unperturbed tuning rollouts),
and which variant of the default (respawn target, change gate, per-stage scales, retry jitter,
the grip detector left out or given the change score's longer gate window, the arm settled at
the respawn target before the policy resumes) rescues most, per condition.

These seeds are never used to calibrate, fit baselines or evaluate (`rewind.eval.records`): this
script is where the default's choices (respawn target, detector set) were measured, and it writes
what it measured to ``results/tuning.json``. Rollouts are cached like the evaluation's.

    .venv/bin/python tools/tune_recovery.py --model pick_place/act --episodes 20
"""

from __future__ import annotations

import argparse
import functools
import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

TUNE_SEEDS = 500_000
LIFT_M = 0.06  # the ``lift`` variant's SafeguardConfig.respawn_lift_m: clear of a cube's height
SETTLE_S = 1 / 3  # the ``settle`` variant's SafeguardConfig.respawn_settle_s (10 steps at 30 Hz)


def main() -> int:
    import torch
    from rich.console import Console

    from rewind.conformal import Calibration
    from rewind.detectors import DETECTOR_ORDER, Detector, DetectorSet, first_alarm_step
    from rewind.eval.records import RolloutSet, make_env_for, rollouts, suite_record
    from rewind.eval.success import median_alarm_delay_s, run_safeguarded
    from rewind.policies import load_policy
    from rewind.safeguard import SafeguardConfig, SafeguardSession, piper_gripper_dims
    from rewind.scene import scene_points
    from rewind.sim.perturbations import condition_perturbations
    from rewind.templates import CheckpointDB

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default="pick_place/act", help="<task>/<name> under rewind/artifacts")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--detection-episodes", type=int, default=60)
    p.add_argument(
        "--calibration-episodes", type=int, default=None,
        help="successes the recalibrated variants use (default: as many as the shipped suite)",
    )  # fmt: skip
    p.add_argument("--variants", default="default,ladder,gate_position,per_stage,retry_jitter")
    p.add_argument("--conditions", default="none,perturb,paper")
    p.add_argument("--work", type=Path, default=Path("runs/eval"))
    p.add_argument("--out", type=Path, default=Path("results/tuning.json"))
    args = p.parse_args()
    torch.set_num_threads(1)
    console = Console()
    task = args.model.split("/")[0]
    pdir = Path("rewind/artifacts") / args.model
    policy = load_policy(pdir)
    spec = policy.spec
    cal = Calibration.load(pdir / "calibration" / "detectors.json")
    assert cal.detectors is not None
    db = CheckpointDB.load(pdir / "recovery_db")
    seeds = list(range(TUNE_SEEDS, TUNE_SEEDS + args.episodes))
    out: dict[str, object] = {"model": args.model, "seeds": [seeds[0], seeds[-1]]}

    # Which detectors: every subset of the shipped suite (+ TIDE at its episode-level threshold).
    from rewind.detectors import DetectorThreshold, suite_scores
    from rewind.eval.detection import onset_of
    from rewind.eval.metrics import detection_metrics

    dseeds = list(range(TUNE_SEEDS, TUNE_SEEDS + args.detection_episodes))
    from rewind.model_settings import ModelSettings
    from rewind.sim.tasks import TASK_TYPES

    # The scene detector's scenes: in the frame the model's clients send them in (its settings'
    # frame, else world), from the records' environment states.
    model_settings = ModelSettings.of_model(pdir)
    scene_frame = cal.detectors.scene_frame or (
        (model_settings.scene_frame if model_settings is not None else None) or "world"
    )
    env_names = TASK_TYPES[task].env_state_names
    wants_scene = "scene" in args.variants.split(",") or Detector.SCENE.value in cal.detectors.names
    # (--detection-episodes 0: no detector table, for variants that change only the recovery)
    test = (
        rollouts(
            policy, task, RolloutSet(args.work, spec.digest, None, "tune"), dseeds, environment=wants_scene
        )
        if dseeds
        else []
    )
    scores = [
        suite_scores(
            suite_record(r, cal.tide, (env_names, scene_frame)),
            db.templates,
            control_hz=spec.control_hz, gripper_dims=piper_gripper_dims(spec.action_size),
            gate_eps=cal.detectors.gate_eps, gate_steps=cal.detectors.gate_steps, gate_position=cal.detectors.gate_position,
            grip_gate_steps=cal.detectors.grip_gate_steps, gate_from=cal.detectors.gate_from,
        )
        for r in test
    ]  # fmt: skip
    # TIDE (smoothed) at the calibration's episode-level threshold, beside the shipped detectors.
    entries = {e.detector: e for e in cal.detectors.entries}
    entries.setdefault(
        Detector.TIDE, DetectorThreshold(Detector.TIDE, cal.threshold, cal.alpha, cal.n_scores, cal.alpha)
    )
    combos = [(d,) for d in DETECTOR_ORDER if d in entries] + [
        (Detector.CHANGE, Detector.PROGRESS),
        (Detector.CHANGE, Detector.PROGRESS, Detector.TIDE),
    ]
    if Detector.GRIP in entries:  # a suite that holds it: with and without it
        combos.append((Detector.CHANGE, Detector.GRIP, Detector.PROGRESS))
    if Detector.HOLD in entries:
        combos.append((Detector.CHANGE, Detector.GRIP, Detector.HOLD, Detector.PROGRESS))
    # the shipped suite as a whole, where no combination above is it
    whole = tuple(d for d in DETECTOR_ORDER if d.value in cal.detectors.names)
    if whole not in combos and len(whole) > 1:
        combos.append(whole)
    det_rows = {}
    for combo in combos if test else []:
        frame = cal.detectors.scene_frame if Detector.SCENE in combo else ""
        dset = DetectorSet(
            tuple(entries[d] for d in combo), 0.05, control_hz=spec.control_hz, scene_frame=frame
        )
        alarms = [first_alarm_step(s, dset, cal.trim)[0] for s in scores]
        res = detection_metrics(
            alarms, [r.meta.success for r in test], [onset_of(r) for r in test], fps=spec.control_hz
        )
        det_rows["+".join(d.value for d in combo)] = {
            "tpr": res.tpr, "tnr": res.tnr, "balanced_accuracy": res.balanced_accuracy,
        }  # fmt: skip
        console.print(f"{'+'.join(d.value for d in combo):24s} BA {res.balanced_accuracy:.3f}")
    out["detectors"] = det_rows

    # Design variants of the default, per condition: the respawn target, the change gate, per-stage
    # scales, retry jitter. A variant that changes the calibration recalibrates on the same
    # calibration rollouts the shipped suite came from.
    from rewind.commands.calibrate import suite_calibration
    from rewind.eval.records import CALIBRATION_SEEDS, RolloutRecord, successful_rollouts

    n_cal = args.calibration_episodes or cal.detectors.entries[0].n_scores

    @functools.cache
    def calibration_set() -> list[RolloutRecord]:  # made on first use: only recalibrated variants need it
        return successful_rollouts(
            policy, task, RolloutSet(args.work, spec.digest, None, "calibration"), seed_start=CALIBRATION_SEEDS,
            n_success=n_cal, max_tries=20 * n_cal,
        )  # fmt: skip

    names = list(cal.detectors.names)
    shipped = cal.detectors

    def recalibrated(
        detectors: list[str] | None = None,
        *,
        alpha_total: float | None = None,
        n: int | None = None,
        frame: str | None = None,
        **kw: bool | int,
    ) -> Calibration:
        dets = names if detectors is None else detectors
        # every setting a variant does not name is the shipped suite's
        kw.setdefault("gate_position", shipped.gate_position)
        kw.setdefault("grip_gate_steps", shipped.grip_gate_steps)
        kw.setdefault("gate_from", shipped.gate_from)
        # A suite with the scene detector calibrates on records that kept the environment state,
        # its scenes in ``frame`` (default: the shipped suite's frame).
        scene = (env_names, frame or scene_frame) if "scene" in dets else None
        if scene is not None or (n is not None and n != n_cal):  # the first n successes
            k = n or n_cal
            records = successful_rollouts(
                policy, task, RolloutSet(args.work, spec.digest, None, "calibration"),
                seed_start=CALIBRATION_SEEDS, n_success=k, max_tries=20 * k, environment=scene is not None,
            )  # fmt: skip
        else:
            records = calibration_set()
        return suite_calibration(
            records,
            db,
            spec,
            dets,
            alpha_total=shipped.alpha_total if alpha_total is None else alpha_total,
            trim=cal.trim,
            tide=cal.tide,
            scene=scene,
            **kw,  # type: ignore[arg-type]
        )

    # The scene detector added to the shipped suite (`scene_frame`), on as many calibration
    # successes as its share of the budget needs for the largest score to bound it (and at least
    # the shipped suite's; --calibration-episodes sets it), every other setting kept.
    def with_scene() -> Calibration:
        dets = names if "scene" in names else [*names, "scene"]
        n = args.calibration_episodes or max(n_cal, math.ceil(len(dets) / shipped.alpha_total))
        records = successful_rollouts(
            policy, task, RolloutSet(args.work, spec.digest, None, "calibration"), seed_start=CALIBRATION_SEEDS,
            n_success=n, max_tries=20 * n, environment=True,
        )  # fmt: skip
        return suite_calibration(
            records, db, spec, dets, alpha_total=shipped.alpha_total, trim=cal.trim, tide=cal.tide,
            per_stage=bool(shipped.progress_scale), gate_position=shipped.gate_position,
            grip_gate_steps=shipped.grip_gate_steps, gate_from=shipped.gate_from, scene=(env_names, scene_frame),
        )  # fmt: skip

    # The variants that recalibrate on more successes start from the shipped suite less the hold
    # score (which some shipped suites hold), so that each names what it changes.
    base = [n for n in names if n != "hold"]
    base_names = [n for n in names if n != "scene"]
    # Each variant's calibration is made on first use (a recalibration takes a while).
    variants: dict[str, tuple[Callable[[], Calibration], dict[str, object]]] = {
        "default": (lambda: cal, {}),
        "ladder": (lambda: cal, {"respawn_target": "ladder"}),
        "gate_position": (lambda: recalibrated(gate_position=True), {}),
        "per_stage": (lambda: recalibrated(per_stage=True), {}),
        "retry_jitter": (lambda: cal, {"retry_jitter_rad": 0.1}),
        # After a respawn, the policy's raw chunks open-loop (25 or 50 steps each), not the ensemble.
        "retry_chunked": (lambda: cal, {"retry_n_execute": 25}),
        "retry_chunked_50": (lambda: cal, {"retry_n_execute": 50}),
        # The false-alarm budget of the `lost` target (2% of episodes) instead of 5%, on enough
        # calibration successes (200) that each detector's bound is still their maximum.
        "budget_2pct": (lambda: recalibrated(base, alpha_total=0.02, n=200), {}),
        # The shipped suite (every detector it holds) at a 2% budget on 200 calibration successes:
        # each detector's bound is then the largest of the 200.
        "budget_2pct_suite": (lambda: recalibrated(alpha_total=0.02, n=200), {}),
        # The scene detector added to the shipped suite, the whole at a 2% budget on 200 successes.
        "scene_2pct": (
            lambda: recalibrated([*base_names, "scene"], alpha_total=0.02, n=200),
            {},
        ),
        # The same 5% budget on 200 calibration successes instead of 60.
        "calibration_200": (lambda: recalibrated(base, n=200), {}),
        # The hold score added (a still gripper closed past every successful hold), on 200
        # successes: four detectors at a 5% budget need at least 79 for a finite bound.
        "hold_200": (lambda: recalibrated([*base, "hold"], n=200), {}),
        # The same on 100 successes (still >= 79): for the models whose calibration rollouts
        # cost the most (a flow-matching head integrates its ODE at every step).
        "hold_100": (lambda: recalibrated([*base, "hold"], n=100), {}),
        # The shipped detectors on the same 100: hold_100's other bounds are these (each the
        # largest of 100 at either share), so the two differ by the hold score alone.
        "calibration_100": (lambda: recalibrated(base, n=100), {}),
        # The gates opened by gripper moves from step 10 on only: the first chunks' disagreement
        # on the gripper command (a flow-matching head's) no longer blinds the change score
        # through the approach. On the shipped suite's calibration successes.
        "gate_from_10": (lambda: recalibrated(gate_from=10), {}),
        # The ladder whose rungs must still match the scene: the objects' points within 3.5 cm of
        # where the checkpoint saw them (`SafeguardConfig.scene_match_m`; the scene from the
        # environment state, `rewind.scene.scene_points` in the ``objects`` frame).
        "scene_objects": (lambda: cal, {"respawn_target": "ladder", "scene_match_m": 0.035}),
        # The same ladder with the suite's scene detector recalibrated in the ``objects`` frame, so
        # that the detector and the ladder's scene check read the same points (drawer/act's
        # settings); for a suite that holds the scene detector.
        "scene_ladder": (
            lambda: recalibrated(frame="objects"),
            {"respawn_target": "ladder", "scene_match_m": 0.035},
        ),
        # An alarm of the instant detectors (change, scene, grip) with every gripper open lets the
        # policy go on first (`SafeguardConfig.stay_when_open`; on the ladder: with scene_objects).
        "stay": (lambda: cal, {"stay_when_open": True}),
        # After the respawn trajectory, its target held 10 steps (1/3 s at 30 Hz) before the policy
        # resumes: the speed-limited line ends with the arm still moving, far from a start's state.
        "settle": (lambda: cal, {"respawn_settle_s": SETTLE_S}),
        # A respawn that opens the grippers in place and lifts each tool straight up before it
        # travels (`SafeguardConfig.respawn_lift_m`): it leaves what the gripper touches upward
        # instead of dragging it along the joint line (a drawer tray, a cube between the pads).
        "lift": (lambda: cal, {"respawn_lift_m": LIFT_M}),
        "lift_low": (lambda: cal, {"respawn_lift_m": LIFT_M / 2}),  # 3 cm
        "lift_high": (lambda: cal, {"respawn_lift_m": 5 * LIFT_M / 3}),  # 10 cm
        # The scene detector beside the shipped ones (`with_scene`): every step passes its scene.
        "scene": (with_scene, {}),
        # A shipped suite that holds the scene detector, without it, on the same calibration successes.
        "no_scene": (lambda: recalibrated([n for n in names if n != "scene"]), {}),
    }
    scene_frames = {"scene_objects": "objects", "scene_ladder": "objects", "scene": scene_frame}
    if "grip" in names:  # the grip detector left out, or with the change score's longer gate window
        variants["no_grip"] = (lambda: recalibrated([n for n in names if n != "grip"]), {})
        variants["grip_gate_15"] = (lambda: recalibrated(grip_gate_steps=shipped.gate_steps), {})
    chosen = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = {p for v in chosen for p in v.split("+")} - set(variants)
    if unknown:
        raise SystemExit(f"--variants: unknown {sorted(unknown)}; have {sorted(variants)}")
    # ``a+b``: the variants' overrides together, on the calibration of the one that recalibrates
    # (at most one may) and in the scene frame of the one that names it.
    for name in chosen:
        parts = name.split("+")
        if len(parts) < 2:
            continue
        overrides: dict[str, object] = {}
        for part in parts:
            overrides.update(variants[part][1])
        makers = [variants[part][0] for part in parts]

        def combined(makers: list[Callable[[], Calibration]] = makers) -> Calibration:
            own = [c for c in (m() for m in makers) if c is not cal]
            if len(own) > 1:
                raise SystemExit("--variants: at most one part of a combined variant may recalibrate")
            return own[0] if own else cal

        variants[name] = (combined, overrides)
        frames = {scene_frames[part] for part in parts if part in scene_frames}
        if len(frames) > 1:
            raise SystemExit(f"--variants {name}: its parts send scenes in different frames")
        if frames:
            scene_frames[name] = frames.pop()
    made: dict[str, Calibration] = {}
    succ: dict[str, dict[str, object]] = {}
    for cond in [c.strip() for c in args.conditions.split(",") if c.strip()]:
        perts = condition_perturbations(task, cond, seeds)
        plain: dict[int, bool] = {}
        for pert in dict.fromkeys(perts):
            ss = [s for s, q in zip(seeds, perts, strict=True) if q == pert]
            for s, r in zip(
                ss, rollouts(policy, task, RolloutSet(args.work, spec.digest, pert, "tune"), ss), strict=True
            ):
                plain[s] = r.meta.success
        row: dict[str, object] = {"plain": sum(plain.values())}
        for name in chosen:
            make, over = variants[name]
            if name not in made:
                made[name] = make()
            vcal = made[name]
            config = SafeguardConfig(control_hz=spec.control_hz, **over)  # type: ignore[arg-type]
            session = SafeguardSession(config, vcal, db)
            eps = {}
            for pert in dict.fromkeys(perts):
                env = make_env_for(task, policy, pert)
                # the variant's own scene frame, else its scene detector's (every step then passes one)
                frame = (
                    scene_frames.get(name) or (vcal.detectors.scene_frame if vcal.detectors else "") or None
                )
                scene = None if frame is None else scene_points(env.spec.env_state_names, frame)
                try:
                    for s in [s for s, q in zip(seeds, perts, strict=True) if q == pert]:
                        eps[s] = run_safeguarded(
                            env, policy, session, seed=s, max_steps=env.spec.max_steps, scene=scene
                        )
                finally:
                    env.close()
            row[name] = {
                "success": sum(e.success for e in eps.values()),
                "rescued": sum(eps[s].success and not plain[s] for s in seeds),
                "lost": sum(plain[s] and not eps[s].success for s in seeds),
                "median_alarm_delay_s": median_alarm_delay_s(list(eps.values()), spec.control_hz),
                # what this variant ran with (entries of earlier runs may hold older suites)
                "overrides": over,
                "detectors": list(vcal.detectors.names) if vcal.detectors is not None else ["tide"],
                "alpha_total": vcal.detectors.alpha_total if vcal.detectors is not None else None,
                "calibration_episodes": vcal.detectors.entries[0].n_scores
                if vcal.detectors is not None
                else None,
            }
            console.print(f"{cond:8s} {name:14s} plain {row['plain']}/{len(seeds)} -> {row[name]}")
        succ[cond] = row
    out["variants"] = succ
    # Each recalibrated variant's whole suite on the same unperturbed tuning rollouts.
    from rewind.eval.detection import evaluate_suite

    vdet: dict[str, dict[str, object]] = {}
    for name, vcal in made.items():
        if vcal is cal or vcal.detectors is None:
            continue
        vd = vcal.detectors
        res = evaluate_suite(
            test, vd, db.templates, tide=vcal.tide, gripper_dims=piper_gripper_dims(spec.action_size),
            trim=vcal.trim, scene=(env_names, vd.scene_frame) if vd.scene_frame else None,
        ).result  # fmt: skip
        vdet[name] = {
            "tpr": res.tpr, "tnr": res.tnr, "balanced_accuracy": res.balanced_accuracy,
            "thresholds": {e.detector.value: e.threshold for e in vd.entries},
        }  # fmt: skip
        console.print(
            f"{name:24s} suite BA {res.balanced_accuracy:.3f} (TPR {res.tpr:.3f}, TNR {res.tnr:.3f})"
        )
    out["variant_detection"] = vdet
    # Several models may run at once into one file: the read-merge-write holds a lock on it.
    import fcntl

    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        fh.seek(0)
        text = fh.read()
        doc = json.loads(text) if text.strip() else {}
        # Variants not re-run this time keep their earlier results (same seeds, same plain outcomes).
        prior = doc.get(args.model, {})
        if prior.get("seeds") == out["seeds"]:
            for cond, row in succ.items():
                old = prior.get("variants", {}).get(cond, {})
                if old.get("plain") == row["plain"]:
                    succ[cond] = {**old, **row}
            for cond, old in prior.get("variants", {}).items():
                succ.setdefault(cond, old)
            # and so do the recalibrated variants' detection rows (``detectors``, the shipped
            # suite's, is this run's: the suite shipped now)
            out["variant_detection"] = {**prior.get("variant_detection", {}), **vdet}
        doc[args.model] = json.loads(
            json.dumps(out, default=lambda x: float(x) if isinstance(x, np.floating) else x)
        )
        fh.seek(0)
        fh.truncate()
        fh.write(json.dumps(dict(sorted(doc.items())), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
