"""``rewind render-tasks``: one PNG per simulated task, mid-task, for the README."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

log = logging.getLogger(__name__)

# Control steps into the expert's demonstration at which each picture is taken (mid-task).
_FRAME_AT = {"pick_place": 70, "drawer": 200, "handover": 115}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("docs/images"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", default="480x640", help="HEIGHTxWIDTH of the pictures")


def run(args: argparse.Namespace) -> int:
    from PIL import Image

    from rewind.sim.env import TASKS, make_env
    from rewind.sim.experts import make_expert

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    h, w = (int(v) for v in args.size.lower().split("x"))
    args.out.mkdir(parents=True, exist_ok=True)
    for task in TASKS:
        with make_env(task) as env:
            obs = env.reset(args.seed)
            expert = make_expert(task, env)
            expert.reset(obs)
            for _ in range(_FRAME_AT.get(task, 60)):
                obs, _, terminated, truncated, _ = env.step(expert.act(obs))
                if terminated or truncated:
                    break
            path = args.out / f"{task}.png"
            Image.fromarray(env.render("scene", (h, w))).save(path)
            log.info("wrote %s", path)
    return 0
