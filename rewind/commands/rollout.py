"""``rewind rollout``: run a plain policy (no safeguard) in sim, report success, record every step.

Records (chunk, feature, executed action, position, phase per step) go to ``--out`` in the
format of `rewind.policies.rollout`; they are the raw material for ``rewind calibrate``,
``rewind build-db`` and the evaluation tables. A ``summary.json`` there holds the success rate.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from rewind.commands.options import sim_task

log = logging.getLogger(__name__)

DEFAULT_SEED_START = 100_000  # far from the demonstration seeds, so rollouts are held out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", required=True, type=sim_task, help="sim task, e.g. pick_place")
    parser.add_argument("--policy", required=True, type=Path, help="policy checkpoint directory")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument(
        "--seed-start", type=int, default=DEFAULT_SEED_START, help="episode i uses seed start + i"
    )
    parser.add_argument("--mode", choices=("ensemble", "chunked"), default="ensemble")
    parser.add_argument(
        "--n-execute", type=int, default=None, help="chunked mode: actions per query (default K)"
    )
    parser.add_argument("--perturbation", default=None, help="a perturbation of the task (default: none)")
    parser.add_argument("--max-steps", type=int, default=None, help="default: the task's episode limit")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="directory for per-episode records (an earlier run's records there are replaced)",
    )
    parser.add_argument(
        "--results",
        type=Path,
        default=None,
        help='merge {"<task>/<policy>": {episodes, success_rate, params, train_steps, train_minutes}} into this JSON',
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")


def run(args: argparse.Namespace) -> int:
    import torch

    from rewind.policies import load_policy
    from rewind.policies.rollout import ExecutionMode, clear_rollouts, run_episode, write_rollout
    from rewind.sim.env import make_env

    if args.episodes < 1:
        raise SystemExit("--episodes must be >= 1")
    torch.set_num_threads(args.threads)
    policy = load_policy(args.policy, device=args.device)
    spec = policy.spec
    cams = spec.cameras
    image_size = (cams[0].height, cams[0].width) if cams else (96, 128)
    env = make_env(args.task, cameras=bool(cams), image_size=image_size, perturbation=args.perturbation)
    try:
        if (
            tuple(env.spec.state_names) != spec.state_names
            or tuple(env.spec.action_names) != spec.action_names
        ):
            raise SystemExit(
                f"policy {spec.policy_id} was not trained on task {args.task!r} (state/action names differ)"
            )
        if args.out is not None and (n_old := clear_rollouts(args.out)):
            log.info("%s: replaced %d records of an earlier run", args.out, n_old)
        mode = ExecutionMode(args.mode)
        n_execute = args.n_execute or (spec.chunk_size if mode is ExecutionMode.CHUNKED else 1)
        max_steps = args.max_steps or env.spec.max_steps
        successes = 0
        progress = Progress(
            TextColumn("[bold]rollout[/] {task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("success {task.fields[rate]}"),
            TimeElapsedColumn(),
        )
        with progress:
            bar = progress.add_task(f"{spec.policy_id} on {args.task}", total=args.episodes, rate="-")
            for i in range(args.episodes):
                record = run_episode(
                    env,
                    policy,
                    seed=args.seed_start + i,
                    episode_index=i,
                    task=args.task,
                    max_steps=max_steps,
                    mode=mode,
                    n_execute=n_execute,
                )
                successes += record.meta.success
                if args.out is not None:
                    write_rollout(args.out, record)
                progress.update(bar, advance=1, rate=f"{successes}/{i + 1}")
    finally:
        env.close()
    rate = successes / args.episodes
    summary = {
        "task": args.task,
        "policy_id": spec.policy_id,
        "policy_digest": spec.digest,
        "episodes": args.episodes,
        "successes": successes,
        "success_rate": rate,
        "mode": args.mode,
        "perturbation": args.perturbation,
        "seed_start": args.seed_start,
    }
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if args.results is not None:
        _merge_results(args.results, args.task, args.policy, spec.policy_id, args.episodes, rate)
    Console().print(f"{spec.policy_id} on {args.task}: success {successes}/{args.episodes} = {rate:.1%}")
    return 0


def _merge_results(
    path: Path, task: str, policy_dir: Path, policy_id: str, episodes: int, rate: float
) -> None:
    """One entry per policy; the key is the policy id (``<task>/<name>``), training facts from its manifest."""
    manifest = json.loads((policy_dir / "manifest.json").read_text())
    prov = manifest.get("provenance", {})
    results = json.loads(path.read_text()) if path.exists() else {}
    results[policy_id] = {
        "episodes": episodes,
        "success_rate": round(rate, 4),
        "params": prov.get("params"),
        "train_steps": prov.get("train_steps"),
        "train_minutes": prov.get("train_minutes"),
        "task": task,
        "digest": manifest.get("digest"),
        "weights_dtype": manifest.get("weights_dtype"),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(dict(sorted(results.items())), indent=2) + "\n")
