"""``rewind import-lerobot``: a LeRobot ACT ``pretrained_model/`` -> a Rewind policy checkpoint.

    rewind import-lerobot outputs/train/act_piper/checkpoints/last/pretrained_model \
        --dataset data/piper_pick --out models/piper/act

The result loads with `rewind.policies.load_policy` and is accepted by every command and by the
inference service; it computes what LeRobot's preprocessor, ``predict_action_chunk`` and
postprocessor compute (`rewind.policies.lerobot_act`). ``--dataset`` (the LeRobot dataset the
policy was trained on) supplies the state and action names and the control rate; without it,
``--state-names`` / ``--action-names`` / ``--control-hz`` do, else generic names and 30 Hz.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.console import Console


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("src", type=Path, help="LeRobot pretrained_model/ directory")
    parser.add_argument("--out", required=True, type=Path, help="the Rewind policy directory to write")
    parser.add_argument("--dataset", type=Path, default=None, help="LeRobot dataset: names and fps")
    parser.add_argument("--state-names", default=None, help="comma-separated observation.state names")
    parser.add_argument("--action-names", default=None, help="comma-separated action names")
    parser.add_argument(
        "--position-indices",
        default=None,
        help="comma-separated state index of each action entry (default: by name, else 0..D-1)",
    )
    parser.add_argument("--control-hz", type=float, default=None, help="default: the dataset's fps, else 30")
    parser.add_argument("--policy-id", default=None, help="default: the last two parts of --out")
    parser.add_argument("--force", action="store_true", help="replace a non-empty --out")


def _names(text: str | None) -> tuple[str, ...] | None:
    if text is None:
        return None
    return tuple(s.strip() for s in text.split(",") if s.strip())


def run(args: argparse.Namespace) -> int:
    from rewind.policies.lerobot_import import LeRobotImportError, Names, import_lerobot

    if args.out.exists() and any(args.out.iterdir()) and not args.force:
        raise SystemExit(f"--out {args.out} exists and is not empty (--force replaces it)")
    try:
        base = Names.from_dataset(args.dataset) if args.dataset is not None else Names()
        positions = None
        if args.position_indices is not None:
            try:
                positions = tuple(int(p) for p in args.position_indices.split(",") if p.strip())
            except ValueError:
                raise SystemExit(f"--position-indices: not integers: {args.position_indices!r}") from None
        names = Names(
            state_names=_names(args.state_names) or base.state_names,
            action_names=_names(args.action_names) or base.action_names,
            control_hz=args.control_hz or base.control_hz,
            position_indices=positions,
        )
        digest = import_lerobot(args.src, args.out, names=names, policy_id=args.policy_id)
    except LeRobotImportError as exc:
        raise SystemExit(f"import-lerobot: {exc}") from None
    from rewind.policies.spec import read_spec

    spec = read_spec(args.out)
    generic = (
        " (generic names: pass --dataset or --state-names/--action-names)"
        if (names.state_names is None and names.action_names is None)
        else ""
    )
    Console().print(
        f"imported {args.src} -> {args.out}: policy {spec.policy_id}, digest {digest[:12]}, "
        f"state {spec.state_size}, action {spec.action_size}, cameras {[c.name for c in spec.cameras]}, "
        f"chunk {spec.chunk_size}, {spec.control_hz:g} Hz{generic}"
    )
    return 0
