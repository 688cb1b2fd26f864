"""``rewind demos``: scripted-expert demonstrations written as a LeRobot v3.0 dataset."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

log = logging.getLogger(__name__)


def _image_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH such as 96x128, got {text!r}") from e
    if h <= 0 or w <= 0:
        raise argparse.ArgumentTypeError("image size must be positive")
    return h, w


def _video_codec(choice: str | None, *, cameras: bool, image_size: tuple[int, int]) -> str | None:
    """The codec for ``--video`` (None without it); one-line errors before anything is recorded."""
    if choice is None:
        return None
    if not cameras:
        raise SystemExit("--video records the cameras: drop --no-cameras")
    if image_size[0] % 2 or image_size[1] % 2:
        raise SystemExit(f"--video needs an even --image-size (yuv420p), got {image_size[0]}x{image_size[1]}")
    try:
        import av
    except ImportError:
        raise SystemExit("--video needs PyAV: pip install 'av>=12' (or the rewind-il[sim] extra)") from None
    candidates = ("libx264", "mpeg4") if choice == "auto" else (choice,)
    for name in candidates:
        try:
            av.codec.Codec(name, "w")
        except Exception:  # PyAV raises several types for an unknown codec
            continue
        return name
    raise SystemExit(f"--video: codec {choice!r} is not available in this PyAV build")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from rewind.sim.env import TASKS

    parser.add_argument("--task", required=True, choices=TASKS)
    parser.add_argument("--episodes", type=int, default=50, help="successful episodes to record")
    parser.add_argument("--out", type=Path, required=True, help="dataset directory to create")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode; then +1 per attempt")
    parser.add_argument(
        "--cameras", action=argparse.BooleanOptionalAction, default=True, help="record camera images"
    )
    parser.add_argument("--image-size", type=_image_size, default=(96, 128), help="HEIGHTxWIDTH")
    parser.add_argument("--perturbation", default=None, help="record recoveries from this disturbance")
    parser.add_argument(
        "--keep-failures", action="store_true", help="also store episodes the expert failed (success=False)"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    parser.add_argument(
        "--video",
        nargs="?",
        const="auto",
        default=None,
        metavar="CODEC",
        help="store cameras as mp4 video features (lossy, as LeRobot records) instead of PNG frames; "
        "CODEC e.g. libx264, mpeg4, libsvtav1 (default: libx264 where PyAV has it, else mpeg4)",
    )


def run(args: argparse.Namespace) -> int:
    from rewind.data.lerobot import DatasetFeatures, EpisodeMetadata, LeRobotWriter
    from rewind.sim.env import make_env
    from rewind.sim.rollout import record_episode

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.episodes <= 0:
        raise SystemExit("--episodes must be positive")
    codec = _video_codec(args.video, cameras=args.cameras, image_size=args.image_size)
    env = make_env(
        args.task, cameras=args.cameras, image_size=args.image_size, perturbation=args.perturbation
    )
    spec = env.spec
    features = DatasetFeatures(
        state_names=spec.state_names,
        action_names=spec.action_names,
        env_state_names=spec.env_state_names,
        cameras={c.name: (c.height, c.width) for c in spec.cameras},
    )
    if not args.overwrite and args.out.exists() and (not args.out.is_dir() or any(args.out.iterdir())):
        raise SystemExit(f"{args.out}: exists and is not empty; pass --overwrite to replace it")
    # A bounded number of attempts, so a broken expert fails loudly instead of looping forever.
    max_attempts = 2 * args.episodes + 20
    attempts = failures = 0
    try:
        with (
            LeRobotWriter(
                args.out,
                fps=spec.control_hz,
                robot_type=spec.robot_type,
                features=features,
                overwrite=args.overwrite,
                video_codec=codec,
            ) as writer,
            Progress(
                TextColumn(f"[bold]{args.task}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("failed {task.fields[failed]}"),
                TimeElapsedColumn(),
            ) as progress,
        ):
            bar = progress.add_task("demos", total=args.episodes, failed=0)
            while writer.num_episodes < args.episodes:
                if attempts >= max_attempts:
                    log.error("expert failed %d of %d attempts; giving up", failures, attempts)
                    raise RuntimeError(
                        f"only {writer.num_episodes} successful episodes in {attempts} attempts"
                    )
                seed = args.seed + attempts
                attempts += 1
                rollout = record_episode(env, seed, index=writer.num_episodes)
                if not rollout.episode.success:
                    failures += 1
                    log.warning("seed %d: expert failed after %d steps", seed, rollout.episode.length)
                    progress.update(bar, failed=failures)
                    if not args.keep_failures:
                        continue
                writer.add_episode(
                    rollout.episode,
                    EpisodeMetadata(
                        seed=seed,
                        perturbation=rollout.perturbation,
                        perturbed_at_step=rollout.perturbed_at_step,
                    ),
                )
                progress.update(bar, completed=writer.num_episodes)
    finally:
        env.close()
    log.info(
        "wrote %d episodes (%d attempts, %d expert failures) to %s",
        args.episodes,
        attempts,
        failures,
        args.out,
    )
    return 0
