"""``rewind build-db``: demonstrations -> slot features through the policy's encoder -> `CheckpointDB`.

    rewind build-db --dataset data/pick_place --policy models/pick_place/act \
        --keyframes heuristic --out models/pick_place/act/checkpoint_db

Slot timestamps come from ``--keyframes``: ``heuristic`` (recorded phase transitions, else
gripper events; `rewind.keyframes.heuristic_slots`), ``recovery`` (every grasp's ``pre_grasp``
with the gripper still open, ``grasped`` and ``released``: the slots the product default respawns
to and tracks progress on; `rewind.keyframes.recovery_slots`), ``manual`` (an annotation file,
``--annotations``) or ``vlm`` (an OpenAI-compatible endpoint shown one camera's frames). The
feature at each slot frame is the policy's encoder feature (the same one the safeguard matches
online); templates are chosen per slot by the paper's KDE rule (`rewind.templates`). The DB pins
the policy digest. The annotations used are written next to it (``annotations.json``).

``--out <artifacts>/checkpoint-dbs/<name>`` (``checkpoint_db.json`` + ``checkpoint_db.safetensors``)
is then, as it is, the checkpoint DB ``<name>`` of a safeguard whose
``REWIND_SAFEGUARD_ARTIFACTS_DIR`` is ``<artifacts>``, and what
``rewind push checkpoint-db <name> <dir>`` uploads to the admin.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.progress import track

if TYPE_CHECKING:
    from rewind.data.lerobot import FeatureInfo
    from rewind.policies.base import PolicySpec


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, type=Path, help="LeRobot v3 dataset of demonstrations")
    parser.add_argument("--policy", required=True, type=Path, help="policy checkpoint directory")
    parser.add_argument(
        "--keyframes", choices=("heuristic", "recovery", "manual", "vlm"), default="heuristic"
    )
    parser.add_argument("--annotations", type=Path, default=None, help="manual: the annotation JSON file")
    parser.add_argument("--slots", default="grasped,placed", help="comma-separated slot names, in task order")
    parser.add_argument("--gripper-dim", type=int, default=6, help="heuristic: action index of the gripper")
    parser.add_argument(
        "--gripper-dims",
        default=None,
        help="recovery: comma-separated action indices of the grippers (default: index 6 of every 7-dim arm)",
    )
    parser.add_argument(
        "--lead-frames", type=int, default=15, help="recovery: frames before a grasp closes for pre_grasp"
    )
    parser.add_argument(
        "--mode", choices=("kde", "mean"), default="kde", help="template rule (mean = ablation)"
    )
    parser.add_argument("--vlm-url", default=None)
    parser.add_argument("--vlm-model", default=None)
    parser.add_argument("--vlm-camera", default=None, help="vlm: camera whose frames are shown")
    parser.add_argument("--vlm-api-key-file", type=Path, default=None)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", required=True, type=Path, help="directory for the checkpoint DB")


def run(args: argparse.Namespace) -> int:
    import torch

    from rewind.data.lerobot import read_dataset
    from rewind.keyframes import SlotAnnotations, VlmKeyframeClient, heuristic_annotations, load_annotations
    from rewind.policies import load_policy
    from rewind.policies.features import frame_features
    from rewind.templates import build_checkpoint_db

    torch.set_num_threads(args.threads)
    slot_names = tuple(s.strip() for s in args.slots.split(",") if s.strip())
    policy = load_policy(args.policy)
    spec = policy.spec
    ds = read_dataset(args.dataset)
    _check_names(args.dataset, ds.info.features, spec)
    episodes = [ds.episode(i) for i in range(ds.num_episodes)]
    console = Console()
    if args.keyframes == "manual":
        if args.annotations is None:
            raise SystemExit("--keyframes manual needs --annotations FILE")
        ann = load_annotations(args.annotations)
    elif args.keyframes == "heuristic":
        ann, missing = heuristic_annotations(episodes, slot_names, gripper_dim=args.gripper_dim)
        if missing:
            console.print(f"heuristic found too few events in episodes {list(missing)}; left out")
    elif args.keyframes == "recovery":
        from rewind.keyframes import recovery_annotations
        from rewind.safeguard import piper_gripper_dims

        if args.gripper_dims is None:
            dims = piper_gripper_dims(spec.action_size)
        else:
            try:
                dims = tuple(int(p) for p in args.gripper_dims.split(",") if p.strip())
            except ValueError:
                raise SystemExit(f"--gripper-dims: not a list of integers: {args.gripper_dims!r}") from None
        if not dims:
            raise SystemExit("recovery keyframes need at least one gripper dimension (--gripper-dims)")
        try:
            ann, missing = recovery_annotations(episodes, dims, lead_frames=args.lead_frames)
        except ValueError as exc:
            raise SystemExit(str(exc)) from None
        if missing:
            console.print(
                f"{len(missing)} episodes with another gripper-event sequence left out: {list(missing)}"
            )
    else:
        if not (args.vlm_url and args.vlm_model and args.vlm_camera):
            raise SystemExit("--keyframes vlm needs --vlm-url, --vlm-model and --vlm-camera")
        key = args.vlm_api_key_file.read_text().strip() if args.vlm_api_key_file else ""
        client = VlmKeyframeClient(url=args.vlm_url, model=args.vlm_model, api_key=key)
        frames = {}
        for e in track(episodes, description="VLM keyframes"):
            if args.vlm_camera not in e.images:
                raise SystemExit(f"episode {e.index} has no camera {args.vlm_camera!r}")
            frames[e.index] = client.slots_for(e.images[args.vlm_camera], len(slot_names), task=e.task)
        ann = SlotAnnotations(slot_names, frames, "vlm")
    by_index = {e.index: e for e in episodes}
    features, ids = [], []
    for ep_index, slot_frames in track(sorted(ann.frames.items()), description="slot features"):
        found = by_index.get(ep_index)
        if found is None:
            raise SystemExit(f"annotations name episode {ep_index}, which the dataset does not have")
        e = found
        try:
            features.append(frame_features(policy, e, slot_frames))
        except ValueError as exc:
            raise SystemExit(str(exc)) from None
        ids.append(ep_index)
    if not features:
        raise SystemExit("no annotated episodes to build the database from")
    db = build_checkpoint_db(
        features, policy_digest=spec.digest, slot_names=ann.slot_names, episode_ids=ids, mode=args.mode
    )
    args.out.mkdir(parents=True, exist_ok=True)
    db.save(args.out)
    ann.save(args.out / "annotations.json")
    console.print(
        f"checkpoint DB: {db.n_slots} slots {list(db.slot_names)} from {len(ids)} episodes "
        f"({ann.source} keyframes), policy {spec.digest[:12]} -> {args.out}"
    )
    return 0


def _check_names(dataset: Path, features: Mapping[str, FeatureInfo], spec: PolicySpec) -> None:
    """The demonstrations must be in the policy's layout: same widths and, where named, same names."""
    for key, want in (("observation.state", spec.state_names), ("action", spec.action_names)):
        feat = features.get(key)
        if feat is None:
            raise SystemExit(f"--dataset {dataset} has no {key}")
        width = int(feat.shape[0]) if feat.shape else 0
        if width != len(want):
            raise SystemExit(f"--dataset {dataset}: {key} has {width} values, the policy reads {len(want)}")
        if feat.names is not None and tuple(feat.names) != want:
            raise SystemExit(
                f"--dataset {dataset}: {key} names {list(feat.names)} are not the policy's {list(want)} "
                "(a dataset of another robot layout; for an imported LeRobot policy, import it with --dataset)"
            )
