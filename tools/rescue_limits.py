"""Why some targets of the recovery evidence are missed: two measurements on tuning seeds only.

Seeds 500000 and up (the tuning range of `tools/tune_recovery.py`): never calibration (300000+),
baseline-fitting (400000+) or evaluation (100000+) seeds. Writes ``results/rescue_limits.json``.

``retry`` -- are unperturbed failures rescuable by a respawn to the start pose at all? The plain
policy and the product default run the same seeds three ways: as evaluated; with twice the
task's step limit in both arms (so time cannot be what stops a retry); and with the step limit
doubled and, for ACT with a CVAE, a fresh latent drawn from the prior N(0, scale^2 I) for every
attempt after a respawn (ACT infers with the prior's mean, z = 0, so each retry from the same
pose would otherwise repeat the same chunks; for the flow head, a fresh initial noise).

``gate`` -- can the change score see a disturbance that comes while a gripper moves? Per
width of the gripper gate: the threshold the calibration successes give (the largest gated
per-episode maximum, as the shipped suite's 60 episodes give at its alpha) and how many
paper-protocol disturbances it catches within 0.5 s. Also the change score while the gate is
closed: its per-episode maximum on the calibration successes against the largest jump within 5
steps of each disturbance.

``modes`` -- would the policy's failures go otherwise under another execution mode? The plain
policy's tuning rollouts (temporal ensembling) are rerun from the start executing each chunk's
first n actions open-loop (n per ``--n-execute``): how many of the ensemble's failures, and of
its first 10 successes, then succeed. What led to the safeguard's ``retry_n_execute`` option.

``targets`` -- does the right respawn target depend on the disturbance? Per perturbation of the
task's paper-protocol suite, on the tuning seeds that the suite gives it (alternating by seed),
the product default runs once per respawn target (``--targets``, default the start pose and the
ladder): successes against the plain policy's on the same seeds. Besides the session's targets,
``scene`` is the ladder with ``scene_match_m`` (``--scene-match-m``): a checkpoint is skipped
when the scene (the environment state's object positions, `rewind.scene.scene_points`;
objects in the drawer's frame, and the drawer's handle) moved since it was reached;
``scene_world`` the same with the positions in the world frame; ``scene_objects`` the objects
alone, in the drawer's frame (the drawer's opening not compared). ``--first-seed`` starts elsewhere in the tuning range.
``oracle`` as a target: no detector, one start-pose respawn 5 steps after the perturbation fires.

``oracle`` -- how much does detection cost, against what the recovery can buy? ``targets`` with
the start pose (the product default's detectors) beside the ``oracle`` target, per paper-protocol
perturbation, kept under its own key.

``oracle_time`` -- does the episode's step limit stop the oracle's rescues? The ``oracle`` target
per paper-protocol perturbation, as evaluated and with twice the task's step limit: what the
start-pose respawn rescues when neither detection nor time is in the way; beside it the plain
policy on the same seeds undisturbed (``plain_unperturbed``): how often a fresh attempt succeeds.

``oracle_settle`` -- the ``oracle`` target with the arm settled at the start pose before the
policy resumes (``SafeguardConfig.respawn_settle_s`` 1/3 s): does the state the arm arrives in,
still moving, cost the fresh attempt? Compare with ``oracle``'s as-evaluated column.

``scene_jump`` -- would the objects' own positions show a disturbance at once? The plain policy on
tuning seeds, undisturbed and under the paper protocol, with the scene the environment state
gives (`rewind.scene.scene_points`, world frame): per successful undisturbed episode its largest
one-step move of any object point (from step 5), and per disturbance the largest move within a
step of its fire. The separation a scene-jump detector would have (the sim's disturbances move an
object within one step; a hand on a real arm takes several).

``trace`` -- what did the detectors see when a perturbation fired? Per episode of one
paper-protocol perturbation (``--perturbation``) under the product default: the change gate for
15 steps from the fire, the change score for 8, and how many steps later which detector alarmed.

    .venv/bin/python tools/rescue_limits.py retry --model pick_place/act --episodes 20
    .venv/bin/python tools/rescue_limits.py gate --model handover/act --episodes 12
    .venv/bin/python tools/rescue_limits.py modes --model pick_place/act --episodes 50
    .venv/bin/python tools/rescue_limits.py targets --model drawer/act --episodes 16
    .venv/bin/python tools/rescue_limits.py targets --model drawer/act --episodes 16 \
        --targets start ladder scene scene_world
    .venv/bin/python tools/rescue_limits.py oracle --model pick_place/act_fm --episodes 20
    .venv/bin/python tools/rescue_limits.py oracle_time --model pick_place/act --episodes 20
    .venv/bin/python tools/rescue_limits.py oracle_settle --model handover/act --episodes 20
    .venv/bin/python tools/rescue_limits.py scene_jump --model pick_place/act --episodes 20
    .venv/bin/python tools/rescue_limits.py trace --model pick_place/act_fm --episodes 20 --perturbation nudge_cube
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

TUNE_SEEDS = 500_000


def _latent_policy(policy, scale: float):  # type: ignore[no-untyped-def]
    """A wrapper of a shipped ACTPolicy whose CVAE latent (or flow noise) can be redrawn."""
    import torch

    from rewind.policies.act_policy import ACTPolicy
    from rewind.policies.base import ChunkPolicy, PolicyKind

    assert isinstance(policy, ACTPolicy)
    model = policy.model
    cfg = model.cfg

    class Redrawn(ChunkPolicy):
        def __init__(self) -> None:
            self.latent: torch.Tensor | None = None
            self.gen = torch.Generator()

        @property
        def spec(self):  # type: ignore[no-untyped-def]
            return policy.spec

        def seed(self, seed: int) -> None:
            self.gen.manual_seed(seed)
            self.latent = None

        def redraw(self) -> None:
            if cfg.kind is PolicyKind.ACT_CVAE:
                self.latent = scale * torch.randn(1, cfg.latent_dim, generator=self.gen)
            else:
                self.latent = torch.randn(cfg.chunk_size, cfg.action_dim, generator=self.gen)

        def predict_chunks(self, batch):  # type: ignore[no-untyped-def]
            if self.latent is None:
                return policy.predict_chunks(batch)
            inputs = policy._inputs(batch)
            with torch.inference_mode():
                if cfg.kind is PolicyKind.ACT_CVAE:
                    b = inputs.state.shape[0]
                    memory, pos = model.encode(inputs, self.latent.expand(b, -1))
                    chunk = model._decode(torch.zeros(b, cfg.chunk_size, cfg.d_model), memory, pos)
                    feature = model.feature(memory)
                else:
                    chunk, feature = model.predict(inputs, self.latent)
                n = policy.normalization.action
                chunk = chunk * torch.tensor(np.asarray(n.std, np.float32)) + torch.tensor(
                    np.asarray(n.mean, np.float32)
                )
            return chunk.numpy().astype(np.float32), feature.numpy().astype(np.float32)

    return Redrawn()


def _session_type():  # type: ignore[no-untyped-def]
    from rewind.safeguard import SafeguardSession

    class Session(SafeguardSession):
        """A session that tells the experiment when it starts a respawn."""

        on_respawn = None

        def step(self, chunk, feature, position, scene=None):  # type: ignore[no-untyped-def]
            d = super().step(chunk, feature, position, scene)
            if d.respawn is not None and self.on_respawn is not None:
                self.on_respawn()
            return d

    return Session


def _shipped(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    """Torch on one thread; a console, the task, the model's directory and its loaded policy."""
    import torch
    from rich.console import Console

    from rewind.policies import load_policy

    torch.set_num_threads(1)
    pdir = Path("rewind/artifacts") / args.model
    return Console(), args.model.split("/")[0], pdir, load_policy(pdir)


def retry(args: argparse.Namespace) -> dict[str, object]:
    from rich.progress import track

    from rewind.conformal import Calibration
    from rewind.eval.records import RolloutSet, make_env_for, rollouts
    from rewind.eval.success import run_safeguarded
    from rewind.safeguard import SafeguardConfig
    from rewind.sim.tasks import TASK_TYPES
    from rewind.templates import CheckpointDB

    console, task, pdir, policy = _shipped(args)
    _Session = _session_type()
    spec = policy.spec
    cal = Calibration.load(pdir / "calibration" / "detectors.json")
    db = CheckpointDB.load(pdir / "recovery_db")
    seeds = list(range(TUNE_SEEDS, TUNE_SEEDS + args.episodes))
    task_type = TASK_TYPES[task]
    base_limit = task_type.max_steps
    out: dict[str, object] = {"seeds": [seeds[0], seeds[-1]], "step_limit": base_limit}
    for name, factor, redraw in (("as_evaluated", 1, False), ("twice_the_limit", 2, False),
                                 ("twice_the_limit_redrawn_latent", 2, True)):  # fmt: skip
        task_type.max_steps = base_limit * factor
        try:
            label = "tune" if factor == 1 else f"tune_limit{base_limit * factor}"
            plain = {
                r.meta.seed: r.meta.success
                for r in rollouts(policy, task, RolloutSet(args.work, spec.digest, None, label), seeds)
            }
            arm = _latent_policy(policy, args.latent_scale) if redraw else policy

            session = _Session(SafeguardConfig(control_hz=spec.control_hz), cal, db)
            session.on_respawn = arm.redraw if redraw else None  # the next attempt samples another mode
            env = make_env_for(task, policy, None)
            eps = {}
            try:
                for s in track(seeds, description=f"{args.model} {name}"):
                    if redraw:
                        arm.seed(s)
                    eps[s] = run_safeguarded(env, arm, session, seed=s, max_steps=env.spec.max_steps)
            finally:
                env.close()
        finally:
            task_type.max_steps = base_limit
        failed = [s for s in seeds if not plain[s]]
        out[name] = {
            "step_limit": base_limit * factor,
            "plain": sum(plain.values()),
            "rewind": sum(e.success for e in eps.values()),
            "plain_failures": len(failed),
            "failures_with_respawn": sum(eps[s].respawns > 0 for s in failed),
            "rescued": sum(eps[s].success for s in failed),
            "lost": sum(plain[s] and not eps[s].success for s in seeds),
            "respawns_per_failure": (float(np.mean([eps[s].respawns for s in failed])) if failed else None),
        }
        console.print(name, out[name])
    if args.latent_scale != 1.0:
        out["latent_scale"] = args.latent_scale
    return out


def gate(args: argparse.Namespace) -> dict[str, object]:

    from rewind.detectors import score_series, steady_mask
    from rewind.eval.records import CALIBRATION_SEEDS, RolloutSet, rollouts, successful_rollouts
    from rewind.safeguard import piper_gripper_dims
    from rewind.sim.perturbations import condition_perturbations
    from rewind.templates import CheckpointDB

    console, task, pdir, policy = _shipped(args)
    spec = policy.spec
    hz = spec.control_hz
    db = CheckpointDB.load(pdir / "recovery_db")
    grip = piper_gripper_dims(spec.action_size)
    cal = successful_rollouts(
        policy, task, RolloutSet(args.work, spec.digest, None, "calibration"), seed_start=CALIBRATION_SEEDS,
        n_success=args.calibration_episodes, max_tries=20 * args.calibration_episodes,
    )  # fmt: skip
    seeds = list(range(TUNE_SEEDS, TUNE_SEEDS + args.episodes))
    perts = condition_perturbations(task, "paper", seeds)
    tests = []
    for pert in dict.fromkeys(perts):
        ss = [s for s, q in zip(seeds, perts, strict=True) if q == pert]
        tests += [r for r in rollouts(policy, task, RolloutSet(args.work, spec.digest, pert, "tune"), ss)
                  if r.meta.perturbation_step is not None]  # fmt: skip

    def changes(r) -> npt.NDArray[np.float64]:  # type: ignore[no-untyped-def]
        return score_series(r.features, db.templates, control_hz=hz).change

    def mask(r, steps: int) -> npt.NDArray[np.bool_]:  # type: ignore[no-untyped-def]
        return steady_mask(r.positions, r.actions, grip, eps=1e-3, steps=steps)

    cal_change = [changes(r) for r in cal]
    test_change = [changes(r) for r in tests]
    widths: dict[str, object] = {}
    for steps in args.widths:
        gated = [np.where(mask(r, steps), c, np.nan)[5:] for r, c in zip(cal, cal_change, strict=True)]
        maxima = [np.nanmax(g) for g in gated if np.isfinite(g).any()]
        thr = float(max(maxima))
        delays = []
        for r, c in zip(tests, test_change, strict=True):
            p = r.meta.perturbation_step
            hit = np.flatnonzero((np.where(mask(r, steps), c, np.nan) > thr)[p:])
            delays.append(hit[0] / hz if hit.size else np.inf)
        d = np.asarray(delays, dtype=np.float64)
        widths[str(steps)] = {
            "threshold": thr, "caught": int(np.isfinite(d).sum()), "within_0_5_s": int((d <= 0.5).sum()),
        }  # fmt: skip
        console.print(f"gate {steps:2d} steps: {widths[str(steps)]}")

    closed = [np.where(~mask(r, 15), c, np.nan)[5:] for r, c in zip(cal, cal_change, strict=True)]
    closed_max = np.asarray([np.nanmax(x) for x in closed if np.isfinite(x).any()])
    jumps = np.asarray([
        float(np.nanmax(c[r.meta.perturbation_step : r.meta.perturbation_step + 6]))
        for r, c in zip(tests, test_change, strict=True)
    ])  # fmt: skip
    open_at_jump = sum(
        bool(mask(r, 15)[r.meta.perturbation_step : r.meta.perturbation_step + 6].any()) for r in tests
    )
    return {
        "seeds": [seeds[0], seeds[-1]],
        "calibration_episodes": len(cal),
        "disturbances": len(tests),
        "gate_widths": widths,
        "gate_open_within_5_steps_of_the_disturbance": int(open_at_jump),
        "closed_gate_change_calibration_max": (
            {
                "median": float(np.median(closed_max)),
                "q95": float(np.quantile(closed_max, 0.95)),
                "max": float(closed_max.max()),
            }
            if closed_max.size
            else None
        ),
        # What a bound of its own for gate-closed steps would catch at once (within 5 steps), at
        # the successes' 95th percentile (a 5% false-alarm share for that class) and at their max.
        "disturbances_above_closed_q95": (
            int((jumps > np.quantile(closed_max, 0.95)).sum()) if closed_max.size and jumps.size else None
        ),
        "disturbances_above_closed_max": (
            int((jumps > closed_max.max()).sum()) if closed_max.size and jumps.size else None
        ),
        "disturbance_jump": (
            {"median": float(np.median(jumps)), "min": float(jumps.min())} if jumps.size else None
        ),
    }


def modes(args: argparse.Namespace) -> dict[str, object]:

    from rewind.eval.records import RolloutSet, make_env_for, rollouts
    from rewind.policies.rollout import ExecutionMode, run_episode

    console, task, _pdir, policy = _shipped(args)
    seeds = list(range(TUNE_SEEDS, TUNE_SEEDS + args.episodes))
    plain = rollouts(policy, task, RolloutSet(args.work, policy.spec.digest, None, "tune"), seeds)
    failed = [r.meta.seed for r in plain if not r.meta.success]
    succeeded = [r.meta.seed for r in plain if r.meta.success][:10]
    out: dict[str, object] = {
        "seeds": [seeds[0], seeds[-1]], "ensemble_successes": len(plain) - len(failed),
        "ensemble_failures": len(failed), "chunked": {},
    }  # fmt: skip
    env = make_env_for(task, policy, None)
    try:
        for n in args.n_execute:

            def ok(seed: int, n: int = n) -> bool:
                return run_episode(
                    env, policy, seed=seed, episode_index=0, task=task, max_steps=env.spec.max_steps,
                    mode=ExecutionMode.CHUNKED, n_execute=n,
                ).meta.success  # fmt: skip

            row = {
                "failures_that_succeed": sum(ok(s) for s in failed),
                "successes_that_succeed": sum(ok(s) for s in succeeded),
                "successes_tried": len(succeeded),
            }
            out["chunked"][str(n)] = row  # type: ignore[index]
            console.print(f"{args.model} n_execute={n}: {row} (of {len(failed)} ensemble failures)")
    finally:
        env.close()
    return out


# targets' "oracle": no detector, one start-pose respawn this many steps after the perturbation
# fires (`rewind.eval.success.run_oracle_respawn`): what the recovery buys when detection is perfect.
ORACLE_DELAY_STEPS = 5
# The ladder with scene_match_m, per scene frame (`rewind.scene.scene_points`).
SCENE_TARGETS = {"scene": "fixture", "scene_world": "world", "scene_objects": "objects"}


def _tuning_seeds(args: argparse.Namespace) -> list[int]:
    """``--episodes`` seeds from ``--first-seed``, refused unless it is in the tuning range."""
    if args.first_seed < TUNE_SEEDS:
        raise SystemExit(f"--first-seed must be a tuning seed (>= {TUNE_SEEDS})")
    return list(range(args.first_seed, args.first_seed + args.episodes))


def _by_paper_perturbation(task: str, seeds: Sequence[int]) -> dict[str, list[int]]:
    """The seeds per paper-protocol perturbation the suite gives them (they alternate by seed)."""
    from rewind.sim.perturbations import suite_perturbation

    by_pert: dict[str, list[int]] = {}
    for s in seeds:
        by_pert.setdefault(suite_perturbation(task, "paper", s), []).append(s)
    return by_pert


def _oracle_hits(env: Any, policy: Any, config: Any, seeds: Sequence[int]) -> list[bool]:
    """Per seed, whether the oracle's episode (`run_oracle_respawn`) succeeds."""
    from rewind.eval.success import run_oracle_respawn

    return [
        run_oracle_respawn(
            env, policy, config, seed=s, max_steps=env.spec.max_steps, delay_steps=ORACLE_DELAY_STEPS
        )[0]
        for s in seeds
    ]


def _shipped_suite(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    """`_shipped` plus the model's detector suite and recovery DB, on tuning seeds only."""
    from rewind.conformal import Calibration
    from rewind.templates import CheckpointDB

    _tuning_seeds(args)
    console, task, pdir, policy = _shipped(args)
    cal = Calibration.load(pdir / "calibration" / "detectors.json")
    return console, task, policy, cal, CheckpointDB.load(pdir / "recovery_db")


def targets(args: argparse.Namespace) -> dict[str, object]:
    from rewind.eval.records import RolloutSet, make_env_for, rollouts
    from rewind.eval.success import run_safeguarded
    from rewind.safeguard import RespawnTarget, SafeguardConfig, SafeguardSession
    from rewind.scene import scene_points

    console, task, policy, cal, db = _shipped_suite(args)
    seeds = _tuning_seeds(args)
    by_pert = _by_paper_perturbation(task, seeds)
    out: dict[str, object] = {
        "seeds": [seeds[0], seeds[-1]],
        "detectors": list(cal.detectors.names) if cal.detectors is not None else ["tide"],
        "perturbations": {},
    }
    if any(t in SCENE_TARGETS for t in args.targets):
        out["scene_match_m"] = args.scene_match_m
    for pert, ss in by_pert.items():
        plain = rollouts(policy, task, RolloutSet(args.work, policy.spec.digest, pert, "tune"), ss)
        row: dict[str, object] = {"seeds": ss, "plain": sum(r.meta.success for r in plain)}
        env = make_env_for(task, policy, pert)
        try:
            for target in args.targets:
                if target == "oracle":  # the recovery alone: a start-pose respawn 5 steps after the fire
                    hits = _oracle_hits(env, policy, SafeguardConfig(), ss)
                    row[target] = {
                        "success": sum(hits),
                        "delay_steps": ORACLE_DELAY_STEPS,
                        "succeeded": [s for s, ok in zip(ss, hits, strict=True) if ok],
                    }
                    console.print(
                        f"{args.model} {pert} oracle: {row[target]} (plain {row['plain']}/{len(ss)})"
                    )
                    continue
                scene = None
                if target in SCENE_TARGETS:
                    config = SafeguardConfig(
                        respawn_target=RespawnTarget.LADDER, scene_match_m=args.scene_match_m
                    )
                    scene = scene_points(env.spec.env_state_names, SCENE_TARGETS[target])
                else:
                    config = SafeguardConfig(respawn_target=target)
                session = SafeguardSession(config, cal, db)
                eps = [
                    run_safeguarded(env, policy, session, seed=s, max_steps=env.spec.max_steps, scene=scene)
                    for s in ss
                ]
                row[target] = {
                    "success": sum(e.success for e in eps),
                    "first_targets": sorted({e.respawn_targets[0] for e in eps if e.respawn_targets}),
                    "succeeded": [e.seed for e in eps if e.success],
                }
                console.print(f"{args.model} {pert} {target}: {row[target]} (plain {row['plain']}/{len(ss)})")
        finally:
            env.close()
        out["perturbations"][pert] = row  # type: ignore[index]
    return out


def trace(args: argparse.Namespace) -> dict[str, object]:
    """Per episode of one paper-protocol perturbation: what the detectors saw when it fired."""
    import math

    from rewind.eval.records import make_env_for
    from rewind.eval.success import run_safeguarded
    from rewind.safeguard import Decision, SafeguardConfig, SafeguardSession
    from rewind.sim.perturbations import suite_perturbation

    console, task, policy, cal, db = _shipped_suite(args)
    seeds = range(args.first_seed, args.first_seed + args.episodes)
    pert = args.perturbation or suite_perturbation(task, "paper", args.first_seed)
    ss = [s for s in seeds if suite_perturbation(task, "paper", s) == pert]
    if not ss:
        raise SystemExit(f"no seed among {seeds[0]}..{seeds[-1]} has the paper perturbation {pert!r}")
    session = SafeguardSession(SafeguardConfig(), cal, db)
    seen: list[Decision] = []
    step = session.step

    def recording_step(*a: Any, **k: Any) -> Decision:
        d = step(*a, **k)
        seen.append(d)
        return d

    session.step = recording_step  # type: ignore[method-assign]
    env = make_env_for(task, policy, pert)
    episodes = []
    try:
        for s in ss:
            seen.clear()
            e = run_safeguarded(env, policy, session, seed=s, max_steps=env.spec.max_steps)
            p = e.perturbation_step
            row: dict[str, object] = {"seed": s, "success": e.success, "fired_at": p}
            if p is not None:
                after = seen[p:]
                first = next((i for i, d in enumerate(after) if d.failing), None)
                row |= {
                    "gate_open": [bool(d.steady) for d in after[:15]],
                    "change": [None if math.isnan(d.change) else round(d.change, 4) for d in after[:8]],
                    "first_alarm_steps": first,
                    "first_alarm_by": after[first].detector if first is not None else "",
                }
            episodes.append(row)
            console.print(row)
    finally:
        env.close()
    thresholds = {e.detector.value: e.threshold for e in cal.detectors.entries} if cal.detectors else {}
    return {"perturbation": pert, "thresholds": thresholds, "episodes": episodes}


def scene_jump(args: argparse.Namespace) -> dict[str, object]:
    from rewind.ensembler import TemporalEnsembler
    from rewind.eval.records import make_env_for
    from rewind.scene import scene_points
    from rewind.sim.perturbations import suite_perturbation

    seeds = _tuning_seeds(args)
    console, task, _pdir, policy = _shipped(args)
    spec = policy.spec

    def episode(pert: str | None, seed: int) -> tuple[bool, npt.NDArray[np.float64], int | None]:
        env = make_env_for(task, policy, pert)
        try:
            scene = scene_points(env.spec.env_state_names, "world")
            agg = TemporalEnsembler(spec.chunk_size, spec.action_size)
            policy.reset()
            obs = env.reset(seed)
            points, fired, success = [scene(obs)], None, False
            for _ in range(env.spec.max_steps):
                chunk, _ = policy.predict_chunk(obs)
                obs, _, terminated, truncated, info = env.step(agg.update(chunk).astype(np.float32))
                points.append(scene(obs))
                success = bool(getattr(info, "success", False))
                if fired is None:
                    fired = getattr(info, "perturbed_at_step", None)
                if terminated or truncated:
                    break
        finally:
            env.close()
        p = np.asarray(points, dtype=np.float64).reshape(len(points), -1, 3)
        return success, np.linalg.norm(np.diff(p, axis=0), axis=2).max(axis=1), fired

    quiet = []
    for s in seeds:
        ok, move, _ = episode(None, s)
        if ok:
            quiet.append(round(float(move[5:].max()), 5))
    disturbed: list[dict[str, Any]] = []
    for s in seeds:
        pert = suite_perturbation(task, "paper", s)
        _, move, fired = episode(pert, s)
        if fired is not None:  # move[i]: from step i to i + 1; the fire lands between fired - 1 and fired
            disturbed.append({"seed": s, "perturbation": pert,
                              "move_m": round(float(move[max(0, fired - 1) : fired + 1].max()), 5)})  # fmt: skip
    out: dict[str, object] = {
        "seeds": [seeds[0], seeds[-1]],
        "successes_largest_move_m": quiet,
        "disturbances": disturbed,
    }
    if quiet and disturbed:
        console.print(
            f"{args.model}: successes' largest one-step move {min(quiet):.4f}-{max(quiet):.4f} m; "
            f"disturbances {min(d['move_m'] for d in disturbed):.4f}-{max(d['move_m'] for d in disturbed):.4f} m"
        )
    return out


SETTLE_S = 1 / 3  # oracle_settle's respawn_settle_s: 10 steps at 30 Hz


def oracle_settle(args: argparse.Namespace) -> dict[str, object]:
    from rewind.eval.records import make_env_for
    from rewind.safeguard import SafeguardConfig

    seeds = _tuning_seeds(args)
    console, task, _pdir, policy = _shipped(args)
    by_pert = _by_paper_perturbation(task, seeds)
    config = SafeguardConfig(control_hz=policy.spec.control_hz, respawn_settle_s=SETTLE_S)
    out: dict[str, object] = {
        "seeds": [seeds[0], seeds[-1]], "delay_steps": ORACLE_DELAY_STEPS, "respawn_settle_s": SETTLE_S,
        "settle_steps": config.settle_steps, "perturbations": {},
    }  # fmt: skip
    for pert, ss in by_pert.items():
        env = make_env_for(task, policy, pert)
        try:
            hits = _oracle_hits(env, policy, config, ss)
        finally:
            env.close()
        out["perturbations"][pert] = {  # type: ignore[index]
            "seeds": ss, "success": sum(hits), "succeeded": [s for s, ok in zip(ss, hits, strict=True) if ok],
        }  # fmt: skip
        console.print(f"{args.model} {pert} oracle, settled: {sum(hits)} of {len(ss)}")
    return out


def oracle_time(args: argparse.Namespace) -> dict[str, object]:
    from rewind.eval.records import RolloutSet, make_env_for, rollouts
    from rewind.safeguard import SafeguardConfig
    from rewind.sim.tasks import TASK_TYPES

    seeds = _tuning_seeds(args)
    console, task, _pdir, policy = _shipped(args)
    by_pert = _by_paper_perturbation(task, seeds)
    task_type = TASK_TYPES[task]
    base_limit = task_type.max_steps
    out: dict[str, object] = {"seeds": [seeds[0], seeds[-1]], "step_limit": base_limit, "delay_steps": ORACLE_DELAY_STEPS,
                              "perturbations": {}}  # fmt: skip
    fresh = {
        r.meta.seed: r.meta.success
        for r in rollouts(policy, task, RolloutSet(args.work, policy.spec.digest, None, "tune"), seeds)
    }
    for pert, ss in by_pert.items():
        row: dict[str, object] = {"seeds": ss, "plain_unperturbed": sum(fresh[s] for s in ss)}
        for name, factor in (("as_evaluated", 1), ("twice_the_limit", 2)):
            task_type.max_steps = base_limit * factor
            env = make_env_for(task, policy, pert)
            try:
                hits = _oracle_hits(env, policy, SafeguardConfig(), ss)
            finally:
                env.close()
                task_type.max_steps = base_limit
            row[name] = {"success": sum(hits), "succeeded": [s for s, ok in zip(ss, hits, strict=True) if ok]}
            console.print(f"{args.model} {pert} oracle, {name}: {sum(hits)} of {len(ss)}")
        out["perturbations"][pert] = row  # type: ignore[index]
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "part",
        choices=(
            "retry",
            "gate",
            "modes",
            "targets",
            "oracle",
            "oracle_time",
            "oracle_settle",
            "scene_jump",
            "trace",
        ),
    )
    p.add_argument("--model", default="pick_place/act", help="<task>/<name> under rewind/artifacts")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--latent-scale", type=float, default=1.0, help="retry: std of the redrawn latent")
    p.add_argument("--calibration-episodes", type=int, default=60, help="gate: calibration successes")
    p.add_argument("--widths", type=int, nargs="+", default=[2, 4, 6, 10, 15], help="gate: widths (steps)")
    p.add_argument("--n-execute", type=int, nargs="+", default=[10, 25], help="modes: steps per chunk")
    p.add_argument(
        "--targets",
        nargs="+",
        default=["start", "ladder"],
        help="targets: respawn targets to compare (oracle: a start-pose respawn 5 steps after the perturbation, no detector)",
    )
    p.add_argument(
        "--scene-match-m", type=float, default=0.035,
        help="targets scene/scene_world: the scene tolerance (m; default half the gripper's 7 cm stroke)",
    )  # fmt: skip
    p.add_argument("--first-seed", type=int, default=TUNE_SEEDS, help="targets: the first tuning seed")
    p.add_argument(
        "--perturbation", default=None, help="trace: the paper perturbation (default: the first seed's)"
    )
    p.add_argument("--work", type=Path, default=Path("runs/eval"))
    p.add_argument("--out", type=Path, default=Path("results/rescue_limits.json"))
    args = p.parse_args(argv)
    if args.part == "oracle":  # targets' start pose beside the oracle, kept under its own key
        args.targets = ["start", "oracle"]
    parts = {
        "retry": retry,
        "gate": gate,
        "modes": modes,
        "targets": targets,
        "oracle": targets,
        "oracle_time": oracle_time,
        "oracle_settle": oracle_settle,
        "scene_jump": scene_jump,
        "trace": trace,
    }
    result = parts[args.part](args)
    doc = json.loads(args.out.read_text()) if args.out.exists() else {}
    doc.setdefault(args.model, {})[args.part] = result
    args.out.write_text(json.dumps(dict(sorted(doc.items())), indent=2, allow_nan=False) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
