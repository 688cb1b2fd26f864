"""``python -m clients.sim``: run sim episodes against a safeguard service.

Real-time pacing at the task's control rate by default (``--as-fast-as-possible`` for
evaluation); a live status line per step; per-episode records and a summary under ``--out``.
When the first session opens, the task's observation is checked against the policy the session
steps (the cameras are rendered at the policy's size); a mismatch ends the run with one line and
exit status 2. ``--record DIR`` (with ``--monitor``) writes each episode as a rollout record that
``rewind calibrate`` reads, unlabelled (``rewind label``) unless ``--label-sim`` labels it with the
sim's own success check.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import grpc
from rich.console import Console
from rich.live import Live
from rich.table import Table

from clients.recording import (
    DatasetBuffer,
    EpisodeBuffer,
    RecordedPolicy,
    finish_dataset,
    next_episode_index,
    save_episode,
)
from clients.sim.link import LinkError, SafeguardLink, SessionRefs
from clients.sim.runner import EpisodeRecord, RunOptions, policy_mismatch, run_episode
from rewind.api.v1 import inference_service_pb2 as inf_pb2
from rewind.api.v1 import types_pb2
from rewind.model_settings import ModelSettings
from rewind.scene import scene_points
from rewind.sim import TASKS, TaskEnv, TaskSpec, make_env

if TYPE_CHECKING:
    from rewind.data.lerobot import LeRobotWriter

_KIND_NAMES = {1: "act", 2: "RESPAWN", 3: "HOLD"}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m clients.sim", description=__doc__.splitlines()[0] if __doc__ else ""
    )
    p.add_argument("--safeguard", default=os.environ.get("REWIND_SAFEGUARD_TARGET", "127.0.0.1:50052"))
    p.add_argument(
        "--token-env", default="REWIND_TOKEN", help="environment variable holding the bearer token"
    )
    p.add_argument("--task", default="pick_place", choices=TASKS)
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--seed", type=int, default=1000, help="seed of the first episode (then +1 each)")
    p.add_argument("--perturbation", default=None, help="a perturbation of the task (see rewind.sim)")
    p.add_argument("--monitor", action="store_true", help="only watch: the safeguard never respawns")
    p.add_argument("--robot-id", default="sim-0")
    p.add_argument("--policy-id", default="")
    p.add_argument("--checkpoint-db", default="")
    p.add_argument("--calibration", default="")
    p.add_argument("--cameras", action="store_true", help="render and send camera images")
    p.add_argument("--deadline-ms", type=int, default=30)
    p.add_argument(
        "--settings", type=Path, default=None, metavar="JSON",
        help="a model's safeguard settings (its safeguard.json): the session's config overrides, and "
        "the scene each step passes when the file names a scene frame",
    )  # fmt: skip
    p.add_argument("--as-fast-as-possible", action="store_true", help="no real-time pacing")
    p.add_argument(
        "--out", type=Path, default=None, help="directory for per-episode records and summary.json"
    )
    p.add_argument("--max-steps", type=int, default=None, help="end each episode after this many steps")
    p.add_argument(
        "--record", type=Path, default=None, metavar="DIR", help="--monitor: record the episodes into DIR"
    )
    p.add_argument(
        "--label-sim", action="store_true", help="--record: label each episode with the sim's success check"
    )
    p.add_argument(
        "--dataset",
        type=Path,
        default=None,
        metavar="DIR",
        help="--monitor: also write the episodes as a LeRobot v3 dataset (a new directory)",
    )
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error")
    return p


def _status(record: EpisodeRecord, episode: int, total: int) -> Table:
    t = Table(show_header=True, header_style="bold")
    for col in ("episode", "step", "decision", "tide", "threshold", "alarms", "respawns", "phase"):
        t.add_column(col)
    kind = _KIND_NAMES.get(record.kinds[-1], "?") if record.kinds else "-"
    tide = record.tide[-1] if record.tide else float("nan")
    thr = record.threshold[-1] if record.threshold else float("nan")
    t.add_row(
        f"{episode + 1}/{total}",
        str(record.steps),
        kind,
        f"{tide:.4g}",
        f"{thr:.4g}",
        str(record.alarms),
        str(record.respawns),
        str(record.phases[-1] if record.phases else "-"),
    )
    return t


def _dataset_writer(root: Path, spec: TaskSpec, cameras: Sequence[inf_pb2.CameraSpec]) -> LeRobotWriter:
    """A LeRobot v3 writer for the episodes: the task's state and action names, the policy's cameras."""
    from rewind.data.lerobot import DatasetFeatures, LeRobotWriter  # only with --dataset: pyarrow

    features = DatasetFeatures(
        state_names=spec.state_names,
        action_names=spec.action_names,
        env_state_names=spec.env_state_names,
        cameras={c.name: (c.height, c.width) for c in cameras},
    )
    return LeRobotWriter(root, fps=spec.control_hz, robot_type=spec.robot_type, features=features)


def _fail(message: str) -> int:
    """One line on stderr (whatever --quiet says) and exit status 2."""
    sys.stderr.write(message + "\n")
    return 2


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return _run(args)
    except (LinkError, ValueError, OSError) as exc:  # the service, the task options, --out
        if args.debug:
            raise
        sys.stderr.write(f"python -m clients.sim: error: {' '.join(str(exc).splitlines())}\n")
        return 2


def _run(args: argparse.Namespace) -> int:
    console = Console(stderr=True, quiet=args.quiet)
    if args.record is not None and not args.monitor:
        return _fail("--record records the plain policy for calibration: add --monitor")
    if args.dataset is not None and not args.monitor:
        return _fail("--dataset records the plain policy: add --monitor")
    if args.dataset is not None and args.dataset.exists() and any(args.dataset.iterdir()):
        return _fail(f"--dataset {args.dataset} exists and is not empty: a dataset is written whole")
    if args.label_sim and args.record is None and args.dataset is None:
        return _fail("--label-sim labels recorded episodes: it needs --record DIR or --dataset DIR")
    link = SafeguardLink(
        args.safeguard,
        token=os.environ.get(args.token_env) or None,
        include_prediction=args.record is not None,
    )
    settings = None
    if args.settings is not None:
        try:
            settings = ModelSettings.load(args.settings)
        except ValueError as exc:
            return _fail(str(exc))
    refs = SessionRefs(
        robot_id=args.robot_id,
        policy_id=args.policy_id,
        checkpoint_db=args.checkpoint_db,
        calibration=args.calibration,
        guard=not args.monitor,
        config_overrides=tuple(settings.overrides.items()) if settings is not None else (),
    )
    options = RunOptions(
        realtime=not args.as_fast_as_possible, deadline_ms=args.deadline_ms, max_steps=args.max_steps
    )
    summaries = []
    env: TaskEnv | None = None
    writer: LeRobotWriter | None = None
    try:
        try:
            opened = link.open(refs)
        except grpc.RpcError as err:
            return _fail(f"OpenSession failed: {err.code().name}: {err.details()}")
        if opened.policy is None:
            link.close()
            return _fail("the safeguard did not say which policy the session steps: cannot check the task")
        policy = opened.policy
        cams = policy.observation_spec.cameras
        sizes = {(c.height, c.width) for c in cams}
        if len(sizes) > 1:
            link.close()
            return _fail(
                f"the policy reads cameras of different sizes {sorted(sizes)}; the sim renders one size"
            )
        image_size = sizes.pop() if sizes else (96, 128)
        env = make_env(
            args.task,
            cameras=args.cameras or bool(cams),
            image_size=image_size,
            perturbation=args.perturbation,
        )
        problems = policy_mismatch(env.spec, policy)
        if problems:
            link.close()
            return _fail(
                f"task {args.task!r} does not match policy {policy.policy_id} ({policy.digest[:12]}): "
                + "; ".join(problems)
            )
        options = dataclasses.replace(options, cameras=tuple(c.name for c in cams))
        if settings is not None:
            try:
                settings.check_policy(opened.policy_digest)
            except ValueError as exc:
                link.close()
                return _fail(f"--settings: {exc}")
        # The scene each step passes: in the settings' frame (the ladder's scene match) and in
        # the frame the session's scene detector reads (the safeguard says which); one frame.
        frame = settings.scene_frame if settings is not None else None
        if opened.scene_frame and frame is not None and frame != opened.scene_frame:
            link.close()
            return _fail(
                f"--settings: scene frame {frame!r}, but the session's calibration scores scenes in "
                f"{opened.scene_frame!r}"
            )
        frame = frame or opened.scene_frame or None
        if frame is not None:
            try:
                scene = scene_points(env.spec.env_state_names, frame)
            except ValueError as exc:
                link.close()
                return _fail(f"scene frame {frame!r}: {exc}")
            options = dataclasses.replace(options, scene=scene)
        recorded = RecordedPolicy(
            policy_id=policy.policy_id, digest=policy.digest, chunk_size=policy.chunk_size,
            action_dim=policy.action_dim, feature_dim=policy.feature_dim, control_hz=policy.control_hz,
        )  # fmt: skip
        first_index = next_episode_index(args.record) if args.record is not None else 0
        with Live(console=console, refresh_per_second=8, transient=True) as live:
            for ep in range(args.episodes):
                seed = args.seed + ep
                if ep > 0:
                    link.open(refs)

                def show(rec: EpisodeRecord, _d: types_pb2.Decision | None, ep: int = ep) -> None:
                    if rec.steps % 5 == 0:
                        live.update(_status(rec, ep, args.episodes))

                buffer = EpisodeBuffer(recorded) if args.record is not None else None
                frames = DatasetBuffer(tuple(c.name for c in cams)) if args.dataset is not None else None
                try:
                    record = run_episode(
                        env, link, seed, guard=refs.guard, options=options, on_step=show, recorder=buffer,
                        dataset=frames,
                    )  # fmt: skip
                finally:
                    link.close()
                label = record.success if args.label_sim else None
                if frames is not None:
                    if writer is None:
                        writer = _dataset_writer(args.dataset, env.spec, cams)
                    from rewind.data.lerobot import EpisodeMetadata

                    writer.add_episode(
                        frames.episode(index=ep, task=env.spec.description, fps=float(env.spec.control_hz),
                                       success=label),
                        EpisodeMetadata(seed=seed),
                    )  # fmt: skip
                summary = record.summary()
                summaries.append(summary)
                if args.out is not None:
                    record.save(args.out, f"episode_{seed:06d}")
                if buffer is not None:
                    save_episode(
                        args.record, buffer, episode_index=first_index + ep, task=args.task, seed=seed,
                        success=label,
                    )  # fmt: skip
                console.print(
                    f"episode {ep + 1}/{args.episodes} seed={seed} success={record.success} "
                    f"steps={record.steps} alarms={record.alarms} respawns={record.respawns} holds={record.holds}"
                )
    except KeyboardInterrupt:
        console.print("interrupted")
        return 130
    finally:
        if writer is not None:
            finish_dataset(writer)  # the episodes so far make a whole dataset
        if env is not None:
            env.close()
        link.shutdown()
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "summary.json").write_text(
            json.dumps({"task": args.task, "episodes": summaries}, indent=2)
        )
    n_ok = sum(1 for s in summaries if s["success"])
    console.print(f"success {n_ok}/{len(summaries)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
