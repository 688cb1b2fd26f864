"""Write the hand-chosen ("manual") slot annotation file for the pick_place demonstrations.

Usage: ``python tools/annotate_manual_keyframes.py --dataset data/pick_place
--out rewind/artifacts/pick_place/keyframes/manual.json``

The heuristic keyframes (``rewind build-db --keyframes heuristic``) are the gripper's close and
open events: ``grasped`` (cube in the closed gripper) and ``placed``. A respawn to ``grasped``
restores a robot state that is only valid while the cube is still in the gripper. The manual
choice is the one an operator would mark as a state that stays safe to return to whatever
happened to the cube: ``approach``, the arm above the cube with the gripper still open, 0.5 s
before the gripper starts to close, and ``placed``, the release over the bin (the same frame as
the heuristic). The frames are chosen by hand in kind, not clicked one by one: this script
locates the same two moments in every demonstration by that rule, and the file it writes is the
``manual`` annotation format (`rewind.keyframes.load_annotations`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from rewind.data.lerobot import read_dataset
from rewind.keyframes import SlotAnnotations, gripper_events

GRIPPER_DIM = 6  # the Piper layout: joints 0-5, gripper 6
LEAD_FRAMES = 15  # 0.5 s at 30 Hz before the gripper starts to close


def approach_and_placed(actions: np.ndarray) -> tuple[int, int] | None:
    g = actions[:, GRIPPER_DIM].astype(np.float64)
    lo, hi = float(g.min()), float(g.max())
    closing = np.flatnonzero(g < hi - 0.02 * (hi - lo))  # the first frame the command leaves "open"
    opens = [t for t, kind in gripper_events(g) if kind == "open"]
    if hi - lo < 1e-3 or closing.size == 0 or not opens:
        return None
    return max(0, int(closing[0]) - LEAD_FRAMES), opens[-1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    args = ap.parse_args()
    ds = read_dataset(args.dataset)
    frames: dict[int, tuple[int, int]] = {}
    skipped = []
    for i in range(ds.num_episodes):
        ep = ds.episode(i)
        f = approach_and_placed(ep.actions)
        if f is None:
            skipped.append(ep.index)
        else:
            frames[ep.index] = f
    args.out.parent.mkdir(parents=True, exist_ok=True)
    SlotAnnotations(("approach", "placed"), frames, "manual").save(args.out)
    print(f"{len(frames)} episodes annotated ({len(skipped)} without a grasp: {skipped}) -> {args.out}")  # noqa: T201
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
