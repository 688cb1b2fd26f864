"""``rewind label``: mark recorded episodes as successes or failures, or list their labels.

    rewind label runs/piper/monitor show                  # list every episode and its label
    rewind label runs/piper/monitor --episode 3 failure   # label (or relabel) episode 3
    rewind label runs/piper/monitor success               # label every still-unlabelled episode

The episodes are rollout records (`rewind.policies.rollout`) as the robot and sim clients write
them with ``--record``; only the ``success`` field of each episode's JSON changes (written to a
temporary file and renamed over the old one, so an interrupted run leaves it whole).
`rewind calibrate` refuses a directory while any of its episodes is unlabelled.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

LABELS = {"success": True, "failure": False}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("directory", type=Path, help="directory of recorded episodes (a --record DIR)")
    # A required positional (not nargs="?"), so that it may follow --episode N on the command line.
    parser.add_argument(
        "label",
        choices=(*LABELS, "show"),
        help="success or failure; show: list the episodes and their labels",
    )
    parser.add_argument(
        "--episode",
        type=int,
        action="append",
        default=None,
        metavar="N",
        help="episode index to label (repeatable); default: every unlabelled episode",
    )


def _episodes(directory: Path) -> dict[int, tuple[Path, dict[str, object]]]:
    from rewind.policies.rollout import RolloutMeta

    if not directory.is_dir():
        raise SystemExit(f"{directory}: not a directory")
    out: dict[int, tuple[Path, dict[str, object]]] = {}
    for path in sorted(directory.glob("episode_*.json")):
        if not path.with_suffix(".npz").is_file():
            continue
        try:
            doc = json.loads(path.read_text())
            meta = RolloutMeta.from_json(doc)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise SystemExit(f"{path}: not a rollout record ({exc})") from None
        out[meta.episode_index] = (path, doc)
    if not out:
        raise SystemExit(f"{directory}: no recorded episodes (episode_XXXXXX.npz + .json)")
    return out


def _name(doc: dict[str, object]) -> str:
    success = doc.get("success")
    return "unlabelled" if success is None else ("success" if success else "failure")


def _write(path: Path, doc: dict[str, object]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    os.replace(tmp, path)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    console = Console()
    episodes = _episodes(args.directory)
    if args.label == "show":
        for index, (_path, doc) in episodes.items():
            console.print(f"episode {index}: {_name(doc)} ({doc.get('steps')} steps, task {doc.get('task')})")
        n = sum(1 for _, doc in episodes.values() if doc.get("success") is None)
        console.print(f"{len(episodes)} episodes, {n} unlabelled")
        return 0
    if args.episode:
        missing = sorted(set(args.episode) - set(episodes))
        if missing:
            raise SystemExit(f"{args.directory}: no episode {missing}; it has {sorted(episodes)}")
        chosen = sorted(set(args.episode))
    else:
        chosen = [i for i, (_, doc) in episodes.items() if doc.get("success") is None]
        if not chosen:
            raise SystemExit(
                f"{args.directory}: no unlabelled episodes; name one with --episode N to relabel it"
            )
    value = LABELS[args.label]
    for index in chosen:
        path, doc = episodes[index]
        before = _name(doc)
        doc["success"] = value
        _write(path, doc)
        console.print(f"episode {index}: {before} -> {args.label}")
    return 0
