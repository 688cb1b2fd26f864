"""``rewind train``: train ACT (CVAE) or ACT-FM on a LeRobot v3 dataset.

    rewind train --dataset data/pick_place --policy act --out models/pick_place/act

Shows a progress bar, writes periodic checkpoints and a resumable training state into
``--out`` (layout: `rewind.policies.training`), validates on held-out episodes, and optionally
rolls the policy out in sim every ``--eval-every`` steps. The defaults are CPU-feasible
(d_model 128, chunk 50, batch 8, lr 1e-4, 2 threads); ``--gpu-reference`` switches to the ACT
paper's scale (d_model 512, FFN 3200, chunk 100, ResNet18 with cameras, lr 1e-5).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console

from rewind.commands.options import sim_task

if TYPE_CHECKING:
    from rewind.policies.act_policy import ACTPolicy
    from rewind.policies.training import Evaluator

log = logging.getLogger(__name__)

POLICIES = {"act": "act_cvae", "act_fm": "act_flow"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, type=Path, help="LeRobot v3 dataset directory")
    parser.add_argument(
        "--policy", choices=sorted(POLICIES), default="act", help="act (CVAE) or act_fm (flow)"
    )
    parser.add_argument("--out", required=True, type=Path, help="run directory; the final policy lands here")
    parser.add_argument("--policy-id", default=None, help="default: the last two parts of --out")
    parser.add_argument(
        "--task", type=sim_task, default=None, help="sim task for --eval-every and names (default: dataset's)"
    )
    parser.add_argument("--cameras", default="none", help="'none', 'all' or comma-separated camera names")
    parser.add_argument(
        "--environment-state",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="read privileged object state (default: on without cameras, off with cameras)",
    )
    parser.add_argument(
        "--action-names-map",
        default=None,
        help="where each action's joint sits in observation.state when names differ: "
        "'ACTION=STATE,...' (the rest by name) or 'positional' (action i = state i)",
    )
    parser.add_argument("--backbone", choices=("small_cnn", "resnet18"), default="small_cnn")
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--chunk-size", type=int, default=50)
    parser.add_argument("--d-model", type=int, default=128)
    parser.add_argument("--dim-feedforward", type=int, default=512)
    parser.add_argument("--n-encoder-layers", type=int, default=4)
    parser.add_argument("--kl-weight", type=float, default=10.0)
    parser.add_argument("--flow-steps", type=int, default=10)
    parser.add_argument("--flow-noise-seed", type=int, default=0)
    parser.add_argument("--dropout", type=float, default=0.1)
    parser.add_argument(
        "--image-shift",
        type=int,
        default=0,
        help="random-shift augmentation of camera images by up to N pixels (DrQ); 0: off",
    )
    parser.add_argument("--val-fraction", type=float, default=0.1)
    parser.add_argument("--checkpoint-every", type=int, default=1000)
    parser.add_argument("--log-every", type=int, default=100)
    parser.add_argument(
        "--eval-every", type=int, default=0, help="closed-loop sim evaluation period (0 = off)"
    )
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--export-dtype", choices=("float32", "float16"), default="float32")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--gpu-reference", action="store_true", help="the ACT paper's GPU-scale settings")


def run(args: argparse.Namespace) -> int:
    from rewind.policies.base import PolicyKind
    from rewind.policies.configuration_act import ACTConfig, Backbone
    from rewind.policies.datasets import load_training_data, parse_action_names_map
    from rewind.policies.training import STATE_DIR, TrainConfig, train_policy

    if not args.resume and (args.out / STATE_DIR).exists():
        raise SystemExit(
            f"{args.out}: already holds a training run; pass --resume to continue it or choose another --out"
        )
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    # A bad dataset or map raises ValueError/OSError naming the file: `rewind.cli` makes it one line.
    data = load_training_data(
        args.dataset,
        cameras=args.cameras,
        task=args.task,
        action_names_map=parse_action_names_map(args.action_names_map),
    )
    use_env = args.environment_state if args.environment_state is not None else not data.cameras
    if use_env and data.environment_state_dim == 0:
        raise SystemExit(
            f"{args.dataset}: no observation.environment_state (train with cameras or --no-environment-state)"
        )
    cams = data.cameras
    cfg = ACTConfig(
        kind=PolicyKind(POLICIES[args.policy]),
        state_dim=len(data.metadata.state_names),
        action_dim=len(data.metadata.action_names),
        environment_state_dim=data.environment_state_dim if use_env else 0,
        cameras=cams,
        backbone=Backbone(args.backbone) if cams else Backbone.NONE,
        chunk_size=args.chunk_size,
        d_model=args.d_model,
        dim_feedforward=args.dim_feedforward,
        n_encoder_layers=args.n_encoder_layers,
        dropout=args.dropout,
        kl_weight=args.kl_weight,
        flow_steps=args.flow_steps,
        flow_noise_seed=args.flow_noise_seed,
    )
    lr = args.lr
    if args.gpu_reference:
        cfg = cfg.gpu_reference()
        lr = 1e-5
    tc = TrainConfig(
        steps=args.steps,
        batch_size=args.batch_size,
        lr=lr,
        lr_backbone=lr,
        seed=args.seed,
        val_fraction=args.val_fraction,
        checkpoint_every=args.checkpoint_every,
        log_every=args.log_every,
        eval_every=args.eval_every,
        num_threads=args.threads,
        export_dtype=args.export_dtype,
        image_shift=args.image_shift,
    )
    policy_id = args.policy_id or "/".join(args.out.resolve().parts[-2:])
    evaluator = None
    if args.eval_every:
        task = data.task or _sim_task_of(data.episodes[0].task)
        if task is None:
            raise SystemExit("--eval-every needs --task (the dataset's task is not one of the sim's)")
        evaluator = _sim_evaluator(task, args.eval_episodes)
    result = train_policy(
        data.episodes,
        cfg,
        data.metadata,
        tc,
        args.out,
        policy_id=policy_id,
        resume=args.resume,
        evaluator=evaluator,
        device=args.device,
        provenance={"dataset": str(args.dataset), "task": data.task or ""},
    )
    Console().print(
        f"trained {policy_id}: {result.steps} steps in {result.train_minutes:.1f} min, "
        f"train loss {result.final_train_loss:.4f}, val loss {result.final_val_loss}, "
        f"{result.params} params, digest {result.digest[:12]}"
    )
    return 0


def _sim_task_of(description: str) -> str | None:
    """The sim task whose instruction a dataset recorded (LeRobot stores the instruction text)."""
    from rewind.sim.env import TASK_TYPES

    return next((name for name, cls in TASK_TYPES.items() if cls.description == description), None)


def _sim_evaluator(task: str, episodes: int) -> Evaluator:
    from rewind.policies.rollout import run_episode
    from rewind.sim.env import make_env

    def evaluate(policy: ACTPolicy) -> float:
        cams = policy.spec.cameras
        size = (cams[0].height, cams[0].width) if cams else (96, 128)
        with make_env(task, cameras=bool(cams), image_size=size) as env:
            wins = 0
            for i in range(episodes):
                rec = run_episode(
                    env, policy, seed=200_000 + i, episode_index=i, task=task, max_steps=env.spec.max_steps
                )
                wins += rec.meta.success
        return wins / episodes

    return evaluate
